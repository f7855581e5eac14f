"""Seeded episodes across workers: the same episodes for 1 and 2 workers, on MultiSyncCollector and Ray, and worker faults.

Worker processes (forkserver) and Ray start slowly on a loaded 2-core machine, so the multi-process runs are
shared by module-scoped fixtures and each test compares their episodes against the in-process reference
(``env.rollout`` with the scripted expert, the ``talker-rl collect`` local path).
"""
from __future__ import annotations

import functools
import importlib.util
import os
import signal

import pytest
import torch

from talker_rl import schema
from talker_rl.collectors import (
    ScheduledSeeds,
    SeededCollector,
    WorkerDiedError,
    worker_seeds,
)
from talker_rl.envs import make_env
from talker_rl.envs.experts import make_expert
from talker_rl.scripts.collect import CollectConfig, collect

SEEDS = [3, 4, 5, 6, 7]
HORIZON = 30
MAKE = functools.partial(make_env, "testing:point", image_size=16, max_episode_steps=HORIZON)


def _evidence():
    from talker_rl.data import EvidenceConfig, build_evidence

    return build_evidence(EvidenceConfig().to_dict())


def _reference(seeds, evidence=False):
    from torchrl.envs import TransformedEnv

    base = MAKE()
    expert = make_expert(base)
    env = TransformedEnv(base, _evidence()) if evidence else base
    out = {}
    for seed in seeds:
        env.set_seed(seed)
        with torch.no_grad():
            out[seed] = env.rollout(HORIZON, policy=expert, break_when_any_done=True)
    env.close()
    return out


def _tuple(key):
    return (key,) if isinstance(key, str) else tuple(key)


def _assert_same(a, b):
    # the tools' wall time is the one entry that is not a function of the seed
    a, b = (x.exclude(schema.TOOL_TIME_KEY, ("next", *_tuple(schema.TOOL_TIME_KEY))) for x in (a, b))
    keys = set(a.keys(True, True))
    assert keys == set(b.keys(True, True))
    assert a.shape == b.shape
    for key in keys:
        if isinstance(a.get(key), torch.Tensor):
            # bit-identical; NaN (the evidence pads of absent objects) equals NaN
            torch.testing.assert_close(a.get(key), b.get(key), rtol=0, atol=0, equal_nan=True, msg=str(key))
        else:
            assert a.get(key).tolist() == b.get(key).tolist(), key


@pytest.fixture(scope="module")
def reference():
    return _reference(SEEDS)


@pytest.fixture(scope="module")
def reference_evidence():
    return _reference(SEEDS, evidence=True)


@pytest.fixture(scope="module")
def multi_runs():
    """1 and 2 worker processes, the evidence pipeline (oracle tools, captions) running in the workers."""
    runs = {}
    for workers in (1, 2):
        with SeededCollector(MAKE, SEEDS, workers=workers, backend="multi", expert={}, transforms=_evidence,
                             frames_per_worker=4) as c:
            runs[workers] = c.collect()
    return runs


def test_round_robin_seeds():
    assert worker_seeds([10, 11, 12, 13, 14], 2) == [[10, 12, 14], [11, 13]]
    assert worker_seeds([10, 11], 3) == [[10], [11], []]


def test_scheduled_seeds_reuses_a_seed_after_a_reset_without_an_episode():
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(MAKE(), ScheduledSeeds([3, 4]))
    first = env.reset()["observation", "state"].clone()
    again = env.reset()  # no step in between: still seed 3 (a collector's start-up reset)
    assert int(again["scheduled_seed"]) == 3 and torch.equal(again["observation", "state"], first)
    td = env.rollout(HORIZON + 5, break_when_any_done=False, auto_reset=False, tensordict=again)
    seeds = td["scheduled_seed"].reshape(-1).tolist()
    assert seeds[:HORIZON] == [3] * HORIZON and seeds[HORIZON] == 4
    assert td["scheduled_step"].reshape(-1).tolist()[HORIZON - 1 : HORIZON + 2] == [HORIZON - 1, 0, 1]
    env.close()


def test_local_collector_equals_rollout(reference):
    with SeededCollector(MAKE, SEEDS, backend="local", expert={}, frames_per_worker=4) as c:
        episodes = c.collect()
    assert list(episodes) == SEEDS
    for seed in SEEDS:
        _assert_same(episodes[seed], reference[seed])


def test_two_workers_collect_the_same_episodes_as_one(reference, reference_evidence, multi_runs):
    for workers in (1, 2):
        assert list(multi_runs[workers]) == SEEDS  # each seed once, in seed order
    outcomes = {w: [(bool(ep["next", "success"].any()), ep.shape[0]) for ep in multi_runs[w].values()] for w in (1, 2)}
    expected = [(bool(reference[s]["next", "success"].any()), reference[s].shape[0]) for s in SEEDS]
    assert outcomes[1] == outcomes[2] == expected
    assert expected == [(True, 6), (True, 5), (True, 5), (True, 5), (True, 6)]  # the point expert reaches every cube
    for seed in SEEDS:
        _assert_same(multi_runs[1][seed], reference_evidence[seed])
        _assert_same(multi_runs[2][seed], reference_evidence[seed])
        assert torch.equal(multi_runs[2][seed]["action"], reference[seed]["action"])
        assert torch.equal(multi_runs[2][seed]["next", "observation", "image"],
                           reference[seed]["next", "observation", "image"])
        captions = multi_runs[2][seed].get(schema.CAPTION_KEY).tolist()
        assert captions == reference_evidence[seed].get(schema.CAPTION_KEY).tolist() and any(captions)


