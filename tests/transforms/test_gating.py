"""KeyframeGate and the carry-forward of tool transforms: exact call counts, partial resets."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv

from _battery import TransformBattery, point_env, raw_rollout
from talker_rl import schema
from talker_rl.tools import SimDepth
from talker_rl.transforms import DEPTH_MAP_KEY, STEPS_SINCE_KEYFRAME_KEY, DepthEstimation, KeyframeGate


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
    gate = KeyframeGate(period=2, on_gripper_change=False)
    out = gate(data)
    assert out["evidence", "keyframe"].squeeze(-1).tolist() == [True, False, True, True, False, True]
    counter = CountingDepth()
    out = DepthEstimation(counter)(out)
    assert counter.calls == 4
    assert out["evidence", "tool_calls"][:, 0].tolist() == [1, 1, 2, 1, 1, 2]
    assert torch.equal(out[DEPTH_MAP_KEY][1], out[DEPTH_MAP_KEY][0])


def test_forward_non_keyframe_without_history_is_empty():
    td = raw_rollout()[0].clone()
    td["evidence", "keyframe"] = torch.tensor([False])
    out = DepthEstimation(CountingDepth())(td)
    assert torch.isnan(out[DEPTH_MAP_KEY]).all()
