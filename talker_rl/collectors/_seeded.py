"""Seeded episodes across worker processes on torchrl's collectors: the same episodes whatever the worker count.

:class:`SeededCollector` plays one episode per seed of a fixed list
``seeds = [s_0, ..., s_{N-1}]`` on ``workers`` envs and hands every episode
back once, keyed by its seed. How the set of episodes stays the same for any
``workers``:

* Worker ``w`` is given the seeds ``s_w, s_{w+W}, s_{w+2W}, ...`` (round
  robin). Its env is ``TransformedEnv(base, Compose(ScheduledSeeds(...),
  *transforms, [ExpertAction]))``, built by :class:`SeededWorkerEnv` *in the
  worker* (the evidence transforms run there too): :class:`ScheduledSeeds`
  seeds the base env with the worker's next seed before each reset that
  follows a finished episode (a reset without a step in between, such as the
  one a collector makes at start-up, re-uses the seed), and writes the
  episode's seed and step into every observation (:data:`SEED_TAG_KEY`,
  :data:`STEP_TAG_KEY`). Past its last seed a worker plays filler episodes
  tagged ``-1``.
* The main process groups the rows of the collector batches by their seed tag
  (an episode starts at the row with step tag 0 and ends at the row whose
  ``("next", "done")`` is set), drops the filler episodes and any seed not
  asked for, and stops once every seed has its episode. Rows are matched by
  their tag, never by their position in a batch, so the batch layout, the
  order in which workers finish and the backend do not matter.
* The policy acts on one env's observation at a time, so an episode depends on
  its seed alone; the tags are removed before an episode is handed back, which
  then holds the keys ``env.rollout`` gives (plus torchrl's ``"collector"``
  entries, also removed).

Scripted experts read the simulator's internal state, which lives in the
worker: a policy sent to the worker cannot reach the env instance. So the
expert runs in the env, as the transform :class:`ExpertAction`: after each
reset and each step that does not end the episode it calls the expert on the
new observation and writes the action into the observation
(:data:`EXPERT_ACTION_KEY`); the collector's policy, :class:`ExpertPolicy`,
copies it to ``"action"``. The expert is thus called exactly where
``env.rollout(policy=expert)`` calls it (once per step, after the step's
observation, never after the last step), so the episodes equal those of the
in-process path of ``talker-rl collect``.

Backends (``backend=``):

* ``"multi"``: :class:`torchrl.collectors.MultiSyncCollector`, one process
  per worker (start method ``spawn``). Synchronous rather than
  :class:`~torchrl.collectors.MultiAsyncCollector`: the seeds are dealt round
  robin, so each worker has the same number of episodes to play and lockstep
  batches keep them evenly loaded; it bounds the filler frames played after
  the last episode to one batch per worker, and its output is deterministic
  batch by batch (easier to test). Async only pays off with very unequal
  step costs, which seeded episodes of one task do not have.
* ``"ray"``: :class:`torchrl.collectors.distributed.RayCollector`, one Ray
  actor per worker (local, or the nodes of a Ray cluster with
  ``ray_address``; needs ``pip install talker_rl[distributed]``).
* ``"local"``: one :class:`torchrl.collectors.Collector` in this process
  (``workers`` must be 1): the same episodes without any process.

Threads: each worker sets ``LP_NUM_THREADS`` (llvmpipe's rendering threads)
to ``render_threads`` before it builds its env (the GL context is created
then), and torch's intra-op threads to ``torch_threads``, so ``W`` workers use
about ``W * max(render_threads, torch_threads)`` cores.

Faults: a worker process that is killed (a signal: ``SIGKILL``, the
out-of-memory killer; a Ray actor that dies) makes the collector raise
:class:`WorkerDiedError` after the episodes already handed back (none is lost: they were complete); with ``restarts=k`` the collector is
instead rebuilt up to ``k`` times for the seeds still missing (the replaced
workers replay those episodes from their start, so nothing is handed back
twice). A worker whose code raises (a bug, a broken env) stops the run with
a ``RuntimeError`` pointing at its traceback: replaying it would fail again.
Simulator errors inside a step are not caught here (wrap the base env
in :class:`~talker_rl.evaluation.SimFaultGuard` for the evaluation fault policy).
"""
from __future__ import annotations

import importlib.util
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "SEED_TAG_KEY",
    "STEP_TAG_KEY",
    "EXPERT_ACTION_KEY",
    "BACKENDS",
    "ScheduledSeeds",
    "ExpertAction",
    "ExpertPolicy",
    "SeededWorkerEnv",
    "SeededCollector",
    "WorkerDiedError",
    "worker_seeds",
    "check_ray",
]

