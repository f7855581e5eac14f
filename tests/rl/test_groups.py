"""Group rollouts, tempered sampling and the GRPO update on the point env and on a toy policy."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import UniformActionTokenizer
from torchrl.envs.transforms import Transform
from torchrl.modules.vla import VLAWrapperBase

from talker_rl import schema
from talker_rl.objectives import GroupRelativeAdvantage, GRPOLoss
from talker_rl.rl import TemperatureSampling, collect_groups, grpo_update, make_group_env
from talker_rl.testing import PointTabletopEnv

NUM_BINS = 4  # bin centres -0.75, -0.25, 0.25, 0.75: bins 2 and 3 are the upper half


class Table(VLAWrapperBase):
    """A token policy whose logits are a learnable table ``[H, A, bins]``, whatever the observation."""

    def __init__(self, chunk_size: int = 1):
        super().__init__(None, action_dim=4, chunk_size=chunk_size, action_head="tokens", vocab_size=NUM_BINS,
                         action_tokenizer=UniformActionTokenizer(NUM_BINS, low=-1.0, high=1.0, action_dim=4),
                         output_mode="both", log_probs_mode="token")
        self.table = torch.nn.Parameter(torch.zeros(chunk_size, 4, NUM_BINS))

    def _predict_logits(self, td):
        return self.table.expand(*td.batch_size, *self.table.shape)

    def upper_half_probability(self) -> float:
        return float(self.table[0, 0].detach().softmax(-1)[NUM_BINS // 2 :].sum())


class FirstActionSuccess(Transform):
    """Success when the executed action's first dimension is positive (the toy's reward)."""

    def __init__(self):
        super().__init__(in_keys=[], out_keys=[])

    def _step(self, tensordict, next_tensordict):
        next_tensordict.set(schema.SUCCESS_KEY, tensordict.get(schema.ACTION_KEY)[..., :1] > 0)
        return next_tensordict


def _point():
    return PointTabletopEnv(image_size=8)


def test_a_group_starts_from_one_state_and_groups_differ():
    env = make_group_env(_point, num_envs=4, max_steps=5)  # two groups per wave
    try:
        decisions, episodes = collect_groups(Table(chunk_size=2), env, seeds=[3, 4, 5], group_size=2, max_steps=5,
                                             group_offset=10)
    finally:
        env.close()
    assert episodes["group_id"].tolist() == [10, 10, 11, 11, 12, 12]
    assert episodes["traj_id"].tolist() == [20, 21, 22, 23, 24, 25]
    assert episodes["seed"].tolist() == [3, 3, 4, 4, 5, 5]
    # 5 steps in chunks of 2: 3 decisions, the last executes one action (its second step is padding)
    assert episodes["decisions"].tolist() == [3] * 6 and episodes["steps"].tolist() == [5] * 6
    assert decisions.batch_size == torch.Size([18])
    assert decisions["action_is_pad"].reshape(6, 3, 2).tolist() == [[[False, False], [False, False], [False, True]]] * 6
    first = decisions[decisions["step_count"].squeeze(-1) == 0] if "step_count" in decisions.keys() else None
    assert first is None  # only what the loss needs is kept
    state = decisions["observation", "state"].reshape(6, 3, 4)[:, 0]  # the initial state of each episode
    assert torch.equal(state[0], state[1]) and torch.equal(state[2], state[3]) and torch.equal(state[4], state[5])
    assert not torch.equal(state[0], state[2]) and not torch.equal(state[2], state[4])
    # the sparse reward sits on the last decision: 0.1 (every absent tool call parsed), no success in 5 steps
    reward = decisions["next", "reward"].reshape(6, 3)
    assert reward[:, :2].abs().sum() == 0 and torch.allclose(episodes["reward"], reward[:, 2])
    assert decisions["vla_action", "log_probs"].shape == (18, 2, 4)
    assert torch.allclose(decisions["vla_action", "log_probs"], torch.full((18, 2, 4), -torch.log(torch.tensor(4.0))))


def test_temperature_scales_the_sampled_distribution_and_the_ratio_starts_at_one():
    policy = Table()
    with torch.no_grad():
        policy.table[0, 0] = torch.tensor([0.0, 0.0, 0.0, 2.0])
    hot = TemperatureSampling(policy, temperature=2.0)
    decisions, _ = collect_groups(hot, _point, seeds=[0], group_size=4, max_steps=2)
    tempered = torch.tensor([0.0, 0.0, 0.0, 1.0]).log_softmax(-1)
    tokens = decisions["vla_action", "tokens"][:, 0, 0]
    assert torch.allclose(decisions["vla_action", "log_probs"][:, 0, 0], tempered[tokens])
    decisions["next", "reward"][-1] = 1.0  # one winner: non-zero advantages
    out = GRPOLoss(hot, beta=0.01)(GroupRelativeAdvantage()(decisions))
    assert out["clip_fraction"] == 0 and abs(float(out["ess"]) - 1) < 1e-6 and float(out["kl_to_ref"]) == 0
    with pytest.raises(ValueError, match="temperature must be > 0"):
        TemperatureSampling(policy, temperature=0.0)


def test_the_rewarded_action_becomes_more_likely():
    torch.manual_seed(0)
    policy = Table()
    env = make_group_env(_point, num_envs=8, max_steps=1, evidence=lambda: [FirstActionSuccess()])
    loss = GRPOLoss(policy, beta=0.01)
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.15)
    generator = torch.Generator().manual_seed(0)
    probabilities, rates = [policy.upper_half_probability()], []
    try:
        for iteration in range(4):
            decisions, episodes = collect_groups(policy, env, seeds=range(3 * iteration, 3 * iteration + 3),
                                                 group_size=8, max_steps=1, group_offset=3 * iteration)
            rates.append(float(episodes["success"].float().mean()))
            # success <=> the sampled first-dimension bin is in the upper half
            assert torch.equal(episodes["success"], decisions["vla_action", "tokens"][:, 0, 0] >= NUM_BINS // 2)
            assert torch.allclose(episodes["reward"], episodes["success"].float() + 0.1)
            grpo_update(loss, optimizer, decisions, epochs=2, batch_size=16, generator=generator)
            probabilities.append(policy.upper_half_probability())
    finally:
        env.close()
    assert probabilities[0] == 0.5
    assert all(b > a for a, b in zip(probabilities, probabilities[1:])), probabilities  # rises at every update
    assert probabilities[-1] > 0.8, probabilities
    assert sum(rates[-2:]) / 2 > sum(rates[:2]) / 2, rates
    # the other action dimensions carry no reward signal: their upper halves drift (noise) much less
    others = policy.table[0, 1:].detach().softmax(-1)[:, NUM_BINS // 2 :].sum(-1)
    assert float((others - 0.5).abs().max()) < probabilities[-1] - 0.5 - 0.2, others


def _rows(rewards):
    n = len(rewards)
    return TensorDict({
        ("observation", "state"): torch.zeros(n, 4),
        ("observation", "image"): torch.zeros(n, 3, 8, 8, dtype=torch.uint8),
        "language_instruction": "reach",
        "vla_action": {"tokens": torch.zeros(n, 1, 4, dtype=torch.long),
                       "log_probs": torch.full((n, 1, 4), -torch.log(torch.tensor(4.0)))},
        "group_id": torch.arange(n).div(2, rounding_mode="floor").unsqueeze(-1),
        "collector": {"traj_ids": torch.arange(n)},
        "next": {"reward": torch.tensor(rewards).unsqueeze(-1)},
    }, batch_size=[n])


def test_all_equal_rewards_give_zero_advantages_and_no_update():
    policy = Table()
    before = policy.table.detach().clone()
    loss = GRPOLoss(policy, beta=0.01)
    rows = _rows([1.1, 1.1, 0.1, 0.1])
    advantages = GroupRelativeAdvantage()(rows.clone())
    assert advantages["advantage"].abs().sum() == 0
    assert advantages[schema.ZERO_VARIANCE_GROUP_KEY].all()
    metrics = grpo_update(loss, torch.optim.Adam(policy.parameters(), lr=0.1), rows, batch_size=4)
    assert metrics["zero_variance_fraction"] == 1.0 and metrics["group_reward_std"] == 0.0
    assert metrics["loss_objective"] == 0.0 and metrics["kl_to_ref"] == 0.0
    assert torch.equal(policy.table, before)  # no signal, and the KL anchor's gradient is 0 at the reference


def test_bad_input():
    policy = Table()
    with pytest.raises(ValueError, match="group_size must be >= 2"):
        collect_groups(policy, _point, seeds=[0], group_size=1, max_steps=2)
    with pytest.raises(ValueError, match="seeds is empty"):
        collect_groups(policy, _point, seeds=[], group_size=2, max_steps=2)
    env = make_group_env(_point, num_envs=3, max_steps=2)
    with pytest.raises(ValueError, match="not a multiple of group_size=2"):
        collect_groups(policy, env, seeds=[0], group_size=2, max_steps=2)
    before = policy.table.detach().clone()
    with pytest.raises(ValueError, match="rewards must be finite"):
        grpo_update(GRPOLoss(policy), torch.optim.Adam(policy.parameters(), lr=0.1), _rows([1.0, float("nan"), 0.0, 1.0]))
    assert torch.equal(policy.table, before)  # raised before any step
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        grpo_update(GRPOLoss(policy), torch.optim.Adam(policy.parameters()), _rows([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="TemperatureSampling wraps a token VLA policy"):
        TemperatureSampling(torch.nn.Linear(2, 2))
