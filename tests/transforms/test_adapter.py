"""MujocoGeometry: camera geometry of foreign MuJoCo envs, checked by hand and against renders."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

import talker_rl  # noqa: F401  (headless GL)
from talker_rl import schema
from talker_rl.envs import camera_extrinsics, camera_intrinsics
from talker_rl.transforms import CaptionRenderer, GripperProjection, KeyframeGate, MujocoGeometry

_XML = """
<mujoco>
  <visual><global fovy="60"/><headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/></visual>
  <worldbody>
    <camera name="top" pos="0.1 -0.05 1.0" fovy="60"/>
    <body name="tip" pos="0.12 0.08 0.1">
      <geom type="sphere" size="0.03" rgba="1 0 0 1"/>
      <site name="tip_site" pos="0 0 0"/>
    </body>
    <body name="cube" pos="-0.1 0.0 0.05"><geom name="cube_geom" type="box" size=".02 .02 .02" rgba="0 0 1 1"/></body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def sim():
    model = mujoco.MjModel.from_xml_string(_XML)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _project(point, K, E):
    cam = E[:3, :3] @ np.asarray(point, dtype=np.float64) + E[:3, 3]
    return (K @ cam)[:2] / cam[2]


def _red_centroid(image: torch.Tensor) -> np.ndarray:
    rgb = image.permute(1, 2, 0).numpy().astype(int)
    red = (rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)
    rows, cols = np.nonzero(red)
    return np.array([cols.mean(), rows.mean()])


def test_model_camera_matches_hand_computation(sim):
    model, data = sim
    geometry = MujocoGeometry(lambda: (model, data), camera="top", eef=["tip_site"], objects=["geom:cube_geom"],
                              image_size=(48, 64))
    td = geometry._call(TensorDict({}, batch_size=[]))
    K, E = td[schema.INTRINSICS_KEY].double().numpy(), td[schema.EXTRINSICS_KEY].double().numpy()
    # by hand: fovy 60 -> f = 24 / tan(30 deg); principal point at the centre of pixel centres
    f = 24.0 / math.tan(math.radians(30))
    np.testing.assert_allclose(K, [[f, 0, 31.5], [0, f, 23.5], [0, 0, 1]], rtol=1e-6)
    # an unrotated MuJoCo camera looks down -z with y up: OpenCV x = x, y = -y, z = -z
    R = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(E[:3, :3], R, atol=1e-6)
    np.testing.assert_allclose(E[:3, 3], -R @ np.array([0.1, -0.05, 1.0]), atol=1e-6)
    # and the env helpers of talker_rl agree
    np.testing.assert_allclose(K, camera_intrinsics(model, 0, 48, 64), rtol=1e-6)
    np.testing.assert_allclose(E, camera_extrinsics(data, 0), atol=1e-6)
    assert td[schema.EEF_POS_KEY].shape == (1, 3)
    np.testing.assert_allclose(td[schema.EEF_POS_KEY][0].numpy(), [0.12, 0.08, 0.1], atol=1e-6)
    np.testing.assert_allclose(td[schema.OBJECT_POS_KEY][0].numpy(), [-0.1, 0.0, 0.05], atol=1e-6)
    assert td.get(schema.OBJECT_NAMES_KEY).tolist() == ["cube_geom"]
    # the projected gripper pixel equals the hand projection: u = cx + f X / Z, v = cy + f Y / Z
    out = GripperProjection()(td)
    X, Y, Z = 0.12 - 0.1, -(0.08 + 0.05), 1.0 - 0.1
    expected = [31.5 + f * X / Z, 23.5 + f * Y / Z]
    np.testing.assert_allclose(out[schema.GRIPPER_UV_KEY][0].numpy(), expected, atol=1e-3)
    # ... and lands on the red sphere the renderer drew (within a pixel)
    assert td[schema.IMAGE_KEY].shape == (3, 48, 64)
    np.testing.assert_allclose(_red_centroid(td[schema.IMAGE_KEY]), expected, atol=1.0)
    geometry.close()


def test_free_camera_matches_hand_computation(sim):
    model, data = sim
    view = {"lookat": (0.0, 0.05, 0.1), "distance": 0.9, "azimuth": 60.0, "elevation": -50.0}
    geometry = MujocoGeometry(lambda: (model, data), free_camera=view, eef=["tip"], image_size=64)
    td = geometry._call(TensorDict({}, batch_size=[]))
    # MuJoCo's free camera (mjv_updateCamera): forward from azimuth / elevation, fovy of the model
    az, el = math.radians(60.0), math.radians(-50.0)
    forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    up = np.array([-math.sin(el) * math.cos(az), -math.sin(el) * math.sin(az), math.cos(el)])
    pos = np.array(view["lookat"]) - view["distance"] * forward
    R = np.stack([np.cross(forward, up), -up, forward])
    f = 32.0 / math.tan(math.radians(30))
    K = np.array([[f, 0, 31.5], [0, f, 31.5], [0, 0, 1]])
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ pos
    np.testing.assert_allclose(td[schema.INTRINSICS_KEY].double().numpy(), K, rtol=1e-5)
    np.testing.assert_allclose(td[schema.EXTRINSICS_KEY].double().numpy(), E, atol=1e-5)
    uv = GripperProjection()(td)[schema.GRIPPER_UV_KEY][0].numpy()
    expected = _project([0.12, 0.08, 0.1], K, E)
    np.testing.assert_allclose(uv, expected, atol=1e-3)
    np.testing.assert_allclose(_red_centroid(td[schema.IMAGE_KEY]), expected, atol=1.0)
    geometry.close()


