"""Tests of the grounding tasks: the instruction names one of several look-alike objects.

``g1-tabletop:pick-named`` and ``g1-tabletop:stack-named`` (the G1 tabletop,
:mod:`talker_rl.envs._tabletop`) and ``robosuite:PickPlaceNamed`` (the Panda,
:mod:`talker_rl.envs._robosuite`). Images are small (64 px): the tests check
values (names, look-alike rules, seeds, projections against the segmentation,
expert success), not pictures.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.envs import g1_tabletop, make_env, project_points
from talker_rl.envs.experts import G1TabletopExpert, RobosuiteExpert, make_expert
from talker_rl.tools._instructions import parse_instruction

logging.getLogger("robosuite_logs").setLevel(logging.ERROR)

G1_TASKS = ["pick-named", "stack-named"]


def _looks(name: str) -> tuple[str, str]:
    colour, shape = name.split()
    return colour, shape


def _pickable_names(env) -> list[str]:
    """The names of the pickable objects (the bin slot left out), target first."""
    return [n for n, slot in zip(env.object_names, env._slots) if slot != "bin"]


def _projection_errors(td, min_pixels: int = 5) -> list[float]:
    """Distance (px) from each object's projection to its segmentation centroid;
    every object must cover at least ``min_pixels`` pixels."""
    K = td[schema.INTRINSICS_KEY].double().numpy()
    E = td[schema.EXTRINSICS_KEY].double().numpy()
    seg = td[schema.SEGMENTATION_KEY][0].numpy()
    uv, depth = project_points(td[schema.OBJECT_POS_KEY].double().numpy(), K, E)
    errors = []
    for k, instance in enumerate(td[schema.OBJECT_IDS_KEY].tolist()):
        rows, cols = np.nonzero(seg == instance)
        assert len(rows) >= min_pixels and depth[k] > 0, f"slot {k} is not visible"
        errors.append(float(np.hypot(cols.mean() - uv[k, 0], rows.mean() - uv[k, 1])))
    return errors


# -- G1 tabletop ----------------------------------------------------------------------
_G1_ENVS: dict = {}


def _g1(task: str):
    """One env per task for the whole module (building the G1 scene takes ~1 s)."""
    if task not in _G1_ENVS:
        _G1_ENVS[task] = g1_tabletop(task=task, image_size=64)
    return _G1_ENVS[task]


@pytest.fixture(scope="module", autouse=True)
def _close_g1_envs():
    yield
    while _G1_ENVS:
        _G1_ENVS.popitem()[1].close()


@pytest.mark.parametrize("task", G1_TASKS)
def test_g1_instruction_names_target_and_lookalikes(task):
    """Over 12 seeds: the parser's queries are the target's and the receptacle's slot
    names; every name is unique; the look-alike rule of the task holds."""
    env = _g1(task)
    targets = set()
    for seed in range(12):
        env.set_seed(seed)
        td = env.reset()
        names = list(td[schema.OBJECT_NAMES_KEY])
        instruction = td[schema.INSTRUCTION_KEY]
        assert parse_instruction(instruction)[:2] == names[:2], (instruction, names)
        assert len(set(names)) == len(names)
        pickables = _pickable_names(env)
        colour, shape = _looks(pickables[0])
        others = [_looks(n) for n in pickables[1:]]
        # the shape alone and the colour alone are ambiguous
        assert any(s == shape and c != colour for c, s in others), names
        assert any(c == colour and s != shape for c, s in others), names
        if task == "pick-named":
            assert names[1].endswith(" bin") and len(names) == 4
            assert instruction == f"put the {names[0]} in the {names[1]}"
        else:
            base_colour, base_shape = _looks(names[1])
            assert base_shape == shape and base_colour != colour
            # the base has a colour look-alike too
            assert (base_colour, "can" if shape == "cube" else "cube") in others
            assert len(names) == 4 and "bin" not in " ".join(names)
            assert instruction == f"put the {names[0]} on the {names[1]}"
        targets.add(names[0])
    assert len(targets) >= 4, targets  # the target's colour and shape vary


@pytest.mark.parametrize("task", G1_TASKS)
def test_g1_positions_random_and_reproducible(task):
    env = _g1(task)

    def scene(seed):
        env.set_seed(seed)
        td = env.reset()
        return td[schema.OBJECT_POS_KEY].clone(), list(td[schema.OBJECT_NAMES_KEY])

    pos_a, names_a = scene(3)
    pos_b, names_b = scene(3)
    torch.testing.assert_close(pos_a, pos_b)
    assert names_a == names_b
    positions = torch.stack([scene(seed)[0][0] for seed in range(4, 10)])
    # the target moves by centimetres across seeds, and lies on the table's workspace
    assert positions[:, :2].std(0).min() > 0.01, positions
    (x_min, x_max), (y_min, y_max) = env.workspace
    assert ((positions[:, 0] >= x_min) & (positions[:, 0] <= x_max)).all()
    assert ((positions[:, 1] >= y_min) & (positions[:, 1] <= y_max)).all()
    # pickable objects keep the gripper's clearance (12 cm) from the target
    pos = pos_a.numpy()
    pickable = [k for k, slot in enumerate(env._slots) if slot != "bin"]
    for k in pickable[1:]:
        assert np.linalg.norm(pos[k, :2] - pos[0, :2]) > 0.12


@pytest.mark.parametrize("task", G1_TASKS)
def test_g1_projection_lands_on_segmentation(task):
    """Every object's projected centre is within 2 px (median; 4 px max) of its mask centroid."""
    env = _g1(task)
    errors = []
    for seed in range(6):
        env.set_seed(seed)
        errors += _projection_errors(env.reset())
    assert np.median(errors) < 2.0 and max(errors) < 4.0, errors


