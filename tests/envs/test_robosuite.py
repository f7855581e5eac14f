"""Tests of RobosuiteEnv (robosuite 1.5 tasks) and RobosuiteExpert.

Images are 64 px: robosuite's meshes make every render ~50-200 ms on the
CPU rasteriser, so resets, not physics, set the time of this file.
"""
from __future__ import annotations

import functools
import logging

import numpy as np
import pytest
import torch

pytest.importorskip("robosuite")

from torchrl.envs import ParallelEnv, SerialEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from talker_rl import schema  # noqa: E402
from talker_rl.envs import MujocoCamera, RobosuiteEnv, project_points  # noqa: E402
from talker_rl.envs._robosuite import ROBOSUITE_ROBOTS, ROBOSUITE_TASKS  # noqa: E402
from talker_rl.envs.experts import RobosuiteExpert, make_expert  # noqa: E402

logging.getLogger("robosuite_logs").setLevel(logging.ERROR)

SIZE = 64


def make_lift(image_size: int = 32) -> RobosuiteEnv:
    """Module-level factory (picklable) for the Serial/Parallel tests."""
    return RobosuiteEnv("Lift", image_size=image_size)


@pytest.fixture(scope="module")
def lift():
    env = RobosuiteEnv("Lift", image_size=SIZE)
    yield env
    env.close()