def test_errors(sim):
    model, data = sim
    with pytest.raises(ValueError, match="at least one end-effector"):
        MujocoGeometry(lambda: (model, data), camera="top")
    with pytest.raises(ValueError, match="free camera"):
        MujocoGeometry(lambda: (model, data), eef=["tip"])
    with pytest.raises(ValueError, match="no site/body/geom named 'nope'.*tip_site"):
        MujocoGeometry(lambda: (model, data), camera="top", eef=["nope"], render=False)._call(TensorDict())
    with pytest.raises(ValueError, match="not a camera.*top"):
        MujocoGeometry(lambda: (model, data), camera="side", eef=["tip"], render=False)._call(TensorDict())
    with pytest.raises(RuntimeError, match="live simulator"):
        MujocoGeometry(lambda: (model, data), camera="top", eef=["tip"])(TensorDict())


def _reacher(**kwargs):
    return TransformedEnv(
        GymEnv("Reacher-v5"),
        MujocoGeometry(
            eef=["fingertip"],
            objects=["target"],
            image_size=32,
            free_camera={"lookat": (0, 0, 0), "distance": 0.8, "azimuth": 90, "elevation": -90},
            **kwargs,
        ),
    )


def test_gym_reacher_specs_and_evidence():
    env = _reacher()
    check_env_specs(env)
    env.append_transform(KeyframeGate(period=3, on_gripper_change=False))
    env.append_transform(GripperProjection())
    env.append_transform(
        GripperProjection(eef_pos_key=schema.OBJECT_POS_KEY, uv_key=schema.OBJECTS_UV_KEY,
                          visible_key=schema.OBJECTS_MASK_KEY)
    )
    env.append_transform(CaptionRenderer(single_template=True))
    check_env_specs(env)
    env.set_seed(0)
    rollout = env.rollout(4)
    assert rollout["observation", "state"].shape == (4, 10)
    assert rollout["evidence", "keyframe"].squeeze(-1).tolist() == [True, False, False, True]
    captions = list(rollout["caption"])
    assert captions[0].startswith("<spatial>gripper:") and "target" in captions[0] and captions[1] == ""
    # the gripper pixel equals a hand projection of the fingertip with K and E
    K, E = rollout[0][schema.INTRINSICS_KEY].double().numpy(), rollout[0][schema.EXTRINSICS_KEY].double().numpy()
    expected = _project(rollout[0][schema.EEF_POS_KEY][0].double().numpy(), K, E)
    np.testing.assert_allclose(rollout[0][schema.GRIPPER_UV_KEY][0].numpy(), expected, atol=1e-3)
    env.close()


def test_gym_reacher_known_pose():
    env = _reacher(render=False)
    env.reset()
    unwrapped = env.base_env._env.unwrapped
    unwrapped.data.qpos[:2] = 0.0  # the arm straight along +x: fingertip at (0.21, 0, 0.01)
    mujoco.mj_forward(unwrapped.model, unwrapped.data)
    td = env.transform._call(TensorDict({}, batch_size=[]))
    np.testing.assert_allclose(td[schema.EEF_POS_KEY][0].numpy(), [0.21, 0.0, 0.01], atol=1e-6)
    f = 16.0 / math.tan(math.radians(22.5))  # Reacher's fovy is MuJoCo's default 45 degrees
    # top-down (elevation -90, azimuth 90): image x = world x, image y = -world y, depth 0.8 - z
    uv = GripperProjection(image_size=32)(td)[schema.GRIPPER_UV_KEY][0].numpy()
    np.testing.assert_allclose(uv, [15.5 + f * 0.21 / 0.79, 15.5], atol=1e-3)
    env.close()


def test_gripper_projection_with_plain_tensor_observation():
    # "observation" is a plain tensor (every GymEnv): with image_size the image is not looked up
    td = TensorDict(
        {
            "observation": torch.zeros(10),
            "robot": {"eef_pos": torch.tensor([[0.0, 0.0, 1.0]])},
            "camera": {"intrinsics": torch.tensor([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]]), "extrinsics": torch.eye(4)},
        }
    )
    out = GripperProjection(image_size=8)(td)
    assert out["evidence", "gripper", "uv"].tolist() == [[3.5, 3.5]]
    assert out["evidence", "gripper", "visible"].tolist() == [True]


def test_pusher_bodies():
    env = TransformedEnv(
        GymEnv("Pusher-v5"),
        Compose(MujocoGeometry(eef=["tips_arm"], objects=["object", "goal"], render=False,
                               free_camera={"lookat": (0.4, -0.4, -0.2), "distance": 2.0, "azimuth": 90, "elevation": -60}),
                GripperProjection(image_size=96)),
    )
    check_env_specs(env)
    td = env.reset()
    assert td[schema.OBJECT_POS_KEY].shape == (2, 3) and td.get(schema.OBJECT_NAMES_KEY).tolist() == ["object", "goal"]
    assert td[schema.GRIPPER_VISIBLE_KEY].all()
    env.close()
