"""make_evidence_pipeline: battery, env wrapping, offline annotation, real envs, hf backends."""
from __future__ import annotations

import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from _battery import TransformBattery, point_env, raw_rollout, two_arm_env
from talker_rl import schema
from talker_rl.transforms import make_evidence_pipeline
from talker_rl.schema import DEPTH_MAP_KEY, GRIPPER_OBJECT_RELATION_KEY, OBJECT_QUERIES_KEY

EVIDENCE = [
    schema.KEYFRAME_KEY,
    schema.GRIPPER_UV_KEY,
    schema.GRIPPER_DEPTH_KEY,
    schema.OBJECTS_UV_KEY,
    schema.OBJECTS_DEPTH_KEY,
    schema.OBJECTS_SOURCE_KEY,
    schema.TOOL_CALLS_KEY,
    GRIPPER_OBJECT_RELATION_KEY,
]


def make_pipeline():
    return make_evidence_pipeline(max_objects=2, period=3)


class TestPipelineBattery(TransformBattery):
    make_transform = staticmethod(make_pipeline)
    out_keys = EVIDENCE


def test_order_of_the_pipeline():
    names = [type(t).__name__ for t in make_evidence_pipeline(detector_dropout=0.2, centroid_noise_px=2.0)]
    assert names == [
        "KeyframeGate", "EpisodeSeed", "InstructionParser", "GripperProjection", "DepthEstimation", "ObjectDetection",
        "DetectorDropout", "CentroidNoise", "VLMLocator", "DepthSampling", "SpatialRelations",
    ]
    assert "ObjectDetection" not in [type(t).__name__ for t in make_evidence_pipeline(cascade="vlm")]
    assert "VLMLocator" not in [type(t).__name__ for t in make_evidence_pipeline(cascade="detector")]


def test_env_values_on_two_arm_scene():
    env = TransformedEnv(two_arm_env(), make_evidence_pipeline(max_objects=4, period=5))
    env.set_seed(0)
    td = env.reset()
    assert td.get(OBJECT_QUERIES_KEY).tolist() == ["red cube", "white plate", "green cube", ""]
    assert td["evidence", "gripper", "uv"].shape == (2, 2)
    assert td["evidence", "objects", "mask"].tolist() == [True, True, True, False]
    visible = td["evidence", "objects", "source"][:3] == schema.SOURCE_DETECTOR
    assert visible.any()
    assert torch.isfinite(td["evidence", "objects", "depth"][:3][visible]).all()
    assert ((td["evidence", "objects", "depth"][:3][visible] >= 0) & (td["evidence", "objects", "depth"][:3][visible] <= 1)).all()
    assert td["evidence", "tool_calls"].tolist()[:2] == [1, 1]
    env.close()


def test_annotating_a_replay_buffer_of_demos():
    data = raw_rollout(point_env, 6).clone()
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.extend(data)
    stored = rb[:]  # a stored trajectory, batch [T]
    out = make_evidence_pipeline(max_objects=2, period=3, on_gripper_change=False, time_dim=0)(stored.clone())
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [True, False, False, True, False, False]
    assert out["evidence", "tool_calls"][:, 1].tolist() == [1, 1, 1, 2, 2, 2]
    uv = out["evidence", "objects", "uv"]
    torch.testing.assert_close(uv[1], uv[0], equal_nan=True)  # carried forward
    # a keyframe row gets the same evidence as a single-frame call
    single = make_evidence_pipeline(max_objects=2)(data[3].clone())
    torch.testing.assert_close(single["evidence", "objects", "uv"], uv[3], equal_nan=True)
    # without a declared time dim, every row is annotated alone
    rows = make_evidence_pipeline(max_objects=2, period=3)(stored.clone())
    assert rows["evidence", "keyframe"].all() and rows["evidence", "tool_calls"][:, 1].tolist() == [1] * 6
    for t in range(6):
        alone = make_evidence_pipeline(max_objects=2)(data[t].clone())
        torch.testing.assert_close(rows["evidence", "objects", "uv"][t], alone["evidence", "objects", "uv"], equal_nan=True)


def test_decisions_and_the_gating_sweep_through_the_pipeline():
    def keyframes(**options):
        env = TransformedEnv(point_env(), make_evidence_pipeline(max_objects=1, **options))
        env.set_seed(0)
        calls = []

        def policy(td):  # closes the gripper from step 6 on
            calls.append(1)
            return td.set("action", torch.tensor([0.0, 0.0, 0.0, 1.0 if len(calls) > 5 else -1.0]))

        r = env.rollout(24, policy, break_when_any_done=False)
        decision = r["evidence", "decision"].squeeze(-1)
        keyframe = r["evidence", "keyframe"].squeeze(-1)
        assert not (keyframe & ~decision).any()
        # tools ran exactly on the keyframes, and every keyframe was read by a decision
        assert int(r["next", "evidence", "tool_calls"][-1, 0]) == int(keyframe.sum()) + int(
            r["next", "evidence", "keyframe"][-1].sum())
        return [t for t, k in enumerate(keyframe.tolist()) if k]

    assert keyframes(schedule="initial", decision_every=4) == [0]
    assert keyframes(schedule="gripper_change", decision_every=4) == [0, 8]
    assert keyframes(schedule="periodic", period=2, decision_every=4) == [0, 8, 16]
    assert keyframes(schedule="every_decision", decision_every=4) == [0, 4, 8, 12, 16, 20]
    assert keyframes(period=10) == [0, 6, 16]  # H = 1: the gripper change itself, then 10 steps
    with pytest.raises(ValueError, match="schedule must be one of"):
        make_evidence_pipeline(schedule="often")