@pytest.mark.parametrize("task", G1_TASKS)
def test_g1_check_env_specs(task):
    check_env_specs(_g1(task), seed=0)


@pytest.mark.parametrize("task", G1_TASKS)
def test_g1_expert_succeeds(task):
    env = g1_tabletop(task=task, render=False)
    try:
        expert = make_expert(env)
        assert isinstance(expert, G1TabletopExpert)
        for seed in (100, 101):
            env.set_seed(seed)
            rollout = env.rollout(env.max_episode_steps, policy=expert, break_when_any_done=True)
            assert rollout["next", schema.SUCCESS_KEY][-1].item(), f"seed {seed} failed"
            # the named object moved, the look-alikes stayed where they were
            start, end = rollout[0][schema.OBJECT_POS_KEY], env._sim_object_pos()
            assert np.linalg.norm(end[0, :2] - start[0, :2].numpy()) > 0.05
            for k, slot in enumerate(env._slots[1:], start=1):
                if slot != "bin":
                    assert np.linalg.norm(end[k] - start[k].numpy()) < 0.02, env.object_names[k]
    finally:
        env.close()


def test_g1_stack_success_needs_the_named_base():
    """Teleporting the target onto the base succeeds; onto a look-alike it does not."""
    env = _g1("stack-named")
    env.set_seed(0)
    env.reset()
    data, model = env.mj_data, env.mj_model
    target = env._slots[0]
    adr = env._free_qpos[target]
    import mujoco

    for slot, expected in ((1, True), (2, False)):
        below = data.xpos[env._objects[env._slots[slot]]]
        top = below[2] + env.object_half_height(slot)
        data.qpos[adr : adr + 3] = [below[0], below[1], top + env.object_half_height(0) + 0.001]
        mujoco.mj_forward(model, data)
        assert env._sim_success() is expected, slot


def test_g1_too_many_objects_raise():
    with pytest.raises(ValueError, match=r"num_objects=9 is out of range for task='pick-named'"):
        g1_tabletop(task="pick-named", num_objects=9, render=False)
    with pytest.raises(ValueError, match=r"num_objects=3 is out of range for task='pick-place'"):
        g1_tabletop(task="pick-place", num_objects=3, render=False)
    with pytest.raises(
        ValueError,
        match=r"num_objects=6 does not fit workspace=.*pass a smaller num_objects or a larger "
        r"workspace",
    ):
        g1_tabletop(
            task="pick-named", num_objects=6, workspace=((0.23, 0.30), (-0.12, 0.12)), render=False
        )


def test_g1_more_objects_fit_the_default_workspace():
    env = g1_tabletop(task="pick-named", num_objects=5, render=False)
    try:
        td = env.reset()
        assert td[schema.OBJECT_POS_KEY].shape == (6, 3)
        assert len(set(td[schema.OBJECT_NAMES_KEY])) == 6
    finally:
        env.close()


