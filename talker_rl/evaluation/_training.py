"""Evaluation during training on :class:`torchrl.collectors.Evaluator` (thread backend), with seeded episodes.

:class:`TrainingEvaluator` is what a trainer calls every ``every`` steps: it
plays ``len(seeds)`` greedy episodes of one evaluation worker (the env of
:func:`~talker_rl.evaluation.make_eval_env`: evidence pipeline, step counter,
reward sum, chunk execution) through torchrl's ``Evaluator``, blocking
(:meth:`TrainingEvaluator.evaluate`) or in a background thread
(:meth:`TrainingEvaluator.trigger` then :meth:`~TrainingEvaluator.poll` /
:meth:`~TrainingEvaluator.wait`), on a copy of the policy that receives the
trainer's current weights at each request, so training can go on while an
evaluation runs.

What ``Evaluator`` gives and what is added here (torchrl 0.14.1):

* ``Evaluator`` runs a :class:`~torchrl.collectors.Collector` with
  ``trajs_per_batch``: the collector auto-resets its env and keeps the first
  ``num_trajectories`` episodes that complete. It has no per-episode seed:
  the env is seeded once and each evaluation continues the env's random
  stream, so two evaluations of the same weights would see other episodes.
  Here a :class:`SeedSchedule` transform, placed on the base env, seeds it
  with ``seeds[k]`` at its ``k``-th reset, and the collector's full reset
  (which ``Evaluator`` calls before every evaluation) rewinds ``k`` to 0:
  episode ``k`` of every evaluation is played with ``seeds[k]``, the same
  episode as :func:`~talker_rl.evaluation.run_episodes` plays for that seed
  (the evidence transforms' episode seed is derived from the seeded reset).
* One worker only. With a batched env, the collector returns the first
  trajectories to *complete*, an order that depends on the episodes'
  lengths: the set of seeds evaluated would depend on the number of
  workers. For many episodes with several workers use
  :func:`~talker_rl.evaluation.run_episodes` (waves of seeded workers).
* Chunked policies work unchanged: chunk execution is an env transform
  (:class:`~talker_rl.transforms.ChunkExecution`), one collector frame is
  one decision.
* ``Evaluator`` reports ``reward`` (the mean episode return, here the
  number of successful steps), ``episode_length`` (env steps) and ``fps``;
  ``metrics_fn`` adds ``success_rate``, ``successes``, ``mean_steps``,
  ``mean_decisions`` and ``mean_decisions_with_evidence``, all under
  ``"<log_prefix>/"``.
* No ``wait_steps`` (no-op steps after the reset) and no videos: use
  :func:`~talker_rl.evaluation.evaluate` for the full protocol.
* The ``"process"`` and ``"ray"`` backends of ``Evaluator`` build the env and
  the policy in another process; they are not wrapped here (the ``thread``
  backend is the one tested).
"""
from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.evaluation._rollout import EVIDENCE_READ_KEY, EvalPolicy, _EvalWorker

__all__ = ["SeedSchedule", "TrainingEvaluator", "episode_metrics"]


class SeedSchedule(Transform):
    """Seed the base env with ``seeds[k]`` before its ``k``-th reset (place it first, on the base env).

    :meth:`rewind` restarts at ``seeds[0]``; after the last seed the schedule
    goes on with ``seeds[-1] + 1, seeds[-1] + 2, ...`` (episodes a collector
    starts but never returns).

    Args:
        seeds (sequence of int): one seed per episode, in order.

    Raises:
        ValueError: for an empty ``seeds``.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16), SeedSchedule([3, 4]))
        >>> a, b = env.reset()["observation", "state"], env.reset()["observation", "state"]
        >>> env.transform.rewind()
        >>> bool((env.reset()["observation", "state"] == a).all()), env.transform.resets
        (True, 1)
    """

    def __init__(self, seeds: Sequence[int]) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("SeedSchedule needs at least one seed, got an empty sequence.")
        self.resets = 0

    def rewind(self) -> None:
        """The next reset uses ``seeds[0]``."""
        self.resets = 0

    def next_seed(self) -> int:
        k = self.resets
        return self.seeds[k] if k < len(self.seeds) else self.seeds[-1] + k - len(self.seeds) + 1

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        parent = self.parent
        if parent is None:
            raise RuntimeError("SeedSchedule must sit in a TransformedEnv, on the env it seeds.")
        parent.base_env.set_seed(self.next_seed())
        self.resets += 1
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


