"""The counterfactual-evidence probe on a toy where the answer is known, and its bad input."""
import re

import pytest
import torch
from tensordict import NonTensorStack
from tensordict.nn import TensorDictModule
from torchrl.data.vla import UniformActionTokenizer

from talker_rl import schema
from talker_rl.data import EvidenceConfig, make_sft_buffer
from talker_rl.evaluation import counterfactual_pairs, counterfactual_probe, episode_steps
from talker_rl.scripts.collect import CollectConfig, collect

CONFIG = EvidenceConfig(single_template=True)  # "red cube: (x=U, y=V, depth=D)": a toy policy can read it
CUBE = re.compile(r"red cube: \(x=(-?\d+), y=(-?\d+)")
ANY_CUBE = re.compile(r"cube: \(x=(-?\d+), y=(-?\d+)")  # "red cube" or "cube"
GRIPPER = re.compile(r"gripper: \(x=(-?\d+), y=(-?\d+)")


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe-demos")
    collect(CollectConfig(env="testing:point", episodes=12, out=str(root), image_size=32, logger="none", videos=0),
            progress=False)
    data = make_sft_buffer(root, chunk_size=2, captions="none", batch_size=1,
                           action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4))
    return episode_steps(data)


def _features(captions, pattern=CUBE) -> torch.Tensor:
    rows = []
    for text in captions:
        cube, gripper = pattern.search(str(text)), GRIPPER.search(str(text))
        rows.append([float(cube[1]), float(cube[2]), float(gripper[1]), float(gripper[2]), 1.0])
    return torch.tensor(rows)


def _trained_follower(steps, pattern=CUBE):
    """A linear policy fitted (least squares) from the caption's numbers to the expert's first chunk."""
    factual, _ = counterfactual_pairs(steps, CONFIG)
    x = _features(factual.get(schema.CAPTION_KEY).tolist())
    y = steps.get(schema.ACTION_CHUNK_KEY).flatten(1)
    weights = torch.linalg.lstsq(x, y).solution
    return TensorDictModule(lambda captions: (_features(captions, pattern) @ weights).unflatten(-1, (2, 4)),
                            in_keys=[schema.CAPTION_KEY], out_keys=[schema.ACTION_CHUNK_KEY])


def test_only_the_target_moves_in_the_counterfactual(steps):
    factual, moved = counterfactual_pairs(steps, CONFIG)
    before, after = _features(factual.get(schema.CAPTION_KEY).tolist()), _features(moved.get(schema.CAPTION_KEY).tolist())
    assert torch.equal(after[:, :2], before[:, :2].roll(-1, 0))  # the cube where the next episode had it
    assert torch.equal(after[:, 2:], before[:, 2:])  # the gripper as observed
    assert torch.equal(moved["observation", "image"], steps["observation", "image"])  # same observations


def test_a_caption_follower_moves_toward_the_described_location_and_a_blind_policy_does_not(steps):
    follower = counterfactual_probe(_trained_follower(steps), steps, CONFIG)
    assert follower["pairs"] == 12
    assert follower["follow"] > 0.5 and follower["toward"] >= 0.9, follower
    blind_weights = steps.get(schema.ACTION_CHUNK_KEY).mean(0)
    blind = TensorDictModule(lambda image: blind_weights.expand(image.shape[0], 2, 4),
                             in_keys=[("observation", "image")], out_keys=[schema.ACTION_CHUNK_KEY])
    result = counterfactual_probe(blind, steps, CONFIG)
    assert result["follow"] == 0.0 and result["response"] == 0.0 and result["toward"] == 0.0