def test_killed_worker_is_replaced(reference):
    collector = SeededCollector(MAKE, SEEDS, workers=2, backend="multi", expert={}, frames_per_worker=2, restarts=1)
    got = {}
    with collector:
        for seed, episode in collector:
            if not got:
                os.kill(collector.worker_pids()[1], signal.SIGKILL)
            assert seed not in got  # never handed back twice
            got[seed] = episode
    assert collector.restarted == 1
    assert sorted(got) == SEEDS
    for seed in SEEDS:
        _assert_same(got[seed], reference[seed])


def test_killed_worker_stops_collect_and_rerun_resumes(tmp_path, reference, monkeypatch):
    """SIGKILL a worker after the first stored episode: clear error; the same command resumes; each seed once."""
    import multiprocessing

    from talker_rl.data import _demos
    from talker_rl.data._demos import load_episode, read_manifest

    config = dict(env="testing:point", episodes=len(SEEDS), seed=SEEDS[0], out=str(tmp_path / "demos"),
                  image_size=16, max_steps=HORIZON, videos=0, logger="none", collector="multi", workers=2,
                  frames_per_worker=2)
    write = _demos.DemoWriter.write_episode
    calls = []

    def write_then_kill(self, index, trajectory):
        record = write(self, index, trajectory)
        calls.append(index)
        if len(calls) == 1:
            os.kill(multiprocessing.active_children()[0].pid, signal.SIGKILL)
        return record

    monkeypatch.setattr(_demos.DemoWriter, "write_episode", write_then_kill)
    with pytest.raises(WorkerDiedError, match="Run the same command again to play only the missing episodes"):
        collect(CollectConfig(**config), progress=False)
    first = len(calls)
    assert 1 <= first < len(SEEDS)
    monkeypatch.setattr(_demos.DemoWriter, "write_episode", write)
    summary = collect(CollectConfig(**config), progress=False)
    assert summary["new_episodes"] == len(SEEDS) - first
    manifest = read_manifest(tmp_path / "demos")
    assert [r["index"] for r in manifest["episodes"]] == list(range(len(SEEDS)))
    assert [r["seed"] for r in manifest["episodes"]] == SEEDS
    assert sorted(p.name for p in (tmp_path / "demos" / "episodes").iterdir()) == [
        f"ep_{i:06d}" for i in range(len(SEEDS))]
    for index, seed in enumerate(SEEDS):
        stored = load_episode(tmp_path / "demos", index).exclude("episode")
        _assert_same(stored, reference[seed])


@pytest.mark.slow  # ray.init and two actors: 30-45 s on a loaded 2-core machine
@pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                    reason="Ray is not installed (pip install talker_rl[distributed])")
def test_ray_two_workers_same_episodes(reference):
    import ray

    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as error:  # noqa: BLE001 - a machine where Ray cannot start
        pytest.skip(f"Ray cannot start on this machine: {error}")
    try:
        with SeededCollector(MAKE, SEEDS, workers=2, backend="ray", expert={}, frames_per_worker=4) as c:
            episodes = c.collect()
    finally:
        ray.shutdown()
    assert list(episodes) == SEEDS
    for seed in SEEDS:
        _assert_same(episodes[seed], reference[seed])


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"workers": 0}, ValueError, "workers must be >= 1, got 0"),
        ({"workers": 2.0}, TypeError, "workers must be an int, got float"),
        ({"backend": "mpi"}, ValueError, r"Unknown backend 'mpi'. Available: \['local', 'multi', 'ray'\]"),
        ({"backend": "local", "workers": 2}, ValueError, "backend='local' runs one env in this process"),
        ({"seeds": [1, 1]}, ValueError, "seeds must be distinct"),
        ({"seeds": []}, ValueError, "seeds must hold at least one seed"),
        ({"expert": None}, ValueError, r"pass policy=<a TensorDictModule>, policy_factory=<a picklable callable"),
        ({"policy": torch.nn.Identity(), "policy_factory": torch.nn.Identity}, ValueError,
         "pass policy or policy_factory, not both"),
        ({"policy_factory": 3}, TypeError, "policy_factory must be a callable returning the policy, got int"),
        ({"exploration_type": "greedy"}, ValueError, r"Unknown exploration_type 'greedy'. Available: \['mode', "),
        ({"restarts": -1}, ValueError, "restarts must be >= 0"),
        ({"mp_start_method": "fork"}, ValueError, "Unknown mp_start_method 'fork'"),
        ({"device": "tpu"}, ValueError, "device='tpu' is not a device"),
    ],
)
def test_bad_arguments(kwargs, error, match):
    options = {"seeds": SEEDS, "expert": {}, **kwargs}
    with pytest.raises(error, match=match):
        SeededCollector(MAKE, options.pop("seeds"), **options)


def test_ray_missing_names_the_extra(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ImportError, match=r"pip install talker_rl\[distributed\]"):
        SeededCollector(MAKE, SEEDS, backend="ray", workers=2, expert={})
    with pytest.raises(ValueError, match=r"--collector ray needs Ray.*pip install talker_rl\[distributed\]"):
        CollectConfig(env="testing:point", collector="ray", workers=2, out="unused")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"workers": 0}, "workers must be >= 1, got 0"),
        ({"collector": "mpi"}, r"Unknown collector 'mpi'. Available: \['local', 'multi', 'ray'\]"),
        ({"workers": 2}, "--collector local plays the episodes in this process.*pass --collector multi"),
        ({"render_threads": -1}, "render_threads must be >= 0, got -1"),
        ({"ray_address": "auto"}, "--ray-address needs --collector ray"),
        ({"device": "tpu"}, "--device='tpu' is not a device"),
    ],
)
def test_collect_config_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CollectConfig(env="testing:point", out="unused", **kwargs)
