"""KeyframeGate and the carry-forward of tool transforms: exact call counts, partial resets."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv

from _battery import TransformBattery, point_env, raw_rollout
from talker_rl import schema
from talker_rl.tools import SimDepth
from talker_rl.transforms import DepthEstimation, KeyframeGate
from talker_rl.schema import DEPTH_MAP_KEY, STEPS_SINCE_KEYFRAME_KEY


def make_gate():
    return KeyframeGate(period=3)


class TestKeyframeGateBattery(TransformBattery):
    make_transform = staticmethod(make_gate)
    out_keys = [schema.KEYFRAME_KEY, STEPS_SINCE_KEYFRAME_KEY]


class CountingDepth:
    """A depth backend that counts its calls (and returns SimDepth's map)."""

    def __init__(self):
        self.calls = 0
        self.inner = SimDepth()

    def __call__(self, image, context=None):
        self.calls += 1
        return self.inner(image, context)


HOLD = torch.tensor([0.1, 0.0, 0.0, -1.0])  # gripper stays open


def constant_policy(action):
    return lambda td: td.set("action", action.expand(*td.batch_size, 4).clone())


def test_schedule_initial_and_period():
    env = TransformedEnv(point_env(), KeyframeGate(period=3))
    env.set_seed(0)
    r = env.rollout(7, constant_policy(HOLD), break_when_any_done=False)
    assert r["evidence", "keyframe"].squeeze(-1).tolist() == [True, False, False, True, False, False, True]
    assert r["evidence", "steps_since_keyframe"].squeeze(-1).tolist() == [0, 1, 2, 0, 1, 2, 0]


def test_gripper_change_is_a_keyframe():
    env = TransformedEnv(point_env(), KeyframeGate(period=None))
    env.set_seed(0)
    td = env.reset()
    flags = []
    for t in range(6):
        close = 1.0 if t in (2, 3) else -1.0  # closes at step 2, opens at step 4
        td = env.step(td.set("action", torch.tensor([0.0, 0.0, 0.0, close])))
        flags.append(bool(td["next", "evidence", "keyframe"]))
        td = td["next"]
    assert flags == [False, False, True, False, True, False]


def test_initial_false_and_period_none():
    env = TransformedEnv(point_env(), KeyframeGate(period=None, initial=False, on_gripper_change=False))
    r = env.rollout(4, constant_policy(HOLD), break_when_any_done=False)
    assert not r["evidence", "keyframe"].any()


def test_invalid_period():
    with pytest.raises(ValueError, match="period must be >= 1"):
        KeyframeGate(period=0)


def test_backend_called_exactly_once_per_keyframe_single_env():
    counter = CountingDepth()
    env = TransformedEnv(point_env(), Compose(KeyframeGate(period=4), DepthEstimation(counter)))
    env.set_seed(1)
    r = env.rollout(10, break_when_any_done=False)
    keyframes = int(r["evidence", "keyframe"].sum()) + int(r["next", "evidence", "keyframe"][-1].sum())
    assert counter.calls == keyframes
    assert int(r["next", "evidence", "tool_calls"][-1, 0]) == keyframes
    # carried forward: a non-keyframe map equals the previous step's map
    maps, kf = r["next", "evidence", "depth_map"], r["next", "evidence", "keyframe"].squeeze(-1)
    for t in range(1, 10):
        if not kf[t]:
            assert torch.equal(maps[t], maps[t - 1])
    # and a keyframe map is the fresh one
    last_kf = int(kf.nonzero().max())
    fresh = SimDepth()(None, {"depth": r["next", "observation", "depth"][last_kf, 0].numpy(),
                              "segmentation": r["next", "observation", "segmentation"][last_kf, 0].numpy()})
    np.testing.assert_allclose(maps[last_kf, 0].numpy(), fresh)


def test_backend_called_exactly_once_per_keyframe_batched_env():
    counter = CountingDepth()
    env = TransformedEnv(SerialEnv(2, point_env), Compose(KeyframeGate(period=3), DepthEstimation(counter)))
    env.set_seed(2)
    r = env.rollout(8, break_when_any_done=False)
    keyframes = int(r["evidence", "keyframe"].sum()) + int(r["next", "evidence", "keyframe"][:, -1].sum())
    assert counter.calls == keyframes
    assert r["next", "evidence", "tool_calls"][:, -1, 0].tolist() == (
        r["evidence", "keyframe"].sum((1, 2)) + r["next", "evidence", "keyframe"][:, -1].sum((1,)).squeeze(-1)
    ).tolist()
    env.close()


def test_serial_workers_each_count_their_own_keyframes():
    counters = []

    def make():
        counter = CountingDepth()
        counters.append(counter)
        return TransformedEnv(point_env(), Compose(KeyframeGate(period=2), DepthEstimation(counter)))

    env = SerialEnv(2, make)
    env.set_seed(0)
    r = env.rollout(5, break_when_any_done=False)
    for b, counter in enumerate(counters[-2:]):
        expected = int(r["evidence", "keyframe"][b].sum()) + int(r["next", "evidence", "keyframe"][b, -1].sum())
        assert counter.calls == expected
        assert int(r["next", "evidence", "tool_calls"][b, -1, 0]) == expected
    env.close()


def test_partial_reset_clears_only_the_reset_row():
    counter = CountingDepth()
    env = TransformedEnv(SerialEnv(2, point_env), Compose(KeyframeGate(period=100), DepthEstimation(counter)))
    env.set_seed(0)
    td = env.reset()
    for _ in range(3):
        td = env.step(td.set("action", HOLD.expand(2, 4).clone()))["next"]
    calls_before = counter.calls
    assert td["evidence", "tool_calls"][:, 0].tolist() == [1, 1]
    td["_reset"] = torch.tensor([[True], [False]])
    td = env.reset(td)
    assert counter.calls == calls_before + 1  # only the reset row ran its tool
    assert td["evidence", "tool_calls"][:, 0].tolist() == [1, 1]  # row 0: fresh episode, 1 call
    assert td["evidence", "keyframe"].squeeze(-1).tolist() == [True, False]
    td = env.step(td.set("action", HOLD.expand(2, 4).clone()))["next"]
    assert td["evidence", "tool_calls"][:, 0].tolist() == [1, 1]
    assert td["evidence", "steps_since_keyframe"].squeeze(-1).tolist() == [1, 4]
    env.close()


def test_forward_on_trajectory_reads_time_and_episodes():
    data = raw_rollout().clone()
    data["next", "done"][2] = True  # an episode ends after row 2
    gate = KeyframeGate(period=2, on_gripper_change=False, time_dim=0)
    out = gate(data)
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [True, False, True, True, False, True]
    counter = CountingDepth()
    out = DepthEstimation(counter, time_dim=0)(out)
    assert counter.calls == 4
    assert out["evidence", "tool_calls"][:, 0].tolist() == [1, 1, 2, 1, 1, 2]
    assert torch.equal(out[DEPTH_MAP_KEY][1], out[DEPTH_MAP_KEY][0])


def test_forward_rows_alone_by_default():
    data = raw_rollout().clone()
    out = KeyframeGate(period=2)(data)
    assert out["evidence", "keyframe"].all()  # every row is the first of its own history
    assert out["evidence", "steps_since_keyframe"].eq(0).all()
    counter = CountingDepth()
    out = DepthEstimation(counter)(out)
    assert counter.calls == 6
    assert out["evidence", "tool_calls"][:, 0].tolist() == [1] * 6


def test_forward_non_keyframe_without_history_is_empty():
    td = raw_rollout()[0].clone()
    td["evidence", "keyframe"] = torch.tensor([False])
    out = DepthEstimation(CountingDepth())(td)
    assert torch.isnan(out[DEPTH_MAP_KEY]).all()


# -- decisions, schedules, state in the TensorDict, bad input ----------------------
def scripted_gripper(close_from: int):
    """A policy that keeps still and closes the gripper from step ``close_from`` on."""
    calls = []

    def policy(td):
        t = len(calls)
        calls.append(t)
        close = 1.0 if t >= close_from else -1.0
        return td.set("action", torch.tensor([0.0, 0.0, 0.0, close]).expand(*td.batch_size, 4).clone())

    return policy


def keyframe_steps(rollout):
    return [t for t, k in enumerate(rollout["evidence", "keyframe"].squeeze(-1).tolist()) if k]


def test_gripper_change_inside_a_chunk_makes_the_next_decision_a_keyframe():
    env = TransformedEnv(point_env(), KeyframeGate(period=None, decision_every=4))
    env.set_seed(0)
    r = env.rollout(10, scripted_gripper(close_from=1), break_when_any_done=False)  # closed at step 2
    assert r["evidence", "decision"].squeeze(-1).tolist() == [t % 4 == 0 for t in range(10)]
    assert keyframe_steps(r) == [0, 4]
    assert r["evidence", "keyframe_pending"].squeeze(-1).tolist() == [False, False, True, True] + [False] * 6
    assert r["evidence", "chunk_step"].squeeze(-1).tolist() == [t % 4 for t in range(10)]
    assert r["evidence", "steps_since_keyframe"].squeeze(-1).tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize(
    "schedule, expected",
    [
        ("initial", [0]),
        ("gripper_change", [0, 8]),
        ("periodic", [0, 8, 16]),
        ("every_decision", [0, 4, 8, 12, 16, 20]),
    ],
)
def test_the_papers_gating_sweep(schedule, expected):
    # chunks of 4; the gripper closes at step 6 (inside the second chunk); period 2 decisions
    env = TransformedEnv(point_env(), KeyframeGate(schedule=schedule, period=2, decision_every=4))
    env.set_seed(0)
    r = env.rollout(24, scripted_gripper(close_from=5), break_when_any_done=False)
    assert keyframe_steps(r) == expected


def test_every_keyframe_falls_on_a_decision():
    env = TransformedEnv(SerialEnv(2, point_env), KeyframeGate(period=2, decision_every=3))
    env.set_seed(4)
    r = env.rollout(20, break_when_any_done=False)  # random actions: gripper changes anywhere
    keyframe, decision = r["evidence", "keyframe"], r["evidence", "decision"]
    assert keyframe.any() and not (keyframe & ~decision).any()
    # and every gripper change is served by the next decision
    gripper = r["robot", "gripper_open"][..., 0]
    for b in range(2):
        for t in range(1, 17):
            if gripper[b, t] != gripper[b, t - 1]:
                nxt = t + (-t % 3)
                assert keyframe[b, nxt, 0], (b, t)
    env.close()


def test_invalid_schedule_and_decision_every():
    with pytest.raises(ValueError, match="schedule must be one of"):
        KeyframeGate(schedule="sometimes")
    with pytest.raises(ValueError, match="decision_every must be >= 1"):
        KeyframeGate(decision_every=0)


def test_same_reset_tensordict_stepped_many_times():
    # the reproduction: the counter lived on the instance, so the 10th call was a keyframe
    env = TransformedEnv(point_env(), KeyframeGate(period=10))
    env.set_seed(0)
    td = env.reset()
    outs = [env.step(td.clone().set("action", HOLD))["next"] for _ in range(12)]
    assert [bool(o["evidence", "keyframe"]) for o in outs] == [False] * 12
    assert [int(o["evidence", "steps_since_keyframe"]) for o in outs] == [1] * 12


def test_branching_from_a_saved_tensordict():
    env = TransformedEnv(point_env(), Compose(KeyframeGate(period=3), DepthEstimation(CountingDepth())))
    env.set_seed(0)
    td = env.reset()
    td = env.step(td.set("action", HOLD))["next"]
    saved = td.clone()
    a = env.step(td.set("action", HOLD))["next"]
    a = env.step(a.set("action", HOLD))["next"]
    b = env.step(saved.clone().set("action", HOLD))["next"]
    b = env.step(b.set("action", HOLD))["next"]
    for key in (schema.KEYFRAME_KEY, STEPS_SINCE_KEYFRAME_KEY, schema.TOOL_CALLS_KEY):
        assert torch.equal(a[key], b[key]), key
    assert bool(a["evidence", "keyframe"]) and a["evidence", "tool_calls"][0].item() == 2


def test_step_without_state_starts_an_episode():
    data = raw_rollout().clone()
    gate = KeyframeGate(period=5)
    # the first row of stored data: no state keys in the input
    out = gate._step(data[0:2].exclude("evidence"), data[1:3].clone())
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [True, True]
    assert out["evidence", "steps_since_keyframe"].squeeze(-1).tolist() == [0, 0]
    assert not KeyframeGate(period=5, initial=False)._step(data[0:2], data[1:3].clone())["evidence", "keyframe"].any()


def test_mismatched_batch_shapes_raise():
    data = raw_rollout().clone()
    with pytest.raises(ValueError, match=r"KeyframeGate: the input tensordict has batch size \(2,\).*\(3,\)"):
        KeyframeGate()._step(data[0:2], data[0:3].clone())
    with pytest.raises(ValueError, match="DepthEstimation: the input tensordict has batch size"):
        DepthEstimation(SimDepth())._step(data[0:2], data[0:3].clone())
    with pytest.raises(ValueError, match="KeyframeGate: the input tensordict has batch size"):
        KeyframeGate()._reset(TensorDict({"_reset": torch.ones(5, 1, dtype=torch.bool)}, [5]), data[0:3].clone())
    from talker_rl.transforms._base import _reset_rows

    with pytest.raises(ValueError, match="'_reset' mask has shape"):
        _reset_rows(TensorDict({"_reset": torch.ones(5, 1, dtype=torch.bool)}, []), torch.Size([3]))


def test_reset_without_env_resets_every_row():
    data = raw_rollout().clone()[0:3]
    out = KeyframeGate()._reset(None, data.clone())
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [True] * 3
    counter = CountingDepth()
    out = DepthEstimation(counter)._reset(None, out)
    assert counter.calls == 3 and out["evidence", "tool_calls"][:, 0].tolist() == [1, 1, 1]


def test_partial_reset_keeps_the_other_rows_state_when_given():
    data = raw_rollout().clone()[0:2]
    gate = KeyframeGate(period=10)
    state = gate.forward(data.clone())
    state["evidence", "steps_since_keyframe"] = torch.tensor([[4], [7]])
    state["evidence", "keyframe"] = torch.tensor([[False], [False]])
    state["_reset"] = torch.tensor([[False], [True]])
    out = gate._reset(state, data.clone())
    assert out["evidence", "steps_since_keyframe"].squeeze(-1).tolist() == [4, 0]
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [False, True]


def test_forward_time_mode_follows_trajectory_ids():
    data = raw_rollout().clone()  # 6 rows, read as two trajectories of 3 by their ids
    data[schema.TRAJ_IDS_KEY] = torch.tensor([0, 0, 0, 1, 1, 1])
    gate = KeyframeGate(period=10, on_gripper_change=False, traj_key=schema.TRAJ_IDS_KEY)
    out = gate(data)
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [True, False, False, True, False, False]
    counter = CountingDepth()
    out = DepthEstimation(counter, traj_key=schema.TRAJ_IDS_KEY)(out)
    assert counter.calls == 2
    assert out["evidence", "tool_calls"][:, 0].tolist() == [1, 1, 1, 1, 1, 1]
    # never across trajectories: row 3 holds its own map, rows 4-5 carry it
    assert torch.equal(out[DEPTH_MAP_KEY][4], out[DEPTH_MAP_KEY][3])
    assert not torch.equal(out[DEPTH_MAP_KEY][3], out[DEPTH_MAP_KEY][2])


def test_forward_time_mode_errors():
    data = raw_rollout().clone()
    with pytest.raises(ValueError, match="time_dim=2 is not a batch dim"):
        KeyframeGate(time_dim=2)(data)
    with pytest.raises(KeyError, match="traj_key .*'collector', 'traj_ids'.* is not in the tensordict"):
        KeyframeGate(traj_key=schema.TRAJ_IDS_KEY)(data)
    data[schema.TRAJ_IDS_KEY] = torch.zeros(6, 2, dtype=torch.long)
    with pytest.raises(ValueError, match="one id per row"):
        KeyframeGate(traj_key=schema.TRAJ_IDS_KEY)(data)
    with pytest.raises(ValueError, match="no batch dims"):
        KeyframeGate(time_dim=0)(data[0])
    with pytest.raises(TypeError, match="time_dim must be an int"):
        KeyframeGate(time_dim="t")


def test_time_mode_equals_the_env_path():
    """Stored raw data annotated along time gives what the env wrote online (one update rule)."""
    env = TransformedEnv(point_env(), Compose(KeyframeGate(period=3, decision_every=2), DepthEstimation(SimDepth())))
    env.set_seed(2)
    online = env.rollout(9, scripted_gripper(close_from=3), break_when_any_done=False)
    raw = online.exclude("evidence", ("next", "evidence"))
    offline = Compose(
        KeyframeGate(period=3, decision_every=2, time_dim=0), DepthEstimation(SimDepth(), time_dim=0)
    )(raw.clone())
    for key in (schema.KEYFRAME_KEY, schema.DECISION_KEY, STEPS_SINCE_KEYFRAME_KEY, schema.CHUNK_STEP_KEY,
                schema.KEYFRAME_PENDING_KEY, DEPTH_MAP_KEY, schema.TOOL_CALLS_KEY):
        assert torch.equal(offline[key].nan_to_num(-1), online[key].nan_to_num(-1)), key


def test_restart_starts_a_new_decision_timeline():
    """restart() before step 6 (inside the second chunk of 4): the output of step 6 is a decision and a
    keyframe, the next decisions fall at 10 and 14 (every 4 from there), period 2 counts from the restart."""
    gate = KeyframeGate(period=2, on_gripper_change=False, decision_every=4)
    env = TransformedEnv(point_env(), gate)
    env.set_seed(0)
    td = env.reset()
    decision, keyframe = [bool(td["evidence", "decision"])], [bool(td["evidence", "keyframe"])]
    for t in range(1, 19):
        if t == 6:
            before = td.clone()
            restarted = gate.restart(td)
            assert ("evidence", "chunk_step") not in restarted.keys(True) and ("evidence", "keyframe") in restarted.keys(True)
            assert (td == before).all()  # the input is not modified
            td = restarted
        td = env.step_mdp(env.step(td.set("action", HOLD)))
        decision.append(bool(td["evidence", "decision"]))
        keyframe.append(bool(td["evidence", "keyframe"]))
    assert [t for t, d in enumerate(decision) if d] == [0, 4, 6, 10, 14, 18]
    assert [t for t, k in enumerate(keyframe) if k] == [0, 6, 14]
    assert int(td["evidence", "chunk_step"]) == 0 and int(td["evidence", "steps_since_keyframe"]) == 4
    # with initial=False the restart is a decision, not a keyframe (as an episode's first frame)
    quiet = KeyframeGate(period=None, on_gripper_change=False, initial=False, decision_every=4)
    env = TransformedEnv(point_env(), quiet)
    td = env.step_mdp(env.step(env.reset().set("action", HOLD)))
    out = env.step(quiet.restart(td).set("action", HOLD))["next"]
    assert bool(out["evidence", "decision"]) and not bool(out["evidence", "keyframe"])
