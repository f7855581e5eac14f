"""Seeded evaluation episodes through torchrl envs: ``SerialEnv`` + :class:`~talker_rl.transforms.ChunkExecution` + ``env.rollout``.

Each worker env is ``TransformedEnv(base, Compose(*evidence, StepCounter(),
RewardSum(), ChunkExecution()))``: the evidence pipeline (when given) runs on
every env step, one outer step of the rollout is one policy decision whose
chunk is executed open loop, and the step counter and the reward sum (reward
= success of the step) give the episode's length and outcome. The
``num_envs`` workers of a :class:`~torchrl.envs.SerialEnv` play the episodes
in waves: before each wave, worker ``j`` is seeded with its episode's seed, so
episode ``i`` always uses seed ``seeds[i]`` whatever ``num_envs`` is, and
the policy is applied row by row (:class:`EvalPolicy`), so each episode's
actions do not depend on the other rows of the batch: ``num_envs`` changes
the wall time, never the episodes.

The policy is any ``TensorDictModule`` writing an action chunk
``[*B, H, A]`` at ``chunk_key`` (``InContextVLA``, a torchrl or
LeRobot-wrapped policy, ...); one that writes a single action ``[*B, A]`` is
executed as a chunk of one.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from tensordict import NonTensorData, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = ["EvalPolicy", "StepRecorder", "make_eval_env", "run_episodes", "EVIDENCE_READ_KEY"]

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
        chunk_key (NestedKey): the policy's output. Defaults to ``("vla_action", "chunk")``.
        caption_key, generated_caption_key (NestedKey): evidence keys.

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
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        caption_key: NestedKey = schema.CAPTION_KEY,
        generated_caption_key: NestedKey = schema.GENERATED_CAPTION_KEY,
    ) -> None:
        super().__init__()
        if caption_mode not in ("pipeline", "empty", "generate"):
            raise ValueError(f"Unknown caption_mode {caption_mode!r}. Available: ['pipeline', 'empty', 'generate'].")
        if execute is not None and int(execute) < 1:
            raise ValueError(f"execute must be >= 1 or None, got {execute}.")
        self.policy = policy
        self.caption_mode = caption_mode
        self.execute = None if execute is None else int(execute)
        self.chunk_key = chunk_key
        self.caption_key = caption_key
        self.generated_caption_key = generated_caption_key
        self.in_keys = list(policy.in_keys)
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
        with torch.no_grad():
            out = self.policy(data)
        chunk = out.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(
                f"the policy {type(self.policy).__name__} wrote nothing at {self.chunk_key!r}; pass chunk_key=<the "
                "key of its action chunk [*B, H, A]>."
            )
        chunk = chunk[0]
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


class StepRecorder(Transform):
    """Keep every env step of the current episode (for videos): place it before :class:`ChunkExecution`.

    ``steps`` holds the input of each step (observation, evidence, caption and
    action, ``"next"`` excluded) and ``final`` the last observation; both are
    cleared at reset.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.steps: list[TensorDictBase] = []
        self.final: TensorDictBase | None = None

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self.steps.append(tensordict.exclude("next").clone())
        self.final = next_tensordict.clone()
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.steps, self.final = [], tensordict_reset.clone()
        return tensordict_reset


