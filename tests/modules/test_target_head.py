"""The target head: InContextVLA(target_head=True), MaskedBCLoss(target_coef) and train-sft --target-coef."""
import csv
import json
import math

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import TensorDictModule

from talker_rl import schema
from talker_rl.data import load_demos
from talker_rl.distributed import token_counts
from talker_rl.modules import InContextVLA, PromptTransform
from talker_rl.objectives import MaskedBCLoss
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, _target_transforms, run

SMALL = {"action_dim": 2, "chunk_size": 2, "hidden_size": 32, "num_layers": 1, "num_heads": 2,
         "image_patch_size": 4, "image_grid_size": 2}
NAN = float("nan")


def _policy(**kwargs) -> InContextVLA:
    torch.manual_seed(0)
    return InContextVLA(**SMALL, **kwargs)


def _batch(policy, uv: list) -> TensorDict:
    """Three rows of 16 x 16 images with object pixels ``uv`` [3, K, 2] and prompts."""
    n = len(uv)
    td = TensorDict({
        "observation": {"image": torch.randint(0, 255, (n, 3, 16, 16), dtype=torch.uint8,
                                               generator=torch.Generator().manual_seed(1))},
        "language_instruction": NonTensorStack(*["pick up the red cube"] * n),
        "caption": NonTensorStack(*[""] * n),
        "vla_action": {"tokens": torch.randint(256, (n, 2, 2), generator=torch.Generator().manual_seed(2))},
        "evidence": {"objects": {"uv": torch.tensor(uv)}},
    }, batch_size=[n])
    return PromptTransform(policy.prompt_builder, scheme="inject-action-only")(td)


def _constant_head(policy, u: float, v: float) -> None:
    with torch.no_grad():
        policy.target_head.weight.zero_()
        policy.target_head.bias.copy_(torch.tensor([u, v]))