class _Dummy:
    """A backend that is never called (the option checks run at construction)."""

    def __init__(self, **attributes):
        self.__dict__.update(attributes)

    def __call__(self, *args):
        raise AssertionError("not called")


def test_detector_box_threshold_must_be_below_the_fallback_threshold():
    models = {"depth": _Dummy(), "vlm": _Dummy(), "detector": _Dummy(box_threshold=0.35)}
    with pytest.raises(ValueError, match=r"keeps boxes scoring >= 0.35.*detector_threshold=0.3"):
        make_evidence_pipeline(backend="hf", hf_models=models)
    models["detector"] = _Dummy(box_threshold=0.25)
    assert make_evidence_pipeline(backend="hf", hf_models=models) is not None
    make_evidence_pipeline(backend="hf", hf_models={**models, "detector": _Dummy(box_threshold=0.35)}, cascade="detector")


def test_scripted_vlm_options_reach_the_vlm():
    def run(**options):
        env = TransformedEnv(point_env(), make_evidence_pipeline(max_objects=1, cascade="vlm", **options))
        env.set_seed(0)
        return env.reset()

    exact, degraded = run(), run(vlm_noise_px=6.0, vlm_confidence=0.55)
    assert exact["evidence", "objects", "score"].tolist() == pytest.approx([0.8])
    assert degraded["evidence", "objects", "score"].tolist() == pytest.approx([0.55])
    assert not torch.allclose(exact["evidence", "objects", "uv"], degraded["evidence", "objects", "uv"])
    hidden = run(vlm_occlusion_aware=True, vlm_min_visible_px=10_000)  # nothing shows that many pixels
    assert hidden["evidence", "objects", "source"].tolist() == [schema.SOURCE_NONE]
    assert torch.isnan(hidden["evidence", "objects", "uv"]).all()
    assert "hidden" in hidden.get("object_locator_text").tolist()[0]


def test_unknown_options():
    with pytest.raises(ValueError, match="backend"):
        make_evidence_pipeline(backend="magic")
    with pytest.raises(ValueError, match="cascade"):
        make_evidence_pipeline(cascade="both")
    with pytest.raises(ValueError, match="hf_models has unknown roles"):
        make_evidence_pipeline(backend="hf", hf_models={"ocr": "x"})


def test_g1_tabletop_pipeline():
    from talker_rl.envs import g1_tabletop

    env = TransformedEnv(g1_tabletop(image_size=64), make_evidence_pipeline(max_objects=3, period=4))
    env.set_seed(0)
    check_env_specs(env)
    td = env.reset()
    assert td["evidence", "gripper", "uv"].shape == (2, 2)
    assert (td["evidence", "objects", "source"][:2] != schema.SOURCE_NONE).all()
    env.close()


@pytest.mark.slow
def test_robosuite_lift_pipeline():
    from talker_rl.envs import RobosuiteEnv

    env = TransformedEnv(RobosuiteEnv("Lift", image_size=64), make_evidence_pipeline(max_objects=2, period=4))
    env.set_seed(0)
    check_env_specs(env)
    r = env.rollout(5, break_when_any_done=False)
    assert r.get(OBJECT_QUERIES_KEY)[0].tolist() == ["red cube", ""]
    assert (r["evidence", "objects", "source"][:, 0] == schema.SOURCE_DETECTOR).all()
    assert r["evidence", "gripper", "visible"].all()
    env.close()


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    from talker_rl.testing import make_tiny_depth_anything, make_tiny_owlv2, make_tiny_qwen2_5_vl

    root = tmp_path_factory.mktemp("tiny")
    return {
        "depth": str(make_tiny_depth_anything(root / "depth")),
        # OWLv2: the tiny GroundingDINO fails on square images (1 x 1 top feature level)
        "detector": str(make_tiny_owlv2(root / "owlv2")),
        "vlm": {"model": str(make_tiny_qwen2_5_vl(root / "qwen")), "max_new_tokens": 8},
    }


def test_hf_pipeline_runs_end_to_end_on_tiny_models(tiny_models):
    pipeline = make_evidence_pipeline(
        backend="hf", detector="owlv2", hf_models=tiny_models, max_objects=2, period=2
    )
    by_name = {type(t).__name__: t for t in pipeline}
    assert type(by_name["DepthEstimation"].backend).__name__ == "TransformersDepth"
    assert type(by_name["ObjectDetection"].backend).__name__ == "OWLv2Detector"
    env = TransformedEnv(point_env(), pipeline)
    env.set_seed(0)
    r = env.rollout(2, break_when_any_done=False)
    depth = r[DEPTH_MAP_KEY]
    assert depth.shape == (2, 1, 48, 48) and depth.min() >= 0 and depth.max() <= 1
    source = r["evidence", "objects", "source"]
    uv = r["evidence", "objects", "uv"]
    # random weights: whatever the tools say, a slot has coordinates only with a source
    assert (torch.isnan(uv[..., 0]) | (source != schema.SOURCE_NONE)).all()
    assert r["next", "evidence", "tool_calls"][-1, 0] >= 1
    env.close()
