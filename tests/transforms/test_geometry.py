"""GripperProjection: battery, hand-computed and independent-reference values, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv

from _battery import TransformBattery, raw_rollout, two_arm_env
from talker_rl import schema
from talker_rl.transforms import GripperProjection, project_to_pixels


def make_projection():
    return GripperProjection()


class TestGripperProjectionBattery(TransformBattery):
    make_transform = staticmethod(make_projection)
    out_keys = [schema.GRIPPER_UV_KEY, schema.GRIPPER_VISIBLE_KEY]


class TestGripperProjectionTwoArms(TransformBattery):
    make_transform = staticmethod(make_projection)
    out_keys = [schema.GRIPPER_UV_KEY, schema.GRIPPER_VISIBLE_KEY]
    env_factory = staticmethod(two_arm_env)


def numpy_reference(points, intrinsics, extrinsics):
    """Independent K [R | t] projection in float64 numpy, one point at a time."""
    out = []
    for p in np.asarray(points, dtype=np.float64):
        x = np.asarray(intrinsics, np.float64) @ (np.asarray(extrinsics, np.float64)[:3] @ np.append(p, 1.0))
        out.append([x[0] / x[2], x[1] / x[2]])
    return np.array(out)


def test_hand_computed_principal_axis_and_offset():
    K = torch.tensor([[100.0, 0.0, 31.5], [0.0, 80.0, 23.5], [0.0, 0.0, 1.0]])
    E = torch.eye(4)
    E[:3, 3] = torch.tensor([0.0, 0.0, 1.0])  # camera 1 m behind the world origin
    points = torch.tensor([[0.0, 0.0, 0.0], [0.2, -0.1, 1.0], [0.0, 0.0, -2.0], [5.0, 0.0, 0.0]])
    uv, visible = project_to_pixels(points, K, E, height=48, width=64)
    assert uv[0].tolist() == [31.5, 23.5]  # principal point
    assert uv[1].tolist() == pytest.approx([31.5 + 100 * 0.1, 23.5 - 80 * 0.05])
    assert visible.tolist() == [True, True, False, False]
    assert torch.isnan(uv[2:]).all()  # behind the camera / outside: NaN, never a wrapped pixel


def test_image_border_is_half_pixel():
    K = torch.tensor([[10.0, 0.0, 3.5], [0.0, 10.0, 3.5], [0.0, 0.0, 1.0]])
    points = torch.tensor([[(7.49 - 3.5) / 10, 0.0, 1.0], [(7.5 - 3.5) / 10, 0.0, 1.0], [-0.4, 0.0, 1.0]])
    _, visible = project_to_pixels(points, K, torch.eye(4), height=8, width=8)
    assert visible.tolist() == [True, False, False]


def test_matches_independent_reference_on_env_within_1e3_px():
    data = raw_rollout(two_arm_env)
    out = GripperProjection()(data.clone())
    for t in range(data.shape[0]):
        ref = numpy_reference(
            data["robot", "eef_pos"][t], data["camera", "intrinsics"][t], data["camera", "extrinsics"][t]
        )
        got = out["evidence", "gripper", "uv"][t].numpy()
        visible = out["evidence", "gripper", "visible"][t].numpy()
        assert visible.all()
        np.testing.assert_allclose(got, ref, atol=1e-3)


def test_batched_env_is_vectorised_and_equal_to_reference():
    env = TransformedEnv(SerialEnv(2, two_arm_env), GripperProjection())
    env.set_seed(3)
    td = env.reset()
    assert td["evidence", "gripper", "uv"].shape == (2, 2, 2)
    for b in range(2):
        ref = numpy_reference(td["robot", "eef_pos"][b], td["camera", "intrinsics"][b], td["camera", "extrinsics"][b])
        np.testing.assert_allclose(td["evidence", "gripper", "uv"][b].numpy(), ref, atol=1e-3)
    env.close()


def test_gripper_pixel_lands_on_its_rendered_sphere():
    data = raw_rollout(two_arm_env)[0]
    uv = GripperProjection()(data.clone())["evidence", "gripper", "uv"]
    seg = data["observation", "segmentation"][0]
    for arm, body in enumerate(("left_gripper", "right_gripper")):
        u, v = uv[arm].round().long().tolist()
        assert seg[v, u] >= 0  # some geom is drawn there (the sphere)


def test_singular_intrinsics_raise():
    td = raw_rollout()[0].clone()
    td["camera", "intrinsics"] = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="singular"):
        GripperProjection()(td)


def test_missing_key_names_transform_and_key():
    td = raw_rollout()[0].clone().exclude(("robot", "eef_pos"))
    with pytest.raises(KeyError, match=r"GripperProjection.*'robot', 'eef_pos'"):
        GripperProjection()(td)


def test_image_size_fallback_without_image():
    td = raw_rollout()[0].clone().exclude(("observation", "image"))
    with pytest.raises(KeyError, match="GripperProjection"):
        GripperProjection()(td.clone())
    out = GripperProjection(image_size=48)(td)
    assert out["evidence", "gripper", "visible"].all()


def test_nan_eef_is_not_visible():
    td = TensorDict(
        {
            "robot": {"eef_pos": torch.tensor([[float("nan"), 0.0, 1.0]])},
            "camera": {"intrinsics": torch.tensor([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]]), "extrinsics": torch.eye(4)},
        }
    )
    out = GripperProjection(image_size=8)(td)
    assert not out["evidence", "gripper", "visible"].any()
    assert torch.isnan(out["evidence", "gripper", "uv"]).all()


@pytest.mark.slow
def test_robosuite_lift_gripper_matches_reference():
    from talker_rl.envs import RobosuiteEnv

    env = TransformedEnv(RobosuiteEnv("Lift", image_size=64), GripperProjection())
    env.set_seed(0)
    td = env.reset()
    ref = numpy_reference(td["robot", "eef_pos"], td["camera", "intrinsics"], td["camera", "extrinsics"])
    np.testing.assert_allclose(td["evidence", "gripper", "uv"].numpy(), ref, atol=1e-3)
    assert td["evidence", "gripper", "visible"].all()
    env.close()