def _distance_to_mask(mask: np.ndarray, uv: np.ndarray) -> float:
    """Pixel distance from ``uv`` (u, v) to the nearest pixel of ``mask``."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return np.inf
    return float(np.min(np.hypot(cols - uv[0], rows - uv[1])))


def _geometry(env: RobosuiteEnv, td) -> dict:
    """Projection of every object / eef against the segmentation of one frame."""
    intrinsics = td[schema.INTRINSICS_KEY].double().numpy()
    extrinsics = td[schema.EXTRINSICS_KEY].double().numpy()
    seg = td[schema.SEGMENTATION_KEY][0].numpy()
    rgb = td[schema.IMAGE_KEY].double().numpy()
    out = {"objects": [], "eef": []}
    uv_objects, _ = project_points(td[schema.OBJECT_POS_KEY].double().numpy(), intrinsics, extrinsics)
    for uv, oid in zip(uv_objects, td[schema.OBJECT_IDS_KEY].tolist()):
        mask = seg == oid
        rows, cols = np.nonzero(mask)
        centroid = np.array([cols.mean(), rows.mean()]) if len(rows) else np.full(2, np.nan)
        colour = rgb[:, rows, cols].mean(1) if len(rows) else np.full(3, np.nan)
        out["objects"].append(
            dict(
                pixels=len(rows),
                error=float(np.hypot(*(centroid - uv))),
                inside=_distance_to_mask(mask, np.round(uv)) == 0.0,
                uv=uv,
                centroid=centroid,
                colour=colour,
            )
        )
    uv_eef, _ = project_points(td[schema.EEF_POS_KEY].double().numpy(), intrinsics, extrinsics)
    for arm, uv in enumerate(uv_eef):
        mask = np.isin(seg, env.gripper_body_ids[arm])
        out["eef"].append(dict(pixels=int(mask.sum()), distance=_distance_to_mask(mask, uv)))
    return out


# -- specs ---------------------------------------------------------------------
def test_check_env_specs_single(lift):
    lift.set_seed(0)
    check_env_specs(lift)


def test_check_env_specs_serial():
    env = SerialEnv(2, functools.partial(make_lift, 32))
    try:
        check_env_specs(env)
        rollout = env.rollout(2)
        assert rollout.batch_size == torch.Size([2, 2])
        assert rollout[schema.IMAGE_KEY].shape == (2, 2, 3, 32, 32)
        assert rollout[0, 0][schema.INSTRUCTION_KEY] == "pick up the red cube"
    finally:
        env.close()


def test_check_env_specs_parallel():
    env = ParallelEnv(2, functools.partial(make_lift, 32))
    try:
        check_env_specs(env)
    finally:
        env.close()


# -- key contract --------------------------------------------------------------
def test_key_contract(lift):
    lift.set_seed(3)
    td = lift.reset()
    expected = {
        schema.IMAGE_KEY: (torch.uint8, (3, SIZE, SIZE)),
        schema.DEPTH_KEY: (torch.float32, (1, SIZE, SIZE)),
        schema.SEGMENTATION_KEY: (torch.int64, (1, SIZE, SIZE)),
        schema.STATE_KEY: (torch.float32, (9,)),
        schema.INTRINSICS_KEY: (torch.float32, (3, 3)),
        schema.EXTRINSICS_KEY: (torch.float32, (4, 4)),
        schema.EEF_POS_KEY: (torch.float32, (1, 3)),
        schema.GRIPPER_OPEN_KEY: (torch.bool, (1,)),
        schema.OBJECT_POS_KEY: (torch.float32, (1, 3)),
        schema.OBJECT_IDS_KEY: (torch.int64, (1,)),
        schema.SUCCESS_KEY: (torch.bool, (1,)),
    }
    for key, (dtype, shape) in expected.items():
        assert td[key].dtype == dtype, key
        assert tuple(td[key].shape) == shape, key
    assert td[schema.INSTRUCTION_KEY] == "pick up the red cube"
    assert list(td[schema.OBJECT_NAMES_KEY]) == ["red cube"]
    model, data = lift.mj_model, lift.mj_data
    assert td[schema.OBJECT_IDS_KEY].tolist() == [model.body("cube_main").id]
    np.testing.assert_allclose(
        td[schema.OBJECT_POS_KEY][0].numpy(), data.xpos[model.body("cube_main").id], atol=1e-6
    )
    # state = eef pos, eef quat (w, x, y, z), 2 finger joints
    state = td[schema.STATE_KEY].numpy()
    np.testing.assert_allclose(state[:3], td[schema.EEF_POS_KEY][0].numpy(), atol=1e-6)
    assert abs(np.linalg.norm(state[3:7]) - 1.0) < 1e-5
    assert state[7] > 0 > state[8]  # Panda fingers open symmetrically
    # the cube rests on the table, below the gripper; not yet lifted
    assert 0.81 < td[schema.OBJECT_POS_KEY][0, 2] < 0.84
    assert td[schema.EEF_POS_KEY][0, 2] > td[schema.OBJECT_POS_KEY][0, 2] + 0.1
    assert not td[schema.SUCCESS_KEY].item()
    assert td[schema.GRIPPER_OPEN_KEY].tolist() == [True]
    # K: pixel centres at integers; E: a rigid transform
    intrinsics = td[schema.INTRINSICS_KEY].numpy()
    assert intrinsics[0, 2] == intrinsics[1, 2] == (SIZE - 1) / 2
    rotation = td[schema.EXTRINSICS_KEY][:3, :3].double().numpy()
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-5)
    # depth at the cube's centroid: its visible surface, in front of the cube
    # centre by at most its half diagonal (2 cm * sqrt(3))
    geometry = _geometry(lift, td)["objects"][0]
    u, v = np.round(geometry["centroid"]).astype(int)
    _, depth = project_points(
        td[schema.OBJECT_POS_KEY].double().numpy(),
        intrinsics.astype(np.float64),
        td[schema.EXTRINSICS_KEY].double().numpy(),
    )
    assert 0.0 < depth[0] - td[schema.DEPTH_KEY][0, v, u].item() < 0.036
    # closing the gripper flips gripper_open
    action = torch.zeros(7)
    action[6] = 1.0
    td = lift.step(td.set(schema.ACTION_KEY, action))["next"]
    assert td[schema.GRIPPER_OPEN_KEY].tolist() == [False]
    assert td[schema.REWARD_KEY].item() == 0.0


def test_collision_geoms_hidden(lift):
    """robosuite's collision geoms (group 0) do not appear in the images."""
    lift.set_seed(0)
    td = lift.reset()
    seen_geoms = set(np.unique(td[schema.SEGMENTATION_KEY].numpy()).tolist()) - {-1}
    model = lift.mj_model
    # every id seen is a body with at least one visible (group > 0) geom
    for body in seen_geoms:
        groups = model.geom_group[model.geom_bodyid == body]
        assert (groups > 0).any(), model.body(body).name