def test_object_direction_compares_with_the_described_displacement(steps):
    """direction="object": the response against the cube's world displacement to the paired episode."""
    follower = _trained_follower(steps)
    result = counterfactual_probe(follower, steps, CONFIG, direction="object")
    factual, moved = counterfactual_pairs(steps, CONFIG)
    chunk = lambda td: follower(td).get(schema.ACTION_CHUNK_KEY)[..., :3].mean(-2)
    response = chunk(moved) - chunk(factual)
    cube = steps.get(schema.OBJECT_POS_KEY)[:, 0]
    shift = cube.roll(-1, 0) - cube  # where the moved caption puts the cube, minus where it is
    assert result["follow"] == pytest.approx(float((response * shift).sum() / (shift**2).sum()), rel=1e-5)
    assert result["object_shift"] == pytest.approx(float(shift.norm(dim=-1).mean()), rel=1e-6)
    assert "expert_shift" not in result and result["toward"] >= 0.9, result
    blind_weights = steps.get(schema.ACTION_CHUNK_KEY).mean(0)
    blind = TensorDictModule(lambda image: blind_weights.expand(image.shape[0], 2, 4),
                             in_keys=[("observation", "image")], out_keys=[schema.ACTION_CHUNK_KEY])
    blind_result = counterfactual_probe(blind, steps, CONFIG, direction="object")
    assert blind_result["follow"] == 0.0 and blind_result["toward"] == 0.0
    with pytest.raises(ValueError, match=r"Unknown direction 'world'"):
        counterfactual_probe(follower, steps, CONFIG, direction="world")
    with pytest.raises(ValueError, match=r"position_dims must name the three translation dims, got \[0, 1\]"):
        counterfactual_probe(follower, steps, CONFIG, direction="object", position_dims=[0, 1])
    with pytest.raises(KeyError, match=r"the rows have no \('privileged', 'object_pos'\)"):
        counterfactual_probe(follower, steps.exclude(schema.OBJECT_POS_KEY), CONFIG, direction="object")


def test_by_target_pairs_rows_within_each_named_object(steps):
    """Rows naming "cube" and "red cube" (the point env's one object, so both are located): without by_target the
    mix is refused; with it each object's rows are probed on their own and the figures pool their pairs."""
    mixed = steps.clone()
    names = ["pick up the red cube", "pick up the cube"] * 6
    mixed.set(schema.INSTRUCTION_KEY, NonTensorStack(*names))
    follower = _trained_follower(steps, pattern=ANY_CUBE)
    with pytest.raises(ValueError, match=r"not in the scene.*by_target=True"):
        counterfactual_probe(follower, mixed, CONFIG)
    result = counterfactual_probe(follower, mixed, CONFIG, by_target=True)
    assert sorted(result["groups"]) == ["cube", "red cube"] and result["pairs"] == 12
    red_cube_rows, cube_rows = mixed[0::2], mixed[1::2]
    assert result["groups"]["cube"] == counterfactual_probe(follower, cube_rows, CONFIG)
    assert result["groups"]["red cube"] == counterfactual_probe(follower, red_cube_rows, CONFIG)
    # pooled over the pairs: the least-squares slope of all 12, not a mean of the two slopes
    response, shift = [], []
    for rows in (cube_rows, red_cube_rows):
        factual, moved = counterfactual_pairs(rows, CONFIG)
        chunk = lambda td: follower(td).get(schema.ACTION_CHUNK_KEY)[..., :3].mean(-2)
        expert = rows.get(schema.ACTION_CHUNK_KEY)[..., :3].mean(-2)
        response.append(chunk(moved) - chunk(factual))
        shift.append(expert.roll(-1, 0) - expert)
    response, shift = torch.cat(response), torch.cat(shift)
    assert result["follow"] == pytest.approx(float((response * shift).sum() / (shift**2).sum()), rel=1e-6)
    assert result["toward"] == pytest.approx(float(((response * shift).sum(-1) > 0).float().mean()))
    assert result["follow"] > 0.5, result
    lonely = mixed[:3].clone()  # red cube, cube, red cube: only "red cube" has two rows
    assert sorted(counterfactual_probe(follower, lonely, CONFIG, by_target=True)["groups"]) == ["red cube"]
    with pytest.raises(ValueError, match=r"no named object has two rows"):
        counterfactual_probe(follower, mixed[:2], CONFIG, by_target=True)


def test_bad_input(steps):
    other = steps.clone()
    other.set(schema.INSTRUCTION_KEY, NonTensorStack(*(["open the drawer"] + ["pick up the red cube"] * 11)))
    with pytest.raises(ValueError, match=r"not in the scene"):
        counterfactual_pairs(other, CONFIG)
    with pytest.raises(ValueError, match=r"position_dims \[7\] must index the action's 4 dimensions"):
        counterfactual_probe(_trained_follower(steps), steps, CONFIG, position_dims=[7])
    same = steps[:2].clone()
    same.set(schema.ACTION_CHUNK_KEY, torch.zeros(2, 2, 4))
    with pytest.raises(ValueError, match="no shift to follow"):
        counterfactual_probe(_trained_follower(steps), same, CONFIG)