def test_registry_lists_grounding_tasks():
    from talker_rl.envs import available_envs

    names = available_envs()
    for name in ("g1-tabletop:pick-named", "g1-tabletop:stack-named", "robosuite:PickPlaceNamed"):
        assert name in names


# -- robosuite PickPlaceNamed (Panda) ----------------------------------------------------
@pytest.fixture(scope="module")
def named():
    pytest.importorskip("robosuite")
    env = make_env("robosuite:PickPlaceNamed", image_size=64)
    yield env
    env.close()


_PHRASES = {
    "milk carton": "top left bin",
    "bread": "bottom left bin",
    "cereal box": "top right bin",
    "can": "bottom right bin",
}


def test_pick_place_named_instruction_and_slots(named):
    """Over 8 seeds: the target varies, is first, its compartment second, the three
    other objects follow; the parser's queries are the first two slot names."""
    targets = []
    for seed in range(8):
        named.set_seed(seed)
        td = named.reset()
        names = list(td[schema.OBJECT_NAMES_KEY])
        target = names[0]
        assert names[1] == _PHRASES[target]
        assert sorted(names[2:]) == sorted(set(_PHRASES) - {target})
        assert td[schema.INSTRUCTION_KEY] == f"place the {target} in the {names[1]}"
        assert parse_instruction(td[schema.INSTRUCTION_KEY]) == names[:2]
        assert td[schema.OBJECT_IDS_KEY][1].item() == named.mj_model.body("bin2").id
        targets.append(target)
    assert len(set(targets)) >= 3, targets


def test_pick_place_named_seeding(named):
    def scene(seed):
        named.set_seed(seed)
        td = named.reset()
        return td[schema.OBJECT_POS_KEY].clone(), list(td[schema.OBJECT_NAMES_KEY])

    a, b = scene(2), scene(2)
    torch.testing.assert_close(a[0], b[0])
    assert a[1] == b[1]
    c = scene(5)
    # objects are placed anew: compare by name (slot order follows the target)
    moved = [
        np.linalg.norm(a[0][a[1].index(n)].numpy() - c[0][c[1].index(n)].numpy())
        for n in _PHRASES
    ]
    assert min(moved) > 0.005, moved


def test_pick_place_named_projection(named):
    """Every object is seen, and its projected centre lies within 2 px of its mask
    centroid (the compartment slot, a point on the goal bin, is left out). The
    objects lie in a heap: at 64 px the flat bread or an occluded one may show
    only 2 pixels (measured over seeds 0-7: 2-54 pixels, errors 0.0-1.3 px)."""
    errors = []
    for seed in range(4):
        named.set_seed(seed)
        td = named.reset()
        errs = _projection_errors(td, min_pixels=1)
        errors += errs[:1] + errs[2:]
    assert np.median(errors) <= 1.0 and max(errors) <= 2.0, errors


def test_pick_place_named_success_is_the_named_object(named):
    """The target alone in its compartment is success; a distractor there is not."""
    import mujoco

    named.set_seed(1)
    named.reset()
    suite, data = named.robosuite_env, named.mj_data
    compartment = named._sim_object_pos()[1]
    assert not named._sim_success()
    by_name = {obj.name: obj for obj in suite.objects}
    distractor = next(obj for obj in suite.objects if obj is not named.target_object)
    for obj, expected in ((distractor, False), (named.target_object, True)):
        adr = suite.sim.model.get_joint_qpos_addr(obj.joints[0])[0]
        data.qpos[adr : adr + 3] = compartment + [0.0, 0.0, 0.05]
        mujoco.mj_forward(named.mj_model, data)
        assert named._sim_success() is expected, obj.name
    assert by_name  # robosuite's four objects are there


def test_pick_place_named_check_env_specs(named):
    check_env_specs(named, seed=0)


@pytest.mark.slow  # ~10 s alone (robosuite build + 112 steps), the only proof in this file
def test_pick_place_named_expert_succeeds():
    pytest.importorskip("robosuite")
    env = make_env("robosuite:PickPlaceNamed", render=False)
    try:
        expert = make_expert(env)
        assert isinstance(expert, RobosuiteExpert)
        env.set_seed(3)  # a short episode (112 steps)
        rollout = env.rollout(env.max_episode_steps, policy=expert, break_when_any_done=True)
        assert rollout["next", schema.SUCCESS_KEY][-1].item()
        assert rollout[0][schema.OBJECT_NAMES_KEY][0] == "milk carton"
    finally:
        env.close()
