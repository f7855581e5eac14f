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
GRIPPER = re.compile(r"gripper: \(x=(-?\d+), y=(-?\d+)")


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe-demos")
    collect(CollectConfig(env="testing:point", episodes=12, out=str(root), image_size=32, logger="none", videos=0),
            progress=False)
    data = make_sft_buffer(root, chunk_size=2, captions="none", batch_size=1,
                           action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4))
    return episode_steps(data)


def _features(captions) -> torch.Tensor:
    rows = []
    for text in captions:
        cube, gripper = CUBE.search(str(text)), GRIPPER.search(str(text))
        rows.append([float(cube[1]), float(cube[2]), float(gripper[1]), float(gripper[2]), 1.0])
    return torch.tensor(rows)


def _trained_follower(steps):
    """A linear policy fitted (least squares) from the caption's numbers to the expert's first chunk."""
    factual, _ = counterfactual_pairs(steps, CONFIG)
    x = _features(factual.get(schema.CAPTION_KEY).tolist())
    y = steps.get(schema.ACTION_CHUNK_KEY).flatten(1)
    weights = torch.linalg.lstsq(x, y).solution
    return TensorDictModule(lambda captions: (_features(captions) @ weights).unflatten(-1, (2, 4)),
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
