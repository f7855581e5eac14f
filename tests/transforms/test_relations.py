"""SpatialRelations: battery, hand-computed offsets and codes, dead zones, missing evidence."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from _battery import TransformBattery, two_arm_env
from talker_rl.transforms import RELATION_UNKNOWN, SpatialRelations, make_evidence_pipeline
from talker_rl.schema import GRIPPER_OBJECT_DEPTH_DIFF_KEY, GRIPPER_OBJECT_OFFSET_KEY, GRIPPER_OBJECT_RELATION_KEY, OBJECT_OBJECT_OFFSET_KEY, OBJECT_OBJECT_RELATION_KEY


def make_pipeline_relations():
    return make_evidence_pipeline(max_objects=3, period=2)


class TestSpatialRelationsBattery(TransformBattery):
    make_transform = staticmethod(make_pipeline_relations)
    out_keys = [GRIPPER_OBJECT_OFFSET_KEY, GRIPPER_OBJECT_RELATION_KEY, OBJECT_OBJECT_RELATION_KEY]
    env_factory = staticmethod(two_arm_env)


def _evidence(g_uv, g_depth, o_uv, o_depth, mask):
    return TensorDict(
        {
            "evidence": {
                "gripper": {"uv": torch.tensor(g_uv), "depth": torch.tensor(g_depth)},
                "objects": {"uv": torch.tensor(o_uv), "depth": torch.tensor(o_depth), "mask": torch.tensor(mask)},
            }
        }
    )


def test_hand_computed_offsets_and_codes():
    td = _evidence([[30.0, 20.0]], [0.7], [[50.0, 22.0], [10.0, 40.0], [33.0, 17.0]], [0.6, 0.9, 0.72], [True, True, True])
    out = SpatialRelations()(td)
    assert out[GRIPPER_OBJECT_OFFSET_KEY][0].tolist() == [[20.0, 2.0], [-20.0, 20.0], [3.0, -3.0]]
    assert out[GRIPPER_OBJECT_DEPTH_DIFF_KEY][0].tolist() == pytest.approx([-0.1, 0.2, 0.02], abs=1e-6)
    # (horizontal, vertical, depth): right/left=2/1, below/above=2/1, nearer/farther=1/2, 0 in the dead zones
    assert out[GRIPPER_OBJECT_RELATION_KEY][0].tolist() == [[2, 0, 2], [1, 2, 1], [0, 0, 0]]
    rel = out[OBJECT_OBJECT_RELATION_KEY]
    assert rel[0, 1].tolist() == [2, 1, 2]  # object 0 is right of, above and farther than object 1
    assert rel[1, 0].tolist() == [1, 2, 1]
    assert rel[0, 0].tolist() == [RELATION_UNKNOWN] * 3
    assert out[OBJECT_OBJECT_OFFSET_KEY][0, 1].tolist() == [40.0, -18.0]


def test_dead_zone_is_configurable_and_inclusive():
    td = _evidence([[0.0, 0.0]], [0.5], [[5.0, -5.0]], [0.54], [True])
    assert SpatialRelations()(td.clone())[GRIPPER_OBJECT_RELATION_KEY][0, 0].tolist() == [0, 0, 0]
    out = SpatialRelations(pixel_dead_zone=4.0, depth_dead_zone=0.01)(td)
    assert out[GRIPPER_OBJECT_RELATION_KEY][0, 0].tolist() == [2, 1, 1]


def test_missing_evidence_is_unknown():
    nan = float("nan")
    td = _evidence([[nan, nan], [1.0, 1.0]], [nan, 0.5], [[20.0, 20.0], [3.0, 3.0]], [0.5, 0.5], [True, False])
    out = SpatialRelations()(td)
    rel = out[GRIPPER_OBJECT_RELATION_KEY]
    assert (rel[0] == RELATION_UNKNOWN).all()  # invisible gripper
    assert (rel[1, 1] == RELATION_UNKNOWN).all()  # unused slot
    assert rel[1, 0].tolist() == [2, 2, 0]


def test_batched_and_without_depth():
    td = _evidence([[0.0, 0.0]], [0.5], [[10.0, 0.0]], [0.5], [True]).expand(3).clone()
    out = SpatialRelations(gripper_depth_key=None, objects_depth_key=None)(td)
    assert out[GRIPPER_OBJECT_RELATION_KEY].shape == (3, 1, 1, 3)
    assert out[GRIPPER_OBJECT_RELATION_KEY][:, 0, 0].tolist() == [[2, 0, RELATION_UNKNOWN]] * 3


def test_errors():
    with pytest.raises(ValueError, match="dead zones"):
        SpatialRelations(pixel_dead_zone=-1)
    with pytest.raises(KeyError, match="SpatialRelations"):
        SpatialRelations()(TensorDict({}))


def test_skipping_non_keyframes_equals_recomputing():
    from torchrl.envs import TransformedEnv

    from _battery import point_env
    from talker_rl.transforms import DepthSampling

    env = TransformedEnv(point_env(), make_evidence_pipeline(max_objects=2, period=3))
    env.set_seed(0)
    step = torch.tensor([0.2, -0.2, -0.3, -1.0])
    r = env.rollout(7, lambda td: td.set("action", step.clone()), break_when_any_done=False)["next"]
    assert not r["evidence", "keyframe"].all()
    fresh = SpatialRelations(skip_non_keyframes=False)(DepthSampling(skip_non_keyframes=False)(r.clone()))
    for key in (GRIPPER_OBJECT_OFFSET_KEY, GRIPPER_OBJECT_RELATION_KEY, OBJECT_OBJECT_RELATION_KEY, ("evidence", "gripper", "depth")):
        torch.testing.assert_close(r[key], fresh[key], equal_nan=True)
    env.close()
