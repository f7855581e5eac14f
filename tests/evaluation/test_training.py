"""TrainingEvaluator: torchrl's Evaluator (thread backend) with seeded episodes, the trainer's weights, run_episodes' results."""
import functools

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from talker_rl import schema
from talker_rl.data import build_evidence
from talker_rl.envs import make_env
from talker_rl.evaluation import EvalPolicy, SeedSchedule, TrainingEvaluator, make_eval_env, run_episodes
from talker_rl.evaluation._stats import summarize_task

SEEDS = [21, 22, 23]
EVIDENCE = functools.partial(build_evidence, {"period": 2, "seed": 1})


def point_env(horizon: int = 10):
    env = make_env("testing:point", image_size=32)
    env.max_episode_steps = horizon
    return env


class Reacher(nn.Module):
    """A chunk of 2 towards the cube with a learnable gain (gain 0: no motion, no success)."""

    def __init__(self, gain: float) -> None:
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(float(gain)))

    def forward(self, eef, objects):
        move = (self.gain * (objects[..., 0, :] - eef[..., 0, :]) / 0.05).clamp(-1, 1)
        action = torch.cat([move, torch.ones_like(move[..., :1])], -1)
        return action.unsqueeze(-2).expand(*action.shape[:-1], 2, 4)


def reacher(gain):
    return TensorDictModule(Reacher(gain), in_keys=[schema.EEF_POS_KEY, schema.OBJECT_POS_KEY],
                            out_keys=[schema.ACTION_CHUNK_KEY])


def reference(policy):
    env, workers = make_eval_env(point_env, evidence=EVIDENCE)
    try:
        rows = run_episodes(env, workers, EvalPolicy(policy, caption_mode="pipeline"), seeds=SEEDS, max_steps=10)
    finally:
        env.close()
    return summarize_task(rows)


def _check(metrics, summary):
    assert metrics["eval/success_rate"] == summary["success_rate"]
    assert metrics["eval/mean_steps"] == summary["mean_steps"]
    assert metrics["eval/mean_decisions"] == summary["mean_decisions"]
    assert metrics["eval/mean_decisions_with_evidence"] == summary["mean_decisions_with_evidence"]
    assert metrics["eval/num_episodes"] == len(SEEDS)


def test_seeded_evaluations_follow_the_trainer_weights():
    train_policy = reacher(0.0)
    still, moving = reference(reacher(0.0)), reference(reacher(0.5))
    assert still["success_rate"] == 0.0 and still["mean_steps"] == 10.0
    assert moving["success_rate"] > 0.0 and moving["mean_steps"] < 10.0
    with TrainingEvaluator(point_env, train_policy, seeds=SEEDS, every=5, evidence=EVIDENCE,
                           caption_mode="pipeline") as evaluator:
        assert evaluator.step(3) is None  # not an evaluation step
        first = evaluator.step(0)
        _check(first, still)
        assert first["eval/step"] == 0
        with torch.no_grad():
            train_policy.module.gain.fill_(0.5)  # "training"
        second = evaluator.step(5)
        _check(second, moving)
        # the same weights again: the same seeded episodes (torchrl's Evaluator alone continues the env's stream)
        again = evaluator.evaluate()
        assert {k: v for k, v in again.items() if k not in ("eval/fps", "eval/step")} == {
            k: v for k, v in second.items() if k not in ("eval/fps", "eval/step")}
        # the evaluated copy is not the training module
        assert evaluator.policy.policy.module.gain is not train_policy.module.gain


def test_asynchronous_evaluation_in_the_thread_backend():
    results = []
    with TrainingEvaluator(point_env, reacher(0.5), seeds=SEEDS, every=2, blocking=False, evidence=EVIDENCE,
                           caption_mode="pipeline", on_result=results.append) as evaluator:
        assert evaluator.step(4) is True
        metrics = evaluator.wait(timeout=120)
    _check(metrics, reference(reacher(0.5)))
    assert len(results) == 1 and float(results[0]["eval/success_rate"]) == metrics["eval/success_rate"]


def test_seed_schedule_and_bad_input():
    schedule = SeedSchedule([5, 6])
    assert [schedule.next_seed() for schedule.resets in range(4)] == [5, 6, 7, 8]
    with pytest.raises(ValueError, match="at least one seed"):
        SeedSchedule([])
    with pytest.raises(ValueError, match="seeds must hold at least one seed"):
        TrainingEvaluator(point_env, reacher(0.0), seeds=[])
    with pytest.raises(ValueError, match="every must be >= 0"):
        TrainingEvaluator(point_env, reacher(0.0), seeds=[1], every=-1)
    with pytest.raises(ValueError, match=r"Unknown busy_policy 'wait'. Available: \['skip', 'error', 'queue'\]"):
        TrainingEvaluator(point_env, reacher(0.0), seeds=[1], busy_policy="wait")