@pytest.fixture(scope="module")
def point_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("point")
    collect(CollectConfig(env="testing:point", episodes=4, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def test_the_head_is_built_last_and_writes_a_normalised_estimate():
    plain, located = _policy(), _policy(target_head=True)
    shared = plain.state_dict()
    # without the option the module and its random init are the ones before it existed
    assert set(located.state_dict()) - set(shared) == {"target_head.weight", "target_head.bias"}
    assert all(torch.equal(shared[k], located.state_dict()[k]) for k in shared)
    assert schema.TARGET_UV_KEY in located.out_keys and schema.TARGET_UV_KEY not in plain.out_keys
    td = _batch(located, [[[4.0, 12.0]], [[8.0, 8.0]], [[NAN, NAN]]])
    _constant_head(located, 0.25, -0.75)
    acting = located(td.exclude("prompt"))
    teacher_forced = located(td.clone(), logits_only=True)
    for out in (acting, teacher_forced):
        assert out[schema.TARGET_UV_KEY].shape == (3, 2)
        assert torch.allclose(out[schema.TARGET_UV_KEY], torch.tensor([[0.25, -0.75]] * 3))
    assert schema.TARGET_UV_KEY not in plain(td.exclude("prompt")).keys(True)
    with pytest.raises(RuntimeError, match="target_head=True"):
        plain.target_uv(torch.zeros(1, 4, 32))


def test_loss_target_hand_computed():
    policy = _policy(target_head=True)
    _constant_head(policy, 0.5, -0.5)
    # 16 x 16 images: (12, 4) px is (0.5, -0.5) normalised, (8, 8) px is (0, 0); the third row's tools abstained
    td = _batch(policy, [[[12.0, 4.0], [1.0, 1.0]], [[8.0, 8.0], [2.0, 2.0]], [[NAN, NAN], [3.0, 3.0]]])
    out = MaskedBCLoss(policy, target_coef=2.0)(td)
    # row 0: no error; row 1: |0.5| per coordinate, Huber(beta=0.05) = 0.5 - 0.025 each, 0.95 per row;
    # the mean over the 2 rows with a target, times target_coef 2
    assert out["loss_target"].item() == pytest.approx(2.0 * (0.0 + 0.95) / 2, abs=1e-5)
    # pixel error: row 1 misses by 0.5 * 8 px in u and v
    assert out["target_pixel_error"].item() == pytest.approx((0.0 + 4 * math.sqrt(2)) / 2, abs=1e-4)
    assert out["num_target_rows"].item() == 2
    per_row = MaskedBCLoss(policy, target_coef=2.0, reduction="none")(td)["loss_target"]
    assert per_row.shape == (3,)
    # group mean: each row's Huber sum times 3 rows / 2 with a target, so that their mean is the mean above
    assert torch.allclose(per_row, torch.tensor([0.0, 2.0 * 0.95 * 3 / 2, 0.0]), atol=1e-5)
    # another slot
    out = MaskedBCLoss(policy, target_coef=1.0, target_slot=1)(td)
    assert out["num_target_rows"].item() == 3
    # token_counts (DDP weights) count the same rows
    assert int(token_counts(MaskedBCLoss(policy, target_coef=1.0), td)["loss_target"]) == 2


def test_loss_target_masking_and_gradient_routing():
    policy = _policy(target_head=True)
    td = _batch(policy, [[[12.0, 4.0]], [[3.0, 9.0]], [[NAN, NAN]]])
    loss = MaskedBCLoss(policy, target_coef=1.0)
    base = loss(td)
    # what a row without a target holds elsewhere never matters (here: its image's estimate is not supervised)
    other = td.clone()
    other["evidence", "objects", "uv"][2] = torch.tensor([[NAN, 5.0]])
    assert torch.equal(loss(other)["loss_target"], base["loss_target"])
    # the term's gradient reaches the head and the backbone, not the action-token head
    policy.zero_grad()
    base["loss_target"].backward()
    assert policy.target_head.weight.grad.abs().sum() > 0
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)  # NaN rows stay out
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.model.parameters())
    assert policy.token_head.weight.grad is None or policy.token_head.weight.grad.abs().sum() == 0
    # and loss_action never trains the target head
    policy.zero_grad()
    loss(td)["loss_action"].backward()
    assert policy.target_head.weight.grad is None or policy.target_head.weight.grad.abs().sum() == 0
    # target_coef = 0: the term is not computed and nothing about targets is read
    plain = MaskedBCLoss(policy)(td.exclude(("evidence", "objects", "uv")))
    assert "loss_target" not in plain.keys()


def test_loss_target_errors():
    policy = _policy(target_head=True)
    td = _batch(policy, [[[12.0, 4.0]], [[3.0, 9.0]], [[NAN, NAN]]])
    with pytest.raises(ValueError, match="target_coef must be >= 0"):
        MaskedBCLoss(policy, target_coef=-1.0)
    with pytest.raises(ValueError, match="target_slot must be an object slot index"):
        MaskedBCLoss(policy, target_coef=1.0, target_slot=-1)
    with pytest.raises(ValueError, match="target_slot must be an object slot index"):
        MaskedBCLoss(policy, target_coef=1.0, target_slot=True)
    with pytest.raises(KeyError, match="target_pixels.*annotated demos"):
        MaskedBCLoss(policy, target_coef=1.0)(td.exclude(("evidence", "objects", "uv")))
    with pytest.raises(ValueError, match="target_slot=1 but .* holds 1 object slots"):
        MaskedBCLoss(policy, target_coef=1.0, target_slot=1)(td)
    bad = td.clone()
    bad["evidence", "objects", "uv"] = torch.zeros(3, 2)
    with pytest.raises(ValueError, match=r"must be shaped \[\*B, K, 2\]"):
        MaskedBCLoss(policy, target_coef=1.0)(bad)
    with pytest.raises(KeyError, match="target_uv.*target_head=True"):
        MaskedBCLoss(_policy(), target_coef=1.0)(td)
    flat = td.clone()
    flat["observation", "image"] = torch.zeros(3, 16, 16, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"target_image\) must be shaped \[\*B, C, H, W\]"):
        MaskedBCLoss(policy, target_coef=1.0)._target_uv(flat, (3,))

    class ThreeNumbers(torch.nn.Module):  # any actor: here one whose estimate has 3 numbers, not 2
        def forward(self, tokens):
            return torch.zeros(*tokens.shape, 256), torch.zeros(tokens.shape[0], 3)

    actor = TensorDictModule(ThreeNumbers(), in_keys=[schema.ACTION_TOKENS_KEY],
                             out_keys=[schema.ACTION_LOGITS_KEY, schema.TARGET_UV_KEY])
    with pytest.raises(ValueError, match=r"the target estimate must be shaped \[\*B, 2\] = \[3, 2\], got \(3, 3\)"):
        MaskedBCLoss(actor, use_text_logits=False, target_coef=1.0)(td)


