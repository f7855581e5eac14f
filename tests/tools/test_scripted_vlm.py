"""ScriptedVLM, the imperfect VLM stand-in: noise, confidence, occlusion-aware abstention, seeds."""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

from talker_rl.tools import ScriptedVLM

K = [[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]]


def context(pixels: int = 16, seed=None) -> dict:
    seg = np.full((64, 64), -1)
    seg.reshape(-1)[:pixels] = 7  # the object's visible pixels
    out = {"object_names": ["cube"], "object_ids": [7], "object_pos": [[0.0, 0.0, 1.0]],
           "intrinsics": K, "extrinsics": np.eye(4), "segmentation": seg}
    if seed is not None:
        out["seed"] = seed
    return out


IMAGE = np.zeros((64, 64, 3), np.uint8)


def test_occlusion_aware_abstains_on_hidden_targets():
    vlm = ScriptedVLM(occlusion_aware=True, min_visible_px=4)
    seen = vlm(IMAGE, "cube", context(pixels=4))
    assert seen.uv == (31.5, 31.5) and seen.confidence == 0.8
    hidden = vlm(IMAGE, "cube", context(pixels=3))
    assert hidden.abstained and hidden.uv is None and hidden.confidence == 0.0
    assert json.loads(hidden.raw_text)["description"] == "cube is hidden"
    # without the mode the same frame gets coordinates (the projection is in view)
    assert ScriptedVLM()(IMAGE, "cube", context(pixels=0)).uv == (31.5, 31.5)


def test_occlusion_aware_needs_the_segmentation():
    ctx = context()
    del ctx["segmentation"]
    with pytest.raises(KeyError, match="ScriptedVLM \\(occlusion_aware\\) needs \\['segmentation'\\]"):
        ScriptedVLM(occlusion_aware=True)(IMAGE, "cube", ctx)


def test_confidence_and_noise_are_configurable():
    vlm = ScriptedVLM(noise_px=3.0, confidence=0.4)
    errors = np.array([np.subtract(vlm(IMAGE, "cube", context(seed=s)).uv, (31.5, 31.5)) for s in range(400)])
    assert 2.5 < errors.std() < 3.5 and abs(errors.mean()) < 0.4
    assert vlm(IMAGE, "cube", context(seed=0)).confidence == 0.4


def test_the_context_seed_decides_the_draw():
    vlm = ScriptedVLM(noise_px=3.0, describe_prob=0.5, seed=1)
    a, b = vlm(IMAGE, "cube", context(seed=11)), vlm(IMAGE, "cube", context(seed=11))
    assert a == b  # in any call order: the instance's generator is not used
    assert len({vlm(IMAGE, "cube", context(seed=s)).raw_text for s in range(8)}) > 1
    other = ScriptedVLM(noise_px=3.0, describe_prob=0.5, seed=2)
    assert [other(IMAGE, "cube", context(seed=s)).raw_text for s in range(8)] != [
        vlm(IMAGE, "cube", context(seed=s)).raw_text for s in range(8)]


def test_validation():
    with pytest.raises(ValueError, match="min_visible_px must be >= 0, got -1"):
        ScriptedVLM(min_visible_px=-1)


def test_grounding_dino_default_box_threshold_is_below_the_cascade_fallback():
    from talker_rl.tools import GroundingDINODetector
    from talker_rl.transforms import ToolCascade, make_evidence_pipeline

    box = inspect.signature(GroundingDINODetector.__init__).parameters["box_threshold"].default
    fallback = inspect.signature(ToolCascade.__init__).parameters["threshold"].default
    pipeline = inspect.signature(make_evidence_pipeline).parameters["detector_threshold"].default
    assert box == 0.25 and box < fallback == pipeline == 0.3