_log = logging.getLogger("talker_rl")

# the keys live in talker_rl.schema, re-exported here
SEED_TAG_KEY = schema.SEED_TAG_KEY
STEP_TAG_KEY = schema.STEP_TAG_KEY
EXPERT_ACTION_KEY = schema.EXPERT_ACTION_KEY
BACKENDS = ("local", "multi", "ray")
_RAY_HINT = "pip install talker_rl[distributed]"


class WorkerDiedError(RuntimeError):
    """A collector worker died; the episodes handed back before are complete, the missing ones were not played."""


def check_ray() -> None:
    """Raise a clear error when Ray is not installed.

    Raises:
        ImportError: naming ``pip install talker_rl[distributed]``.

    Examples:
        >>> import importlib.util
        >>> try:
        ...     check_ray()
        ...     ok = True
        ... except ImportError:
        ...     ok = False
        >>> ok == (importlib.util.find_spec("ray") is not None)
        True
    """
    if importlib.util.find_spec("ray") is None:
        raise ImportError(
            f"backend='ray' needs Ray, which is not installed: run `{_RAY_HINT}` (or pick backend 'multi')."
        )


def worker_seeds(seeds: Sequence[int], workers: int) -> list[list[int]]:
    """The seeds of each worker: worker ``w`` plays ``seeds[w::workers]``.

    Raises:
        ValueError: for ``workers < 1``.

    Examples:
        >>> worker_seeds([10, 11, 12, 13, 14], 2)
        [[10, 12, 14], [11, 13]]
    """
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}.")
    return [list(seeds[w:: int(workers)]) for w in range(int(workers))]


def _int_spec(env):
    from torchrl.data import Unbounded

    return Unbounded(shape=(*env.batch_size, 1), dtype=torch.int64, device=env.device)


class _Schedule:
    """The schedule of a :class:`ScheduledSeeds` (shared with its clones): episode index, whether it ended, step."""

    __slots__ = ("index", "finished", "count")

    def __init__(self) -> None:
        self.index, self.finished, self.count = -1, True, 0