# -- geometry -------------------------------------------------------------------
def _check_geometry(env: RobosuiteEnv, resets: int, seed: int, colours: dict[int, int]):
    """Over seeded resets: centroid of each object slot in ``colours`` vs its
    projection (median <= 2 px), its colour (``colours[slot]`` = the dominant
    RGB channel), and each eef within 3 px of its gripper's mask."""
    env.set_seed(seed)
    errors, eef = [], []
    for _ in range(resets):
        td = env.reset()
        geometry = _geometry(env, td)
        for slot, channel in colours.items():
            obj = geometry["objects"][slot]
            assert obj["pixels"] >= 5, env.object_names[slot]
            errors.append(obj["error"])
            colour = obj["colour"]
            others = np.delete(colour, channel)
            assert colour[channel] > others.max() + 30, (env.object_names[slot], colour)
        for arm in geometry["eef"]:
            if arm["pixels"]:
                eef.append(arm["distance"])
    assert np.median(errors) <= 2.0, errors
    assert len(eef) >= resets * len(env.arms) // 2, "grippers mostly out of view"
    assert np.median(eef) <= 3.0 and np.quantile(eef, 0.9) <= 3.0, eef
    return td


def test_geometry_lift(lift):
    _check_geometry(lift, resets=50, seed=11, colours={0: 0})


def test_geometry_lift_quality_preset():
    """The geometry holds at the quality preset too (the presets change shading only)."""
    env = RobosuiteEnv("Lift", image_size=SIZE, render_preset="quality")
    try:
        assert env.camera.preset == "quality"
        _check_geometry(env, resets=12, seed=11, colours={0: 0})
    finally:
        env.close()


@pytest.mark.parametrize("task", ["Lift", "PickPlaceCan"])
def test_presets_picture_the_same_scene(task):
    from _presets import assert_presets_agree

    env = RobosuiteEnv(task, image_size=SIZE, render=False)
    try:
        env.set_seed(3)
        env.reset()
        for _ in range(5):  # the arm moves into the scene
            env.step(env.full_action_spec.zero().set("action", torch.tensor([0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0])))
        assert_presets_agree(env)
    finally:
        env.close()


def test_geometry_stack():
    env = RobosuiteEnv("Stack", image_size=SIZE)
    try:
        assert env.instruction == "stack the red cube on the green cube"
        assert env.object_names == ["red cube", "green cube"]
        _check_geometry(env, resets=8, seed=5, colours={0: 0, 1: 1})
    finally:
        env.close()


@pytest.mark.parametrize("preset", ["fast", "quality"])
def test_geometry_pick_place_can(preset):
    env = RobosuiteEnv("PickPlaceCan", image_size=SIZE, render_preset=preset)
    try:
        assert env.instruction == "place the can in the bottom right bin"
        assert env.object_names == ["can", "bottom right bin"]
        # the can is red
        td = _check_geometry(env, resets=8, seed=7, colours={0: 0})
        # the compartment centre falls on the goal bin, in its bottom-right
        # quarter as seen from agentview
        compartment = _geometry(env, td)["objects"][1]
        assert compartment["inside"]
        assert compartment["uv"][0] > compartment["centroid"][0] + 2
        assert compartment["uv"][1] > compartment["centroid"][1] + 2
        assert td[schema.OBJECT_IDS_KEY][1].item() == env.mj_model.body("bin2").id
    finally:
        env.close()


def test_g1_geometry_both_arms():
    env = RobosuiteEnv("Lift", robot="G1ArmsOnly", image_size=SIZE)
    try:
        assert env.arms == ["right", "left"]
        assert env.action_spec.shape == (26,)
        assert env.action_layout["left_gripper"] == (19, 26)
        check_env_specs(env)
        env.set_seed(0)
        for _ in range(3):
            td = env.reset()
            assert td[schema.STATE_KEY].shape == (28,)
            assert td[schema.EEF_POS_KEY].shape == (2, 3)
            # right hand on the right (-y), both above the table top
            eef = td[schema.EEF_POS_KEY].numpy()
            assert eef[0, 1] < 0 < eef[1, 1] and (eef[:, 2] > 0.85).all()
            geometry = _geometry(env, td)
            for arm in geometry["eef"]:
                assert arm["pixels"] > 0 and arm["distance"] <= 3.0, arm
            cube = geometry["objects"][0]
            assert cube["error"] <= 2.0 and cube["colour"][0] > cube["colour"][1:].max() + 30
        # no scripted expert for the G1 hands
        with pytest.raises(ValueError, match="robot='Panda' only, got robot='G1ArmsOnly'"):
            RobosuiteExpert(env)
    finally:
        env.close()


