"""SimDepth, DepthEstimation and DepthSampling: battery, normalisation, ordering, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv

from _battery import TransformBattery, point_env, raw_rollout, two_arm_env
from talker_rl import schema
from talker_rl.tools import SegmentationOracle, SimDepth
from talker_rl.transforms import DepthEstimation, DepthSampling, GripperProjection, InstructionParser, ObjectDetection, sample_patches
from talker_rl.schema import DEPTH_MAP_KEY


def make_depth():
    return DepthEstimation(SimDepth())


def make_sampling():
    return Compose(
        InstructionParser(max_objects=3),
        GripperProjection(),
        DepthEstimation(SimDepth()),
        ObjectDetection(SegmentationOracle()),
        DepthSampling(),
    )


class TestDepthEstimationBattery(TransformBattery):
    make_transform = staticmethod(make_depth)
    out_keys = [DEPTH_MAP_KEY, schema.TOOL_CALLS_KEY]


class TestDepthSamplingBattery(TransformBattery):
    make_transform = staticmethod(make_sampling)
    out_keys = [schema.GRIPPER_DEPTH_KEY, schema.OBJECTS_DEPTH_KEY]
    env_factory = staticmethod(two_arm_env)


def test_simdepth_fixed_and_per_image_normalisation():
    z = np.array([[0.5, 1.0], [1.5, 3.0]], dtype=np.float32)
    image = np.zeros((2, 2, 3), np.uint8)
    assert SimDepth(near=0.5, far=1.5)(image, {"depth": z}).tolist() == [[1.0, 0.5], [0.0, 0.0]]
    out = SimDepth()(image, {"depth": z})
    np.testing.assert_allclose(out, [[1.0, 0.8], [0.6, 0.0]])
    seg = np.array([[3, 3], [3, -1]])  # the 3.0 m pixel (the deepest, no geom) is background
    out = SimDepth()(image, {"depth": z, "segmentation": seg})
    np.testing.assert_allclose(out, [[1.0, 0.5], [0.0, 0.0]])


def test_simdepth_bad_input():
    image = np.zeros((2, 2, 3), np.uint8)
    nan = np.array([[0.5, np.nan], [1.0, 1.0]])
    with pytest.raises(ValueError, match="1 NaN pixel"):
        SimDepth()(image, {"depth": nan})
    out = SimDepth(invalid="propagate")(image, {"depth": nan})
    assert np.isnan(out[0, 1]) and out[0, 0] == 1.0 and out[1, 0] == 0.0
    with pytest.raises(ValueError, match="near must be < far"):
        SimDepth(near=2.0, far=1.0)
    with pytest.raises(KeyError, match="SimDepth needs \\['depth'\\]"):
        SimDepth()(image, {})


def test_depth_map_range_and_nan_handling_in_transform():
    td = raw_rollout()[0].clone()
    out = DepthEstimation(SimDepth())(td)
    depth = out[DEPTH_MAP_KEY]
    assert depth.shape == (1, 48, 48) and depth.min() == 0.0 and depth.max() == 1.0
    td["observation", "depth"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        DepthEstimation(SimDepth())(td)


def test_bad_image_dtype_and_shape():
    td = raw_rollout()[0].clone()
    td["observation", "image"] = td["observation", "image"].float()
    with pytest.raises(TypeError, match="uint8"):
        DepthEstimation(SimDepth())(td)
    td = raw_rollout()[0].clone()
    td["observation", "image"] = td["observation", "image"].permute(1, 2, 0).contiguous()
    with pytest.raises(ValueError, match=r"\[\*B, 3, H, W\]"):
        DepthEstimation(SimDepth())(td)


def test_backend_out_of_range_or_wrong_shape():
    td = raw_rollout()[0].clone()
    with pytest.raises(ValueError, match="must lie in \\[0, 1\\]"):
        DepthEstimation(lambda image, context: np.full(image.shape[:2], 2.0))(td.clone())
    with pytest.raises(ValueError, match="must\\s+return \\[H, W\\]"):
        DepthEstimation(lambda image, context: np.zeros((3, 3)))(td.clone())
    with pytest.raises(TypeError, match="callable"):
        DepthEstimation(3)


def test_sample_patches_median_and_invalid_points():
    depth = torch.arange(25, dtype=torch.float32).reshape(1, 5, 5) / 24
    uv = torch.tensor([[2.0, 2.0], [0.0, 0.0], [float("nan"), 1.0], [7.0, 2.0], [2.2, 1.6]])
    out = sample_patches(depth, uv, radius=1)
    assert out[0] == pytest.approx(12 / 24)  # median of the 3x3 around the centre
    assert out[1] == pytest.approx(1 / 24)  # in-image pixels only: {0, 1, 5, 6} -> lower median 1
    assert torch.isnan(out[2]) and torch.isnan(out[3])
    assert out[4] == pytest.approx(12 / 24)  # rounds to (2, 2)
    depth[0, 2, 2] = float("nan")
    assert not torch.isnan(sample_patches(depth, uv[:1], radius=1)).any()


def test_sampling_masks_invisible_and_unused():
    td = TensorDict(
        {
            "evidence": {
                "depth_map": torch.ones(1, 8, 8),
                "gripper": {"uv": torch.tensor([[2.0, 2.0], [float("nan")] * 2]), "visible": torch.tensor([True, False])},
                "objects": {"uv": torch.tensor([[4.0, 4.0], [4.0, 4.0]]), "mask": torch.tensor([True, False])},
            }
        }
    )
    out = DepthSampling(radius=0)(td)
    assert out["evidence", "gripper", "depth"][0] == 1.0 and torch.isnan(out["evidence", "gripper", "depth"][1])
    assert out["evidence", "objects", "depth"][0] == 1.0 and torch.isnan(out["evidence", "objects", "depth"][1])
    with pytest.raises(ValueError, match="radius"):
        DepthSampling(radius=-1)


def test_depth_ordering_gripper_nearer_than_table_far_edge():
    env = TransformedEnv(point_env(), Compose(GripperProjection(), DepthEstimation(SimDepth()), DepthSampling(objects_uv_key=None)))
    env.set_seed(0)
    step = torch.tensor([0.3, -0.3, -0.5, -1.0])  # the gripper moves and descends towards the table
    r = env.rollout(5, lambda td: td.set("action", step.clone()), break_when_any_done=False)
    for t in range(5):
        seg = r["observation", "segmentation"][t, 0]
        table = (seg == 0).nonzero()
        far_row = int(table[:, 0].min())  # the table's far edge is its top-most row
        far_cols = table[table[:, 0] == far_row, 1]
        far_depth = r["evidence", "depth_map"][t, 0, far_row, far_cols].median()
        assert r["evidence", "gripper", "visible"][t].all()
        assert r["evidence", "gripper", "depth"][t, 0] > far_depth + 0.2


@pytest.mark.slow
def test_depth_ordering_on_robosuite_lift():
    from talker_rl.envs import RobosuiteEnv

    env = TransformedEnv(
        RobosuiteEnv("Lift", image_size=64),
        Compose(GripperProjection(), DepthEstimation(SimDepth()), DepthSampling(objects_uv_key=None)),
    )
    env.set_seed(0)
    td = env.reset()
    depth = td["evidence", "depth_map"][0]
    assert td["evidence", "gripper", "visible"].all()
    seg = td["observation", "segmentation"][0]
    # pixels of the table (its body is the most frequent non-background id in the lower half)
    ids, counts = seg[32:].unique(return_counts=True)
    table_id = ids[(ids >= 0)][counts[ids >= 0].argmax()]
    rows = (seg == table_id).nonzero()
    far_row = int(rows[:, 0].min())
    far_depth = depth[far_row, rows[rows[:, 0] == far_row, 1]].median()
    assert td["evidence", "gripper", "depth"][0] > far_depth
    env.close()
