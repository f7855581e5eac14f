"""OccludeTarget: which pixels it paints, with what, how often, and its errors; train-sft --occlude-target."""
import json

import pytest
import torch
from tensordict import TensorDict

from talker_rl import schema
from talker_rl.data import OccludeTarget, load_demos
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, _target_transforms, run


def _scene(n=1, *, query="red cube", names=("cube", "plate"), ids=(7, 9)):
    """n copies of a 8 x 8 image: background 10, the cube (id 7) rows 1-2 cols 1-2 at 200, the plate (id 9)
    rows 5-6 cols 5-6 at 100, per channel offsets so that the median is checked per channel."""
    image = torch.full((n, 3, 8, 8), 10, dtype=torch.uint8) + torch.arange(3, dtype=torch.uint8).view(1, 3, 1, 1)
    seg = torch.full((n, 1, 8, 8), -1, dtype=torch.int64)
    image[..., 1:3, 1:3] = 200
    seg[..., 1:3, 1:3] = ids[0]
    image[..., 5:7, 5:7] = 100
    seg[..., 5:7, 5:7] = ids[1]
    td = TensorDict({schema.IMAGE_KEY: image, schema.SEGMENTATION_KEY: seg,
                     schema.OBJECT_IDS_KEY: torch.tensor([list(ids)] * n)}, batch_size=[n])
    td.set_non_tensor(schema.OBJECT_NAMES_KEY, list(names))
    td.set_non_tensor(schema.OBJECT_QUERIES_KEY, [query, "plate"])
    return td


def test_paints_the_named_objects_mask_grown_by_the_margin_with_the_median():
    td = _scene()
    before = td[schema.IMAGE_KEY].clone()
    out = OccludeTarget(1.0, margin=0)(td.clone())[schema.IMAGE_KEY]
    changed = (out != before).any(1)[0]
    expected = torch.zeros(8, 8, dtype=torch.bool)
    expected[1:3, 1:3] = True
    assert torch.equal(changed, expected)  # the cube only, not the plate
    assert out[0, :, 1, 1].tolist() == [10, 11, 12]  # the per-channel median (the background)
    # margin 1: a ring of one pixel around the cube too (painted over a plate pixel there to see it)
    td[schema.IMAGE_KEY][..., 3, 3] = 100
    before = td[schema.IMAGE_KEY].clone()
    grown = OccludeTarget(1.0, margin=1)(td.clone())[schema.IMAGE_KEY]
    region = torch.zeros(8, 8, dtype=torch.bool)
    region[0:4, 0:4] = True
    assert (grown[0][:, region] == torch.tensor([10, 11, 12], dtype=torch.uint8)[:, None]).all()
    assert torch.equal(grown[0][:, ~region], before[0][:, ~region])
    # slot 1 names the plate
    plate = OccludeTarget(1.0, margin=0, slot=1)(td.clone())[schema.IMAGE_KEY]
    assert (plate != before).any(1)[0].nonzero().tolist() == [[5, 5], [5, 6], [6, 5], [6, 6]]


def test_interpolate_fill_follows_each_rows_shading():
    td = _scene()
    # a horizontal ramp 0, 10, ..., 70 per row (channel c adds c): the interpolated cube pixels continue it
    ramp = (torch.arange(8) * 10).view(1, 1, 1, 8) + torch.arange(3).view(1, 3, 1, 1)
    image = ramp.expand(1, 3, 8, 8).clone()
    image[..., 1:3, 1:3] = 200
    td.set(schema.IMAGE_KEY, image.to(torch.uint8))
    out = OccludeTarget(1.0, margin=0, fill="interpolate")(td.clone())[schema.IMAGE_KEY]
    assert torch.equal(out, ramp.expand(1, 3, 8, 8).to(torch.uint8))
    # a run at the left edge repeats its right neighbour; rows without mask are untouched
    td[schema.SEGMENTATION_KEY][..., 4, 0:2] = 7
    image = out.clone()
    image[..., 4, 0:2] = 250
    td.set(schema.IMAGE_KEY, image)
    edge = OccludeTarget(1.0, margin=0, fill="interpolate")(td.clone())[schema.IMAGE_KEY]
    assert edge[0, :, 4, 0:2].tolist() == [[20, 20], [21, 21], [22, 22]]
    assert torch.equal(edge[0, :, 5:], image[0, :, 5:])
    with pytest.raises(ValueError, match="Unknown fill 'blur'"):
        OccludeTarget(0.5, fill="blur")


def test_probability_and_determinism():
    td = _scene(400)
    before = td[schema.IMAGE_KEY].clone()
    out = OccludeTarget(0.3, seed=4)(td.clone())[schema.IMAGE_KEY]
    hidden = (out != before).flatten(1).any(1)
    assert 0.22 < hidden.float().mean().item() < 0.38
    # the draws are one uniform per row from the seeded generator
    draws = torch.rand(400, generator=torch.Generator().manual_seed(4)) < 0.3
    assert torch.equal(hidden, draws)
    assert torch.equal(OccludeTarget(0.3, seed=4)(td.clone())[schema.IMAGE_KEY], out)
    assert not torch.equal(OccludeTarget(0.3, seed=5)(td.clone())[schema.IMAGE_KEY], out)
    assert torch.equal(OccludeTarget(0.0)(td.clone())[schema.IMAGE_KEY], before)


