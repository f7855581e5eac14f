"""Tests of talker_rl.envs.MetaWorldEnv and its scripted expert (Meta-World 3.1.1)."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from torchrl.envs import ParallelEnv, SerialEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from talker_rl import schema  # noqa: E402
from talker_rl.envs import MetaWorldEnv, project_points  # noqa: E402
from talker_rl.envs._metaworld import (  # noqa: E402
    GRIPPER_OPEN_THRESHOLD,
    METAWORLD_INSTRUCTIONS,
    METAWORLD_OBJECTS,
    METAWORLD_TASKS,
)
from talker_rl.envs.experts import MetaWorldExpert, make_expert  # noqa: E402

TASK = "pick-place-v3"


def _make(task: str = TASK, size: int = 64, **kwargs) -> MetaWorldEnv:
    return MetaWorldEnv(task, image_size=size, **kwargs)


@pytest.fixture(scope="module")
def env():
    env = _make()
    yield env
    env.close()


# -- specs -------------------------------------------------------------------
def test_check_env_specs_single(env):
    env.set_seed(0)
    check_env_specs(env)


def test_check_env_specs_serial():
    env = SerialEnv(2, functools.partial(_make, TASK, 64))
    try:
        env.set_seed(0)
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout.batch_size == torch.Size([2, 3])
        assert list(rollout["object_names"][0][0]) == ["red puck"]
    finally:
        env.close()


def test_check_env_specs_parallel():
    env = ParallelEnv(2, functools.partial(_make, TASK, 64))
    try:
        env.set_seed(0)
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout["language_instruction"][0][0] == METAWORLD_INSTRUCTIONS[TASK]
    finally:
        env.close()


# -- key contract ---------------------------------------------------------------
def test_contract_values(env):
    env.set_seed(1)
    td = env.reset()
    mw = env._mw_env
    obs = env.raw_observation
    image = td[schema.IMAGE_KEY]
    assert image.dtype == torch.uint8 and image.shape == (3, 64, 64)
    assert image.float().std() > 10  # a scene, not a blank frame
    depth = td[schema.DEPTH_KEY]
    assert depth.shape == (1, 64, 64) and torch.isfinite(depth).all()
    # metric depth: the corner camera is ~1.2-2.5 m from the table
    assert 0.5 < depth.median() < 3.0
    seg = td[schema.SEGMENTATION_KEY]
    assert seg.dtype == torch.int64 and seg.shape == (1, 64, 64)

    state = td[schema.STATE_KEY]
    assert state.shape == (39,)
    torch.testing.assert_close(state, torch.as_tensor(obs, dtype=torch.float32))
    # the goal is observable (MT setting) and is metaworld's target
    np.testing.assert_allclose(state[36:39].numpy(), mw._target_pos, atol=1e-6)
    assert np.linalg.norm(mw._target_pos) > 0.5
    # object position = metaworld's, also state[4:7]
    object_pos = td[schema.OBJECT_POS_KEY]
    assert object_pos.shape == (1, 3)
    np.testing.assert_allclose(object_pos[0].numpy(), state[4:7].numpy(), atol=1e-6)
    np.testing.assert_allclose(
        object_pos[0].numpy(), env.mj_data.body("obj").xpos, atol=1e-6
    )
    assert td[schema.OBJECT_IDS_KEY].tolist() == [env.mj_model.body("obj").id]
    assert list(td[schema.OBJECT_NAMES_KEY]) == ["red puck"]
    assert td[schema.INSTRUCTION_KEY] == "pick up the puck and place it at the goal"
    # eef = tool centre point: between the finger pads, at their tips, below the hand body
    eef = td[schema.EEF_POS_KEY][0].double().numpy()
    assert td[schema.EEF_POS_KEY].shape == (1, 3)
    np.testing.assert_allclose(eef, mw.tcp_center, atol=1e-6)
    pads = (env.mj_data.body("leftpad").xpos + env.mj_data.body("rightpad").xpos) / 2
    assert np.linalg.norm(eef[:2] - pads[:2]) < 0.01
    assert 0.01 < pads[2] - eef[2] < 0.06
    assert 0.01 < state[2].item() - eef[2] < 0.08
    assert td[schema.GRIPPER_OPEN_KEY].tolist() == [True]
    assert td[schema.SUCCESS_KEY].tolist() == [False]

    # camera: K from fovy, principal point at the image centre, E rigid
    K = td[schema.INTRINSICS_KEY].double().numpy()
    fovy = env.mj_model.cam_fovy[env.mj_model.camera("corner").id]
    focal = 32 / math.tan(math.radians(fovy) / 2)
    np.testing.assert_allclose(K, [[focal, 0, 31.5], [0, focal, 31.5], [0, 0, 1]], rtol=1e-5)
    E = td[schema.EXTRINSICS_KEY].double().numpy()
    np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-5)
    assert np.linalg.det(E[:3, :3]) == pytest.approx(1.0, abs=1e-5)

    # closing the gripper on nothing: open -> closed within a few steps
    action = torch.tensor([0.0, 0.0, 0.0, 1.0])
    for _ in range(10):
        td = env.step(td.set("action", action))["next"]
    assert env.raw_observation[3] < GRIPPER_OPEN_THRESHOLD
    assert td[schema.GRIPPER_OPEN_KEY].tolist() == [False]
    assert td["reward"].tolist() == [0.0] and td["done"].tolist() == [False]


def test_step_moves_hand(env):
    env.set_seed(2)
    td = env.reset()
    before = td[schema.EEF_POS_KEY][0].clone()
    for _ in range(5):
        td = env.step(td.set("action", torch.tensor([1.0, 0.0, 0.0, -1.0])))["next"]
    moved = td[schema.EEF_POS_KEY][0] - before
    # +x action moves the hand along world +x (1 cm per unit and step at most)
    assert 0.01 < moved[0] < 0.06
    assert abs(moved[1]) < 0.01 and abs(moved[2]) < 0.01


def test_render_false_has_no_images_and_no_renderer():
    env = _make(render=False)
    try:
        env.set_seed(0)
        td = env.reset()
        for key in (schema.IMAGE_KEY, schema.DEPTH_KEY, schema.SEGMENTATION_KEY):
            assert key not in td.keys(True)
            assert key not in env.observation_spec.keys(True)
        assert env.camera._renderer is None
        assert td[schema.INTRINSICS_KEY][0, 2] == pytest.approx(31.5)
        check_env_specs(env)
    finally:
        env.close()


def test_truncation_and_success_termination():
    env = _make(max_episode_steps=4, render=False)
    try:
        env.set_seed(0)
        rollout = env.rollout(10, break_when_any_done=True)
        assert rollout.shape == (4,)
        assert rollout["next", "truncated"][:, 0].tolist() == [False] * 3 + [True]
        assert not rollout["next", "terminated"].any()
    finally:
        env.close()


# -- geometry ---------------------------------------------------------------------
#: Tasks with a compact free object of a saturated colour: its metaworld
#: position is its centre, so it projects onto its mask centroid.
_GEOMETRY_TASKS = (
    "pick-place-v3",
    "basketball-v3",
    "shelf-place-v3",
    "pick-out-of-hole-v3",
)
_RESETS_PER_TASK = 20  # 80 seeded resets in all: ~17 s on an idle 2-core machine


@pytest.mark.parametrize("preset", ["fast", "quality"])
def test_projection_matches_segmentation_and_colour(preset):
    offsets, eef_distances, checked = [], [], 0
    resets = _RESETS_PER_TASK if preset == "fast" else _RESETS_PER_TASK // 4
    for task in _GEOMETRY_TASKS:
        env = _make(task, size=96, render_preset=preset)
        try:
            env.set_seed(123)
            for _ in range(resets):
                td = env.reset()
                K = td[schema.INTRINSICS_KEY].double().numpy()
                E = td[schema.EXTRINSICS_KEY].double().numpy()
                seg = td[schema.SEGMENTATION_KEY][0].numpy()
                rgb = td[schema.IMAGE_KEY].double().numpy() / 255.0
                uv, z = project_points(td[schema.OBJECT_POS_KEY].double().numpy(), K, E)
                # the eef projects onto (or next to) the gripper's mask
                gripper = np.isin(seg, env.gripper_body_ids)
                g_rows, g_cols = np.nonzero(gripper)
                eef_uv, _ = project_points(td[schema.EEF_POS_KEY].double().numpy(), K, E)
                eef_distances.append(
                    np.hypot(g_cols - eef_uv[0, 0], g_rows - eef_uv[0, 1]).min()
                )
                obj_id = int(td[schema.OBJECT_IDS_KEY][0])
                rows, cols = np.nonzero(seg == obj_id)
                if len(rows) < 6:  # hidden behind the arm or a bin wall: no centroid
                    continue
                offsets.append(np.hypot(uv[0, 0] - cols.mean(), uv[0, 1] - rows.mean()))
                # the pixels under the mask have the object's colour
                seen = rgb[:, rows, cols].mean(1)
                ref = env.object_colors[0]
                cosine = seen @ ref / (np.linalg.norm(seen) * np.linalg.norm(ref))
                assert cosine > 0.95, (task, seen, ref)
                assert int(np.argmax(seen)) == int(np.argmax(ref)), (task, seen, ref)
                # upright: world up goes up in the image
                up, _ = project_points(
                    td[schema.OBJECT_POS_KEY].double().numpy() + [0.0, 0.0, 0.1], K, E
                )
                assert up[0, 1] < uv[0, 1] - 3
                checked += 1
        finally:
            env.close()
    assert checked >= 0.8 * len(_GEOMETRY_TASKS) * resets
    assert np.median(offsets) < 2.0, offsets
    assert np.max(eef_distances) <= 3.0, eef_distances


def test_presets_picture_the_same_scene(env):
    from _presets import assert_presets_agree

    env.set_seed(4)
    env.reset()
    assert_presets_agree(env)


def test_segmentation_ids_cover_the_object_subtree():
    env = _make("stick-push-v3", size=64)
    try:
        env.set_seed(0)
        td = env.reset()
        ids = td[schema.OBJECT_IDS_KEY].tolist()
        assert list(td[schema.OBJECT_NAMES_KEY]) == ["stick", "thermos"]
        assert td[schema.OBJECT_POS_KEY].shape == (2, 3)
        seg = td[schema.SEGMENTATION_KEY][0]
        for obj in ids:
            assert (seg == obj).sum() > 0
        # the thermos (a body with several geoms) is one instance
        lut = env._geom_instance()
        thermos_geoms = np.nonzero(np.asarray(env.mj_model.geom_bodyid) == ids[1])[0]
        assert len(thermos_geoms) > 1 and set(lut[thermos_geoms].tolist()) == {ids[1]}
    finally:
        env.close()


@pytest.mark.parametrize("camera", ["corner2", "corner3", "corner4", "topview"])
def test_other_cameras_project_onto_mask(camera):
    env = _make(camera=camera, size=96)
    try:
        env.set_seed(5)
        offsets = []
        for _ in range(4):
            td = env.reset()
            K = td[schema.INTRINSICS_KEY].double().numpy()
            E = td[schema.EXTRINSICS_KEY].double().numpy()
            uv, _ = project_points(td[schema.OBJECT_POS_KEY].double().numpy(), K, E)
            # upright: world up (for the top view: the far side of the table) is up
            away = [0.0, 0.1, 0.0] if camera == "topview" else [0.0, 0.0, 0.1]
            up, _ = project_points(td[schema.OBJECT_POS_KEY].double().numpy() + away, K, E)
            assert up[0, 1] < uv[0, 1] - 1
            seg = td[schema.SEGMENTATION_KEY][0].numpy()
            rows, cols = np.nonzero(seg == env.mj_model.body("obj").id)
            if len(rows) >= 2:  # else hidden behind the arm (the puck is 2-12 px here)
                offsets.append(np.hypot(uv[0, 0] - cols.mean(), uv[0, 1] - rows.mean()))
        assert len(offsets) >= 3 and np.median(offsets) < 2.0, offsets
    finally:
        env.close()


# -- tasks, instructions, objects ---------------------------------------------------
def test_task_registry_and_instructions():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert METAWORLD_TASKS == tuple(ALL_V3_ENVIRONMENTS)
    assert len(METAWORLD_TASKS) == 50 and all(t.endswith("-v3") for t in METAWORLD_TASKS)
    assert set(METAWORLD_INSTRUCTIONS) == set(METAWORLD_TASKS)
    assert set(METAWORLD_OBJECTS) == set(METAWORLD_TASKS)
    assert len(set(METAWORLD_INSTRUCTIONS.values())) == 50  # one sentence per task
    for task, sentence in METAWORLD_INSTRUCTIONS.items():
        assert sentence == sentence.strip() and sentence[0].islower() and len(sentence.split()) >= 2
        # the sentence names the task's (first) object
        noun = METAWORLD_OBJECTS[task][0].name.split()[-1]
        assert noun in sentence, (task, sentence, noun)


@pytest.mark.slow
def test_every_task_builds_with_consistent_objects():
    for task in METAWORLD_TASKS:
        env = MetaWorldEnv(task, render=False)
        try:
            env.set_seed(0)
            td = env.reset()
            k = len(METAWORLD_OBJECTS[task])
            assert td[schema.OBJECT_POS_KEY].shape == (k, 3), task
            assert td[schema.INSTRUCTION_KEY] == METAWORLD_INSTRUCTIONS[task]
            assert td[schema.STATE_KEY].shape == (39,)
            np.testing.assert_allclose(
                td[schema.OBJECT_POS_KEY][0].numpy(), td[schema.STATE_KEY][4:7].numpy(), atol=1e-5
            )
            # each object's point (centre, handle, tip) lies on its body: within
            # 7 cm of the centre of one of the body's geoms
            lut = env._geom_instance()
            positions = td[schema.OBJECT_POS_KEY].numpy()
            for pos, body in zip(positions, td[schema.OBJECT_IDS_KEY].tolist()):
                geoms = np.nonzero(lut == body)[0]
                assert body > 0 and len(geoms) > 0, task
                gap = np.linalg.norm(env.mj_data.geom_xpos[geoms] - pos, axis=1).min()
                assert gap < 0.07, (task, gap)
            td = env.step(td.set("action", torch.zeros(4)))["next"]
            assert torch.isfinite(td[schema.STATE_KEY]).all()
        finally:
            env.close()


# -- errors -----------------------------------------------------------------------
def test_unknown_task():
    match = r"Unknown task 'pick-place-v2'\. Available: \[.*'pick-place-v3'"
    with pytest.raises(ValueError, match=match):
        MetaWorldEnv("pick-place-v2")


def test_unknown_camera():
    with pytest.raises(ValueError, match=r"camera='front'.*Available: \[.*'corner'.*'gripperPOV'"):
        MetaWorldEnv(TASK, camera="front")


@pytest.mark.parametrize(
    "action, match",
    [
        (torch.zeros(3), r"action must have shape \(4,\), got \(3,\)"),
        (torch.tensor([0.0, float("nan"), 0.0, 0.0]), "NaN or infinite"),
    ],
)
def test_bad_action_leaves_sim_untouched(env, action, match):
    env.set_seed(0)
    td = env.reset()
    qpos = env.mj_data.qpos.copy()
    mocap = env.mj_data.mocap_pos.copy()
    steps = env.episode_steps
    with pytest.raises(ValueError, match=match):
        env.step(td.set("action", action))
    np.testing.assert_array_equal(env.mj_data.qpos, qpos)
    np.testing.assert_array_equal(env.mj_data.mocap_pos, mocap)
    assert env.episode_steps == steps


# -- seeding ------------------------------------------------------------------------
def test_seeding_reproducible():
    env_a, env_b = _make(render=False), _make(render=False)
    try:
        env_a.set_seed(7)
        env_b.set_seed(7)
        first = [env_a.reset()[schema.STATE_KEY] for _ in range(3)]
        again = [env_b.reset()[schema.STATE_KEY] for _ in range(3)]
        for x, y in zip(first, again):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
        # successive resets draw new goals and object placements
        assert not torch.equal(first[0][36:], first[1][36:])
        assert not torch.equal(first[0][4:7], first[1][4:7])
        # reseeding replays the same sequence, steps included
        env_a.set_seed(7)
        td = env_a.reset()
        torch.testing.assert_close(td[schema.STATE_KEY], first[0], rtol=0, atol=0)
        action = torch.tensor([0.3, -0.2, 0.1, 1.0])
        out_a = env_a.step(td.set("action", action))["next"][schema.STATE_KEY]
        env_b.set_seed(7)
        td = env_b.reset()
        out_b = env_b.step(td.set("action", action))["next"][schema.STATE_KEY]
        torch.testing.assert_close(out_a, out_b, rtol=0, atol=0)
        env_a.set_seed(8)
        assert not torch.equal(env_a.reset()[schema.STATE_KEY], first[0])
    finally:
        env_a.close()
        env_b.close()


# -- expert ---------------------------------------------------------------------------
def test_expert_pick_place_succeeds():
    env = MetaWorldEnv(TASK, render=False)
    try:
        expert = make_expert(env)
        assert isinstance(expert, MetaWorldExpert)
        assert type(expert.policy).__name__ == "SawyerPickPlaceV3Policy"
        env.set_seed(0)
        for _ in range(3):
            rollout = env.rollout(500, policy=expert, break_when_any_done=True)
            assert rollout["next", "success"][-1].item()
            assert rollout["next", "terminated"][-1].item()
            assert rollout["next", "reward"][-1].item() == 1.0
            assert rollout.shape[0] < 500
            assert (rollout["action"].abs() <= 1).all()
    finally:
        env.close()


def test_expert_rejects_other_envs():
    from talker_rl.testing import PointTabletopEnv

    env = PointTabletopEnv(image_size=16)
    try:
        match = "MetaWorldExpert needs a MetaWorldEnv, got PointTabletopEnv"
        with pytest.raises(TypeError, match=match):
            MetaWorldExpert(env)
    finally:
        env.close()
