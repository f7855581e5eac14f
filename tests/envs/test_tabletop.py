"""Tests of MJCFTabletopEnv, the g1_tabletop preset and the G1 pick-and-place expert."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.envs import MJCFTabletopEnv, g1_tabletop, make_env, project_points
from talker_rl.envs._tabletop import G1_ARM_JOINTS, TABLETOP_TASKS
from talker_rl.envs.experts._tabletop import G1TabletopExpert
from talker_rl.envs._mjcf_gripper import GRIPPER_OPEN_WIDTH

IMAGE = 64

# A tiny one-armed robot: three hinges, a site at the tip, two servos and a
# motor (degrees, and a free root joint that the env must remove).
TINY_ARM = """
<mujoco model="tiny_arm">
  <compiler angle="degree"/>
  <worldbody>
    <body name="base">
      <freejoint/>
      <geom type="cylinder" size="0.05 0.05" pos="0 0 0.05" rgba="0.3 0.3 0.3 1"/>
      <body name="link1" pos="0 0 0.1">
        <joint name="yaw" type="hinge" axis="0 0 1" range="-90 90"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.2" size="0.03"/>
        <body name="link2" pos="0 0 0.2">
          <joint name="shoulder" type="hinge" axis="0 1 0" range="-90 90"/>
          <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.025"/>
          <body name="link3" pos="0.2 0 0">
            <joint name="elbow" type="hinge" axis="0 1 0" range="-120 120"/>
            <geom type="capsule" fromto="0 0 0 0.15 0 0" size="0.02"/>
            <site name="tip" pos="0.15 0 0" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="yaw_servo" joint="yaw" kp="50" ctrlrange="-1.5 1.5"/>
    <position name="shoulder_servo" joint="shoulder" kp="50" ctrlrange="-1.5 1.5"/>
    <motor name="elbow_motor" joint="elbow" ctrlrange="-5 5"/>
  </actuator>
</mujoco>
"""


def make_g1(**kwargs):
    """Module-level factory (picklable for ParallelEnv)."""
    kwargs.setdefault("image_size", IMAGE)
    return g1_tabletop(**kwargs)


@pytest.fixture(scope="module")
def env():
    env = make_g1()
    yield env
    env.close()


@pytest.fixture()
def tiny_mjcf(tmp_path):
    path = tmp_path / "tiny_arm.xml"
    path.write_text(TINY_ARM)
    return path


def _classify_colour(rgb: np.ndarray) -> str:
    """A colour word for a mean RGB, by hand-written rules (independent of the env)."""
    r, g, b = (float(v) for v in rgb)
    if min(r, g, b) > 150 and max(r, g, b) - min(r, g, b) < 50:
        return "white"
    if r > 1.5 * b and g > 1.5 * b and abs(r - g) < 0.35 * max(r, g):
        return "yellow"
    if r > 1.5 * g and b > 1.5 * g:
        return "purple"
    if r > 1.5 * g and r > 1.5 * b:
        return "red"
    if g > 1.3 * r and g > 1.3 * b:
        return "green"
    if b > 1.3 * r and b > 1.3 * g:
        return "blue"
    return "unknown"


# -- specs ----------------------------------------------------------------------
def test_check_env_specs_single(env):
    env.set_seed(0)
    check_env_specs(env)


def test_check_env_specs_serial():
    serial = SerialEnv(2, functools.partial(make_g1, image_size=IMAGE))
    try:
        serial.set_seed(0)
        check_env_specs(serial)
        rollout = serial.rollout(2)
        assert rollout["next", schema.STATE_KEY].shape == (2, 2, 16)
    finally:
        serial.close()


def test_check_env_specs_parallel():
    parallel = ParallelEnv(2, functools.partial(make_g1, image_size=IMAGE))
    try:
        parallel.set_seed(0)
        check_env_specs(parallel)
        rollout = parallel.rollout(2)
        assert rollout["next", schema.IMAGE_KEY].shape == (2, 2, 3, IMAGE, IMAGE)
    finally:
        parallel.close()


# -- key contract ------------------------------------------------------------------
def test_key_contract_values(env):
    env.set_seed(3)
    td = env.reset()
    model, data = env.mj_model, env.mj_data
    image = td[schema.IMAGE_KEY]
    assert image.dtype == torch.uint8 and image.shape == (3, IMAGE, IMAGE)
    assert td[schema.DEPTH_KEY].dtype == torch.float32
    assert td[schema.SEGMENTATION_KEY].dtype == torch.int64
    # intrinsics: fy = (H / 2) / tan(fovy / 2), principal point at the centre
    fovy = np.deg2rad(model.cam_fovy[model.camera("head_camera").id])
    K = td[schema.INTRINSICS_KEY].double().numpy()
    np.testing.assert_allclose(K[1, 1], 0.5 * IMAGE / np.tan(0.5 * fovy), rtol=1e-5)
    np.testing.assert_allclose(K[:2, 2], [(IMAGE - 1) / 2] * 2)
    E = td[schema.EXTRINSICS_KEY].double().numpy()
    np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-5)
    # eef = the grip sites, left first
    eef = td[schema.EEF_POS_KEY].numpy()
    assert eef.shape == (2, 3)
    np.testing.assert_allclose(eef[0], data.site_xpos[model.site("left_grip_site").id], atol=1e-6)
    np.testing.assert_allclose(eef[1], data.site_xpos[model.site("right_grip_site").id], atol=1e-6)
    assert eef[0, 1] > 0 > eef[1, 1]  # left arm on +y
    assert td[schema.GRIPPER_OPEN_KEY].tolist() == [True, True]
    # task objects: [object, receptacle, distractor]
    names = list(td[schema.OBJECT_NAMES_KEY])
    assert len(names) == 3 and names[1].endswith(" bin")
    assert td[schema.INSTRUCTION_KEY] == f"put the {names[0]} in the {names[1]}"
    ids = td[schema.OBJECT_IDS_KEY].tolist()
    assert [model.body(i).name for i in ids] == [n.split()[1] for n in names]
    np.testing.assert_allclose(td[schema.OBJECT_POS_KEY].numpy(), data.xpos[ids], atol=1e-6)
    # objects rest on the table, the bin is placed mid-height on it
    z = td[schema.OBJECT_POS_KEY][:, 2].numpy()
    half = {"cube": 0.022, "can": 0.03, "bin": 0.0175}
    np.testing.assert_allclose(
        z, [env.table_height + half[n.split()[1]] for n in names], atol=2e-3
    )
    # state: 7 normalised joints + gripper (-1 = open) per arm
    state = td[schema.STATE_KEY].numpy()
    assert state.shape == (16,) and np.all(np.abs(state) <= 1.0)
    np.testing.assert_allclose(state[[7, 15]], [-1.0, -1.0], atol=1e-6)
    arm = env.arms[1]
    q = data.qpos[arm.qpos_adr]
    np.testing.assert_allclose(
        state[8:15], 2 * (q - arm.low) / (arm.high - arm.low) - 1, atol=1e-5
    )
    assert not td[schema.SUCCESS_KEY].item()
    # metric depth: the pixel of the object's centre lies in front of it
    uv, depth = project_points(td[schema.OBJECT_POS_KEY].numpy(), K, E)
    u, v = np.round(uv[0]).astype(int)
    assert 0 < depth[0] - td[schema.DEPTH_KEY][0, v, u].item() < 0.06


def test_fixed_base_and_held_legs(env):
    model = env.mj_model
    joint_names = {model.joint(j).name for j in range(model.njnt)}
    free = [model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == 0]
    assert sorted(free) == ["can_joint", "cube_joint"]  # the G1's free joint is gone
    assert "l_leg_knee_joint" not in joint_names and "torso_joint" not in joint_names
    assert set(G1_ARM_JOINTS[0]) | set(G1_ARM_JOINTS[1]) <= joint_names
    env.set_seed(0)
    td = env.reset()
    pelvis = env.mj_data.xpos[model.body("pelvis").id].copy()
    env.rand_step(td)
    env.rand_step(td)
    np.testing.assert_allclose(env.mj_data.xpos[model.body("pelvis").id], pelvis, atol=1e-9)
    np.testing.assert_allclose(pelvis, [0.0, 0.0, 0.755], atol=1e-6)


def test_g1_action_layout(env):
    """[left arm 7, left gripper, right arm 7, right gripper], over the joint ranges."""
    assert env.action_spec.shape == (16,)
    assert env.layout == "arms"
    assert [a.joint_slice for a in env.arms] == [slice(0, 7), slice(8, 15)]
    assert [a.gripper_index for a in env.arms] == [7, 15]
    env.set_seed(0)
    td = env.reset()
    action = torch.linspace(-0.9, 0.9, 16)
    action[7], action[15] = 1.0, -1.0
    td = env.step(td.set("action", action))["next"]
    data = env.mj_data
    for arm in env.arms:
        a = action[arm.joint_slice].double().numpy()
        np.testing.assert_allclose(
            data.ctrl[arm.actuators], arm.low + (a + 1) / 2 * (arm.high - arm.low), atol=1e-6
        )
    np.testing.assert_allclose(data.ctrl[env.arms[0].finger_actuators], [0.0, 0.0])
    np.testing.assert_allclose(data.ctrl[env.arms[1].finger_actuators], [GRIPPER_OPEN_WIDTH] * 2)
    assert td[schema.GRIPPER_OPEN_KEY].tolist() == [False, True]


def test_joint_targets_are_tracked(env):
    """Feeding the state back holds the pose; a small target change is reached."""
    env.set_seed(1)
    td = env.reset()
    target = td[schema.STATE_KEY].clone()
    target[3] += 0.05  # left elbow
    target[11] -= 0.05  # right elbow
    target[9] += 0.03  # right shoulder roll
    for _ in range(15):
        td = env.step(td.set("action", target))["next"]
    state = td[schema.STATE_KEY]
    joints = [i for i in range(16) if i not in (7, 15)]
    np.testing.assert_allclose(state[joints].numpy(), target[joints].numpy(), atol=4e-3)
    np.testing.assert_allclose(state[[7, 15]].numpy(), [-1.0, -1.0], atol=1e-3)


# -- geometry -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quality_env():
    env = make_g1(render_preset="quality")
    yield env
    env.close()


@pytest.mark.parametrize("preset", ["fast", "quality"])
def test_projection_matches_segmentation_and_colours(preset, request):
    """Seeded resets at 64 px (50 fast, 15 quality): object centres, colours, and the grippers' masks."""
    env = request.getfixturevalue("env" if preset == "fast" else "quality_env")
    assert env.camera.preset == preset
    offsets, eef_gaps = [], []
    for seed in range(50 if preset == "fast" else 15):
        env.set_seed(seed)
        td = env.reset()
        K = td[schema.INTRINSICS_KEY].double().numpy()
        E = td[schema.EXTRINSICS_KEY].double().numpy()
        seg = td[schema.SEGMENTATION_KEY][0].numpy()
        rgb = td[schema.IMAGE_KEY].numpy()
        uv, depth = project_points(td[schema.OBJECT_POS_KEY].numpy(), K, E)
        for k, (instance, name) in enumerate(
            zip(td[schema.OBJECT_IDS_KEY].tolist(), td[schema.OBJECT_NAMES_KEY])
        ):
            rows, cols = np.nonzero(seg == instance)
            assert len(rows) >= 8, f"seed {seed}: {name} is not visible"
            offsets.append(np.hypot(cols.mean() - uv[k, 0], rows.mean() - uv[k, 1]))
            colour = _classify_colour(rgb[:, rows, cols].mean(axis=1))
            assert colour == name.split()[0], f"seed {seed}: {name} renders {colour}"
        uv, depth = project_points(td[schema.EEF_POS_KEY].numpy(), K, E)
        for a, arm in enumerate(env.arms):
            u, v = uv[a]
            assert depth[a] > 0 and 0 <= u < IMAGE and 0 <= v < IMAGE
            rows, cols = np.nonzero(np.isin(seg, arm.gripper_bodies))
            assert len(rows) > 0
            eef_gaps.append(np.hypot(cols - u, rows - v).min())
    assert np.median(offsets) < 2.0, np.median(offsets)
    assert max(eef_gaps) <= 3.0, max(eef_gaps)


def test_wrist_camera():
    env = make_g1(camera="right_wrist", wrist_cameras=True)
    try:
        env.set_seed(0)
        td = env.reset()
        assert env.camera_name == "right_wrist_camera"
        K = td[schema.INTRINSICS_KEY].double().numpy()
        E = td[schema.EXTRINSICS_KEY].double().numpy()
        # the grip site is straight ahead of the palm camera, in the lower half
        uv, depth = project_points(td[schema.EEF_POS_KEY].numpy(), K, E)
        assert 0.03 < depth[1] < 0.15
        assert abs(uv[1, 0] - (IMAGE - 1) / 2) < 3 and uv[1, 1] > IMAGE / 2
        seg = td[schema.SEGMENTATION_KEY][0].numpy()
        assert np.isin(seg, env.arms[1].gripper_bodies).any()  # sees its own fingers
    finally:
        env.close()


def test_render_false_has_no_images_and_no_renderer():
    env = make_g1(render=False)
    try:
        td = env.reset()
        assert set(td[schema.OBSERVATION_KEY].keys()) == {"state"}
        env.rand_step(td)
        assert env.camera._renderer is None  # geometry only: no GL context was made
        rendered = make_g1()
        try:
            np.testing.assert_allclose(
                td[schema.INTRINSICS_KEY], rendered.reset()[schema.INTRINSICS_KEY]
            )
        finally:
            rendered.close()
        check_env_specs(env)
    finally:
        env.close()


# -- other robots -------------------------------------------------------------------
def test_generic_robot_layout(tiny_mjcf):
    """One channel per actuator, normalised over its ctrlrange."""
    env = MJCFTabletopEnv(
        tiny_mjcf, eef_sites=("tip",), base_pos=(0.0, 0.0, 0.78), image_size=IMAGE
    )
    try:
        assert env.layout == "generic" and env.action_spec.shape == (3,)
        check_env_specs(env)
        model = env.mj_model
        # the free root joint is removed; the angles were read in degrees
        assert [model.jnt_type[model.joint(n).id] for n in ("yaw", "shoulder", "elbow")] == [
            3,
            3,
            3,
        ]
        np.testing.assert_allclose(
            model.jnt_range[model.joint("elbow").id], np.deg2rad([-120, 120])
        )
        td = env.reset()
        np.testing.assert_allclose(td[schema.STATE_KEY].numpy(), [0.0, 0.0, 0.0], atol=1e-6)
        np.testing.assert_allclose(
            td[schema.EEF_POS_KEY].numpy(), [[0.35, 0.0, 0.78 + 0.3]], atol=1e-6
        )
        assert td[schema.GRIPPER_OPEN_KEY].tolist() == [True]  # no gripper: open
        env.step(td.set("action", torch.tensor([1.0, -0.5, 0.2])))
        np.testing.assert_allclose(env.mj_data.ctrl, [1.5, -0.75, 1.0], atol=1e-6)
    finally:
        env.close()


def test_generic_robot_with_added_gripper(tiny_mjcf):
    env = MJCFTabletopEnv(
        tiny_mjcf,
        wrist_bodies=("link3",),
        wrist_pos=(0.15, 0, 0),
        base_pos=(0, 0, 0.78),
        render=False,
    )
    try:
        assert env.eef_sites == ("arm0_grip_site",)
        assert env.action_spec.shape == (4,)  # 3 actuators + 1 gripper
        check_env_specs(env)
        td = env.reset()
        td = env.step(td.set("action", torch.tensor([0.0, 0.0, 0.0, 1.0])))["next"]
        fingers = env.arms[0].finger_actuators
        np.testing.assert_allclose(env.mj_data.ctrl[fingers], [0.0, 0.0])
        assert td[schema.GRIPPER_OPEN_KEY].tolist() == [False]
    finally:
        env.close()


# -- errors ---------------------------------------------------------------------------
def test_missing_mjcf_path(tmp_path):
    missing = tmp_path / "nope.xml"
    with pytest.raises(FileNotFoundError, match="nope.xml"):
        MJCFTabletopEnv(missing, eef_sites=("tip",))


def test_missing_site_lists_sites(tiny_mjcf):
    with pytest.raises(ValueError, match=r"'hand' is not a site.*Available: \['tip'\]"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=("hand",), render=False)


def test_unknown_task_and_camera(tiny_mjcf):
    with pytest.raises(ValueError, match=r"Unknown task 'stack'. Available: \['pick-named', 'pick-place', 'stack-named'\]"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=("tip",), task="stack")
    with pytest.raises(ValueError, match=r"Unknown camera 'top'. Available: \['head', 'front'\]"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=("tip",), camera="top")
    with pytest.raises(ValueError, match="wrist_cameras=True"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=("tip",), camera="left_wrist")


def test_bad_arm_arguments(tiny_mjcf):
    with pytest.raises(ValueError, match="wrist body 'hand'|mount body 'hand'"):
        MJCFTabletopEnv(tiny_mjcf, wrist_bodies=("hand",))
    with pytest.raises(ValueError, match=r"arm_joints \['knee'\] are not joints"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=("tip",), arm_joints=(("yaw", "knee"),))
    with pytest.raises(ValueError, match="one entry per arm"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=("tip", "tip"), wrist_bodies=("link3",))


@pytest.mark.parametrize(
    "action", [torch.zeros(15), torch.zeros(2, 16), torch.full((16,), float("nan"))]
)
def test_bad_action_leaves_sim_untouched(env, action):
    env.set_seed(0)
    td = env.reset()
    qpos = env.mj_data.qpos.copy()
    with pytest.raises(ValueError, match="action"):
        env.step(td.set("action", action))
    np.testing.assert_array_equal(env.mj_data.qpos, qpos)


# -- seeding ------------------------------------------------------------------------------
def test_seeding_is_reproducible(env):
    def episode(seed):
        env.set_seed(seed)
        td = env.reset()
        torch.manual_seed(seed)
        rollout = env.rollout(3, auto_reset=False, tensordict=td)
        return td, rollout

    first, roll1 = episode(7)
    second, roll2 = episode(7)
    other, _ = episode(8)
    assert first[schema.INSTRUCTION_KEY] == second[schema.INSTRUCTION_KEY]
    torch.testing.assert_close(first[schema.OBJECT_POS_KEY], second[schema.OBJECT_POS_KEY])
    torch.testing.assert_close(first[schema.IMAGE_KEY], second[schema.IMAGE_KEY])
    torch.testing.assert_close(roll1["next", schema.STATE_KEY], roll2["next", schema.STATE_KEY])
    assert not torch.allclose(first[schema.OBJECT_POS_KEY], other[schema.OBJECT_POS_KEY])


def test_registry_builds_the_preset():
    env = make_env("g1-tabletop:pick-place", render=False)
    try:
        assert isinstance(env, MJCFTabletopEnv) and env.task in TABLETOP_TASKS
        assert env.action_spec.shape == (16,)
    finally:
        env.close()


# -- expert ---------------------------------------------------------------------------------
def test_expert_succeeds():
    """Three seeded episodes (render=False): every one ends in success."""
    env = make_g1(render=False)
    try:
        expert = G1TabletopExpert(env)
        for seed in range(3):
            env.set_seed(100 + seed)
            rollout = env.rollout(env.max_episode_steps, policy=expert, break_when_any_done=True)
            assert rollout["next", schema.SUCCESS_KEY][-1].item(), f"seed {100 + seed} failed"
            assert rollout["next", schema.REWARD_KEY][-1].item() == 1.0
            assert rollout["next", schema.TERMINATED_KEY][-1].item()
            # the object ended in the bin, released
            obj = env.mj_data.xpos[env._sim_object_ids()[0]]
            tray = env.bin_geometry()
            assert np.all(np.abs(obj[:2] - tray["centre"][:2]) < tray["inner_half"])
            assert not env.fingers_touch(0)
    finally:
        env.close()


def test_expert_rejects_envs_without_grippers(tiny_mjcf):
    env = MJCFTabletopEnv(tiny_mjcf, eef_sites=("tip",), render=False)
    try:
        with pytest.raises(TypeError, match="arm_joints and a gripper"):
            G1TabletopExpert(env)
    finally:
        env.close()


def test_presets_picture_the_same_scene(env):
    from _presets import assert_presets_agree

    env.set_seed(2)
    env.reset()
    assert_presets_agree(env)


# -- Cartesian arm control ------------------------------------------------------------------
@pytest.fixture(scope="module")
def cartesian():
    env = make_g1(render=False, arm_control="cartesian", init_noise=0.0)
    yield env
    env.close()


def _site_pose(env, arm):
    data = env.mj_data
    return data.site_xpos[arm.site_id].copy(), data.site_xmat[arm.site_id].reshape(3, 3).copy()


def test_cartesian_layout(cartesian):
    assert cartesian.action_spec.shape == (14,)
    assert [a.cartesian_slice for a in cartesian.arms] == [slice(0, 6), slice(7, 13)]
    assert [a.cartesian_gripper_index for a in cartesian.arms] == [6, 13]
    check_env_specs(cartesian)


def test_cartesian_zero_step_holds_and_a_step_moves_the_site(cartesian):
    cartesian.set_seed(0)
    cartesian.reset()
    right = cartesian.arms[1]
    hold = torch.zeros(14)
    hold[[6, 13]] = -1.0  # grippers open
    td = cartesian.reset()
    start, start_rot = _site_pose(cartesian, right)
    left_start, _ = _site_pose(cartesian, cartesian.arms[0])
    for _ in range(10):
        td = cartesian.step(td.set("action", hold))["next"]
    held, held_rot = _site_pose(cartesian, right)
    assert np.linalg.norm(held - start) < 0.005  # a zero step holds the pose (within 5 mm over 10 steps)
    assert np.abs(held_rot - start_rot).max() < 0.05
    # +x at half scale for 6 steps: the right grip site moves forward (+x, toward the table) by ~6 x 2.5 cm
    step = hold.clone()
    step[7] = 0.5
    for _ in range(6):
        td = cartesian.step(td.set("action", step))["next"]
    moved, _ = _site_pose(cartesian, right)
    travel = moved - held
    assert travel[0] > 0.05 and abs(travel[1]) < 0.3 * travel[0] and abs(travel[2]) < 0.3 * travel[0], travel
    left_now, _ = _site_pose(cartesian, cartesian.arms[0])
    assert np.linalg.norm(left_now - left_start) < 0.01  # the left arm held
    # a yaw step about world z turns the site's closing axis (its y column) about z, the sign of the command
    before = _site_pose(cartesian, right)[1][:, 1]
    turn = hold.clone()
    turn[12] = 0.3  # 0.15 rad per step about world z
    for _ in range(4):
        td = cartesian.step(td.set("action", turn))["next"]
    after = _site_pose(cartesian, right)[1][:, 1]
    angle = np.arctan2(after[1], after[0]) - np.arctan2(before[1], before[0])
    assert 0.2 < (angle + np.pi) % (2 * np.pi) - np.pi < 0.9, angle


def test_joint_action_is_the_identity_for_joint_control(env):
    action = np.linspace(-1, 1, 16)
    assert np.array_equal(env.joint_action(action), action)


def test_cartesian_expert_succeeds(cartesian):
    expert = G1TabletopExpert(cartesian)
    for seed in range(3):
        cartesian.set_seed(200 + seed)
        rollout = cartesian.rollout(cartesian.max_episode_steps, policy=expert, break_when_any_done=True)
        assert rollout["next", schema.SUCCESS_KEY][-1].item(), f"seed {200 + seed} failed"
        assert rollout["action"].shape[-1] == 14 and rollout["action"].abs().max() <= 1.0


def test_cartesian_registry_name():
    env = make_env("g1-tabletop-cartesian:pick-named", render=False)
    try:
        assert env.arm_control == "cartesian" and env.action_spec.shape == (14,) and env.task == "pick-named"
    finally:
        env.close()


def test_cartesian_bad_arguments(tiny_mjcf):
    with pytest.raises(ValueError, match="Unknown arm_control 'ik'"):
        make_g1(render=False, arm_control="ik")
    with pytest.raises(ValueError, match="cartesian_step and rotation_step must be > 0"):
        make_g1(render=False, arm_control="cartesian", cartesian_step=0.0)
    with pytest.raises(ValueError, match="pass arm_joints"):
        MJCFTabletopEnv(tiny_mjcf, eef_sites=["tip"], arm_control="cartesian", render=False)
