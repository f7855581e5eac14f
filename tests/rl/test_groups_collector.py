"""GRPO group rollouts on torchrl's collectors: the groups of the batched path, seeded draws, any worker count.

The multi-process run (2 forkserver workers) is shared by a module-scoped fixture: workers start slowly on a
loaded 2-core machine.
"""
from __future__ import annotations

import functools

import pytest
import torch
from torchrl.data.vla import UniformActionTokenizer
from torchrl.modules.vla import VLAWrapperBase

from talker_rl import schema
from talker_rl.collectors import ScheduledSeeds, SeededCollector
from talker_rl.envs import make_env
from talker_rl.rl import collect_groups, collect_groups_on_collector, make_group_env
from talker_rl.rl._groups import _EpisodeSeededSampling
from test_groups import FirstActionSuccess  # the toy reward of the batched-path tests (tests/rl)

NUM_BINS = 4
MAKE = functools.partial(make_env, "testing:point", image_size=8)
SEEDS = [3, 4, 5]
MAX_STEPS = 5


class StateTable(VLAWrapperBase):
    """Token logits ``scale * onehot(bin(state))``: a function of the observation, peaked (greedy-like) for a
    large ``scale``, uniform for ``scale=0``."""

    def __init__(self, scale: float):
        super().__init__(None, action_dim=4, chunk_size=2, action_head="tokens", vocab_size=NUM_BINS,
                         action_tokenizer=UniformActionTokenizer(NUM_BINS, low=-1.0, high=1.0, action_dim=4),
                         output_mode="both", log_probs_mode="token")
        self.scale = torch.nn.Parameter(torch.tensor(float(scale)))

    def _predict_logits(self, td):
        state = td.get(("observation", "state"))
        # bin of each state dimension, as a number in [0, NUM_BINS): depends on where the episode is
        bins = ((state[..., :4] * 7.0).floor().long() % NUM_BINS)
        onehot = torch.nn.functional.one_hot(bins, NUM_BINS).float()
        return self.scale * onehot.unsqueeze(-3).expand(*td.batch_size, 2, 4, NUM_BINS)


def _success_transforms():
    return [FirstActionSuccess()]


def _batched(policy):
    env = make_group_env(MAKE, num_envs=2, max_steps=MAX_STEPS, evidence=_success_transforms)
    try:
        return collect_groups(policy, env, seeds=SEEDS, group_size=2, max_steps=MAX_STEPS, group_offset=1)
    finally:
        env.close()


def _on_collector(policy, **options):
    return collect_groups_on_collector(policy, MAKE, seeds=SEEDS, group_size=2, max_steps=MAX_STEPS, group_offset=1,
                                       evidence=_success_transforms, **options)


@pytest.fixture(scope="module")
def multi_two_workers():
    torch.manual_seed(0)
    policy = StateTable(30.0)
    peaked = _on_collector(policy, workers=2, backend="multi", frames_per_worker=4)
    sampled = _on_collector(StateTable(0.0), workers=2, backend="multi", frames_per_worker=4)
    with torch.no_grad():
        policy.scale.fill_(-30.0)  # the same module, new weights: the next call's workers must act with them
    avoided = _on_collector(policy, workers=2, backend="multi", frames_per_worker=4)
    return peaked, sampled, avoided


def _same(a, b):
    assert a.batch_size == b.batch_size
    for key in (("vla_action", "tokens"), ("vla_action", "log_probs"), schema.ACTION_IS_PAD_KEY, schema.GROUP_ID_KEY,
                schema.TRAJ_IDS_KEY, ("next", schema.REWARD_KEY), ("next", schema.DONE_KEY),
                (schema.GRPO_KEY, "episode_reward"), ("observation", "state")):
        assert torch.equal(a.get(key), b.get(key)), key


def test_a_greedy_policy_gives_the_groups_of_the_batched_path(multi_two_workers):
    peaked = StateTable(30.0)
    decisions, episodes = _batched(peaked)
    # the toy's reward is not constant: some rollouts succeed, others do not
    assert 0 < int(episodes["success"].sum()) < episodes.numel()
    for collected, collected_episodes in (_on_collector(peaked, backend="local"), multi_two_workers[0]):
        for key in ("group_id", "traj_id", "seed", "reward", "success", "decisions", "steps", "format_ok"):
            assert collected_episodes[key].tolist() == episodes[key].tolist(), key
        _same(collected, decisions)
    assert episodes["group_id"].tolist() == [1, 1, 2, 2, 3, 3] and episodes["seed"].tolist() == [3, 3, 4, 4, 5, 5]
    assert episodes["traj_id"].tolist() == [2, 3, 4, 5, 6, 7]


def test_each_call_acts_with_the_policy_weights_of_the_call(multi_two_workers):
    peaked, _, avoided = multi_two_workers
    for (decisions, _), chosen in ((peaked, True), (avoided, False)):
        state = decisions.get(("observation", "state"))
        bins = (state[..., :4] * 7.0).floor().long() % 4
        first = decisions.get(("vla_action", "tokens"))[:, 0]  # the first action of each chunk
        # scale 30 picks the state's bin; scale -30 any bin but it
        assert bool((first == bins).all()) is chosen and bool((first != bins).all()) is not chosen


def test_sampled_rollouts_are_the_same_for_any_worker_count_and_differ_within_a_group(multi_two_workers):
    sampled = StateTable(0.0)  # uniform over the bins: every draw is random
    local, local_episodes = _on_collector(sampled, backend="local")
    again, _ = _on_collector(sampled, backend="local")
    multi, multi_episodes = multi_two_workers[1]
    _same(local, again)
    _same(local, multi)
    assert local_episodes["reward"].tolist() == multi_episodes["reward"].tolist()
    # another sampling seed draws other tokens
    other, _ = _on_collector(sampled, backend="local", sample_seed=1)
    assert not torch.equal(other.get(("vla_action", "tokens")), local.get(("vla_action", "tokens")))
    traj = local.get(schema.TRAJ_IDS_KEY)
    tokens, state = local.get(("vla_action", "tokens")), local.get(("observation", "state"))
    for group in (1, 2, 3):
        first, second = (traj == 2 * group).nonzero()[0, 0], (traj == 2 * group + 1).nonzero()[0, 0]
        # one initial state per group (the first decision sees the same observation) ...
        assert torch.equal(state[first], state[second])
        # ... and two different rollouts from it
        assert not torch.equal(tokens[first], tokens[second])
    # the log-probs are those of the uniform distribution
    assert torch.allclose(local.get(("vla_action", "log_probs")), torch.full_like(local.get(("vla_action", "log_probs")),
                                                                                  -torch.log(torch.tensor(4.0))))
    # the caller's random stream is left as it was
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    _on_collector(sampled, backend="local")
    assert torch.equal(torch.rand(3), expected)


def test_scheduled_env_seeds_repeat_an_initial_state_under_distinct_tags():
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    env = TransformedEnv(MAKE(), Compose(ScheduledSeeds([10, 11, 12], env_seeds=[4, 4, 9]), StepCounter(max_steps=2)))
    td = env.rollout(9, break_when_any_done=False)
    # StepCounter's truncation (after the schedule) ends each episode: the next reset takes the next tag
    assert td["scheduled_seed"].reshape(-1).tolist() == [10, 10, 11, 11, 12, 12, -1, -1, -1]
    first = [td["observation", "state"][i] for i in (0, 2, 4)]
    assert torch.equal(first[0], first[1]) and not torch.equal(first[0], first[2])
    with pytest.raises(ValueError, match="env_seeds must hold one seed per episode of seeds"):
        ScheduledSeeds([1, 2], env_seeds=[1])


def test_bad_input():
    with pytest.raises(ValueError, match="group_size must be >= 2"):
        collect_groups_on_collector(StateTable(0.0), MAKE, seeds=[1], group_size=1, max_steps=3, backend="local")
    with pytest.raises(ValueError, match="seeds is empty"):
        collect_groups_on_collector(StateTable(0.0), MAKE, seeds=[], group_size=2, max_steps=3, backend="local")
    with pytest.raises(ValueError, match="seeds and group_offset must be >= 0"):
        collect_groups_on_collector(StateTable(0.0), MAKE, seeds=[-1], group_size=2, max_steps=3, backend="local")
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        collect_groups_on_collector(StateTable(0.0), MAKE, seeds=[1], group_size=2, max_steps=0, backend="local")
    with pytest.raises(ValueError, match="env_seeds must hold one env seed per entry of seeds"):
        SeededCollector(MAKE, [1, 2], env_seeds=[1], backend="local", expert={})
    with pytest.raises(ValueError, match="env_seeds must be >= 0"):
        SeededCollector(MAKE, [1, 2], env_seeds=[1, -3], backend="local", expert={})
    with pytest.raises(KeyError, match="no episode tag"):
        _EpisodeSeededSampling(StateTable(0.0))(MAKE().reset())
