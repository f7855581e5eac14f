"""Fault injection in the simulator: one worker of a batched eval env raises or returns NaN; its episode fails, the others go on."""
import functools
import logging

import pytest
import torch
from tensordict.nn import TensorDictModule

from talker_rl import schema
from talker_rl.data import build_evidence
from talker_rl.evaluation import EvalPolicy, make_eval_env, run_episodes
from talker_rl.testing import FaultyPointEnv

SEEDS = [7, 8, 9, 10]
FAIL_SEED, FAIL_STEP = 8, 3


def faulty_env(mode: str):
    env = FaultyPointEnv(image_size=16, fail_seed=FAIL_SEED, fail_step=FAIL_STEP, mode=mode)
    env.max_episode_steps = 8
    return env


def _actor():
    return TensorDictModule(lambda s: torch.tensor([0.5, 0.2, 0.0, 0.0]).expand(*s.shape[:-1], 2, 4).clone(),
                            in_keys=[schema.STATE_KEY], out_keys=[schema.ACTION_CHUNK_KEY])


def _play(mode, num_envs, backend, *, fault_guard=True):
    env, workers = make_eval_env(functools.partial(faulty_env, mode), num_envs=num_envs, backend=backend,
                                 evidence=functools.partial(build_evidence, {"period": 2}), fault_guard=fault_guard)
    try:
        return run_episodes(env, workers, EvalPolicy(_actor(), caption_mode="pipeline"), seeds=SEEDS, max_steps=8)
    finally:
        env.close()


@pytest.mark.parametrize("mode,fault", [("raise", "exception"), ("nan", "non-finite")])
def test_a_failing_worker_fails_its_episode_only(mode, fault, caplog):
    reference = _play(mode, 2, "serial", fault_guard=True)
    with caplog.at_level(logging.WARNING, logger="talker_rl"):
        rows = _play(mode, 2, "serial")
    assert [r["seed"] for r in rows] == SEEDS
    failed = [r for r in rows if r["fault"] is not None]
    assert [r["seed"] for r in failed] == [FAIL_SEED] and failed[0]["fault"] == fault
    assert failed[0]["success"] is False and failed[0]["steps"] == FAIL_STEP
    # the others played their whole episode: 8 steps (the horizon) or an earlier success
    for row in rows:
        if row["seed"] != FAIL_SEED:
            assert row["fault"] is None and (row["steps"] == 8 or row["success"])
    assert any(f"seed {FAIL_SEED}) failed: simulator fault ({fault})" in m for m in caplog.messages)
    strip = lambda rs: [{k: v for k, v in r.items() if k != "timing"} for r in rs]  # noqa: E731
    assert strip(rows) == strip(reference)


def test_the_fault_policy_is_the_same_in_worker_processes():
    serial = _play("raise", 1, "serial")
    parallel = _play("raise", 3, "parallel")
    strip = lambda rs: [{k: v for k, v in r.items() if k != "timing"} for r in rs]  # noqa: E731
    assert strip(serial) == strip(parallel)
    assert [r["fault"] for r in parallel] == [None, "exception", None, None]


def test_without_the_guard_the_fault_stops_the_evaluation():
    with pytest.raises(RuntimeError, match="injected simulator fault"):
        _play("raise", 2, "serial", fault_guard=False)
