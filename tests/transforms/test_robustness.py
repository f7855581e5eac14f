"""CentroidNoise and DetectorDropout: battery, seeding, statistics, carry-forward."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv

from _battery import TransformBattery, point_env
from talker_rl import schema
from talker_rl.tools import ScriptedVLM, SegmentationOracle
from talker_rl.transforms import (
    CentroidNoise,
    DetectorDropout,
    EpisodeSeed,
    InstructionParser,
    KeyframeGate,
    ObjectDetection,
    ToolCascade,
)


def make_noise():
    return Compose(
        KeyframeGate(period=2), EpisodeSeed(), InstructionParser(max_objects=2),
        ObjectDetection(SegmentationOracle()), CentroidNoise(3.0, seed=0),
    )


def make_dropout():
    return Compose(
        EpisodeSeed(), InstructionParser(max_objects=2), ObjectDetection(SegmentationOracle()),
        DetectorDropout(0.5, seed=0),
    )


class TestCentroidNoiseBattery(TransformBattery):
    make_transform = staticmethod(make_noise)
    out_keys = [schema.OBJECTS_UV_KEY, schema.OBJECTS_SCORE_KEY]
    noise_key = schema.OBJECTS_UV_KEY


class TestDetectorDropoutBattery(TransformBattery):
    make_transform = staticmethod(make_dropout)
    out_keys = [schema.OBJECTS_UV_KEY, schema.OBJECTS_SOURCE_KEY]
    noise_key = schema.OBJECTS_SOURCE_KEY


def _objects(n, source=1):
    """``n`` identical detections from ``n`` episodes (episode seeds 0 .. n-1, step 0)."""
    return TensorDict(
        {"evidence": {
            "objects": {
                "uv": torch.full((n, 2, 2), 20.0),
                "score": torch.full((n, 2), 0.9),
                "source": torch.tensor([source, 2]).expand(n, 2).clone(),
            },
            "episode_seed": torch.arange(n)[:, None],
            "episode_step": torch.zeros(n, 1, dtype=torch.long),
        }},
        batch_size=[n],
    )


def test_noise_statistics_and_only_detector_slots():
    out = CentroidNoise(4.0, seed=0)(_objects(4000))
    error = out["evidence", "objects", "uv"][:, 0] - 20.0
    assert error.mean().abs() < 0.3 and error.std().item() == pytest.approx(4.0, rel=0.05)
    assert (out["evidence", "objects", "uv"][:, 1] == 20.0).all()  # the VLM slot is untouched


def test_noise_is_reproducible_and_seed_dependent():
    a = CentroidNoise(2.0, seed=1)(_objects(5))["evidence", "objects", "uv"]
    b = CentroidNoise(2.0, seed=1)(_objects(5))["evidence", "objects", "uv"]
    c = CentroidNoise(2.0, seed=2)(_objects(5))["evidence", "objects", "uv"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_noise_score_decay():
    out = CentroidNoise(5.0, seed=0, score_decay_px=5.0)(_objects(200))
    noise = (out["evidence", "objects", "uv"][:, 0] - 20.0).norm(dim=-1)
    torch.testing.assert_close(out["evidence", "objects", "score"][:, 0], 0.9 * torch.exp(-noise / 5.0))


def test_noise_drawn_once_per_keyframe_not_accumulated():
    env = TransformedEnv(point_env(), make_noise())
    env.set_seed(0)
    r = env.rollout(6, lambda td: td.set("action", torch.tensor([0.0, 0.0, 0.0, -1.0])), break_when_any_done=False)
    uv, kf = r["next", "evidence", "objects", "uv"][:, 0], r["next", "evidence", "keyframe"].squeeze(-1)
    for t in range(1, 6):
        if not kf[t]:
            assert torch.equal(uv[t], uv[t - 1])
        else:
            assert not torch.equal(uv[t], uv[t - 1])


def test_dropout_rate_and_reproducibility():
    out = DetectorDropout(0.3, seed=0)(_objects(4000))
    dropped = out["evidence", "objects", "source"][:, 0] == schema.SOURCE_NONE
    assert dropped.float().mean().item() == pytest.approx(0.3, abs=0.03)
    assert torch.isnan(out["evidence", "objects", "uv"][dropped]).any()
    assert (out["evidence", "objects", "source"][:, 1] == schema.SOURCE_VLM).all()
    again = DetectorDropout(0.3, seed=0)(_objects(4000))
    assert torch.equal(again["evidence", "objects", "source"], out["evidence", "objects", "source"])
    per_slot = DetectorDropout(1.0, per="slot")(_objects(3, source=1))
    assert per_slot["evidence", "objects", "source"][:, 0].tolist() == [0, 0, 0]


def test_cascade_covers_dropped_frames_with_the_vlm():
    env = TransformedEnv(point_env(), Compose(
        KeyframeGate(period=1), InstructionParser(max_objects=1),
        ToolCascade(SegmentationOracle(), ScriptedVLM(), threshold=0.3, detector_dropout=0.5, seed=0)))
    env.set_seed(0)
    r = env.rollout(20, break_when_any_done=False)
    source = r["next", "evidence", "objects", "source"][:, 0]
    calls = r["next", "evidence", "tool_calls"][-1]
    assert set(source.tolist()) == {1, 2}  # detector where kept, VLM exactly where dropped
    assert int(calls[2]) == int((source == 2).sum()) + int(r["evidence", "objects", "source"][0, 0] == 2)


def test_validation():
    with pytest.raises(ValueError, match="sigma_px"):
        CentroidNoise(-1.0)
    with pytest.raises(ValueError, match="p must be in"):
        DetectorDropout(1.5)
    with pytest.raises(KeyError, match="CentroidNoise"):
        CentroidNoise(1.0)(TensorDict({}))