class ScheduledSeeds(Transform):
    """Seed the base env with ``seeds[k]`` for its ``k``-th episode and tag every observation with seed and step.

    Place it first (on the base env). Before a reset that follows a finished
    episode -- any reset after at least one step, or the first reset -- the
    schedule moves to the next seed; a reset with no step since the previous
    one re-uses the seed (so a collector's start-up reset does not skip one). Past the last seed it plays
    filler episodes, tagged ``-1``, seeded ``filler_seed + j``.

    Writes ``[*B, 1]`` int64 observations: :data:`SEED_TAG_KEY` (the episode's
    seed) and :data:`STEP_TAG_KEY` (0 at the reset, +1 per env step).

    Under an action-chunk transform placed after it
    (:class:`~talker_rl.transforms.ChunkExecution`, torchrl's ``MultiAction``)
    the inner actions of a chunk are stepped through torchrl's shallow clone of
    the transforms before the chunk transform, and when the episode ends
    inside the chunk the outer step skips this transform's ``_step``. The
    schedule therefore lives in one record shared with such clones: the end
    of the episode is seen whichever copy stepped it, and the step tag counts
    every env step (with per-instance counters the end was lost and the worker
    replayed the same seed forever).

    Args:
        seeds (sequence of int): one seed per episode, in order (may be empty: filler only).

    Keyword Args:
        env_seeds (sequence of int, optional): the seed the base env is reset
            with for each episode, when it is not the tag itself (one per
            entry of ``seeds``; may repeat: the ``M`` rollouts of a GRPO group
            share an initial state, each with its own tag). Default None
            (``env_seeds = seeds``).
        filler_seed (int): first seed of the filler episodes. Default ``2**31``.
        seed_key, step_key (NestedKey): the tag entries.

    Raises:
        ValueError: for ``env_seeds`` of another length than ``seeds``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=2), ScheduledSeeds([7, 8]))
        >>> td = env.rollout(5, break_when_any_done=False)
        >>> td["scheduled_seed"].reshape(-1).tolist(), td["scheduled_step"].reshape(-1).tolist()
        ([7, 7, 8, 8, -1], [0, 1, 0, 1, 0])
    """

    def __init__(
        self,
        seeds: Sequence[int],
        *,
        env_seeds: Sequence[int] | None = None,
        filler_seed: int = 2**31,
        seed_key: NestedKey = SEED_TAG_KEY,
        step_key: NestedKey = STEP_TAG_KEY,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[seed_key, step_key])
        self.seeds = [int(s) for s in seeds]
        if env_seeds is not None and len(env_seeds) != len(self.seeds):
            raise ValueError(
                f"env_seeds must hold one seed per episode of seeds ({len(self.seeds)}), got {len(env_seeds)}."
            )
        self.env_seeds = None if env_seeds is None else [int(s) for s in env_seeds]
        self.filler_seed = int(filler_seed)
        self.seed_key, self.step_key = seed_key, step_key
        # one mutable record, not attributes: torchrl steps the inner actions of a chunk (MultiAction,
        # ChunkExecution) through a shallow clone of the transforms before it, and skips this transform's _step
        # when the episode ended inside the chunk; the clone shares this record, so the end is never lost
        self._state = _Schedule()

    @property
    def current_seed(self) -> int:
        """The tag of the episode in progress (``-1``: filler)."""
        index = self._state.index
        return self.seeds[index] if 0 <= index < len(self.seeds) else -1

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        parent = self.parent
        if parent is None:
            raise RuntimeError("ScheduledSeeds must sit in a TransformedEnv, on the env it seeds.")
        state = self._state
        # a reset after steps starts the next episode whatever ended the last one (the base env, or a transform
        # after this one, e.g. StepCounter's truncation, whose done this transform's _step does not see)
        if state.finished or state.count > 0:
            state.index += 1
            state.finished = False
        seed = self.current_seed
        if seed < 0:
            seed = self.filler_seed + state.index - len(self.seeds)
        elif self.env_seeds is not None:
            seed = self.env_seeds[state.index]
        parent.base_env.set_seed(seed)
        state.count = 0
        return tensordict

    def mark_episode_start(self) -> None:
        """Make the current step the episode's first (step tag 0), as after a reset.

        :class:`~talker_rl.evaluation.WaitSteps` calls it after its no-op
        steps inside a reset: a reset that follows only those steps still
        re-uses the seed.
        """
        self._state.count = 0

    def _tag(self, td: TensorDictBase, batch) -> TensorDictBase:
        td.set(self.seed_key, torch.full((*batch, 1), self.current_seed, dtype=torch.int64, device=td.device))
        td.set(self.step_key, torch.full((*batch, 1), self._state.count, dtype=torch.int64, device=td.device))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._tag(tensordict_reset, tensordict_reset.batch_size)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._state.count += 1
        done = next_tensordict.get(schema.DONE_KEY, None)
        if done is not None and bool(done.any()):
            self._state.finished = True
        return self._tag(next_tensordict, next_tensordict.batch_size)

    def transform_observation_spec(self, observation_spec):
        parent = self.parent
        observation_spec[self.seed_key] = _int_spec(parent)
        observation_spec[self.step_key] = _int_spec(parent)
        return observation_spec


class ExpertAction(Transform):
    """Run a scripted expert inside the env: its next action becomes an observation entry.

    After each reset and each step that does not end the episode, calls
    ``expert`` (a :class:`~talker_rl.envs.experts.ScriptedExpert` bound to
    the base env) on the new observation and writes its action at
    ``action_key`` (zeros after the last step: ``env.rollout`` calls no policy
    there). :class:`ExpertPolicy` copies it to the env's action.

    Args:
        expert (ScriptedExpert): the expert, bound to this env's base env.

    Keyword Args:
        action_key (NestedKey): the observation entry. Default :data:`EXPERT_ACTION_KEY`.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv, PointTabletopExpert
        >>> base = PointTabletopEnv(image_size=16)
        >>> env = TransformedEnv(base, ExpertAction(PointTabletopExpert(base)))
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(40, policy=ExpertPolicy(), break_when_any_done=True)
        >>> bool(td["next", "success"][-1]), bool((td["action"] == td["expert_action"]).all())
        (True, True)
    """

    def __init__(self, expert, *, action_key: NestedKey = EXPERT_ACTION_KEY) -> None:
        super().__init__(in_keys=[], out_keys=[action_key])
        self.expert = expert
        self.action_key = action_key

    def _act(self, td: TensorDictBase) -> torch.Tensor:
        scratch = td.copy()  # the expert writes "action"; keep it out of the observation
        self.expert(scratch)
        return scratch.get(self.expert.action_key)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(self.action_key, self._act(tensordict_reset))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        done = next_tensordict.get(schema.DONE_KEY, None)
        if done is not None and bool(done.any()):
            action = self.parent.full_action_spec[self.expert.action_key].zero()
        else:
            action = self._act(next_tensordict)
        next_tensordict.set(self.action_key, action)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        spec = self.parent.full_action_spec[self.expert.action_key].clone()
        observation_spec[self.action_key] = spec
        return observation_spec


