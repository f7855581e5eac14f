"""Evaluate a checkpoint on torchrl's collectors: the episodes of :func:`~talker_rl.evaluation.evaluate` in worker processes.

:func:`evaluate_on_collector` plays episode ``i`` of a task with env seed
``seed + i``, as :func:`~talker_rl.evaluation.evaluate` does, on a
:class:`~talker_rl.collectors.SeededCollector`: ``backend="multi"``
(torchrl's :class:`~torchrl.collectors.MultiSyncCollector`, one process per
worker), ``"ray"`` (:class:`~torchrl.collectors.distributed.RayCollector`, one
Ray actor per worker, on this machine or a Ray cluster) or ``"local"`` (one
:class:`~torchrl.collectors.Collector` in this process). What runs where:

* Each worker builds its env (the same stack as
  :func:`~talker_rl.evaluation.make_eval_env`: the base env in a
  :class:`~talker_rl.evaluation.SimFaultGuard`, the evidence pipeline of the
  checkpoint's evidence record, ``StepCounter``, ``RewardSum``,
  :class:`~talker_rl.transforms.ChunkExecution`, and
  :class:`~talker_rl.transforms.TemporalEnsembling` with
  ``temporal_ensemble``), behind :class:`~talker_rl.collectors.ScheduledSeeds`,
  which seeds each of the worker's episodes.
* Each worker builds its policy from the checkpoint *path*
  (:class:`PolicyFactory`, torchrl's ``policy_factory``): the weights are
  loaded in the worker, nothing large is pickled. The policy is the
  :class:`~talker_rl.evaluation.EvalPolicy` of ``evaluate()`` (greedy, one
  decision per outer step, the first ``replan_every`` actions of each chunk).
* The main process groups the collector's rows into episodes by their seed
  tag and turns each into the row ``evaluate()`` writes.

An episode therefore depends on its seed alone: the per-episode outcomes
(``seed``, ``success``, ``steps``, ``decisions``, ``decisions_with_evidence``,
``tool_calls``, ``fault``) equal those of ``evaluate()`` on the same seeds,
whatever ``workers`` and ``backend`` (``timing`` is wall time and differs).
``wait_steps`` no-op steps run after each reset, inside the worker
(:class:`WaitSteps`), through the evidence tools and counters, as in
``evaluate()``.

Timing: ``decision_ms`` is the mean policy forward of the episode (measured
in the worker); ``step_ms`` is the run's mean env step, from the time between
consecutive decisions of an episode less the forward (one value per task,
as ``evaluate()`` gives one per wave).

Put calls with ``backend="multi"`` under ``if __name__ == "__main__":`` (the
workers are started with ``forkserver``).
"""
from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.evaluation._rollout import FAULT_KEY, EvalPolicy, grasp_fields

__all__ = ["evaluate_on_collector", "PolicyFactory", "CollectorEvalPolicy", "WaitSteps", "episode_row",
           "DECISION_TIME_KEY", "DECISION_CLOCK_KEY", "COLLECTOR_BACKENDS"]

#: wall time of the decision's policy forward, seconds (``[*B, 1]`` float64, written by :class:`CollectorEvalPolicy`)
DECISION_TIME_KEY = "decision_time"
#: ``time.perf_counter()`` at the start of the decision, in the worker (``[*B, 1]`` float64)
DECISION_CLOCK_KEY = "decision_clock"
COLLECTOR_BACKENDS = ("multi", "ray", "local")
_FAULT_NAMES = {1: "exception", 2: "non-finite"}


class CollectorEvalPolicy(EvalPolicy):
    """:class:`~talker_rl.evaluation.EvalPolicy` that also writes its forward's wall time into the data.

    On a collector the policy lives in the worker, so the per-episode
    ``decision_ms`` of ``evaluate()`` is carried by the rows themselves:
    :data:`DECISION_TIME_KEY` (the forward, seconds) and
    :data:`DECISION_CLOCK_KEY` (``time.perf_counter()`` before it). Same
    arguments as :class:`~talker_rl.evaluation.EvalPolicy`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(lambda s: s.unsqueeze(-2).expand(*s.shape[:-1], 2, 4) * 0,
        ...                          in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")])
        >>> out = CollectorEvalPolicy(actor, caption_mode="empty", execute=1)(
        ...     TensorDict({("observation", "state"): torch.ones(4)}))
        >>> out["vla_action", "chunk"].shape, out["decision_time"].shape, bool(out["decision_time"] > 0)
        (torch.Size([1, 4]), torch.Size([1]), True)
    """

    def __init__(self, policy, **kwargs) -> None:
        super().__init__(policy, **kwargs)
        self.out_keys = [*self.out_keys, DECISION_TIME_KEY, DECISION_CLOCK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        clock = time.perf_counter()
        out = super().forward(tensordict)
        elapsed = time.perf_counter() - clock
        shape = (*tensordict.batch_size, 1)
        out.set(DECISION_TIME_KEY, torch.full(shape, elapsed, dtype=torch.float64))
        out.set(DECISION_CLOCK_KEY, torch.full(shape, clock, dtype=torch.float64))
        return out


class PolicyFactory:
    """Picklable builder of the evaluation policy, called in each collector worker: loads the checkpoint there.

    Args:
        checkpoint (str, Path or a list of them): see :func:`~talker_rl.evaluation.load_policy`.

    Keyword Args:
        caption_mode (str): ``"pipeline"``, ``"empty"`` or ``"generate"``
            (see :class:`~talker_rl.evaluation.EvalPolicy`).
        execute (int, optional): actions kept per chunk (``None``: all).
        decision_steps (int, optional): env steps per decision when a
            transform shortens the chunk (the temporal ensemble: 1).
        device (str or torch.device): where the forwards run. Default ``"cpu"``.
        torch_threads (int): ``torch.set_num_threads`` in the worker (0: leave it). Default 0.

    Examples:
        >>> import tempfile
        >>> from talker_rl.evaluation import save_policy
        >>> from talker_rl.modules import InContextVLA
        >>> path = save_policy(InContextVLA(action_dim=4, chunk_size=2, num_bins=16, state_dim=4, hidden_size=32,
        ...                                 num_layers=1, num_heads=2, image_patch_size=8, image_grid_size=2),
        ...                    tempfile.mkdtemp() + "/policy", {"kind": "bc", "evidence": None, "env": "testing:point",
        ...                                                     "image_size": [16, 16]})
        >>> policy = PolicyFactory(path, caption_mode="empty", execute=1)()
        >>> type(policy).__name__, policy.execute
        ('CollectorEvalPolicy', 1)
    """

    def __init__(
        self,
        checkpoint: str | Path | Sequence[str | Path],
        *,
        caption_mode: Literal["pipeline", "empty", "generate"] = "pipeline",
        execute: int | None = None,
        decision_steps: int | None = None,
        device: str | torch.device = "cpu",
        torch_threads: int = 0,
    ) -> None:
        # a list: the checkpoints of an ensemble (load_policy), each loaded in the worker
        self.checkpoint = str(checkpoint) if isinstance(checkpoint, (str, Path)) else [str(c) for c in checkpoint]
        self.caption_mode = caption_mode
        self.execute = execute
        self.decision_steps = decision_steps
        self.device = str(device)
        self.torch_threads = int(torch_threads)

    def __call__(self) -> CollectorEvalPolicy:
        from talker_rl.evaluation._checkpoint import load_policy

        if self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        policy = load_policy(self.checkpoint)["policy"]
        device = torch.device(self.device)
        policy.to(device)
        return CollectorEvalPolicy(policy, caption_mode=self.caption_mode, execute=self.execute,
                                   decision_steps=self.decision_steps, device=device)


class WaitSteps(Transform):
    """After each reset, step the env ``steps`` times with zero actions (clamped to the bounds): LIBERO's wait.

    Place it right before :class:`~talker_rl.transforms.ChunkExecution`: the
    no-op steps go through the transforms before it (the evidence tools run,
    ``StepCounter`` and ``RewardSum`` count them), and the reset hands the
    policy the observation after the wait (:func:`~talker_rl.evaluation.make_eval_env`'s
    ``wait_steps`` puts it there). The last no-op step restarts the decision
    timeline of every :class:`~talker_rl.transforms.KeyframeGate` before it
    (:meth:`~talker_rl.transforms.KeyframeGate.restart`): the policy's first
    decision reads a keyframe of the observation after the wait, and later
    keyframes fall on its decisions. Under a
    :class:`~talker_rl.collectors.ScheduledSeeds`, that observation's step
    tag is set to 0 (the episode's first stored row).

    Args:
        steps (int): no-op steps (0: nothing).

    Keyword Args:
        action_key (NestedKey): the base env's action. Default ``"action"``.

    Raises:
        ValueError: for ``steps < 0``.

    Examples:
        >>> from torchrl.envs import StepCounter, TransformedEnv, Compose
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16), Compose(StepCounter(), WaitSteps(3)))
        >>> int(env.reset()["step_count"])
        3
    """

    def __init__(self, steps: int, *, action_key=schema.ACTION_KEY) -> None:
        if int(steps) < 0:
            raise ValueError(f"steps must be >= 0, got {steps}.")
        super().__init__(in_keys=[], out_keys=[])
        self.steps = int(steps)
        self.action_key = action_key

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if not self.steps:
            return tensordict_reset
        parent = self.parent
        spec = parent.full_action_spec[self.action_key]
        space = getattr(spec, "space", None)
        noop = spec.zero()
        if space is not None and hasattr(space, "low"):
            noop = noop.clamp(space.low, space.high)
        gates = _gates(parent.transform)
        td = tensordict_reset
        for step in range(self.steps):
            if step == self.steps - 1:
                # the policy's decisions start after the wait: the last no-op step restarts each gate's
                # decision timeline, so the first decision is a keyframe with fresh evidence and the
                # later keyframes fall on the policy's decisions (not on steps counted from the reset)
                for gate in gates:
                    td = gate.restart(td)
            td = parent.step(td.set(self.action_key, noop.clone()))
            td = parent.step_mdp(td)
            if bool(td.get(schema.DONE_KEY, torch.zeros(1, dtype=torch.bool)).any()):
                break  # the episode ended during the wait: the policy's first step sees it done
        tag = td.get(schema.STEP_TAG_KEY, None)
        if tag is not None:
            # a ScheduledSeeds episode starts at step tag 0: the first row the collector stores follows the wait
            td.set(schema.STEP_TAG_KEY, torch.zeros_like(tag))
        for schedule in _schedules(parent.transform):
            schedule.mark_episode_start()  # the wait is part of the reset, not steps of the episode
        return td.exclude(self.action_key)


def _instances(transform, cls) -> list:
    """The instances of ``cls`` in a transform (nested ``Compose`` s included), in order."""
    from torchrl.envs import Compose

    if isinstance(transform, cls):
        return [transform]
    if isinstance(transform, Compose):
        return [found for inner in transform.transforms for found in _instances(inner, cls)]
    return []


def _gates(transform) -> list:
    """The :class:`~talker_rl.transforms.KeyframeGate` s in a transform."""
    from talker_rl.transforms import KeyframeGate

    return _instances(transform, KeyframeGate)


def _schedules(transform) -> list:
    """The :class:`~talker_rl.collectors.ScheduledSeeds` in a transform."""
    from talker_rl.collectors import ScheduledSeeds

    return _instances(transform, ScheduledSeeds)


class _GuardedBase:
    """Picklable base-env factory: the task env in a :class:`~talker_rl.evaluation.SimFaultGuard` (the fault policy)."""

    def __init__(self, make_base) -> None:
        self.make_base = make_base

    def __call__(self):
        from talker_rl.evaluation._rollout import SimFaultGuard

        return SimFaultGuard(self.make_base())


class _EvalTransforms:
    """Picklable builder of a worker's transforms after the seed schedule: the stack of ``make_eval_env``."""

    def __init__(self, evidence_config: dict | None, instructions: str, wait_steps: int,
                 ensemble: tuple[int, float] | None, occlude: dict | None = None) -> None:
        self.evidence_config = evidence_config
        self.instructions = instructions
        self.occlude = occlude
        self.wait_steps = int(wait_steps)
        self.ensemble = ensemble

    def __call__(self) -> list:
        from torchrl.envs import RewardSum, StepCounter

        from talker_rl.evaluation._evaluate import _worker_transforms
        from talker_rl.transforms import ChunkExecution

        # the evidence (held-out instructions, occlusion) exactly as evaluate() builds them
        parts = _worker_transforms(self.evidence_config, self.instructions, self.occlude)
        parts += [StepCounter(), RewardSum()]
        if self.wait_steps:
            parts.append(WaitSteps(self.wait_steps))
        parts.append(ChunkExecution())
        if self.ensemble is not None:
            from talker_rl.transforms import TemporalEnsembling

            chunk_size, coeff = self.ensemble
            parts.append(TemporalEnsembling(chunk_size, coeff=coeff))
        return parts


def episode_row(episode: TensorDictBase, seed: int, *, wait_steps: int = 0) -> dict:
    """The per-episode row of ``evaluate()`` from one collected episode (outer steps ``[T]``, one per decision).

    Args:
        episode (TensorDictBase): the episode as :class:`~talker_rl.collectors.SeededCollector` hands it back.
        seed (int): its seed.

    Keyword Args:
        wait_steps (int): no-op steps played after the reset (not counted in ``steps``).

    Returns:
        ``{"seed", "success", "steps", "decisions", "decisions_with_evidence",
        "tool_calls", "timing": {"decision_ms"}, "fault", "first_grasp_slot",
        "first_grasp_distance"}`` (``step_ms`` is added per task by
        :func:`evaluate_on_collector`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ep = TensorDict({("eval", "evidence_read"): torch.tensor([[True], [False]]),
        ...                  "decision_time": torch.tensor([[0.002], [0.004]], dtype=torch.float64),
        ...                  ("next", "done"): torch.tensor([[False], [True]]),
        ...                  ("next", "step_count"): torch.tensor([[2], [3]]),
        ...                  ("next", "episode_reward"): torch.tensor([[0.0], [1.0]])}, batch_size=[2])
        >>> row = episode_row(ep, 7)
        >>> row["success"], row["steps"], row["decisions"], row["decisions_with_evidence"], row["timing"]
        (True, 3, 2, 1, {'decision_ms': 3.0})
    """
    nxt = episode.get("next")
    done = nxt.get(schema.DONE_KEY).reshape(episode.shape[0], -1).any(-1)
    ends = done.nonzero()
    last = int(ends[0]) if len(ends) else episode.shape[0] - 1
    steps = int(nxt.get("step_count")[last].reshape(-1)[0]) - int(wait_steps)
    code = nxt.get(FAULT_KEY, None)
    code = None if code is None else int(code[last].reshape(-1)[0])
    fault = None if not code else _FAULT_NAMES.get(code, "fault")
    calls = nxt.get(schema.TOOL_CALLS_KEY, None)
    read = episode.get(schema.EVIDENCE_READ_KEY)[: last + 1]
    spent = episode.get(DECISION_TIME_KEY, None)
    decision_ms = 0.0 if spent is None else 1000.0 * float(spent[: last + 1].sum()) / (last + 1)
    return {
        "seed": int(seed),
        "success": fault is None and bool(nxt.get("episode_reward")[last].reshape(-1)[0].item() > 0),
        "steps": steps,
        "decisions": last + 1,
        "decisions_with_evidence": int(read.sum()),
        "tool_calls": {name: 0 for name in schema.TOOL_NAMES} if calls is None
        else {name: int(v) for name, v in zip(schema.TOOL_NAMES, calls[last].reshape(-1).tolist())},
        "timing": {"decision_ms": decision_ms},
        "fault": fault,
        **grasp_fields(nxt[: last + 1]),
    }


def _env_time(episode: TensorDictBase) -> tuple[float, int]:
    """Seconds of env stepping between the episode's decisions and the env steps they cover."""
    clock = episode.get(DECISION_CLOCK_KEY, None)
    spent = episode.get(DECISION_TIME_KEY, None)
    if clock is None or spent is None or episode.shape[0] < 2:
        return 0.0, 0
    clock, spent = clock.reshape(-1), spent.reshape(-1)
    # decision k's env steps run between its forward and decision k + 1's: all but the last decision's are timed
    counts = episode.get(("next", "step_count")).reshape(episode.shape[0], -1)[:, 0]
    seconds = float((clock[1:] - clock[:-1] - spent[:-1]).clamp_min(0).sum())
    return seconds, int(counts[-2]) - int(episode.get("step_count").reshape(-1)[0])


def evaluate_on_collector(
    checkpoint: str | Path | Sequence[str | Path],
    *,
    env: str = "",
    episodes: int = 10,
    seed: int = 10000,
    workers: int = 1,
    backend: Literal["multi", "ray", "local"] = "multi",
    max_steps: int = 0,
    wait_steps: int = 0,
    replan_every: int = 0,
    temporal_ensemble: float | None = None,
    evidence: Literal["auto", "pipeline", "none"] = "auto",
    evidence_overrides: Mapping[str, Any] | None = None,
    instructions: Literal["env", "heldout"] = "env",
    occlude_target: bool = False,
    occlude_margin: int = 2,
    occlude_fill: Literal["median", "interpolate"] = "median",
    image_size: int = 0,
    device: str = "cpu",
    frames_per_worker: int = 16,
    render_threads: int = 1,
    torch_threads: int = 1,
    restarts: int = 0,
    ray_address: str | None = None,
    mp_start_method: str = "forkserver",
    out: str | Path | None = None,
    progress: bool = True,
    keep_rollouts: bool = False,
) -> dict:
    """Evaluate a checkpoint over seeded episodes on torchrl's collectors (see the module docstring).

    Args:
        checkpoint: see :func:`~talker_rl.evaluation.load_policy` (a list: an ensemble of its policies).

    Keyword Args:
        env (str): env name(s), comma-separated (default: the training env of the evidence record).
        episodes (int): episodes per task; episode ``i`` uses seed ``seed + i``. Default 10.
        seed (int): base seed. Default 10000.
        workers (int): collector workers (processes or Ray actors); the episodes do not depend on it. Default 1.
        backend (str): ``"multi"`` (default), ``"ray"`` or ``"local"`` (``workers`` 1).
        max_steps, wait_steps, replan_every, temporal_ensemble, evidence,
            evidence_overrides, instructions, occlude_target, occlude_margin,
            occlude_fill, image_size: as :func:`~talker_rl.evaluation.evaluate`.
        device (str): the policy's device in each worker (:func:`talker_rl._device.resolve_device`).
        frames_per_worker (int): outer steps (decisions) per worker per collector batch. Default 16.
        render_threads (int): llvmpipe threads per worker (``LP_NUM_THREADS``; 0: leave it). Default 1.
        torch_threads (int): torch threads per worker (0: leave it). Default 1.
        restarts (int): rebuild the workers after one died, at most this often
            (the missing episodes are replayed from their start). Default 0.
        ray_address (str, optional): an existing Ray cluster (``"auto"``,
            ``"HOST:PORT"``); ``None`` starts a local one.
        mp_start_method (str): ``"forkserver"`` (default) or ``"spawn"`` (``backend="multi"``).
        out (str | Path, optional): write ``results.json`` here.
        progress (bool): tqdm bar per task.
        keep_rollouts (bool): also return ``"rollouts"``: ``{task: {seed: TensorDict}}``
            (the collected outer steps, with the executed chunks; not written to ``results.json``).

    Returns:
        The dict of ``evaluate()`` (``checkpoint``, ``kind``, ``protocol``
        (with ``collector`` and ``workers``), ``tasks``, ``episodes``,
        ``table``, ``videos`` (always empty: the frames stay in the workers),
        ``seconds``), plus ``rollouts`` with ``keep_rollouts``.

    Raises:
        ValueError: for ``workers < 1``, an unknown ``backend``,
            ``backend="local"`` with ``workers > 1``, ``episodes < 1``,
            ``wait_steps < 0``, and every error of :func:`~talker_rl.evaluation.evaluate`'s
            checkpoint, env and option checks.
        ImportError: for ``backend="ray"`` without Ray.
        WorkerDiedError: a worker died and ``restarts`` are spent.

    Examples:
        >>> results = evaluate_on_collector("runs/quickstart/in-context", env="robosuite:Lift", episodes=4,
        ...                                 workers=2)  # doctest: +SKIP
        >>> [row["seed"] for row in results["episodes"]]  # doctest: +SKIP
        [10000, 10001, 10002, 10003]
    """
    from tqdm.auto import tqdm

    from talker_rl.collectors import SeededCollector, check_ray
    from talker_rl.envs import make_env
    from talker_rl.evaluation._evaluate import _check_compatible, _prepare, _TaskEnv
    from talker_rl.evaluation._stats import format_summary_table, summarize_task

    start_time = time.perf_counter()
    if isinstance(workers, bool) or not isinstance(workers, int):
        raise TypeError(f"workers must be an int, got {type(workers).__name__} ({workers!r}).")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}; pass 1 to play every episode in one worker.")
    if backend not in COLLECTOR_BACKENDS:
        raise ValueError(f"Unknown backend {backend!r}. Available: {list(COLLECTOR_BACKENDS)}.")
    if backend == "local" and workers > 1:
        raise ValueError(
            f"backend='local' runs one env in this process, got workers={workers}; use backend='multi' "
            "(or 'ray') for several workers."
        )
    if backend == "ray":
        check_ray()
    setup = _prepare(checkpoint, env=env, episodes=episodes, wait_steps=wait_steps, max_steps=max_steps,
                     replan_every=replan_every, temporal_ensemble=temporal_ensemble, evidence=evidence,
                     evidence_overrides=evidence_overrides, instructions=instructions, image_size=image_size,
                     device=device, occlude_target=occlude_target, occlude_margin=occlude_margin,
                     occlude_fill=occlude_fill)
    device, loaded, names, mode, policy = setup.device, setup.loaded, setup.names, setup.mode, setup.policy
    size, execute, evidence_config = setup.size, setup.execute, setup.evidence_config
    ensemble = None if temporal_ensemble is None else (policy.chunk_size, float(temporal_ensemble))
    factory = PolicyFactory(loaded.get("members") or loaded["path"], caption_mode=mode,
                            execute=None if temporal_ensemble is not None else execute,
                            decision_steps=1 if temporal_ensemble is not None else None, device=device,
                            torch_threads=torch_threads)
    protocol = {
        **setup.protocol(episodes=episodes, seed=seed, max_steps=max_steps, wait_steps=wait_steps,
                         temporal_ensemble=temporal_ensemble, instructions=instructions),
        "collector": backend,
        "workers": int(workers),
        "device": str(device),
        "greedy": True,
    }
    out = None if out is None else Path(out)
    tasks: dict[str, dict] = {}
    records: list[dict] = []
    rollouts: dict[str, dict] = {}
    seeds = [int(seed) + i for i in range(int(episodes))]
    for name in names:
        probe = make_env(name, **({"image_size": size} if size else {}))
        try:
            _check_compatible(loaded, probe, name)
            horizon = int(max_steps) or probe.max_episode_steps
        finally:
            probe.close()
        make_base = _GuardedBase(_TaskEnv(name, size, horizon + int(wait_steps)))
        collector = SeededCollector(
            make_base, seeds, workers=workers, backend=backend, policy_factory=factory,
            transforms=_EvalTransforms(evidence_config, instructions, int(wait_steps), ensemble, setup.occlude),
            frames_per_worker=frames_per_worker, render_threads=render_threads, torch_threads=torch_threads,
            restarts=restarts, ray_address=ray_address, mp_start_method=mp_start_method,
        )
        collected: dict[int, TensorDictBase] = {}
        bar = tqdm(total=len(seeds), desc=f"eval {name} ({backend} x{workers})", unit="episode",
                   disable=not progress)
        try:
            for episode_seed, episode in collector:
                collected[episode_seed] = episode
                bar.update(1)
        finally:
            bar.close()
            collector.shutdown()
        rows = [episode_row(collected[s], s, wait_steps=int(wait_steps)) for s in seeds]
        spent = [_env_time(collected[s]) for s in seeds]
        step_ms = 1000.0 * sum(s for s, _ in spent) / max(sum(n for _, n in spent), 1)
        for row in rows:
            row["timing"]["step_ms"] = step_ms
        rows = [{"task": name, "episode": i, **row} for i, row in enumerate(rows)]
        tasks[name] = summarize_task(rows)
        records += rows
        if keep_rollouts:
            rollouts[name] = {s: collected[s] for s in seeds}
    results = {
        "checkpoint": loaded["path"],
        "kind": loaded["kind"],
        "protocol": protocol,
        "tasks": tasks,
        "episodes": records,
        "table": format_summary_table(tasks),
        "videos": [],
        "seconds": time.perf_counter() - start_time,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(results, indent=1))
    if keep_rollouts:
        results["rollouts"] = rollouts
    return results