# -- errors -------------------------------------------------------------------
def test_unknown_task_robot():
    with pytest.raises(ValueError, match=r"Unknown task 'Foo'. Available: \['Lift'"):
        RobosuiteEnv("Foo")
    with pytest.raises(ValueError, match=r"Unknown robot 'R2D2'. Available: \['Panda'"):
        RobosuiteEnv("Lift", robot="R2D2")
    assert set(ROBOSUITE_TASKS) >= {
        "Lift", "PickPlaceCan", "PickPlaceBread", "PickPlaceCereal", "PickPlaceMilk", "Stack"
    }
    assert {"Panda", "G1ArmsOnly", "G1FixedLowerBody"} <= set(ROBOSUITE_ROBOTS)


def test_unknown_camera():
    with pytest.raises(ValueError, match=r"Unknown camera 'nope'.*Available: \[.*'agentview'"):
        RobosuiteEnv("Lift", camera="nope", render=False)


def test_bad_action_leaves_sim_untouched(lift):
    lift.set_seed(0)
    td = lift.reset()
    qpos = lift.mj_data.qpos.copy()
    with pytest.raises(ValueError, match=r"action must have shape \(7,\), got \(6,\)"):
        lift.step(td.clone().set(schema.ACTION_KEY, torch.zeros(6)))
    bad = torch.zeros(7)
    bad[2] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        lift.step(td.clone().set(schema.ACTION_KEY, bad))
    np.testing.assert_array_equal(lift.mj_data.qpos, qpos)


# -- seeding --------------------------------------------------------------------
def _positions(env: RobosuiteEnv, seed: int) -> list[np.ndarray]:
    env.set_seed(seed)
    out = []
    for _ in range(3):
        td = env.reset()
        out.append(np.concatenate([td[schema.OBJECT_POS_KEY].numpy().ravel(), env.mj_data.qpos]))
    return out


def test_seeding_reproducible(lift):
    # rendering does not touch the physics: a rendering and a non-rendering
    # env with one seed see the same episodes
    second = RobosuiteEnv("Lift", render=False)
    try:
        a, b = _positions(lift, 123), _positions(second, 123)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
        # episodes of one seed differ from each other, and from another seed
        assert not np.allclose(a[0], a[1])
        c = _positions(second, 124)
        for x, y in zip(a, c):
            assert np.abs(x - y)[:2].max() > 1e-4
    finally:
        second.close()


# -- expert ---------------------------------------------------------------------
def test_expert_lift_without_rendering():
    env = RobosuiteEnv("Lift", render=False)
    try:
        # render=False: no image keys, no renderer, camera matrices still there
        env.set_seed(0)
        td = env.reset()
        for key in (schema.IMAGE_KEY, schema.DEPTH_KEY, schema.SEGMENTATION_KEY):
            assert key not in td.keys(True)
        assert env.camera._renderer is None
        assert td[schema.INTRINSICS_KEY][0, 2] == (128 - 1) / 2
        expert = make_expert(env)
        assert isinstance(expert, RobosuiteExpert)
        env.set_seed(0)
        for _ in range(3):
            rollout = env.rollout(env.max_episode_steps, policy=expert)
            assert rollout["next", schema.SUCCESS_KEY][-1].item()
            assert rollout["next", schema.TERMINATED_KEY][-1].item()
            assert len(rollout) < 120
            # the gripper closed on the cube before success
            assert not rollout["next", schema.GRIPPER_OPEN_KEY][-1].item()
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["Stack", "PickPlaceCereal"])
def test_expert_other_tasks(task):
    env = RobosuiteEnv(task, render=False)
    try:
        expert = RobosuiteExpert(env)
        env.set_seed(1)
        rollout = env.rollout(env.max_episode_steps, policy=expert)
        assert rollout["next", schema.SUCCESS_KEY][-1].item()
    finally:
        env.close()