class _ScheduledCollector(Collector):
    """A :class:`~torchrl.collectors.Collector` whose full reset rewinds the env's :class:`SeedSchedule`."""

    def __init__(self, *args, seed_schedule: SeedSchedule, **kwargs) -> None:
        self._seed_schedule = seed_schedule
        super().__init__(*args, **kwargs)

    def reset(self, index=None, **kwargs) -> None:
        if index is None:
            self._seed_schedule.rewind()
        super().reset(index, **kwargs)


def episode_metrics(trajectories: TensorDictBase) -> dict[str, float]:
    """Success and decision statistics of a padded trajectory batch ``[K, T]`` of the evaluation env.

    The ``metrics_fn`` of :class:`TrainingEvaluator`'s ``Evaluator``: reads
    ``("collector", "mask")``, ``("next", "episode_reward")`` (success steps),
    ``("next", "step_count")`` and the :class:`EvalPolicy` evidence flag.

    Returns:
        ``{"success_rate", "successes", "mean_steps", "mean_decisions",
        "mean_decisions_with_evidence"}`` (floats).

    Raises:
        KeyError: for a batch without ``("collector", "mask")`` (not a padded
            ``trajs_per_batch`` batch).
    """
    mask = trajectories.get(("collector", "mask"), None)
    if mask is None:
        raise KeyError("episode_metrics needs a padded trajectory batch with ('collector', 'mask').")
    mask = mask.reshape(mask.shape[0], -1).bool()
    lengths = mask.sum(-1)
    keep = lengths > 0
    last = (lengths - 1).clamp_min(0)
    rows = torch.arange(mask.shape[0])
    success = trajectories.get(("next", "episode_reward")).reshape(mask.shape[0], mask.shape[1])[rows, last] > 0
    steps = trajectories.get(("next", "step_count")).reshape(mask.shape[0], mask.shape[1])[rows, last]
    read = trajectories.get(EVIDENCE_READ_KEY).reshape(mask.shape[0], mask.shape[1]) & mask
    n = max(int(keep.sum()), 1)
    return {
        "success_rate": float(success[keep].sum()) / n,
        "successes": float(success[keep].sum()),
        "mean_steps": float(steps[keep].sum()) / n,
        "mean_decisions": float(lengths[keep].sum()) / n,
        "mean_decisions_with_evidence": float(read[keep].sum()) / n,
    }


class TrainingEvaluator:
    """Seeded greedy evaluation every ``every`` training steps, on torchrl's ``Evaluator`` (see the module docstring).

    Args:
        make_base (callable): builds the base env (its horizon bounds the episodes).
        policy (TensorDictModule): the training policy; a deep copy is
            evaluated and receives the weights of the policy passed to
            :meth:`evaluate` / :meth:`trigger` / :meth:`step` (or of this one
            when none is passed).

    Keyword Args:
        seeds (sequence of int): episode ``k`` of every evaluation uses ``seeds[k]``.
        every (int): :meth:`step` evaluates when ``step % every == 0`` (0: never).
        evidence (callable, optional): builds the evidence transforms (e.g.
            ``functools.partial(build_evidence, config)``); ``None``: no tool runs.
        caption_mode, execute, chunk_key: of :class:`EvalPolicy`.
        blocking (bool): :meth:`step` waits for the result (``True``) or
            starts it in the evaluator's thread (``False``; collect the result
            with :meth:`poll` / :meth:`wait` or ``on_result``).
        log_prefix (str): prefix of the metric names. Default ``"eval"``.
        on_result (callable, optional): ``Evaluator``'s callback, called with
            a flat TensorDict of the metrics (from the evaluator's thread when
            asynchronous).
        busy_policy (str): ``Evaluator``'s ``"skip"`` (default), ``"error"``
            or ``"queue"`` for a request while one runs.
        frames_per_batch (int): decisions per internal collector iteration. Default 32.

    Raises:
        ValueError: for an empty ``seeds``, ``every < 0`` or an unknown ``busy_policy``.

    Examples:
        >>> evaluator = TrainingEvaluator(make_base, policy, seeds=range(10000, 10005), every=500)  # doctest: +SKIP
        >>> for step in range(total_steps):  # doctest: +SKIP
        ...     train_step()
        ...     metrics = evaluator.step(step, policy)  # None between evaluations
        >>> evaluator.shutdown()  # doctest: +SKIP
    """

    def __init__(
        self,
        make_base: Callable[[], object],
        policy,
        *,
        seeds: Sequence[int],
        every: int = 0,
        evidence: Callable[[], object] | None = None,
        caption_mode: Literal["pipeline", "empty", "generate"] = "empty",
        execute: int | None = None,
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        blocking: bool = True,
        log_prefix: str = "eval",
        on_result: Callable[[TensorDictBase], None] | None = None,
        busy_policy: str = "skip",
        frames_per_batch: int = 32,
    ) -> None:
        from torchrl.collectors import Evaluator

        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seeds must hold at least one seed (one episode per seed), got an empty sequence.")
        if int(every) < 0:
            raise ValueError(f"every must be >= 0 (0: never from step()), got {every}.")
        if busy_policy not in ("skip", "error", "queue"):
            raise ValueError(f"Unknown busy_policy {busy_policy!r}. Available: ['skip', 'error', 'queue'].")
        self.seeds = seeds
        self.every = int(every)
        self.blocking = bool(blocking)
        self.training_policy = policy
        self._wrap = dict(caption_mode=caption_mode, execute=execute, chunk_key=chunk_key)
        self.policy = EvalPolicy(copy.deepcopy(policy), **self._wrap)
        self.schedule = SeedSchedule(seeds)
        schedule = self.schedule

        def first():
            return [schedule]

        self.env = _EvalWorker(make_base, _Prepend(first, evidence), False, None)()
        self.evaluator = Evaluator(
            self.env,
            self.policy,
            num_trajectories=len(seeds),
            max_steps=None,
            frames_per_batch=int(frames_per_batch),
            collector_cls=_ScheduledCollector,
            collector_kwargs={"seed_schedule": schedule, "traj_format": "padded",
                              "auto_register_policy_transforms": False},
            log_prefix=log_prefix,
            metrics_fn=episode_metrics,
            on_result=on_result,
            busy_policy=busy_policy,
            dump_video=False,
            backend="thread",
        )

    def _weights(self, policy) -> TensorDictBase | None:
        source = self.training_policy if policy is None else policy
        if not any(True for _ in source.parameters()) and not any(True for _ in source.buffers()):
            return None  # nothing to copy
        # the same module tree as the evaluated copy: EvalPolicy(policy)
        return self.evaluator.extract_weights(EvalPolicy(source, **self._wrap))

    def evaluate(self, policy=None, *, step: int | None = None) -> dict[str, Any]:
        """Blocking evaluation of ``policy``'s current weights (default: the training policy).

        Returns:
            ``Evaluator``'s metrics: ``"<prefix>/success_rate"``,
            ``"<prefix>/reward"``, ``"<prefix>/episode_length"``, ... and ``"<prefix>/step"``.
        """
        return self.evaluator.evaluate(self._weights(policy), step=step)

    def trigger(self, policy=None, *, step: int | None = None) -> bool:
        """Start an evaluation in the evaluator's thread; ``False`` when skipped (one is running)."""
        return self.evaluator.trigger_eval(self._weights(policy), step=step)

    def step(self, step: int, policy=None) -> dict[str, Any] | bool | None:
        """The trainer's hook: evaluate when ``step % every == 0``.

        Returns:
            ``None`` between evaluations; the metrics when ``blocking``; else
            whether the asynchronous request was accepted.
        """
        if not self.every or int(step) % self.every:
            return None
        if self.blocking:
            return self.evaluate(policy, step=int(step))
        return self.trigger(policy, step=int(step))

    def poll(self, timeout: float = 0) -> dict[str, Any] | None:
        """The latest asynchronous result, or ``None`` while it runs."""
        return self.evaluator.poll(timeout)

    def wait(self, timeout: float | None = None) -> dict[str, Any] | None:
        """Block until the running asynchronous evaluation ends; its result."""
        return self.evaluator.wait(timeout)

    @property
    def pending(self) -> bool:
        return self.evaluator.pending

    def shutdown(self, timeout: float = 5.0) -> None:
        """Stop the evaluator's thread and collector, close the env (call it before the process exits)."""
        self.evaluator.shutdown(timeout)
        if not self.env.is_closed:
            self.env.close()

    def __enter__(self) -> TrainingEvaluator:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()


class _Prepend:
    """Evidence factory with extra transforms first (the seed schedule sits on the base env)."""

    def __init__(self, first: Callable[[], list], evidence: Callable[[], object] | None) -> None:
        self.first, self.evidence = first, evidence

    def __call__(self) -> list:
        return [*self.first(), *(list(self.evidence()) if self.evidence is not None else [])]