class ExpertPolicy(TensorDictModuleBase):
    """The collector policy of :class:`ExpertAction`: copies the expert's action to the env's action.

    Keyword Args:
        in_key (NestedKey): the expert's entry. Default :data:`EXPERT_ACTION_KEY`.
        out_key (NestedKey): the env's action. Default ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ExpertPolicy()(TensorDict({"expert_action": torch.ones(2)}))["action"].tolist()
        [1.0, 1.0]
    """

    def __init__(self, *, in_key: NestedKey = EXPERT_ACTION_KEY, out_key: NestedKey = schema.ACTION_KEY) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [in_key], [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], tensordict.get(self.in_keys[0]).clone())
        return tensordict


class SeededWorkerEnv:
    """Picklable factory of one worker's env (called in the worker process): see the module docstring.

    Args:
        make_base (callable): builds the base env (picklable; called in the worker).
        seeds (sequence of int): this worker's seeds (episode tags), in order.

    Keyword Args:
        env_seeds (sequence of int, optional): the base env's seed of each of
            them (:class:`ScheduledSeeds`). Default None: the tags themselves.
        transforms (callable, optional): builds the transforms placed after
            :class:`ScheduledSeeds` (the evidence pipeline, ...), a list or a
            ``Compose``.
        expert (dict, optional): build the env's scripted expert
            (:func:`~talker_rl.envs.experts.make_expert` with these options)
            and add :class:`ExpertAction` last. ``None``: no expert.
        render_threads (int): ``LP_NUM_THREADS`` set before the env is built (0: leave it).
        torch_threads (int): ``torch.set_num_threads`` in the worker (0: leave it).

    Examples:
        >>> from talker_rl.envs import make_env
        >>> import functools
        >>> env = SeededWorkerEnv(functools.partial(make_env, "testing:point", image_size=16), [3], expert={})()
        >>> td = env.rollout(40, policy=ExpertPolicy(), break_when_any_done=True)
        >>> int(td["scheduled_seed"][0]), bool(td["next", "success"][-1])
        (3, True)
    """

    def __init__(
        self,
        make_base: Callable[[], object],
        seeds: Sequence[int],
        *,
        env_seeds: Sequence[int] | None = None,
        transforms: Callable[[], object] | None = None,
        expert: dict | None = None,
        render_threads: int = 0,
        torch_threads: int = 0,
    ) -> None:
        self.make_base = make_base
        self.seeds = [int(s) for s in seeds]
        self.env_seeds = None if env_seeds is None else [int(s) for s in env_seeds]
        self.transforms = transforms
        self.expert = None if expert is None else dict(expert)
        self.render_threads = int(render_threads)
        self.torch_threads = int(torch_threads)

    def __call__(self):
        from torchrl.envs import Compose, TransformedEnv

        if self.render_threads:
            # llvmpipe reads it when the GL context is created, i.e. when the env is built below
            os.environ["LP_NUM_THREADS"] = str(self.render_threads)
        if self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        base = self.make_base()
        parts = [ScheduledSeeds(self.seeds, env_seeds=self.env_seeds)]
        if self.transforms is not None:
            parts += list(self.transforms())
        if self.expert is not None:
            from talker_rl.envs.experts import make_expert

            inner = base
            while hasattr(inner, "env") and not hasattr(inner, "episode_index"):
                inner = inner.env  # a SimFaultGuard: the expert drives the simulator it wraps
            parts.append(ExpertAction(make_expert(inner, **self.expert)))
        return TransformedEnv(base, Compose(*parts))


def _strip(trajectory: TensorDictBase, drop: Sequence[NestedKey]) -> TensorDictBase:
    keys = [k for k in drop if k in trajectory.keys(include_nested=True)]
    nxt = [(("next", k) if isinstance(k, str) else ("next", *k)) for k in drop]
    keys += [k for k in nxt if k in trajectory.keys(include_nested=True)]
    if "collector" in trajectory.keys():
        keys.append("collector")
    return trajectory.exclude(*keys)


class SeededCollector:
    """One episode per seed across ``workers`` worker envs on a torchrl collector (see the module docstring).

    Args:
        make_base (callable): builds one base env (picklable for ``"multi"`` /
            ``"ray"``: it is called in each worker).
        seeds (sequence of int): the episodes, one per seed (distinct): each
            episode's tag and, unless ``env_seeds`` says otherwise, the seed
            of its env.

    Keyword Args:
        env_seeds (sequence of int, optional): one env seed per entry of
            ``seeds`` when the tags are episode ids rather than env seeds
            (may repeat: several sampled episodes from one initial state, as
            the GRPO groups of :func:`~talker_rl.rl.collect_groups_on_collector`).
            Default None (each episode's env is seeded with its tag).
        workers (int): worker envs. Default 1.
        backend (str): ``"multi"`` (default), ``"ray"`` or ``"local"``.
        policy (TensorDictModule, optional): the acting policy (sent to the
            workers); ``None`` with ``expert`` set: :class:`ExpertPolicy`.
        policy_factory (callable, optional): a picklable callable that builds
            the policy *in each worker* (e.g. loads a checkpoint there:
            :func:`~talker_rl.evaluation.evaluate_on_collector`); torchrl's
            ``policy_factory``, exclusive with ``policy``. The policy it builds
            is trusted as is (not wrapped, not moved to ``device``).
        expert (dict, optional): run the env's scripted expert with these
            options (``{}``: its defaults) through :class:`ExpertAction`.
        transforms (callable, optional): builds each worker's transforms
            (evidence, ...), run in the worker.
        frames_per_worker (int): env frames per worker per collector batch. Default 16.
        render_threads (int): llvmpipe threads per worker (``LP_NUM_THREADS``). Default 1.
        torch_threads (int): torch threads per worker. Default 1.
        device (str or torch.device): the policy's device (``resolve_device``). Default ``"cpu"``.
        restarts (int): rebuild the collector after a worker died, at most this often. Default 0.
        ray_address (str, optional): ``ray.init(address=...)``: an existing Ray
            cluster (``"auto"`` or ``"HOST:PORT"``); ``None`` starts a local one.
        ray_num_cpus (float): CPUs Ray reserves per worker actor. Default 1.
        mp_start_method (str): how ``"multi"`` starts its workers: ``"forkserver"``
            (default: torch, torchrl and talker_rl are imported once in the fork
            server, so workers and restarts start in a fraction of the time) or
            ``"spawn"``; never ``"fork"`` (it can deadlock once the process holds a
            GL / CUDA context). Set for the collector's start only (torchrl reads
            the global start method).
        drop_keys (sequence of NestedKey): entries removed from the handed-back
            episodes (root and ``"next"``). Default: the seed tags and the expert's action.
        exploration_type (str): the interaction type the workers run the
            policy under (torchrl's ``exploration_type``): ``"deterministic"``
            (default: greedy, as ``env.rollout`` outside any context; torchrl's
            collectors would otherwise sample), ``"random"`` (sampled
            rollouts), ``"mode"``, ``"mean"``, ``"median"``.

    Raises:
        ValueError: for ``workers < 1``, an unknown ``backend``, duplicate or
            no seeds, ``env_seeds`` of another length or with a negative seed, ``backend="local"`` with ``workers > 1``, ``frames_per_worker < 1``,
            ``restarts < 0``, an unknown ``exploration_type``, both ``policy``
            and ``policy_factory``, or none of ``policy``, ``policy_factory`` and ``expert``.
        TypeError: for a ``policy_factory`` that is not callable.
        ImportError: for ``backend="ray"`` without Ray (names ``pip install talker_rl[distributed]``).

    Examples:
        >>> import functools
        >>> from talker_rl.envs import make_env
        >>> make = functools.partial(make_env, "testing:point", image_size=16)
        >>> with SeededCollector(make, [5, 6, 7], backend="local", expert={}) as collector:
        ...     episodes = collector.collect()
        >>> sorted(episodes), [bool(ep["next", "success"][-1]) for ep in episodes.values()]
        ([5, 6, 7], [True, True, True])
    """

    def __init__(
        self,
        make_base: Callable[[], object],
        seeds: Sequence[int],
        *,
        env_seeds: Sequence[int] | None = None,
        workers: int = 1,
        backend: Literal["local", "multi", "ray"] = "multi",
        policy=None,
        policy_factory: Callable[[], object] | None = None,
        expert: dict | None = None,
        transforms: Callable[[], object] | None = None,
        frames_per_worker: int = 16,
        render_threads: int = 1,
        torch_threads: int = 1,
        device: str | torch.device = "cpu",
        restarts: int = 0,
        ray_address: str | None = None,
        ray_num_cpus: float = 1.0,
        mp_start_method: str = "forkserver",
        drop_keys: Sequence[NestedKey] = (SEED_TAG_KEY, STEP_TAG_KEY, EXPERT_ACTION_KEY),
        exploration_type: str = "deterministic",
    ) -> None:
        from talker_rl._device import resolve_device

        if isinstance(workers, bool) or not isinstance(workers, int):
            raise TypeError(f"workers must be an int, got {type(workers).__name__} ({workers!r}).")
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}; pass 1 to play every episode in one worker.")
        if backend not in BACKENDS:
            raise ValueError(f"Unknown backend {backend!r}. Available: {list(BACKENDS)}.")
        if backend == "local" and workers > 1:
            raise ValueError(
                f"backend='local' runs one env in this process, got workers={workers}; use backend='multi' "
                "(or 'ray') for several workers."
            )
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed (one episode per seed), got an empty sequence.")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct (an episode is keyed by its seed), got {self.seeds}.")
        if min(self.seeds) < 0:
            raise ValueError(f"seeds must be >= 0 (-1 tags filler episodes), got {min(self.seeds)}.")
        if env_seeds is not None:
            env_seeds = [int(s) for s in env_seeds]
            if len(env_seeds) != len(self.seeds):
                raise ValueError(
                    f"env_seeds must hold one env seed per entry of seeds ({len(self.seeds)}), got {len(env_seeds)}."
                )
            if min(env_seeds) < 0:
                raise ValueError(f"env_seeds must be >= 0, got {min(env_seeds)}.")
        #: the env seed of each episode tag (None: the tag itself)
        self.env_seeds = None if env_seeds is None else dict(zip(self.seeds, env_seeds))
        if int(frames_per_worker) < 1:
            raise ValueError(f"frames_per_worker must be >= 1, got {frames_per_worker}.")
        if int(restarts) < 0:
            raise ValueError(f"restarts must be >= 0, got {restarts}.")
        if policy is not None and policy_factory is not None:
            raise ValueError(
                "pass policy or policy_factory, not both: policy is sent to the workers, policy_factory builds "
                "the policy in each worker."
            )
        if policy_factory is not None and not callable(policy_factory):
            raise TypeError(
                f"policy_factory must be a callable returning the policy, got {type(policy_factory).__name__}."
            )
        if policy is None and policy_factory is None and expert is None:
            raise ValueError(
                "pass policy=<a TensorDictModule>, policy_factory=<a picklable callable building one in each "
                "worker> or expert={} (the env's scripted expert)."
            )
        if mp_start_method not in ("forkserver", "spawn"):
            raise ValueError(f"Unknown mp_start_method {mp_start_method!r}. Available: ['forkserver', 'spawn'].")
        from tensordict.nn import InteractionType

        names = [t.value for t in InteractionType]
        if str(getattr(exploration_type, "value", exploration_type)) not in names:
            raise ValueError(f"Unknown exploration_type {exploration_type!r}. Available: {names}.")
        if backend == "ray":
            check_ray()
        # torchrl's collectors sample (RANDOM) by default; env.rollout outside any context acts greedily
        self.exploration_type = InteractionType(str(getattr(exploration_type, "value", exploration_type)))
        self.mp_start_method = mp_start_method
        self.make_base = make_base
        self.workers = workers
        self.backend = backend
        self.policy_factory = policy_factory
        self.policy = None if policy_factory is not None else (ExpertPolicy() if policy is None else policy)
        self.expert = expert
        self.transforms = transforms
        self.frames_per_worker = int(frames_per_worker)
        self.render_threads = int(render_threads)
        self.torch_threads = int(torch_threads)
        self.device = resolve_device(device)
        self.restarts = int(restarts)
        self.ray_address = ray_address
        self.ray_num_cpus = float(ray_num_cpus)
        self.drop_keys = list(drop_keys)
        self._collector = None
        self.restarted = 0
        #: ``(time.perf_counter(), frames)`` of every collector batch received (throughput, progress)
        self.batch_log: list[tuple[float, int]] = []

    # -- the torchrl collector ------------------------------------------------------------------------------------
    def _factories(self, seeds: list[int]) -> list[SeededWorkerEnv]:
        return [
            SeededWorkerEnv(self.make_base, part, transforms=self.transforms, expert=self.expert,
                            env_seeds=None if self.env_seeds is None else [self.env_seeds[s] for s in part],
                            render_threads=self.render_threads, torch_threads=self.torch_threads)
            for part in worker_seeds(seeds, min(self.workers, len(seeds)))
        ]

    def _build(self, seeds: list[int]):
        factories = self._factories(seeds)
        common = dict(frames_per_batch=self.frames_per_worker * len(factories), total_frames=-1,
                      policy_device=self.device, exploration_type=self.exploration_type,
                      reset_at_each_iter=False, split_trajs=False)
        # no InitTracker added behind our back (it would change the episodes' keys); a policy without weights
        # needs no device cast
        extra = {"auto_register_policy_transforms": False}
        if self.policy_factory is not None:
            # built in each worker: torchrl neither wraps it nor moves it (it places its own forwards)
            extra.update(trust_policy=True, policy_factory=self.policy_factory)
        elif not any(True for _ in self.policy.parameters()):
            extra["trust_policy"] = True
        if self.backend == "local":
            from torchrl.collectors import Collector

            return Collector(factories[0], self.policy, **common, **extra)
        if self.backend == "multi":
            from torchrl.collectors import MultiSyncCollector

            import multiprocessing

            from talker_rl.evaluation._rollout import FORKSERVER_PRELOAD

            if self.mp_start_method == "forkserver":
                multiprocessing.set_forkserver_preload([*FORKSERVER_PRELOAD, "torchrl.collectors", "talker_rl.collectors"])
            previous = multiprocessing.get_start_method(allow_none=True)
            # torchrl takes the global start method when it starts the workers (in the constructor)
            multiprocessing.set_start_method(self.mp_start_method, force=True)
            try:
                # num_threads: keep this process's torch threads (torchrl would lower them to cores - workers);
                # use_buffers=False: the string entries (instructions) cannot travel in shared buffers
                return MultiSyncCollector(factories, self.policy, cat_results="stack",
                                          num_threads=torch.get_num_threads(), use_buffers=False,
                                          num_sub_threads=max(self.torch_threads, 1), **common, **extra)
            finally:
                multiprocessing.set_start_method(previous, force=True)
        from torchrl.collectors import Collector
        from torchrl.collectors.distributed import RayCollector

        init = {"address": self.ray_address} if self.ray_address else {"num_cpus": max(
            int(self.ray_num_cpus * len(factories) + 0.999), 1), "include_dashboard": False}
        init.update(ignore_reinit_error=True, log_to_driver=False)
        common.pop("split_trajs")
        common["total_frames"] = 2**62  # RayCollector reads -1 literally (no batch at all)
        # RayCollector hands its own policy_factory argument to the remote collectors (None would overwrite ours)
        factory = extra.pop("policy_factory", None)
        return RayCollector(factories, self.policy, policy_factory=factory, collector_class=Collector, sync=False,
                            collector_kwargs=extra,
                            ray_init_config=init, remote_configs={"num_cpus": self.ray_num_cpus, "memory": None},
                            split_trajs=False, **common)

    def worker_pids(self) -> list[int]:
        """Process ids of the running ``"multi"`` workers (empty otherwise): for fault tests."""
        procs = getattr(self._collector, "procs", None) or []
        return [p.pid for p in procs]

    def ray_actors(self) -> list:
        """The Ray actors of the running ``"ray"`` workers (empty otherwise): for fault tests."""
        return list(getattr(self._collector, "remote_collectors", None) or [])

    # -- iteration --------------------------------------------------------------------------------------------------
    def _batches(self, collector) -> Iterator[TensorDictBase]:
        iterator = iter(collector)
        while True:
            try:
                batch = next(iterator)
            except StopIteration:
                return
            except Exception as error:  # noqa: BLE001 - classified below
                if self._is_worker_death(error):
                    raise WorkerDiedError(str(error)) from error
                raise
            yield batch

    def _is_worker_death(self, error: BaseException) -> bool:
        """A worker killed from outside (a signal, Ray's actor death), not one whose code raised."""
        import re

        text = f"{type(error).__name__}: {error}"
        if isinstance(error, ValueError) and "Cannot close a process while it is still running" in text:
            # torchrl found a dead worker, terminated the others and closed them 0.1 s later: on a loaded machine
            # one is still exiting, and this error replaces its "process failed" one
            return True
        code = re.search(r"process failed: worker \d+ \(exit code (-?\d+)\)", text)
        if code is not None:
            if int(code.group(1)) >= 0:
                raise RuntimeError(
                    f"a collector worker raised an error and exited ({error}); its traceback is printed above. "
                    "Fix that error and run the same command again (the episodes completed so far are kept)."
                ) from error
            return True
        return "ActorDiedError" in text or "RayActorError" in text or "actor died" in text.lower()

    def __iter__(self) -> Iterator[tuple[int, TensorDictBase]]:
        """Yield ``(seed, episode)`` as episodes complete (any order), each seed once.

        Raises:
            WorkerDiedError: a worker died and ``restarts`` are spent; the
                message names the seeds still missing and the fix.
        """
        missing = list(self.seeds)
        try:
            while missing:
                wanted = set(missing)
                partial: dict[int, list[TensorDictBase]] = {}
                self._collector = self._build(missing)
                try:
                    for batch in self._batches(self._collector):
                        self.batch_log.append((time.perf_counter(), batch.numel()))
                        rows = batch.reshape(-1, batch.shape[-1]) if batch.ndim > 1 else batch.unsqueeze(0)
                        for lane in rows.unbind(0):
                            for seed, episode in self._assemble(lane, partial, wanted):
                                wanted.discard(seed)
                                missing.remove(seed)
                                yield seed, episode
                        if not wanted:
                            break
                    else:
                        raise RuntimeError(
                            f"the {self.backend} collector stopped before every episode was played ({len(missing)} "
                            "missing); this is a bug, please report it."
                        )
                except WorkerDiedError as error:
                    self._close()
                    if self.restarted >= self.restarts:
                        done = len(self.seeds) - len(missing)
                        raise WorkerDiedError(
                            f"a collector worker died ({error}); {done} of {len(self.seeds)} episodes were handed "
                            f"back complete, seeds {missing[:10]}{'...' if len(missing) > 10 else ''} are missing. "
                            "Run the same command again to play only the missing episodes (or allow restarts, e.g. "
                            "--worker-restarts 2)."
                        ) from error
                    self.restarted += 1
                    _log.warning("a collector worker died (%s); restarting the workers for the %d missing episodes "
                                 "(restart %d of %d)", error, len(missing), self.restarted, self.restarts)
                    continue
                self._close()
        finally:
            self._close()

    def _assemble(self, lane: TensorDictBase, partial: dict, wanted: set) -> Iterator[tuple[int, TensorDictBase]]:
        """Group one worker's rows ``[T]`` by seed tag; yield the episodes that end in them."""
        seeds = lane.get(SEED_TAG_KEY).reshape(-1).tolist()
        steps = lane.get(STEP_TAG_KEY).reshape(-1).tolist()
        done = lane.get(("next", schema.DONE_KEY)).reshape(lane.shape[0], -1).any(-1).tolist()
        start = 0
        for t in range(len(seeds)):
            last = t + 1 == len(seeds) or done[t] or seeds[t + 1] != seeds[t] or steps[t + 1] == 0
            if not last:
                continue
            seed, piece = seeds[t], lane[start : t + 1]
            start = t + 1
            if seed not in wanted:
                continue  # a filler episode, or one already handed back
            if steps[int(t - piece.shape[0] + 1)] == 0:
                partial[seed] = [piece]  # the episode (re)starts here
            elif seed in partial:
                partial[seed].append(piece)
            else:
                continue  # the tail of an episode whose start was not seen (cannot happen without a restart)
            if done[t]:
                episode = torch.cat(partial.pop(seed), 0) if len(partial[seed]) > 1 else partial.pop(seed)[0]
                yield seed, _strip(episode, self.drop_keys).clone()

    def collect(self) -> dict[int, TensorDictBase]:
        """Every episode, keyed by seed, in the order of ``seeds``."""
        episodes = dict(iter(self))
        return {seed: episodes[seed] for seed in self.seeds}

    def _close(self) -> None:
        collector, self._collector = self._collector, None
        if collector is None:
            return
        try:
            if self.backend == "ray":
                collector.shutdown(shutdown_ray=False)
            else:
                collector.shutdown()
        except Exception as error:  # noqa: BLE001 - a dead worker can make the shutdown itself fail
            _log.debug("collector shutdown: %s", error)

    def shutdown(self) -> None:
        """Stop the workers (call it before the process exits)."""
        self._close()

    def __enter__(self) -> SeededCollector:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()