def test_abstains_where_the_object_is_unknown_or_out_of_view():
    hidden = _scene()
    hidden[schema.SEGMENTATION_KEY][hidden[schema.SEGMENTATION_KEY] == 7] = -1  # the cube out of view
    for td in (_scene(query=""), _scene(query="green bowl"), hidden):
        before = td[schema.IMAGE_KEY].clone()
        assert torch.equal(OccludeTarget(1.0)(td)[schema.IMAGE_KEY], before)


def test_replay_buffer_and_compose_leave_the_storage_untouched():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.envs.transforms import Compose

    data = _scene(6)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(6), batch_size=4)
    buffer.append_transform(Compose(OccludeTarget(1.0, margin=0)))
    buffer.extend(data)
    sample = buffer.sample()
    # every sampled row has its cube painted with the background colour; the stored rows keep theirs
    assert (sample[schema.IMAGE_KEY][..., 1:3, 1:3] == torch.tensor([10, 11, 12]).view(1, 3, 1, 1)).all()
    assert (buffer.storage[:][schema.IMAGE_KEY][..., 1:3, 1:3] == 200).all()


def test_errors():
    with pytest.raises(ValueError, match="prob must be in"):
        OccludeTarget(1.5)
    with pytest.raises(ValueError, match="margin must be >= 0"):
        OccludeTarget(0.5, margin=-1)
    with pytest.raises(ValueError, match="slot must be >= 0"):
        OccludeTarget(0.5, slot=-1)
    with pytest.raises(KeyError, match="OccludeTarget: the segmentation"):
        OccludeTarget(1.0)(_scene().exclude(schema.SEGMENTATION_KEY))
    with pytest.raises(KeyError, match="OccludeTarget: the queries"):
        OccludeTarget(1.0)(_scene().exclude(schema.OBJECT_QUERIES_KEY))
    td = _scene()
    td.set(schema.SEGMENTATION_KEY, torch.zeros(1, 1, 4, 4, dtype=torch.int64))
    with pytest.raises(ValueError, match="does not match the image"):
        OccludeTarget(1.0)(td)
    td = _scene()
    td.set(schema.IMAGE_KEY, torch.zeros(1, 8, 8, 3, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"must be \[\*B, 3, H, W\]"):
        OccludeTarget(1.0)(td)
    with pytest.raises(ValueError, match="occlude_target must be in"):
        TrainSFTConfig(demos="x", occlude_target=2.0)
    with pytest.raises(ValueError, match="occlude_margin must be >= 0"):
        TrainSFTConfig(demos="x", occlude_target=0.5, occlude_margin=-2)
    with pytest.raises(ValueError, match="Unknown occlude_fill 'zeros'"):
        TrainSFTConfig(demos="x", occlude_target=0.5, occlude_fill="zeros")


@pytest.fixture(scope="module")
def point_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("point")
    collect(CollectConfig(env="testing:point", episodes=3, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def test_train_sft_hides_the_cube_in_sampled_demo_rows(point_demos):
    config = TrainSFTConfig(demos=str(point_demos), occlude_target=1.0, occlude_margin=0)
    td = load_demos(point_demos, batch_size=64).sample()
    before = td[schema.IMAGE_KEY].clone()
    for transform in _target_transforms(config, torch.Generator().manual_seed(0)):
        td = transform(td)
    cube = td[schema.SEGMENTATION_KEY][:, 0] == td[schema.OBJECT_IDS_KEY][:, :1, None]
    visible = cube.flatten(1).any(1)
    assert visible.float().mean() > 0.9
    changed = (td[schema.IMAGE_KEY] != before).any(1)
    # every changed pixel is a cube pixel, and the cube's pixels now hold one colour per image
    assert not (changed & ~cube).any()
    for row in visible.nonzero().squeeze(-1).tolist()[:8]:
        colours = td[schema.IMAGE_KEY][row][:, cube[row]]
        assert (colours == colours[:, :1]).all()


def test_train_sft_records_the_option_and_refuses_demos_without_segmentation(point_demos, tmp_path, strip_segmentation):
    summary = run(TrainSFTConfig(demos=str(point_demos), evidence="none", out=str(tmp_path / "run"), steps=3,
                                 batch_size=4, warmup_steps=1, log_every=1, checkpoint_every=1000, occlude_target=0.5,
                                 logger="none", hidden_size=16, num_layers=1, num_heads=2, prefetch=0),
                  progress=False)
    assert summary["steps"] == 3
    assert json.loads((tmp_path / "run" / "train_config.json").read_text())["occlude_target"] == 0.5
    blind = strip_segmentation(point_demos, tmp_path / "blind")
    with pytest.raises(ValueError, match="--occlude-target 0.5 finds the named object in the demos"):
        run(TrainSFTConfig(demos=str(blind), evidence="none", out=str(tmp_path / "b"), steps=1, occlude_target=0.5,
                           logger="none"), progress=False)