def make_eval_env(
    make_base: Callable[[], object],
    *,
    num_envs: int = 1,
    evidence: Callable[[], object] | None = None,
    record: bool = False,
):
    """A :class:`~torchrl.envs.SerialEnv` of ``num_envs`` evaluation workers (see the module docstring).

    Args:
        make_base (callable): builds one base env (called once per worker).

    Keyword Args:
        num_envs (int): workers.
        evidence (callable, optional): builds the evidence transforms of a
            worker (e.g. ``lambda: build_evidence(config)``); ``None``: no tool runs.
        record (bool): add a :class:`StepRecorder` to every worker (videos).

    Returns:
        ``(env, workers)``: the batched env and the list of the envs its
        factory built (the metadata env first, then the workers, filled when
        the env starts); :func:`run_episodes` seeds the last ``num_envs``.

    Raises:
        ValueError: for ``num_envs < 1``.
    """
    from torchrl.envs import Compose, RewardSum, SerialEnv, StepCounter, TransformedEnv

    from talker_rl.transforms import ChunkExecution

    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    workers: list = []

    def factory():
        base = make_base()
        parts = list(evidence()) if evidence is not None else []
        if record:
            parts.append(StepRecorder())
        env = TransformedEnv(base, Compose(*parts, StepCounter(), RewardSum(), ChunkExecution()))
        workers.append(env)
        return env

    return SerialEnv(int(num_envs), factory), workers


def _value(td: TensorDictBase, key, index):
    value = td.get(key, None)
    return None if value is None else value[index]


def run_episodes(
    env,
    workers: list,
    policy: EvalPolicy,
    *,
    seeds: Sequence[int],
    max_steps: int,
    wait_steps: int = 0,
    progress: Callable[[dict], None] | None = None,
    on_episode: Callable[[int, object], None] | None = None,
) -> list[dict]:
    """Play one episode per seed through ``env.rollout`` (see the module docstring).

    Args:
        env: the batched env of :func:`make_eval_env`.
        workers (list): its worker envs.
        policy (EvalPolicy): the wrapped policy.

    Keyword Args:
        seeds (sequence of int): one episode per seed, in order.
        max_steps (int): policy steps per episode (the base env's horizon must allow them).
        wait_steps (int): no-op steps after the reset (one outer step of zero
            actions clamped to the bounds), not counted; the tools still run.
        progress (callable, optional): called with each finished episode's row.
        on_episode (callable, optional): called as ``on_episode(i, worker_env)``
            after episode ``i`` (its worker still holds its last state, e.g. a
            :class:`StepRecorder`'s steps).

    Returns:
        One row per seed: ``seed``, ``success``, ``steps`` (policy steps),
        ``decisions``, ``decisions_with_evidence``, ``tool_calls`` (per tool,
        wait steps included), ``timing`` (``decision_ms``: mean policy forward
        per decision, warm-up excluded; ``step_ms``: mean env step including
        the tools, the wave's mean).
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
        running = workers[-num_envs:]
        for j in range(num_envs):
            # extra workers of the last wave replay a seed of the wave; their episodes are discarded
            running[j].set_seed(int(wave_seeds[j % len(wave_seeds)]))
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
        tick = time.perf_counter()
        if wait_steps:
            spec = running[0].base_env.action_spec
            noop = torch.zeros(spec.shape, dtype=spec.dtype).clamp(spec.space.low, spec.space.high)
            td.set(schema.ACTION_CHUNK_KEY, noop.expand(num_envs, int(wait_steps), *noop.shape).clone())
            td = env.step_mdp(env.step(td))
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
            steps = int(nxt.get("step_count")[j, last]) - int(wait_steps)
            total_steps += steps + int(wait_steps)
            calls = _value(nxt, schema.TOOL_CALLS_KEY, (j, last))
            read = trajectory.get(EVIDENCE_READ_KEY)[j, : last + 1]
            made = policy.decisions[j]
            wave_rows.append({
                "seed": int(wave_seeds[j]),
                "success": bool(nxt.get("episode_reward")[j, last].item() > 0),
                "steps": steps,
                "decisions": last + 1,
                "decisions_with_evidence": int(read.sum()),
                "tool_calls": {name: 0 for name in schema.TOOL_NAMES}
                if calls is None
                else {name: int(v) for name, v in zip(schema.TOOL_NAMES, calls.reshape(-1).tolist())},
                "timing": {"decision_ms": 1000.0 * policy.times[j] / max(made, 1)},
            })
        step_ms = 1000.0 * elapsed / max(total_steps, 1)
        for row in wave_rows:
            row["timing"]["step_ms"] = step_ms
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows
