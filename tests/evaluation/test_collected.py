"""evaluate_on_collector: the episodes of evaluate() on torchrl's collectors, the same for 1 / 2 workers and any backend.

A random-weight In-Context policy (its evidence record names the oracle pipeline) plays the point env with
``replan_every=3`` and ``max_steps=7``: every episode ends inside a chunk (steps 7 = 3 + 3 + 1), the case where the
collector's workers used to replay the same seed forever. The multi-process runs start worker processes, which is
slow on a loaded 2-core machine, so each configuration runs once (module-scoped fixtures) and the tests compare them.
"""
from __future__ import annotations

import importlib.util

import pytest
import torch

from talker_rl import schema
from talker_rl.collectors import ScheduledSeeds
from talker_rl.evaluation import evaluate, evaluate_on_collector, save_policy

EVAL = {"env": "testing:point", "episodes": 3, "seed": 500, "max_steps": 7, "replan_every": 3, "progress": False}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from talker_rl.data import EvidenceConfig
    from talker_rl.modules import InContextVLA

    torch.manual_seed(0)
    policy = InContextVLA(action_dim=4, chunk_size=4, num_bins=16, state_dim=4, hidden_size=32, num_layers=1,
                          num_heads=2, image_patch_size=8, image_grid_size=2)
    path = tmp_path_factory.mktemp("collected") / "policy"
    save_policy(policy, path, {"kind": "in-context", "evidence": EvidenceConfig(period=2, seed=0).to_dict(),
                               "env": "testing:point", "image_size": [16, 16]})
    return path


def _outcomes(results):
    return [{k: v for k, v in row.items() if k != "timing"} for row in results["episodes"]]


def _actions(results):
    rollouts = results["rollouts"]["testing:point"]
    return {seed: rollouts[seed].get(schema.ACTION_CHUNK_KEY) for seed in sorted(rollouts)}


@pytest.fixture(scope="module")
def reference(checkpoint):
    return evaluate(checkpoint, **EVAL)


@pytest.fixture(scope="module")
def local(checkpoint):
    return evaluate_on_collector(checkpoint, backend="local", keep_rollouts=True, frames_per_worker=2, **EVAL)


@pytest.fixture(scope="module")
def multi(checkpoint):
    return {w: evaluate_on_collector(checkpoint, backend="multi", workers=w, keep_rollouts=True, frames_per_worker=2,
                                     **EVAL) for w in (1, 2)}


def test_local_collector_equals_evaluate(reference, local):
    assert _outcomes(local) == _outcomes(reference)
    rows = local["episodes"]
    assert [r["seed"] for r in rows] == [500, 501, 502]
    for row in rows:
        # 7 steps in decisions of 3, 3, 1: the episode ended inside its third chunk
        assert row["steps"] == 7 and row["decisions"] == 3
        assert 1 <= row["decisions_with_evidence"] <= 3  # the reset frame is a keyframe
        assert row["tool_calls"]["depth"] >= 1 and row["fault"] is None
        assert row["timing"]["decision_ms"] > 0 and row["timing"]["step_ms"] > 0
    actions = _actions(local)
    assert [tuple(a.shape) for a in actions.values()] == [(3, 3, 4)] * 3
    assert len({tuple(a.reshape(-1).tolist()) for a in actions.values()}) == 3  # three different episodes
    assert local["protocol"]["collector"] == "local" and local["protocol"]["replan_every"] == 3
    assert local["tasks"] == reference["tasks"] | {
        "testing:point": {**reference["tasks"]["testing:point"],
                          "decision_ms": local["tasks"]["testing:point"]["decision_ms"],
                          "step_ms": local["tasks"]["testing:point"]["step_ms"]}}


def test_one_and_two_workers_give_the_same_episodes_and_actions(reference, local, multi):
    assert _outcomes(multi[1]) == _outcomes(multi[2]) == _outcomes(local) == _outcomes(reference)
    for w in (1, 2):
        assert multi[w]["protocol"]["workers"] == w
        for seed, chunk in _actions(local).items():
            torch.testing.assert_close(_actions(multi[w])[seed], chunk, rtol=0, atol=0)


def test_wait_steps_match_evaluate(checkpoint):
    options = {**EVAL, "episodes": 2, "wait_steps": 2}
    assert _outcomes(evaluate_on_collector(checkpoint, backend="local", **options)) == _outcomes(
        evaluate(checkpoint, **options))


def test_temporal_ensemble_matches_evaluate(checkpoint):
    options = {**EVAL, "episodes": 2, "replan_every": 1, "temporal_ensemble": 0.01}
    collected = evaluate_on_collector(checkpoint, backend="local", **options)
    assert _outcomes(collected) == _outcomes(evaluate(checkpoint, **options))
    assert [r["decisions"] for r in collected["episodes"]] == [7, 7]  # one decision per env step


@pytest.mark.slow
def test_ray_two_workers_same_episodes(checkpoint, local):
    if importlib.util.find_spec("ray") is None:
        pytest.skip("Ray is not installed (pip install talker_rl[distributed])")
    import ray

    try:
        # started here with the collector's own settings (it then reuses this Ray: ignore_reinit_error), so that
        # only a Ray that cannot start skips (a raylet timing out on a loaded machine raises a plain Exception)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as error:  # noqa: BLE001 - only a Ray that cannot start is a reason to skip
        if ray.is_initialized():
            ray.shutdown()
        pytest.skip(f"Ray cannot start on this machine: {type(error).__name__}: {error}")
    try:
        ray_results = evaluate_on_collector(checkpoint, backend="ray", workers=2, keep_rollouts=True,
                                            frames_per_worker=2, **EVAL)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert _outcomes(ray_results) == _outcomes(local)
    for seed, chunk in _actions(local).items():
        torch.testing.assert_close(_actions(ray_results)[seed], chunk, rtol=0, atol=0)


def test_episode_end_inside_a_chunk_moves_the_schedule_on():
    """The regression of the hang: an episode that ends inside a chunk used to replay its seed forever."""
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from talker_rl.testing import PointTabletopEnv
    from talker_rl.transforms import ChunkExecution

    env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=3),
                         Compose(ScheduledSeeds([7, 8]), StepCounter(), ChunkExecution()))
    td = env.reset()
    tags = []
    for _ in range(3):
        td["vla_action", "chunk"] = torch.zeros(2, 4)
        step, td = env.step_and_maybe_reset(td)  # decisions at steps 0, 2: the episode ends at step 3
        tags.append((int(step["next", "scheduled_seed"]), int(step["next", "scheduled_step"]),
                     bool(step["next", "done"]), int(td["scheduled_seed"])))
    assert tags == [(7, 2, False, 7), (7, 3, True, 8), (8, 2, False, 8)]


def test_a_reset_after_only_the_wait_re_uses_the_seed():
    from torchrl.envs import Compose, StepCounter, TransformedEnv

    from talker_rl.evaluation._collected import WaitSteps
    from talker_rl.testing import PointTabletopEnv

    env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=4),
                         Compose(ScheduledSeeds([7, 8]), StepCounter(), WaitSteps(2)))
    first = env.reset()
    # a second reset with no step of the episode (a collector's start-up reset): the same seed and the same state
    again = env.reset()
    assert int(first["scheduled_seed"]) == int(again["scheduled_seed"]) == 7
    assert int(again["scheduled_step"]) == 0 and int(again["step_count"]) == 2
    torch.testing.assert_close(first["observation", "state"], again["observation", "state"], rtol=0, atol=0)
    # a step of the episode, then a reset: the next seed
    env.rand_step(again)
    assert int(env.reset()["scheduled_seed"]) == 8


@pytest.mark.parametrize("kwargs, error, match", [
    ({"workers": 0}, ValueError, r"workers must be >= 1, got 0"),
    ({"workers": 2.0}, TypeError, r"workers must be an int, got float"),
    ({"backend": "threads"}, ValueError, r"Unknown backend 'threads'. Available: \['multi', 'ray', 'local'\]"),
    ({"backend": "local", "workers": 2}, ValueError, r"backend='local' runs one env in this process, got workers=2"),
    ({"episodes": 0}, ValueError, r"episodes must be >= 1, got 0"),
    ({"wait_steps": -1}, ValueError, r"wait_steps must be >= 0, got -1"),
    ({"replan_every": 9}, ValueError, r"replan_every=9 exceeds the policy's chunk_size=4"),
    ({"env": "nope:env"}, ValueError, r"Unknown env name 'nope:env'"),
])
def test_bad_input(checkpoint, kwargs, error, match):
    with pytest.raises(error, match=match):
        evaluate_on_collector(checkpoint, **{**EVAL, "backend": "local", **kwargs})


def test_cli_collector_flag_gives_the_episodes_of_evaluate(checkpoint, reference, tmp_path):
    import json
    from pathlib import Path

    from talker_rl.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(checkpoint), "--env", "testing:point", "--episodes", "3", "--seed", "500",
                 "--max-steps", "7", "--replan-every", "3", "--device", "cpu", "--collector", "local",
                 "--out", str(out)]) == 0
    results = json.loads(Path(out / "results.json").read_text())
    assert results["protocol"]["collector"] == "local" and results["protocol"]["workers"] == 1
    assert _outcomes(results) == _outcomes(reference)


@pytest.mark.parametrize("kwargs, match", [
    ({"collector": "threads"}, r"Unknown collector 'threads'. Available: \['multi', 'ray', 'local'\]"),
    ({"collector": "multi", "workers": 0}, r"workers must be >= 1, got 0"),
    ({"collector": "multi", "videos": 2}, r"--collector multi plays the episodes in its workers"),
    ({"collector": "ray", "num_envs": 2}, r"it takes neither --videos \(0\) nor --num-envs \(2\)"),
])
def test_cli_collector_config_errors(kwargs, match):
    from talker_rl.scripts.evaluate import EvalConfig

    with pytest.raises(ValueError, match=match):
        EvalConfig(policy="runs/x", **kwargs)


def test_occlusion_matches_evaluate_and_reaches_the_policy(checkpoint, local):
    options = {**EVAL, "episodes": 2, "occlude_target": True}
    collected = evaluate_on_collector(checkpoint, backend="local", keep_rollouts=True, frames_per_worker=2, **options)
    assert _outcomes(collected) == _outcomes(evaluate(checkpoint, **options))
    assert collected["protocol"]["occlude_target"] == {"margin": 2, "fill": "median"}
    # the reset frame of the same seeded episode (501: the cube in view at 16 px): the target's pixels and the
    # margin around them painted in one colour, the caption the same
    hidden, shown = collected["rollouts"]["testing:point"][501], local["rollouts"]["testing:point"][501]
    image, plain = hidden[schema.IMAGE_KEY][0], shown[schema.IMAGE_KEY][0]
    mask = hidden[schema.SEGMENTATION_KEY][0, 0] == hidden[schema.OBJECT_IDS_KEY][0, 0]
    grown = torch.nn.functional.max_pool2d(mask[None, None].float(), 5, stride=1, padding=2)[0, 0] > 0
    assert bool(mask.any()) and not torch.equal(image, plain)
    assert (image[:, grown] == image[:, grown][:, :1]).all() and not (plain[:, grown] == plain[:, grown][:, :1]).all()
    assert torch.equal(image[:, ~grown], plain[:, ~grown])
    assert hidden[schema.CAPTION_KEY][0] == shown[schema.CAPTION_KEY][0]
