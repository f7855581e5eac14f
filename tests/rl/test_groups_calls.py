"""Tool calls in the GRPO stage: tempered call sampling, stored call decisions, calls per episode, learning to call."""
import pytest
import torch
from tensordict import NonTensorStack
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from talker_rl import schema
from talker_rl.modules import InContextVLA, ToolCallingPolicy
from talker_rl.objectives import GroupRelativeAdvantage, GRPOLoss
from talker_rl.rl import TemperatureSampling, collect_groups, grpo_update, make_group_env
from talker_rl.testing import PointTabletopEnv

CONFIG = {"seed": 0}


def _policy(seed=0):
    torch.manual_seed(seed)
    return InContextVLA(action_dim=4, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                        image_patch_size=4, image_grid_size=2, num_bins=8, tool_calls=True).eval()


def _point():
    return PointTabletopEnv(image_size=16)


class CalledSuccess(Transform):
    """The toy's reward: the episode succeeds when the policy called the tools at its decision."""

    def __init__(self, rewarded: bool = True):
        super().__init__(in_keys=[], out_keys=[])
        self.rewarded = rewarded

    def _step(self, tensordict, next_tensordict):
        called = tensordict.get(schema.TOOL_CALL_KEY).reshape(-1, 1).bool()
        next_tensordict.set(schema.SUCCESS_KEY, called if self.rewarded else ~called)
        return next_tensordict


def _call_probability(policy, rows):
    with torch.no_grad():
        td = rows.clone().set(schema.CAPTION_KEY, NonTensorStack(*[""] * rows.shape[0]))
        return float(policy(td)[schema.TOOL_CALL_LOGITS_KEY].softmax(-1)[:, 1].mean())


def test_temperature_tempers_the_call_and_recomputes_it():
    policy = _policy()
    with torch.no_grad():
        policy.call_head.weight.zero_()
        policy.call_head.bias.copy_(torch.tensor([0.0, 2.0]))
    hot = TemperatureSampling(policy, temperature=2.0)
    assert schema.TOOL_CALL_KEY in hot.out_keys and hot.tool_calls and hot.tensor_keys.caption == schema.CAPTION_KEY
    env = _point()
    env.set_seed(0)
    td = env.reset().expand(32).clone().set(schema.CAPTION_KEY, NonTensorStack(*[""] * 32))
    torch.manual_seed(0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = hot(td.clone())
    tempered = torch.tensor([0.0, 1.0]).log_softmax(-1)  # logits / 2
    torch.testing.assert_close(out[schema.TOOL_CALL_LOGITS_KEY], torch.tensor([[0.0, 1.0]] * 32))
    tokens = out[schema.TOOL_CALL_KEY]
    assert 0 < int(tokens.sum()) < 32
    torch.testing.assert_close(out[schema.TOOL_CALL_LOG_PROB_KEY], tempered[tokens])
    again = hot.log_prob(out.exclude(schema.TOOL_CALL_LOG_PROB_KEY, schema.TOOL_CALL_LOGITS_KEY))
    torch.testing.assert_close(again[schema.TOOL_CALL_LOG_PROB_KEY], tempered[tokens])
    with torch.no_grad():
        greedy = hot(td[:2].clone())
    assert greedy[schema.TOOL_CALL_KEY].tolist() == [1, 1]


def test_collected_decisions_store_the_call_and_count_the_calls():
    hot = TemperatureSampling(_policy(), temperature=1.0)
    with torch.no_grad():
        hot.model.call_head.weight.zero_()
        hot.model.call_head.bias.zero_()  # p(call) = 1/2
    caller = ToolCallingPolicy(hot, CONFIG)
    torch.manual_seed(0)
    decisions, episodes = collect_groups(caller, _point, seeds=[0, 1], group_size=4, max_steps=5)
    # 5 steps in chunks of 2: 3 decisions per episode; every replay key is stored on every decision
    assert decisions.batch_size == torch.Size([24]) and episodes["decisions"].tolist() == [3] * 8
    for key in caller.replay_keys:
        assert decisions.get(key, None) is not None, key
    calls = decisions[schema.TOOL_CALL_KEY]
    torch.testing.assert_close(decisions[schema.TOOL_CALL_LOG_PROB_KEY], torch.full((24,), 0.5).log())
    assert episodes["tool_calls"].tolist() == calls.reshape(8, 3).sum(-1).tolist()
    assert 0 < int(calls.sum()) < 24
    # the stored caption is the one read: non-empty exactly where the policy called
    assert [c != "" for c in decisions[schema.CAPTION_KEY]] == calls.bool().tolist()
    # the loss recomputes the behaviour log-probs of actions and calls: ratio 1, KL 0
    decisions["next", "reward"][2] = 1.0
    out = GRPOLoss(hot, beta=0.01)(GroupRelativeAdvantage()(decisions))
    assert out["num_tokens"].item() == 24 * 2 * 4 - 8 * 4 + 24  # padded last chunk step, plus one call per row
    assert out["ess"].item() == pytest.approx(1.0, abs=1e-4) and out["kl_to_ref"].item() == pytest.approx(0, abs=1e-6)
    assert out["clip_fraction"].item() == 0.0


@pytest.mark.parametrize("rewarded", [True, False], ids=["calling-rewarded", "calling-costly"])
def test_the_call_probability_moves_in_the_rewarded_direction(rewarded):
    torch.manual_seed(0)
    policy = _policy()
    actor = TemperatureSampling(policy)
    caller = ToolCallingPolicy(actor, CONFIG)
    loss = GRPOLoss(actor, beta=0.01)
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.02)
    generator = torch.Generator().manual_seed(0)
    probe = make_group_env(_point, num_envs=1, max_steps=1)
    probe.set_seed(0)
    rows = probe.reset().expand(4).clone()
    probe.close()
    env = make_group_env(_point, num_envs=8, max_steps=2, evidence=lambda: [CalledSuccess(rewarded)], tool_calls=True)
    probabilities = [_call_probability(policy, rows)]
    try:
        for iteration in range(2):
            decisions, episodes = collect_groups(caller, env, seeds=[2 * iteration, 2 * iteration + 1], group_size=8,
                                                 max_steps=2, group_offset=2 * iteration)
            called = decisions[schema.TOOL_CALL_KEY].bool()
            assert torch.equal(episodes["success"], called if rewarded else ~called)  # one decision per episode
            assert torch.equal(episodes["tool_calls"], called.long())
            grpo_update(loss, optimizer, decisions, epochs=2, batch_size=16, generator=generator)
            probabilities.append(_call_probability(policy, rows))
    finally:
        env.close()
    sign = 1.0 if rewarded else -1.0
    moved = [sign * (b - a) for a, b in zip(probabilities, probabilities[1:])]
    # the first update moves it the rewarded way; once nearly saturated a group can be all-equal (advantage 0),
    # and Adam's normalised steps on the KL anchor alone then pull it back a little, so only the net move is checked
    assert moved[0] > 0.2, probabilities
    assert sign * (probabilities[-1] - probabilities[0]) > 0.2, probabilities
