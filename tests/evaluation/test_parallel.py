"""ParallelEnv evaluation: the same seeded episodes (and evidence seeds) for N=1 / N=3 serial and N=3 parallel."""
import functools
import time

import pytest
import torch
from tensordict.nn import TensorDictModule

from talker_rl import schema
from talker_rl.data import build_evidence
from talker_rl.envs import make_env
from talker_rl.evaluation import EvalPolicy, make_eval_env, run_episodes

SEEDS = [7, 8, 9, 10]  # N=3: a full wave and a partial one


def point_env(horizon: int = 8):
    env = make_env("testing:point", image_size=32)
    env.max_episode_steps = horizon
    return env


class SeedLoggingActor:
    """Chunks of 2 towards +x/-x by the parity of the evidence episode seed; logs what it saw per decision."""

    def __init__(self) -> None:
        self.seen: list[tuple] = []

    def __call__(self, state, episode_seed, episode_step):
        self.seen.append((int(episode_seed.reshape(-1)[0]), int(episode_step.reshape(-1)[0]),
                          tuple(round(v, 5) for v in state.reshape(-1).tolist())))
        sign = 1.0 if int(episode_seed.reshape(-1)[0]) % 2 else -1.0
        return torch.tensor([sign, 0.3, -0.2, 0.0]).expand(*state.shape[:-1], 2, 4).clone()


def _play(num_envs, backend, wait_steps=0):
    log = SeedLoggingActor()
    actor = TensorDictModule(log, in_keys=[schema.STATE_KEY, schema.EPISODE_SEED_KEY, schema.EPISODE_STEP_KEY],
                             out_keys=[schema.ACTION_CHUNK_KEY])
    env, workers = make_eval_env(
        functools.partial(point_env, 8 + wait_steps), num_envs=num_envs, backend=backend,
        evidence=functools.partial(build_evidence, {"period": 2, "detector_dropout": 0.5, "seed": 3}),
        wait_steps=wait_steps,
    )
    try:
        rows = run_episodes(env, workers, EvalPolicy(actor, caption_mode="pipeline"), seeds=SEEDS, max_steps=8)
    finally:
        env.close()
    assert env.is_closed
    return [{k: v for k, v in r.items() if k != "timing"} for r in rows], log.seen


def test_parallel_env_gives_the_same_episodes_as_serial():
    start = time.perf_counter()
    one, seen_one = _play(1, "serial")
    three, seen_three = _play(3, "serial")
    parallel, seen_parallel = _play(3, "parallel")
    assert one == three == parallel
    assert [r["seed"] for r in one] == SEEDS
    # the policy saw the same evidence seeds, steps and states whatever N / backend (as sets: with N=3 the spare
    # worker of the partial last wave replays a seed of its wave)
    assert set(seen_one) == set(seen_three) == set(seen_parallel)
    # every episode has its own evidence seed (4 episodes, 4 seeds), the same in every worker process
    assert len({seed for seed, step, _ in seen_one if step == 0}) == len(SEEDS)
    for row in one:
        assert row["steps"] <= 8 and row["decisions"] == -(-row["steps"] // 2)
        assert row["decisions_with_evidence"] <= row["decisions"]
    assert time.perf_counter() - start < 120


def test_parallel_wait_steps_and_bad_input():
    serial, _ = _play(1, "serial", wait_steps=2)
    parallel, _ = _play(2, "parallel", wait_steps=2)
    assert serial == parallel
    with pytest.raises(ValueError, match=r"Unknown backend 'threads'. Available: \['serial', 'parallel'\]"):
        make_eval_env(point_env, backend="threads")
    with pytest.raises(ValueError, match="record=True needs backend='serial'"):
        make_eval_env(point_env, backend="parallel", record=True)
    with pytest.raises(ValueError, match="Unknown mp_start_method 'threads'"):
        make_eval_env(point_env, backend="parallel", mp_start_method="threads")


@pytest.mark.parametrize("wait_steps", [0, 3])
def test_wait_steps_keep_keyframes_on_the_policys_decisions(wait_steps):
    """The gate counts decisions from the end of the wait: with chunks of 2 and a keyframe every 2nd
    decision, decisions 0 and 2 of 4 read evidence whatever the wait (before the fix, an odd wait put
    every keyframe between two decisions and the policy read none)."""
    actor = TensorDictModule(lambda state: torch.tensor([0.5, 0.0, 0.0, -1.0]).expand(*state.shape[:-1], 2, 4).clone(),
                             in_keys=[schema.STATE_KEY], out_keys=[schema.ACTION_CHUNK_KEY])
    env, workers = make_eval_env(
        functools.partial(point_env, 8 + wait_steps), num_envs=1,
        evidence=functools.partial(build_evidence, {"period": 2, "decision_every": 2}),
        wait_steps=wait_steps, record=True,
    )
    try:
        rows = run_episodes(env, workers, EvalPolicy(actor, caption_mode="pipeline"), seeds=[7], max_steps=8)
        recorder = next(t for t in workers[-1].transform if type(t).__name__ == "StepRecorder")
        keyframes = [bool(s[schema.KEYFRAME_KEY].any()) for s in recorder.steps]
    finally:
        env.close()
    (row,) = rows
    assert row["steps"] == 8 and row["decisions"] == 4
    assert row["decisions_with_evidence"] == 2
    # the recorder holds each step's input observation, the wait's first: the reset frame's keyframe, then
    # the policy's timeline from the observation after the wait (a keyframe, and one 2 decisions later)
    assert [t for t, k in enumerate(keyframes) if k] == ([0, 4] if wait_steps == 0 else [0, wait_steps, wait_steps + 4])
    with pytest.raises(ValueError, match=r"wait_steps must be >= 0, got -1"):
        make_eval_env(point_env, wait_steps=-1)


def test_step_recorder_keeps_every_step_of_every_episode():
    """The chunk's inner steps run through clones of the transforms before ChunkExecution (torchrl's
    ``Transform.parent``): the recorder keeps every executed step in every episode, not only the first's
    (before the fix, episodes after the first kept one step per decision: 3 of 8 here)."""
    actor = TensorDictModule(lambda state: torch.tensor([0.5, 0.0, 0.0, -1.0]).expand(*state.shape[:-1], 3, 4).clone(),
                             in_keys=[schema.STATE_KEY], out_keys=[schema.ACTION_CHUNK_KEY])
    env, workers = make_eval_env(functools.partial(point_env, 8), num_envs=1, record=True)
    recorded = []

    def on_episode(index, worker):
        recorder = next(t for t in worker.transform if type(t).__name__ == "StepRecorder")
        recorded.append([int(s["step_count"].reshape(-1)[0]) for s in recorder.steps])

    try:
        rows = run_episodes(env, workers, EvalPolicy(actor, caption_mode="empty"), seeds=[7, 8, 9], max_steps=8,
                            on_episode=on_episode)
    finally:
        env.close()
    assert [row["steps"] for row in rows] == [8, 8, 8]
    # each step's input step count, in order: the reset's 0, then one per executed action
    assert recorded == [list(range(8))] * 3
