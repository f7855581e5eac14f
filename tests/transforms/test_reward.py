"""SparseTaskReward: episode-end success + format reward, carried format flag, stateless forward."""
import pytest
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.envs.experts import make_expert
from talker_rl.testing import PointTabletopEnv
from talker_rl.transforms import SparseTaskReward


class _FailCallAt(Transform):
    """Writes the step's tool-call parse flag: False at the given steps (counted from the reset)."""

    def __init__(self, fail_steps):
        super().__init__()
        self.fail_steps = set(fail_steps)
        self.count = 0

    def _reset(self, tensordict, tensordict_reset):
        self.count = 0
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.count += 1
        ok = self.count not in self.fail_steps
        next_tensordict.set(schema.TOOL_CALL_PARSED_KEY, torch.full((*next_tensordict.batch_size, 1), ok))
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        from torchrl.data import Categorical

        observation_spec[schema.TOOL_CALL_PARSED_KEY] = Categorical(2, shape=(1,), dtype=torch.bool)
        return observation_spec


def _point(max_steps=6):
    return PointTabletopEnv(image_size=16, max_episode_steps=max_steps)


def test_success_pays_once_at_the_end():
    env = TransformedEnv(_point(max_steps=80), SparseTaskReward(success_weight=2.0, format_weight=0.25))
    env.set_seed(3)
    rollout = env.rollout(80, make_expert(env.base_env), break_when_any_done=True)
    reward = rollout["next", "reward"].squeeze(-1)
    assert bool(rollout["next", "success"][-1]) and len(reward) < 80
    assert reward[:-1].abs().sum().item() == 0.0
    assert reward[-1].item() == 2.25
    check_env_specs(env)


def test_a_failed_call_removes_the_format_term_for_the_rest_of_the_episode():
    env = TransformedEnv(_point(), Compose(_FailCallAt({2}), SparseTaskReward(format_weight=0.5)))
    env.set_seed(0)
    rollout = env.rollout(6, lambda td: td.set("action", torch.zeros(4)), break_when_any_done=True)
    ok = rollout["next", *schema.FORMAT_OK_KEY].squeeze(-1).tolist()
    assert ok == [True, False, False, False, False, False]
    assert rollout["next", "reward"].squeeze(-1).tolist() == [0.0] * 6  # no success, format broken
    # a clean episode after the reset pays the format term again
    env.transform[0].fail_steps = set()
    rollout = env.rollout(6, lambda td: td.set("action", torch.zeros(4)), break_when_any_done=True)
    assert rollout["next", "reward"].squeeze(-1).tolist() == [0.0] * 5 + [0.5]


def test_forward_on_shuffled_rows_equals_the_env_values():
    env = TransformedEnv(_point(), Compose(_FailCallAt({4}), SparseTaskReward(format_weight=0.5)))
    env.set_seed(1)
    rollouts = [env.rollout(6, lambda td: td.set("action", torch.zeros(4))) for _ in range(2)]
    data = torch.cat(rollouts)
    expected = data["next", "reward"].clone()
    shuffled = data[torch.randperm(len(data), generator=torch.Generator().manual_seed(0))].clone()
    shuffled["next"].del_("reward")
    out = SparseTaskReward(format_weight=0.5)(shuffled)
    perm_expected = expected[torch.randperm(len(data), generator=torch.Generator().manual_seed(0))]
    assert torch.equal(out["next", "reward"], perm_expected)


def test_the_same_input_stepped_twice_gives_the_same_output():
    env = TransformedEnv(_point(), Compose(_FailCallAt({1}), SparseTaskReward()))
    env.set_seed(0)
    td = env.reset()
    td.set("action", torch.zeros(4))
    first = env.step(td.clone())["next", *schema.FORMAT_OK_KEY].clone()
    env.transform[0].count = 5  # the parse flag now says "parsed": the carried state comes from the input
    second = env.step(td.clone())["next", *schema.FORMAT_OK_KEY]
    assert first.tolist() == [False] and second.tolist() == [True]


def test_partial_reset_keeps_the_running_rows_flag():
    env = TransformedEnv(SerialEnv(2, _point), SparseTaskReward())
    td = env.reset()
    td.set("action", torch.zeros(2, 4))
    td = env.step(td)["next"].clone()
    td.set(schema.FORMAT_OK_KEY, torch.tensor([[False], [False]]))
    td.set("_reset", torch.tensor([[True], [False]]))
    out = env.reset(td)
    assert out[schema.FORMAT_OK_KEY].squeeze(-1).tolist() == [True, False]


def test_bad_input():
    with pytest.raises(ValueError, match="success_weight and format_weight must be >= 0"):
        SparseTaskReward(success_weight=-1.0)
    with pytest.raises(ValueError, match="both 0"):
        SparseTaskReward(success_weight=0.0, format_weight=0.0)
    env = TransformedEnv(_point(), SparseTaskReward(success_key="won"))
    td = env.reset().set("action", torch.zeros(4))
    with pytest.raises(KeyError, match="SparseTaskReward: required key 'won'.*success_key="):
        env.step(td)
    with pytest.raises(KeyError, match="forward reads the step's outcome under 'next'"):
        SparseTaskReward()(td.exclude("next"))
