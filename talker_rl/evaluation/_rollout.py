"""Seeded evaluation episodes through torchrl envs: ``SerialEnv`` / ``ParallelEnv`` + :class:`~talker_rl.transforms.ChunkExecution` + ``env.rollout``.

Each worker env is ``TransformedEnv(base, Compose(*evidence, StepCounter(),
RewardSum(), ChunkExecution()))``: the evidence pipeline (when given) runs on
every env step, one outer step of the rollout is one policy decision whose
chunk is executed open loop, and the step counter and the reward sum (reward
= success of the step) give the episode's length and outcome. The
``num_envs`` workers of a :class:`~torchrl.envs.SerialEnv` (``backend=
"serial"``, one process) or of a :class:`~torchrl.envs.ParallelEnv`
(``backend="parallel"``, one process per worker) play the episodes in
waves: before each wave, worker ``j`` alone is seeded with its episode's
seed (``env[j].set_seed(seed)``, a view on that worker, which reaches the
worker process for ``ParallelEnv``), so episode ``i`` always uses seed
``seeds[i]`` whatever ``num_envs`` and the backend are. The evidence
transforms derive their episode seed (:class:`~talker_rl.transforms.EpisodeSeed`)
from the reset observation the seeded env draws, so their noise follows the
episode seed too. The policy runs in the calling process and is applied row
by row (:class:`EvalPolicy`), so each episode's actions do not depend on the
other rows of the batch: ``num_envs`` and the backend change the wall time,
never the episodes.

Fault policy: every worker's base env is wrapped in a :class:`SimFaultGuard`
(``make_eval_env(fault_guard=True)``, the default). A simulator step that
raises, or returns a non-finite value in any floating-point entry (NaN, inf:
an unstable simulation), ends *that worker's* episode at that step: the step
returns the last valid observation with ``done = terminated = True``, zero
reward and ``success = False``, and ``"sim_fault"`` set to
:data:`FAULT_EXCEPTION` or :data:`FAULT_NON_FINITE`; the worker's inner env is
not stepped again until the next reset (the next wave re-seeds and resets
it). The other workers of the batch go on untouched. :func:`run_episodes`
counts such an episode as failed (``success`` False), reports it in its row
(``"fault"``: ``"exception"`` / ``"non-finite"``, ``None`` otherwise) and logs
a warning naming the episode and the seed; the worker logs the exception
itself. Errors outside the simulator step (the policy, a bad chunk, the
evidence transforms' documented errors) are not caught.

``ParallelEnv`` workers are started with ``mp_start_method`` (default
``"forkserver"``: ``fork`` can deadlock once the process holds an EGL / CUDA
context, ``spawn`` re-imports everything per worker); the worker factory is
sent to them with cloudpickle, so the base-env factory must not capture large
objects (a policy). Close the env (``env.close()``) when done; the workers
exit with it.

The policy is any ``TensorDictModule`` writing an action chunk
``[*B, H, A]`` at ``chunk_key`` (``InContextVLA``, a torchrl or
LeRobot-wrapped policy, ...); one that writes a single action ``[*B, A]`` is
executed as a chunk of one.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from tensordict import NonTensorData, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "EvalPolicy",
    "StepRecorder",
    "SimFaultGuard",
    "make_eval_env",
    "run_episodes",
    "grasp_fields",
    "EVIDENCE_READ_KEY",
    "FAULT_KEY",
    "FAULT_EXCEPTION",
    "FAULT_NON_FINITE",
]

_log = logging.getLogger("talker_rl")

#: Observation entry of :class:`SimFaultGuard` (uint8 ``[*B, 1]``): 0 no fault, else the fault code.
FAULT_KEY = "sim_fault"
#: The simulator step raised.
FAULT_EXCEPTION = 1
#: The simulator step returned a NaN or an infinity.
FAULT_NON_FINITE = 2
_FAULT_NAMES = {FAULT_EXCEPTION: "exception", FAULT_NON_FINITE: "non-finite"}


def _non_finite(td: TensorDictBase) -> list[str]:
    """The floating-point entries of ``td`` holding a NaN or an infinity."""
    bad = []
    for key, value in td.items(include_nested=True, leaves_only=True):
        if isinstance(value, torch.Tensor) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            bad.append("/".join(key) if isinstance(key, tuple) else str(key))
    return bad


class SimFaultGuard(EnvBase):
    """Wraps a simulator env so that a failing step ends the episode instead of the process (the fault policy).

    A ``_step`` of the wrapped env that raises (any ``Exception``) or returns
    a non-finite floating-point value is replaced by a terminal step: the
    last valid observation, ``done`` and ``terminated`` True (the rest of the
    done spec, ``success`` included, False), zero reward, and
    :data:`FAULT_KEY` set to :data:`FAULT_EXCEPTION` or
    :data:`FAULT_NON_FINITE`. Until the next reset the wrapped env is not
    stepped again. ``faults`` counts the faults of this guard.

    Args:
        env (EnvBase): the simulator env (unbatched or batched).

    Examples:
        >>> from talker_rl.testing import FaultyPointEnv
        >>> env = SimFaultGuard(FaultyPointEnv(image_size=16, fail_seed=3, fail_step=2, mode="nan"))
        >>> _ = env.set_seed(3)
        >>> td = env.rollout(5)
        >>> td.shape[0], int(td["next", "sim_fault"][-1]), bool(td["next", "done"][-1])
        (2, 2, True)
    """

    def __init__(self, env: EnvBase) -> None:
        from torchrl.data import Unbounded

        super().__init__(device=env.device, batch_size=env.batch_size)
        self.env = env
        self.full_action_spec = env.full_action_spec.clone()
        self.full_reward_spec = env.full_reward_spec.clone()
        self.full_done_spec = env.full_done_spec.clone()
        self.full_state_spec = env.full_state_spec.clone()
        observation = env.full_observation_spec.clone()
        observation[FAULT_KEY] = Unbounded(shape=(*env.batch_size, 1), dtype=torch.uint8, device=env.device)
        self.full_observation_spec = observation
        self._last: TensorDictBase | None = None
        self._faulted = 0
        self.faults = 0

    def __getattr__(self, name: str):
        # simulator attributes (max_episode_steps, image_size, ...) of the wrapped env
        try:
            return super().__getattr__(name)  # nn.Module: the wrapped env is a submodule
        except AttributeError:
            env = self.__dict__.get("_modules", {}).get("env")
            if env is None or name.startswith("_"):
                raise
            return getattr(env, name)

    def _set_seed(self, seed: int | None):
        return self.env._set_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = self.env._reset(tensordict, **kwargs)
        out.set(FAULT_KEY, torch.zeros((*self.batch_size, 1), dtype=torch.uint8, device=self.device))
        self._faulted = 0
        self._last = out.select(*self.observation_keys, strict=False).clone()
        return out

    def _fault_step(self) -> TensorDictBase:
        out = self.full_done_spec.zero()
        out.update(self.full_reward_spec.zero())
        for key in ("done", "terminated"):
            if key in out.keys():
                out.set(key, torch.ones_like(out.get(key)))
        if self._last is not None:
            out.update(self._last.clone())
        out.set(FAULT_KEY, torch.full((*self.batch_size, 1), self._faulted, dtype=torch.uint8, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._faulted:
            return self._fault_step()
        try:
            out = self.env._step(tensordict)
        except Exception as error:  # noqa: BLE001 - the fault policy: any simulator error ends the episode
            _log.warning("simulator step raised %s: %s; the episode ends here as failed (sim_fault=%d)",
                         type(error).__name__, error, FAULT_EXCEPTION)
            self._faulted = FAULT_EXCEPTION
        else:
            bad = _non_finite(out)
            if not bad:
                out.set(FAULT_KEY, torch.zeros((*self.batch_size, 1), dtype=torch.uint8, device=self.device))
                self._last = out.select(*self.observation_keys, strict=False).clone()
                return out
            _log.warning("simulator step returned non-finite values in %s; the episode ends here as failed "
                         "(sim_fault=%d)", ", ".join(bad), FAULT_NON_FINITE)
            self._faulted = FAULT_NON_FINITE
        self.faults += 1
        return self._fault_step()

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.env.close(raise_if_closed=False) if not self.env.is_closed else None
        super().close(raise_if_closed=raise_if_closed)

EVIDENCE_READ_KEY = schema.EVIDENCE_READ_KEY


class EvalPolicy(TensorDictModuleBase):
    """Evaluation wrapper of an acting policy: row-by-row greedy forwards, caption mode, timing.

    Args:
        policy (TensorDictModule): writes an action chunk ``[*B, H, A]`` (or an action ``[*B, A]``) at ``chunk_key``.

    Keyword Args:
        caption_mode (str): ``"pipeline"`` (read the env's captions),
            ``"empty"`` (every caption ``""``: a plain VLA) or ``"generate"``
            (the policy writes its own evidence at ``generated_caption_key``).
        execute (int, optional): keep the first ``execute`` actions of each chunk (``None``: all).
        decision_steps (int, optional): env steps one decision executes when a
            transform after the chunk execution shortens the chunk (a
            :class:`~talker_rl.transforms.TemporalEnsembling`: 1); ``None``
            (default): the (cut) chunk length. :func:`run_episodes` sizes the
            rollouts with it.
        chunk_key (NestedKey): the policy's output. Defaults to ``("vla_action", "chunk")``.
        caption_key, generated_caption_key (NestedKey): evidence keys.
        device (torch.device, optional): run the policy's forwards there (the
            inputs are moved to it, the chunk comes back to the CPU); ``None``:
            where the inputs are.

    Rows whose ``"done"`` is set are not evaluated (they are not stepped).
    ``times`` collects the wall time of each row forward (seconds) and
    ``decisions`` the number of forwards, per row of the last batch;
    :meth:`reset_timing` clears them, :meth:`warm_up` runs one untimed forward.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> actor = TensorDictModule(lambda s: s.unsqueeze(-2).expand(*s.shape[:-1], 2, 4) * 0,
        ...                          in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")])
        >>> wrapped = EvalPolicy(actor, caption_mode="empty", execute=1)
        >>> out = wrapped(TensorDict({("observation", "state"): torch.ones(3, 4)}, batch_size=[3]))
        >>> out["vla_action", "chunk"].shape, wrapped.decisions
        (torch.Size([3, 1, 4]), [1, 1, 1])
    """

    def __init__(
        self,
        policy,
        *,
        caption_mode: Literal["pipeline", "empty", "generate"] = "pipeline",
        execute: int | None = None,
        decision_steps: int | None = None,
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        caption_key: NestedKey = schema.CAPTION_KEY,
        generated_caption_key: NestedKey = schema.GENERATED_CAPTION_KEY,
        device: torch.device | None = None,
    ) -> None:
        super().__init__()
        if caption_mode not in ("pipeline", "empty", "generate"):
            raise ValueError(f"Unknown caption_mode {caption_mode!r}. Available: ['pipeline', 'empty', 'generate'].")
        if execute is not None and int(execute) < 1:
            raise ValueError(f"execute must be >= 1 or None, got {execute}.")
        self.policy = policy
        self.caption_mode = caption_mode
        self.execute = None if execute is None else int(execute)
        if decision_steps is not None and int(decision_steps) < 1:
            raise ValueError(f"decision_steps must be >= 1 or None, got {decision_steps}.")
        self.decision_steps = None if decision_steps is None else int(decision_steps)
        self.chunk_key = chunk_key
        self.caption_key = caption_key
        self.generated_caption_key = generated_caption_key
        self.in_keys = list(policy.in_keys)
        self.device = None if device is None else torch.device(device)
        self.out_keys = [chunk_key, EVIDENCE_READ_KEY]
        self.times: list[float] = []
        self.decisions: list[int] = []

    def reset_timing(self, rows: int) -> None:
        self.times = [0.0] * rows
        self.decisions = [0] * rows

    def _act(self, row: TensorDictBase) -> tuple[torch.Tensor, bool]:
        keys = [k for k in self.policy.in_keys if k in row.keys(include_nested=True)]
        data = row.select(*keys).clone().unsqueeze(0)
        if self.caption_mode == "empty":
            data.set(self.caption_key, NonTensorData("", batch_size=[1]))
        if self.device is not None:
            data = data.to(self.device)
        with torch.no_grad():
            out = self.policy(data)
        chunk = out.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(
                f"the policy {type(self.policy).__name__} wrote nothing at {self.chunk_key!r}; pass chunk_key=<the "
                "key of its action chunk [*B, H, A]>."
            )
        chunk = chunk[0].to(row.device or "cpu") if self.device is not None else chunk[0]
        if chunk.ndim == 1:
            chunk = chunk.unsqueeze(0)  # a single action: a chunk of one
        if self.caption_mode == "generate":
            text = out.get(self.generated_caption_key, None)
            text = getattr(text, "data", text)
            text = text[0] if isinstance(text, list) else text
            read = bool(text)
        elif self.caption_mode == "pipeline":
            caption = row.get(self.caption_key, "")
            read = bool(getattr(caption, "data", caption))
        else:
            read = False
        return chunk, read

    def warm_up(self, tensordict: TensorDictBase) -> torch.Tensor:
        """One untimed forward on the first row (warm-up excluded from the latency); returns its chunk."""
        row = tensordict[(0,) * tensordict.batch_dims] if tensordict.batch_dims else tensordict
        return self._act(row)[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        rows = tensordict.reshape(-1) if tensordict.batch_dims else tensordict.unsqueeze(0)
        if len(self.times) != rows.shape[0]:
            self.reset_timing(rows.shape[0])
        done = rows.get(schema.DONE_KEY, None)
        chunks, flags = [], []
        for index in range(rows.shape[0]):
            if done is not None and bool(done[index].any()):
                chunks.append(None)
                flags.append(False)
                continue
            start = time.perf_counter()
            chunk, read = self._act(rows[index])
            self.times[index] += time.perf_counter() - start
            self.decisions[index] += 1
            chunks.append(chunk)
            flags.append(read)
        template = next((c for c in chunks if c is not None), None)
        if template is None:  # every row is done: nothing is stepped
            return tensordict
        if self.execute is not None:
            template = template[: self.execute]
        stacked = torch.stack([
            (c[: self.execute] if self.execute is not None else c) if c is not None else torch.zeros_like(template)
            for c in chunks
        ])
        tensordict.set(self.chunk_key, stacked.reshape(*batch, *stacked.shape[1:]))
        tensordict.set(EVIDENCE_READ_KEY, torch.tensor(flags).reshape(*batch, 1))
        return tensordict


class _Recording:
    """The steps a :class:`StepRecorder` keeps, shared with its clones."""

    def __init__(self) -> None:
        self.steps: list[TensorDictBase] = []
        self.final: TensorDictBase | None = None


class StepRecorder(Transform):
    """Keep every env step of the current episode (for videos): place it before :class:`ChunkExecution`.

    ``steps`` holds the input of each step (observation, evidence, caption and
    action, ``"next"`` excluded) and ``final`` the last observation; both are
    cleared at reset.

    The inner steps of a chunk run through torchrl's ``Transform.parent`` of
    :class:`ChunkExecution`, which holds shallow clones of the transforms
    before it: the recording lives in one object that the clones share and
    that a reset clears in place, so every executed step is kept, in every
    episode (rebinding the list at reset recorded only the decision steps
    after the first episode).
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._recording = _Recording()

    @property
    def steps(self) -> list[TensorDictBase]:
        return self._recording.steps

    @property
    def final(self) -> TensorDictBase | None:
        return self._recording.final

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._recording.steps.append(tensordict.exclude("next").clone())
        self._recording.final = next_tensordict.clone()
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._recording.steps.clear()  # in place: the clones of the chunk's inner steps share the list
        self._recording.final = tensordict_reset.clone()
        return tensordict_reset


#: modules the forkserver imports once, before forking the ParallelEnv workers
FORKSERVER_PRELOAD = ("torch", "torchrl.envs", "talker_rl.envs", "talker_rl.transforms", "talker_rl.data")

BACKENDS = ("serial", "parallel")


class _EvalWorker:
    """Builds one evaluation worker env (picklable when ``make_base`` and ``evidence`` are)."""

    def __init__(self, make_base, evidence, record: bool, workers: list | None, fault_guard: bool = True,
                 ensemble: tuple[int, float] | None = None, wait_steps: int = 0) -> None:
        self.ensemble = ensemble
        self.wait_steps = int(wait_steps)
        self.make_base = make_base
        self.evidence = evidence
        self.record = record
        self.workers = workers
        self.fault_guard = fault_guard

    def __getstate__(self) -> dict:
        # the list of built envs stays in the calling process
        return {**self.__dict__, "workers": None}

    def __call__(self):
        from torchrl.envs import Compose, RewardSum, StepCounter, TransformedEnv

        from talker_rl.transforms import ChunkExecution

        base = self.make_base()
        if self.fault_guard:
            base = SimFaultGuard(base)
        parts = list(self.evidence()) if self.evidence is not None else []
        if self.record:
            parts.append(StepRecorder())
        parts += [StepCounter(), RewardSum()]
        if self.wait_steps:
            from talker_rl.evaluation._collected import WaitSteps

            parts.append(WaitSteps(self.wait_steps))
        env = TransformedEnv(base, Compose(*parts, ChunkExecution()))
        if self.ensemble is not None:
            from talker_rl.transforms import TemporalEnsembling

            chunk_size, coeff = self.ensemble
            env.append_transform(TemporalEnsembling(chunk_size, coeff=coeff))
        if self.workers is not None:
            self.workers.append(env)
        return env


def make_eval_env(
    make_base: Callable[[], object],
    *,
    num_envs: int = 1,
    evidence: Callable[[], object] | None = None,
    record: bool = False,
    backend: Literal["serial", "parallel"] = "serial",
    mp_start_method: str = "forkserver",
    fault_guard: bool = True,
    temporal_ensemble: tuple[int, float] | None = None,
    wait_steps: int = 0,
):
    """A batched env of ``num_envs`` evaluation workers (see the module docstring).

    Args:
        make_base (callable): builds one base env (called once per worker,
            in the worker's process for ``backend="parallel"``).

    Keyword Args:
        num_envs (int): workers.
        evidence (callable, optional): builds the evidence transforms of a
            worker (e.g. ``functools.partial(build_evidence, config)``); ``None``: no tool runs.
        record (bool): add a :class:`StepRecorder` to every worker (videos;
            ``backend="serial"`` only: the recorders must live in this process).
        backend (str): ``"serial"`` (:class:`~torchrl.envs.SerialEnv`, one
            process) or ``"parallel"`` (:class:`~torchrl.envs.ParallelEnv`,
            one process per worker). The episodes do not depend on it.
        mp_start_method (str): start method of the ``ParallelEnv`` workers
            (``"forkserver"`` or ``"spawn"``; ``"fork"`` can deadlock after
            an EGL / CUDA context exists). With ``"forkserver"``, the modules
            of :data:`FORKSERVER_PRELOAD` are preloaded in the fork server
            (``multiprocessing.set_forkserver_preload``, effective when the
            fork server is not running yet).
        fault_guard (bool): wrap each base env in a :class:`SimFaultGuard`
            (the fault policy of the module docstring). Default ``True``.
        temporal_ensemble (tuple, optional): ``(chunk_size, coeff)``: append a
            :class:`~talker_rl.transforms.TemporalEnsembling` after the chunk
            execution (the policy then writes its whole chunk at every step).
        wait_steps (int): no-op steps after every reset, in the worker
            (:class:`~talker_rl.evaluation.WaitSteps`, before the chunk
            execution): the tools run and ``step_count`` counts them, the
            reset returns the observation after them, and the keyframe gates
            start their decision timeline there. Default 0.

    Returns:
        ``(env, workers)``: the batched env and the list of the envs its
        factory built in this process (``SerialEnv``: the metadata env
        first, then the workers, filled when the env starts;
        ``ParallelEnv``: empty, the workers live in their processes).

    Raises:
        ValueError: for ``num_envs < 1``, ``wait_steps < 0``, an unknown ``backend`` or
            ``mp_start_method``, or ``record=True`` with ``backend="parallel"``.
    """
    import multiprocessing

    from torchrl.envs import ParallelEnv, SerialEnv

    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    if int(wait_steps) < 0:
        raise ValueError(f"wait_steps must be >= 0, got {wait_steps}.")
    if backend not in BACKENDS:
        raise ValueError(f"Unknown backend {backend!r}. Available: {list(BACKENDS)}.")
    if backend == "parallel":
        methods = multiprocessing.get_all_start_methods()
        if mp_start_method not in methods:
            raise ValueError(f"Unknown mp_start_method {mp_start_method!r}. Available here: {methods}.")
        if record:
            raise ValueError(
                "record=True needs backend='serial': the StepRecorder of a ParallelEnv worker lives in the worker's "
                "process, out of reach of on_episode; use backend='serial' for videos."
            )
        if mp_start_method == "forkserver":
            multiprocessing.set_forkserver_preload(list(FORKSERVER_PRELOAD))
        return ParallelEnv(int(num_envs), _EvalWorker(make_base, evidence, False, None, fault_guard, temporal_ensemble,
                                                      wait_steps), mp_start_method=mp_start_method), []
    workers: list = []
    return SerialEnv(int(num_envs), _EvalWorker(make_base, evidence, record, workers, fault_guard,
                                                    temporal_ensemble, wait_steps)), workers


def _value(td: TensorDictBase, key, index):
    value = td.get(key, None)
    return None if value is None else value[index]


def grasp_fields(observations: TensorDictBase) -> dict:
    """``{"first_grasp_slot", "first_grasp_distance"}`` of an episode's observations ``[T]`` (one per decision,
    after it): :func:`~talker_rl.evaluation._stats.first_grasp`; both ``None`` when the gripper never closed or
    the env writes no grip sites, gripper state or object positions."""
    from talker_rl.evaluation._stats import first_grasp

    values = [observations.get(key, None) for key in (schema.EEF_POS_KEY, schema.GRIPPER_OPEN_KEY,
                                                      schema.OBJECT_POS_KEY)]
    slot = distance = None
    if all(value is not None for value in values):
        slot, distance = first_grasp(*values)
    return {"first_grasp_slot": slot, "first_grasp_distance": None if distance is None else round(distance, 4)}


def run_episodes(
    env,
    workers: list | None,
    policy: EvalPolicy,
    *,
    seeds: Sequence[int],
    max_steps: int,
    progress: Callable[[dict], None] | None = None,
    on_episode: Callable[[int, object], None] | None = None,
) -> list[dict]:
    """Play one episode per seed through ``env.rollout`` (see the module docstring).

    Args:
        env: the batched env of :func:`make_eval_env` (``SerialEnv`` or ``ParallelEnv``).
        workers (list, optional): the worker envs it built in this process
            (passed to ``on_episode``; ``None`` or empty for a ``ParallelEnv``).
        policy (EvalPolicy): the wrapped policy.

    Keyword Args:
        seeds (sequence of int): one episode per seed, in order.
        max_steps (int): policy steps per episode (the base env's horizon must allow them).
        progress (callable, optional): called with each finished episode's row.
        on_episode (callable, optional): called as ``on_episode(i, worker_env)``
            after episode ``i`` (its worker still holds its last state, e.g. a
            :class:`StepRecorder`'s steps); the worker is ``None`` when
            ``workers`` is empty (``ParallelEnv``).

    Returns:
        One row per seed: ``seed``, ``success``, ``steps`` (policy steps),
        ``decisions``, ``decisions_with_evidence``, ``tool_calls`` (per tool,
        wait steps included), ``timing`` (``decision_ms``: mean policy forward
        per decision, warm-up excluded; ``step_ms``: mean env step including
        the tools, the wave's mean), ``fault`` (``None``, or ``"exception"`` /
        ``"non-finite"`` for an episode the fault policy ended: it counts as a
        failure, see the module docstring), ``first_grasp_slot`` and
        ``first_grasp_distance`` (:func:`grasp_fields`: the object slot the
        first closed gripper was nearest to, 0 the named target, and how far, in metres).
    """
    num_envs = env.batch_size[0]
    rows: list[dict] = []
    warmed = False
    per_decision = None
    for wave in range(math.ceil(len(seeds) / num_envs)):
        wave_seeds = list(seeds[wave * num_envs : (wave + 1) * num_envs])
        if env.is_closed:
            env.start()
        # SerialEnv builds one env for its metadata first, then its workers: the running ones are the last.
        running = list(workers[-num_envs:]) if workers else [None] * num_envs
        for j in range(num_envs):
            # worker j alone (a view: for ParallelEnv the command reaches the worker's process); extra workers of
            # the last wave replay a seed of the wave and their episodes are discarded
            env[j].set_seed(int(wave_seeds[j % len(wave_seeds)]))
        td = env.reset()
        if not warmed:
            chunk = policy.warm_up(td)
            action_dim = int(env.full_action_spec[schema.ACTION_CHUNK_KEY].shape[-1])
            if chunk.shape[-1] != action_dim:
                raise ValueError(
                    f"the policy's actions have {chunk.shape[-1]} dimensions but the env takes {action_dim}; "
                    "evaluate a policy trained on this env's action space."
                )
            warmed = True
            # actions executed per decision: the (cut) chunk length
            per_decision = min(policy.execute or chunk.shape[-2], chunk.shape[-2]) if chunk.ndim > 1 else 1
            per_decision = getattr(policy, "decision_steps", None) or per_decision
        # steps before the first decision: make_eval_env's wait steps, played by the reset
        waited = td.get("step_count").reshape(num_envs, -1)[:, 0].tolist()
        tick = time.perf_counter()
        policy.reset_timing(num_envs)
        decisions = math.ceil(max_steps / per_decision) + 1
        trajectory = env.rollout(
            decisions, policy, tensordict=td, auto_reset=False, break_when_any_done=False,
            break_when_all_done=True,
        )
        elapsed = time.perf_counter() - tick - sum(policy.times)
        nxt = trajectory.get("next")
        done = nxt.get(schema.DONE_KEY).reshape(num_envs, trajectory.shape[1], -1).any(-1)
        total_steps = 0
        wave_rows = []
        for j in range(len(wave_seeds)):
            if on_episode is not None:
                on_episode(wave * num_envs + j, running[j])
            ends = done[j].nonzero()
            last = int(ends[0]) if len(ends) else trajectory.shape[1] - 1
            steps = int(nxt.get("step_count")[j, last]) - int(waited[j])
            total_steps += steps
            calls = _value(nxt, schema.TOOL_CALLS_KEY, (j, last))
            read = trajectory.get(EVIDENCE_READ_KEY)[j, : last + 1]
            made = policy.decisions[j]
            code = _value(nxt, FAULT_KEY, (j, last))
            fault = None if code is None or int(code.reshape(-1)[0]) == 0 else _FAULT_NAMES.get(
                int(code.reshape(-1)[0]), "fault")
            if fault is not None:
                _log.warning("episode %d (seed %d) failed: simulator fault (%s) after %d steps; counted as a "
                             "failure, the other episodes go on", wave * num_envs + j, int(wave_seeds[j]), fault,
                             steps)
            wave_rows.append({
                "seed": int(wave_seeds[j]),
                "success": fault is None and bool(nxt.get("episode_reward")[j, last].item() > 0),
                "steps": steps,
                "decisions": last + 1,
                "decisions_with_evidence": int(read.sum()),
                "tool_calls": {name: 0 for name in schema.TOOL_NAMES}
                if calls is None
                else {name: int(v) for name, v in zip(schema.TOOL_NAMES, calls.reshape(-1).tolist())},
                "timing": {"decision_ms": 1000.0 * policy.times[j] / max(made, 1)},
                "fault": fault,
                **grasp_fields(nxt[j, : last + 1]),
            })
        step_ms = 1000.0 * elapsed / max(total_steps, 1)
        for row in wave_rows:
            row["timing"]["step_ms"] = step_ms
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows
