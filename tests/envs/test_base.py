"""MujocoTaskEnv through its smallest subclass: specs, contract values, errors, seeding."""
import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.envs import make_env, project_points
from talker_rl.testing import PointTabletopEnv, PointTabletopExpert


@pytest.fixture
def env():
    env = PointTabletopEnv(image_size=(48, 64))
    env.set_seed(0)
    yield env
    env.close()


def _make_point_env(size=32):
    return PointTabletopEnv(image_size=size)


def test_check_env_specs_single(env):
    check_env_specs(env)


def test_check_env_specs_serial():
    env = SerialEnv(2, functools.partial(_make_point_env, 32))
    try:
        check_env_specs(env)
    finally:
        env.close()


def test_check_env_specs_parallel():
    env = ParallelEnv(2, functools.partial(_make_point_env, 32))
    try:
        check_env_specs(env)
        rollout = env.rollout(3)
        assert rollout.get("object_names").tolist() == [[["red cube"]] * 3] * 2
    finally:
        env.close()


def test_key_contract_values(env):
    td = env.reset()
    assert td.get(schema.IMAGE_KEY).dtype == torch.uint8
    assert td.get(schema.IMAGE_KEY).shape == (3, 48, 64)
    assert td.get(schema.DEPTH_KEY).shape == (1, 48, 64)
    assert td.get(schema.SEGMENTATION_KEY).dtype == torch.int64
    assert td[schema.INSTRUCTION_KEY] == "pick up the red cube"
    assert td.get(schema.OBJECT_NAMES_KEY).tolist() == ["red cube"]
    assert td.get(schema.EEF_POS_KEY).shape == (1, 3)
    assert td.get(schema.GRIPPER_OPEN_KEY).tolist() == [True]
    assert td.get(schema.SUCCESS_KEY).tolist() == [False]
    K = td.get(schema.INTRINSICS_KEY)
    assert K[0, 2] == pytest.approx(31.5) and K[1, 2] == pytest.approx(23.5)
    # the eef position equals the mocap body the expert drives
    np.testing.assert_allclose(td.get(schema.EEF_POS_KEY)[0].numpy(), env.mj_data.mocap_pos[0], rtol=1e-6)


def test_object_projection_hits_its_mask(env):
    errors = []
    for _ in range(10):
        td = env.reset()
        uv, _ = project_points(
            td.get(schema.OBJECT_POS_KEY).double().numpy(),
            td.get(schema.INTRINSICS_KEY).double().numpy(),
            td.get(schema.EXTRINSICS_KEY).double().numpy(),
        )
        seg = td.get(schema.SEGMENTATION_KEY)[0].numpy()
        ys, xs = np.nonzero(seg == int(td.get(schema.OBJECT_IDS_KEY)[0]))
        errors.append(np.hypot(uv[0, 0] - xs.mean(), uv[0, 1] - ys.mean()))
        rgb = td.get(schema.IMAGE_KEY)[:, ys, xs].float().mean(1)
        assert rgb[0] > 2 * rgb[1], "the red cube's mask must cover red pixels"
    assert np.median(errors) < 2.0


def test_reward_success_and_termination(env):
    td = env.reset()
    expert = PointTabletopExpert(env)
    rollout = env.rollout(50, policy=expert, break_when_any_done=True)
    assert rollout[-1]["next", "success"].item()
    assert rollout[-1]["next", "terminated"].item() and rollout[-1]["next", "done"].item()
    assert rollout["next", "reward"][-1].item() == 1.0
    assert rollout["next", "reward"][:-1].sum().item() == 0.0


def test_truncation_after_max_episode_steps():
    env = PointTabletopEnv(image_size=16, render=False, max_episode_steps=3)
    td = env.reset()

    def still(tensordict):
        return tensordict.set("action", torch.zeros(4))

    rollout = env.rollout(10, break_when_any_done=True, policy=still)
    assert rollout.shape == (3,)
    assert rollout[-1]["next", "truncated"].item() and not rollout[-1]["next", "terminated"].item()
    env.close()


def test_render_false_has_no_image_keys():
    env = PointTabletopEnv(image_size=16, render=False)
    td = env.reset()
    assert schema.IMAGE_KEY not in td.keys(True)
    # geometry is still reported, but no GL renderer was made
    assert td.get(schema.INTRINSICS_KEY)[0, 2] == pytest.approx(7.5)
    assert env.camera._renderer is None
    check_env_specs(env)
    env.close()


@pytest.mark.parametrize("depth, segmentation", [(True, False), (False, True), (False, False)])
def test_image_keys_follow_the_constructor(depth, segmentation):
    """Only the images asked for are rendered, written and declared in the specs."""
    env = PointTabletopEnv(image_size=16, depth=depth, segmentation=segmentation)
    td = env.reset()
    for key, wanted in ((schema.DEPTH_KEY, depth), (schema.SEGMENTATION_KEY, segmentation)):
        assert (key in td.keys(True)) == wanted
        assert (key in env.observation_spec.keys(True)) == wanted
    assert td.get(schema.IMAGE_KEY).shape == (3, 16, 16)
    check_env_specs(env)
    env.close()


@pytest.mark.parametrize("preset", ["fast", "quality"])
def test_render_preset_reaches_the_camera(preset):
    env = PointTabletopEnv(image_size=16, render_preset=preset)
    assert env.render_preset == preset and env.camera.preset == preset
    check_env_specs(env)
    env.close()


def test_seeding_reproducible():
    a, b, c = (PointTabletopEnv(image_size=16, render=False) for _ in range(3))
    a.set_seed(7), b.set_seed(7), c.set_seed(8)
    pos_a = [a.reset()[schema.OBJECT_POS_KEY] for _ in range(3)]
    pos_b = [b.reset()[schema.OBJECT_POS_KEY] for _ in range(3)]
    pos_c = [c.reset()[schema.OBJECT_POS_KEY] for _ in range(3)]
    assert all(torch.equal(x, y) for x, y in zip(pos_a, pos_b))
    assert not any(torch.equal(x, y) for x, y in zip(pos_a, pos_c))


@pytest.mark.parametrize(
    "action, match",
    [
        (torch.zeros(3), r"action must have shape \(4,\), got \(3,\)"),
        (torch.tensor([0.0, float("nan"), 0.0, 0.0]), "NaN or infinite"),
        (torch.tensor([0.0, 0.0, float("inf"), 0.0]), "NaN or infinite"),
    ],
)
def test_bad_action_raises_and_leaves_sim_untouched(env, action, match):
    td = env.reset()
    before = env.mj_data.mocap_pos.copy(), env.mj_data.qpos.copy(), env.episode_steps
    with pytest.raises(ValueError, match=match):
        env.step(td.set("action", action))
    np.testing.assert_array_equal(env.mj_data.mocap_pos, before[0])
    np.testing.assert_array_equal(env.mj_data.qpos, before[1])
    assert env.episode_steps == before[2]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"image_size": 4}, ValueError, "image_size must be at least 8 x 8"),
        ({"image_size": "big"}, TypeError, "image_size must be an int or a"),
        ({"max_episode_steps": 0}, ValueError, "max_episode_steps must be >= 1"),
        ({"render_preset": "best"}, ValueError, r"render_preset must be one of \['fast', 'quality'\], got 'best'"),
    ],
)
def test_bad_constructor_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        PointTabletopEnv(**kwargs)


def test_make_env_unknown_name_lists_available():
    with pytest.raises(ValueError, match=r"Unknown env name 'mars:rover'.*Available: \[.*robosuite:Lift"):
        make_env("mars:rover")