def test_the_head_survives_a_checkpoint(tmp_path):
    policy = _policy(target_head=True)
    again = InContextVLA.from_pretrained(policy.save_pretrained(tmp_path / "p"))
    assert again.target_head is not None
    assert torch.equal(again.target_head.weight, policy.target_head.weight)
    # a checkpoint written before the option loads without the head
    old = _policy().save_pretrained(tmp_path / "old")
    config = json.loads((old / "config.json").read_text())
    del config["target_head"]
    (old / "config.json").write_text(json.dumps(config))
    assert InContextVLA.from_pretrained(old).target_head is None


def test_train_sft_labels_are_each_rows_named_object(point_demos):
    buffer = load_demos(point_demos, batch_size=64)
    td = buffer.sample()
    for transform in _target_transforms(TrainSFTConfig(demos=str(point_demos), target_coef=1.0), torch.Generator()):
        td = transform(td)
    labels = td[schema.OBJECTS_UV_KEY][:, 0]
    finite = torch.isfinite(labels).all(-1)
    assert finite.float().mean() > 0.9
    # the named object ("red cube", the point env's only object) is the centroid of its segmentation pixels
    for row in finite.nonzero().squeeze(-1).tolist():
        seg = td[schema.SEGMENTATION_KEY][row, 0]
        rows, cols = (seg == td[schema.OBJECT_IDS_KEY][row, 0]).nonzero(as_tuple=True)
        assert labels[row].tolist() == pytest.approx([cols.float().mean().item(), rows.float().mean().item()], abs=1e-4)
    assert _target_transforms(TrainSFTConfig(demos=str(point_demos)), torch.Generator()) == []


def test_train_sft_target_coef_learns_to_locate(point_demos, tmp_path):
    summary = run(TrainSFTConfig(demos=str(point_demos), evidence="none", out=str(tmp_path / "run"), steps=150,
                                 batch_size=16, lr=3e-3, warmup_steps=2, log_every=5, checkpoint_every=1000,
                                 target_coef=1.0, logger="csv", hidden_size=32, num_layers=1, num_heads=2,
                                 image_patch_size=8, image_grid_size=4, chunk_size=4, threads=1), progress=False)
    assert InContextVLA.from_pretrained(summary["policy"]).target_head is not None
    logs = list((tmp_path / "run" / "logs").rglob("target_pixel_error.csv"))
    assert logs, "target_pixel_error was not logged"
    values = [float(row[1]) for row in csv.reader(logs[0].read_text().splitlines()) if row and row[0] != "step"]
    first, last = sum(values[:3]) / 3, sum(values[-3:]) / 3
    # 32 px images; the cube moves over most of the image: a constant guess misses it by several pixels
    assert first > 4.0 and last < first / 2, (first, last)


def test_train_sft_target_coef_errors(point_demos, tmp_path, strip_segmentation):
    with pytest.raises(ValueError, match="target_coef must be >= 0"):
        TrainSFTConfig(demos=str(point_demos), target_coef=-0.5)
    blind = strip_segmentation(point_demos, tmp_path / "blind")
    with pytest.raises(ValueError, match="--target-coef 1.0 labels the named object's pixel with the oracle detector"):
        run(TrainSFTConfig(demos=str(blind), evidence="none", out=str(tmp_path / "run"), steps=2, target_coef=1.0,
                           logger="none", hidden_size=32, num_layers=1, num_heads=2, threads=1), progress=False)
