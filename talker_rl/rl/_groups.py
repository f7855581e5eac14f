"""Group rollouts of the GRPO stage: M sampled episodes from one initial state per group (paper Eq. 6).

:func:`make_group_env` builds the batched env: ``num_envs`` workers (a
multiple of the group size ``M``) of ``TransformedEnv(base, Compose(*evidence,
StepCounter(max_steps), [ToolCallRecord()], SparseTaskReward(...),
RewardSum(), ChunkExecution(execute)))``: the evidence transforms (optional)
run on every env step, one outer step is one policy decision whose chunk is
executed open loop, the step counter ends the episode at ``max_steps`` env
steps and the sparse reward (Eq. 5) is paid once, on the env step that ends
the episode, and so on the decision that ends it (read from the running sum
``schema.EPISODE_REWARD_KEY``, which also holds when the episode ends inside
a chunk).

:func:`collect_groups` plays the groups in waves of ``num_envs // M``
groups: before each wave, the ``M`` workers of group ``g`` are seeded with
the group's seed (``env[gM:(g+1)M].set_seed(seed, static_seed=True)``: every
worker receives the seed itself, the call :func:`~talker_rl.evaluation.run_episodes`
makes per worker, so a seed gives the initial state it gives in evaluation),
so they start from the same initial state (the evidence transforms derive their episode seed from
that reset); the wave is played by ``env.rollout`` with the policy sampling
under ``InteractionType.RANDOM``, until every worker's episode is done.
Rows after a worker's episode end are dropped; each kept row is one decision
with what the loss needs to recompute its log-probs (the policy's input
keys: image, state, instruction, caption) and the sampled tokens, their
behaviour log-probs, the chunk steps that were not executed
(``action_is_pad``: the episode ended inside the chunk), the group id and the
trajectory id.

:func:`collect_groups_on_collector` plays the same groups on torchrl's
collectors instead (worker processes or Ray actors, see its docstring): it
tags each rollout with its trajectory id and assembles the groups from the
collector's batches, which the wave structure below does not need.

Why ``env.rollout`` for the batched path and not a :class:`torchrl.collectors.Collector`
(torchrl 0.14.1): a collector resets every sub-env as soon as its episode
ends (``reset_when_done=False`` raises) and yields either ``frames_per_batch``
frames or the first ``trajs_per_batch`` trajectories to *complete*. A group
needs its ``M`` episodes to start together from one seeded state and all to
finish before the advantage can be computed: with auto-reset, a worker that
finishes early starts another episode with an unseeded (or, with a
per-worker seed schedule, the next group's) initial state, and a batch of
the first trajectories to complete holds the short episodes of the next
group before the long ones of this group, so groups would be cut across
batches and across policy versions. The wave structure (seed, reset, roll
out until all done) is what ``env.rollout(auto_reset=False,
break_when_all_done=True)`` does, with the same envs and transforms a
collector would drive.

Temperature: torchrl's :class:`~torchrl.modules.vla.VLAWrapperBase` has no
sampling temperature, so :class:`TemperatureSampling` wraps a token policy
and divides its action logits by ``temperature``. Give the *same* wrapper to
the collection and to :class:`~talker_rl.objectives.GRPOLoss`: the behaviour
log-probs, the current log-probs of the ratio and the reference log-probs
are then all those of the tempered distribution (the convention of TRL's and
verl's GRPO), and the ratio is 1 before the first update.
"""
from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.vla import VLAWrapperBase

from talker_rl import schema
from talker_rl.modules._policy import write_call_token, write_stored_call_log_prob
from talker_rl.transforms._base import mix_seed

__all__ = ["TemperatureSampling", "make_group_env", "collect_groups", "collect_groups_on_collector", "EPISODE_KEYS"]

#: Keys of the per-episode TensorDict returned by :func:`collect_groups` (each ``[N]``).
EPISODE_KEYS = ("group_id", "traj_id", "seed", "reward", "success", "format_ok", "decisions", "steps", "tool_calls")


class TemperatureSampling(VLAWrapperBase):
    """A token VLA policy whose action logits are divided by ``temperature`` (sampling and log-probs).

    A :class:`~torchrl.modules.vla.VLAWrapperBase` around another one (e.g.
    an :class:`~talker_rl.modules.InContextVLA`): ``_action_logits`` is the
    wrapped policy's teacher-free logits pass (``logits_only=True``) divided
    by ``temperature``; everything else is torchrl's: under
    ``InteractionType.RANDOM`` it samples the tokens and writes
    ``("vla_action", "tokens")``, ``("vla_action", "log_probs")`` ``[*B, H, A]``
    (log-probs of the tempered distribution) and the decoded
    ``("vla_action", "chunk")``; greedy otherwise; ``logits_only=True``
    (what :class:`~talker_rl.objectives.GRPOLoss` calls) writes the tempered
    logits. The parameters are the wrapped policy's (``self.model``).

    A policy with a call head (``InContextVLA(tool_calls=True)``): its 2-way
    call logits are divided by ``temperature`` too and written at the
    policy's ``tool_call_logits`` key (in the same forward as the action
    logits, also with ``logits_only=True``, which is what
    :class:`~talker_rl.objectives.GRPOLoss` reads for the call token's
    ratio); an acting pass then draws the call token (after the action
    tokens; greedy outside ``RANDOM``) and writes it with its tempered
    log-probability; :meth:`log_prob` recomputes a stored call's. The
    wrapper keeps the policy's keys (caption, call keys), so a
    :class:`~talker_rl.modules.ToolCallingPolicy` can wrap it.

    Args:
        policy (VLAWrapperBase): a policy with the ``"tokens"`` action head.

    Keyword Args:
        temperature (float): > 0. Default 1.0 (the policy's own distribution).
        blank_captions (bool): feed ``""`` as the caption (a policy trained
            without evidence, evaluated with empty captions). Default False.

    Raises:
        ValueError: for a non-positive temperature, a policy without token
            head, or a Gen-CoT policy (``evidence="generate"``: its generated
            evidence would be drawn again at loss time).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> class Table(VLAWrapperBase):  # logits from a learnable table, whatever the observation
        ...     def __init__(self):
        ...         super().__init__(None, action_dim=1, chunk_size=1, action_head="tokens", vocab_size=2,
        ...                          action_tokenizer=UniformActionTokenizer(2, low=-1.0, high=1.0, action_dim=1),
        ...                          output_mode="both", log_probs_mode="token")
        ...         self.table = torch.nn.Parameter(torch.tensor([[[0.0, 1.0]]]))
        ...     def _predict_logits(self, td):
        ...         return self.table.expand(*td.batch_size, 1, 1, 2)
        >>> hot = TemperatureSampling(Table(), temperature=2.0)
        >>> td = TensorDict({("observation", "image"): torch.zeros(3, 3, 4, 4),
        ...                  ("observation", "state"): torch.zeros(3, 1), "language_instruction": "reach"}, [3])
        >>> hot(td.copy(), logits_only=True)["vla_action", "logits"][0].flatten().tolist()
        [0.0, 0.5]
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     out = hot(td.copy())
        >>> out["vla_action", "tokens"].shape, out["vla_action", "chunk"].shape
        (torch.Size([3, 1, 1]), torch.Size([3, 1, 1]))
    """

    def __init__(self, policy: VLAWrapperBase, *, temperature: float = 1.0, blank_captions: bool = False) -> None:
        if not isinstance(policy, VLAWrapperBase) or policy.action_head != "tokens":
            raise ValueError(
                f"TemperatureSampling wraps a token VLA policy (a VLAWrapperBase with action_head='tokens'), got "
                f"{type(policy).__name__}. Use an InContextVLA or another token policy."
            )
        if not float(temperature) > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}. Use 1.0 for the policy's own distribution.")
        if getattr(policy, "evidence", "inject") == "generate":
            raise ValueError(
                "TemperatureSampling does not support Gen-CoT policies (evidence='generate'): the evidence they "
                "write would be sampled again when the loss recomputes the log-probs. Train GRPO on an In-Context "
                "or BC policy."
            )
        keys = policy.tensor_keys
        super().__init__(
            policy,
            action_dim=policy.action_dim,
            chunk_size=policy.chunk_size,
            action_head="tokens",
            vocab_size=policy.vocab_size,
            action_tokenizer=policy.action_tokenizer,
            output_mode="both",
            log_probs_mode="token",
            use_state=policy.use_state,
            image_key=keys.image,
            state_key=keys.state,
            instruction_key=keys.instruction,
            vla_action_key=keys.vla_action,
            action_chunk_key=keys.action_chunk,
            action_tokens_key=keys.action_tokens,
            action_logits_key=keys.action_logits,
            action_mask_key=keys.action_mask,
            log_probs_key=keys.log_probs,
        )
        self.temperature = float(temperature)
        self.blank_captions = bool(blank_captions)
        self.caption_key = getattr(keys, "caption", None)
        # the wrapped policy's keys (caption, call keys): a ToolCallingPolicy can wrap this module
        self._tensor_keys = copy.copy(keys)
        self.tool_calls = bool(getattr(policy, "tool_calls", False))
        self._call_logits: torch.Tensor | None = None
        self._update_keys()
        self.in_keys = list(policy.in_keys)
        if self.tool_calls:
            self.out_keys = [*self.out_keys, keys.tool_call_logits, keys.tool_call, keys.tool_call_log_prob]

    def _action_logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        data = tensordict.copy()
        if self.blank_captions and self.caption_key is not None:
            data.set(self.caption_key, NonTensorData("", batch_size=data.batch_size))
        out = self.model(data, logits_only=True)
        logits = out.get(self.model.tensor_keys.action_logits)
        if self.tool_calls:
            call = out.get(self._tensor_keys.tool_call_logits)
            self._call_logits = call / self.temperature if self.temperature != 1.0 else call
        return logits / self.temperature if self.temperature != 1.0 else logits

    def forward(self, tensordict: TensorDictBase, *, logits_only: bool = False, **kwargs) -> TensorDictBase:
        """Act (or, ``logits_only=True``, write the tempered logits); with a call head, also the tempered call.

        The call token is drawn after the action tokens (sampled under
        ``InteractionType.RANDOM``, greedy otherwise) from the call logits
        divided by ``temperature``, its log-probability is that of the
        tempered distribution.
        """
        self._call_logits = None
        try:
            out = super().forward(tensordict, logits_only=logits_only, **kwargs)
            call_logits = self._call_logits
        finally:
            self._call_logits = None
        if call_logits is None:
            return out
        keys = self._tensor_keys
        out.set(keys.tool_call_logits, call_logits)
        if logits_only or self.logits_only:
            return out
        random = (interaction_type() or self.default_interaction_type) == InteractionType.RANDOM
        return write_call_token(out, call_logits, keys, sample=random)

    def log_prob(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        """torchrl's ``log_prob`` of the stored action tokens, and of the stored call token (tempered)."""
        self._call_logits = None
        try:
            out = super().log_prob(tensordict, **kwargs)
            call_logits = self._call_logits
        finally:
            self._call_logits = None
        return write_stored_call_log_prob(out, tensordict, call_logits, self._tensor_keys)


class _GroupTransforms:
    """Builds the transforms of one group worker (picklable when ``evidence`` is): evidence, step counter,
    reward, running reward sum, chunk execution -- the same for the batched envs and the collector workers."""

    def __init__(
        self, evidence, max_steps: int, execute, success_weight: float, format_weight: float, tool_calls: bool = False,
    ):
        self.tool_calls = bool(tool_calls)
        self.evidence = evidence
        self.max_steps = int(max_steps)
        self.execute = execute
        self.success_weight = float(success_weight)
        self.format_weight = float(format_weight)

    def __call__(self) -> list:
        from torchrl.envs import RewardSum, StepCounter

        from talker_rl.modules import ToolCallRecord
        from talker_rl.transforms import ChunkExecution, SparseTaskReward

        parts = list(self.evidence()) if self.evidence is not None else []
        if self.tool_calls:
            parts.append(ToolCallRecord())  # the policy's parse flag, for the reward's format term
        return [
            *parts,
            StepCounter(max_steps=self.max_steps),
            # the reward runs on every env step, before the chunk: when an episode ends inside a chunk,
            # MultiAction skips the outer step and every transform after it, and the outer step carries
            # the observations of the last executed step but not its reward -- hence the running sum,
            # an observation (torchrl's RewardSum), from which collect_groups reads each decision's reward
            SparseTaskReward(success_weight=self.success_weight, format_weight=self.format_weight),
            RewardSum(in_keys=[schema.REWARD_KEY], out_keys=[schema.EPISODE_REWARD_KEY]),
            ChunkExecution(execute=self.execute),
        ]


class _GroupWorker:
    """Builds one worker env of :func:`make_group_env` (picklable when ``make_base`` and ``evidence`` are)."""

    def __init__(self, make_base, transforms: _GroupTransforms):
        self.make_base = make_base
        self.transforms = transforms

    def __call__(self):
        from torchrl.envs import Compose, TransformedEnv

        return TransformedEnv(self.make_base(), Compose(*self.transforms()))


def make_group_env(
    make_base: Callable[[], EnvBase],
    *,
    num_envs: int,
    max_steps: int,
    evidence: Callable[[], object] | None = None,
    execute: int | None = None,
    success_weight: float = 1.0,
    format_weight: float = 0.1,
    backend: Literal["serial", "parallel"] = "serial",
    mp_start_method: str = "forkserver",
    tool_calls: bool = False,
):
    """The batched env of the group rollouts (see the module docstring).

    Args:
        make_base (callable): builds one base env (a picklable factory for
            ``backend="parallel"``: it runs in the worker processes).

    Keyword Args:
        num_envs (int): workers; a multiple of the group size given to
            :func:`collect_groups` (``M`` plays one group per wave).
        max_steps (int): env steps per episode (``StepCounter`` truncation).
        evidence (callable, optional): builds the evidence transforms of a
            worker (e.g. ``functools.partial(build_evidence, config)``).
        execute (int, optional): actions executed per decision (``None``: the whole chunk).
        success_weight, format_weight (float): ``alpha_s`` and ``alpha_f`` of
            :class:`~talker_rl.transforms.SparseTaskReward`.
        backend (str): ``"serial"`` (:class:`~torchrl.envs.SerialEnv`) or
            ``"parallel"`` (:class:`~torchrl.envs.ParallelEnv`).
        mp_start_method (str): start method of the ``ParallelEnv`` workers.
        tool_calls (bool): the policy runs the tools itself (a
            :class:`~talker_rl.modules.ToolCallingPolicy`; pass no
            ``evidence`` then): add a :class:`~talker_rl.modules.ToolCallRecord`
            so that the reward's format term reads the policy's parse flags.
            Default False.

    Returns:
        The batched env; close it with ``env.close()``.

    Raises:
        ValueError: for ``num_envs < 1``, ``max_steps < 1`` or an unknown backend.

    Examples:
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = make_group_env(lambda: PointTabletopEnv(image_size=16), num_envs=2, max_steps=4)
        >>> env.batch_size, env.is_closed  # the workers start at the first reset
        (torch.Size([2]), True)
    """
    from torchrl.envs import ParallelEnv, SerialEnv

    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    if backend not in ("serial", "parallel"):
        raise ValueError(f"Unknown backend {backend!r}. Available: ['serial', 'parallel'].")
    worker = _GroupWorker(
        make_base, _GroupTransforms(evidence, max_steps, execute, success_weight, format_weight, tool_calls)
    )
    if backend == "parallel":
        return ParallelEnv(int(num_envs), worker, mp_start_method=mp_start_method)
    return SerialEnv(int(num_envs), worker)


def _first_done(done: torch.Tensor) -> torch.Tensor:
    """Index of the first done step of each row of ``done`` ``[N, T]`` (``T`` when never done)."""
    steps = torch.arange(done.shape[1]).expand_as(done)
    return torch.where(done, steps, torch.full_like(steps, done.shape[1])).min(-1).values


def _check_groups(group_size, seeds, max_steps) -> tuple[int, list[int]]:
    """The arguments both group collections share, checked: ``(group_size, seeds)`` as ints."""
    group_size = int(group_size)
    if group_size < 2:
        raise ValueError(
            f"group_size must be >= 2 for a group-relative advantage, got {group_size}. "
            "Sample M >= 2 rollouts per initial state (the paper uses M=16)."
        )
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds is empty: pass one seed per group.")
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    return group_size, seeds


def collect_groups(
    policy,
    env: EnvBase | Callable[[], EnvBase],
    *,
    seeds: Sequence[int],
    group_size: int,
    max_steps: int,
    evidence: Callable[[], object] | None = None,
    execute: int | None = None,
    success_weight: float = 1.0,
    format_weight: float = 0.1,
    group_offset: int = 0,
    keep_keys: Sequence[NestedKey] = (),
) -> tuple[TensorDictBase, TensorDictBase]:
    """Play ``group_size`` sampled episodes from the initial state of each seed (see the module docstring).

    Args:
        policy (TensorDictModule): samples under ``InteractionType.RANDOM``
            and writes ``("vla_action", "tokens")``, ``("vla_action",
            "log_probs")`` and ``("vla_action", "chunk")`` (e.g. a
            :class:`TemperatureSampling`); run without gradients.
        env: the batched env of :func:`make_group_env` (reused across calls;
            its ``num_envs`` a multiple of ``group_size``), or a base-env
            factory, for which a one-wave serial env of ``group_size``
            workers is built (with ``evidence``, ``execute``, the reward
            weights) and closed.

    Keyword Args:
        seeds (sequence of int): one group per seed.
        group_size (int): ``M`` >= 2 rollouts per group (the paper: 16).
        max_steps (int): env steps per episode; the rollout plays at most
            ``max_steps`` decisions (at least one step each).
        evidence, execute, success_weight, format_weight: see
            :func:`make_group_env` (used when ``env`` is a factory).
        group_offset (int): id of the first group (ids ``group_offset + g``);
            the trajectory ids are ``group_id * group_size + m``.
        keep_keys (sequence of NestedKey): extra keys kept on each decision row
            (besides the policy's ``in_keys`` and, for a
            :class:`~talker_rl.modules.ToolCallingPolicy`, its ``replay_keys``:
            the caption it read, the call token and its behaviour log-prob).

    Returns:
        ``(decisions, episodes)``. ``decisions`` ``[D]``, one row per
        decision: the policy's input keys, ``("vla_action", "tokens")`` and
        ``("vla_action", "log_probs")`` ``[H, A]``, ``action_is_pad`` ``[H]``
        (chunk steps not executed), ``group_id`` ``[1]``,
        ``("collector", "traj_ids")`` ``[]``, ``("next", "reward")`` and
        ``("next", "done")`` ``[1]`` (the sparse reward sits on the last
        decision of each episode), ``("grpo", "episode_reward")`` ``[1]``.
        ``episodes`` ``[len(seeds) * M]``, one row per episode, keys
        :data:`EPISODE_KEYS`: ``reward`` (float), ``success`` and
        ``format_ok`` (bool), ``decisions``, ``steps`` and ``tool_calls``
        (with a policy that writes ``schema.TOOL_CALL_COUNT_KEY`` -- a
        :class:`~talker_rl.modules.ToolCallingPolicy` -- the sum of its
        per-decision tool invocations; otherwise the evidence transforms'
        calls over all tools, 0 without them).

    Raises:
        ValueError: for ``group_size < 2``, no seed, ``num_envs`` not a
            multiple of ``group_size``, a policy that writes no tokens or
            log-probs, or an episode that did not end within ``max_steps``
            decisions.

    Examples:
        >>> import torch
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from torchrl.modules.vla import VLAWrapperBase
        >>> from talker_rl.testing import PointTabletopEnv
        >>> class Table(VLAWrapperBase):
        ...     def __init__(self):
        ...         super().__init__(None, action_dim=4, chunk_size=2, action_head="tokens", vocab_size=4,
        ...                          action_tokenizer=UniformActionTokenizer(4, low=-1.0, high=1.0, action_dim=4),
        ...                          output_mode="both", log_probs_mode="token")
        ...         self.table = torch.nn.Parameter(torch.zeros(2, 4, 4))
        ...     def _predict_logits(self, td):
        ...         return self.table.expand(*td.batch_size, 2, 4, 4)
        >>> decisions, episodes = collect_groups(Table(), lambda: PointTabletopEnv(image_size=16), seeds=[0, 1],
        ...                                      group_size=2, max_steps=5)
        >>> episodes["group_id"].tolist(), episodes["decisions"].tolist()  # 5 steps in chunks of 2: 3 decisions
        ([0, 0, 1, 1], [3, 3, 3, 3])
        >>> decisions["vla_action", "tokens"].shape, decisions["action_is_pad"][2].tolist()
        (torch.Size([12, 2, 4]), [False, True])
    """
    group_size, seeds = _check_groups(group_size, seeds, max_steps)
    own_env = not isinstance(env, EnvBase)
    if own_env:
        env = make_group_env(
            env, num_envs=group_size, max_steps=max_steps, evidence=evidence, execute=execute,
            success_weight=success_weight, format_weight=format_weight,
            tool_calls=getattr(policy, "parsed_key", None) is not None,  # a ToolCallingPolicy writes parse flags
        )
    try:
        num_envs = int(env.batch_size[0])
        if num_envs % group_size:
            raise ValueError(
                f"the env has {num_envs} workers, not a multiple of group_size={group_size}; build it with "
                f"make_group_env(num_envs=k * {group_size})."
            )
        per_wave = num_envs // group_size
        rows, episodes = [], []
        for wave in range(math.ceil(len(seeds) / per_wave)):
            wave_seeds = seeds[wave * per_wave : (wave + 1) * per_wave]
            if env.is_closed:
                env.start()
            for g in range(per_wave):
                # static_seed: every worker of the group gets the seed itself (SerialEnv and ParallelEnv chain it);
                # extra groups of the last wave replay a seed of the wave and their episodes are dropped
                workers = env if per_wave == 1 else env[g * group_size : (g + 1) * group_size]
                workers.set_seed(wave_seeds[g % len(wave_seeds)], static_seed=True)
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                trajectory = env.rollout(
                    int(max_steps), policy, tensordict=env.reset(), auto_reset=False,
                    break_when_any_done=False, break_when_all_done=True,
                    # a policy on a GPU (train-grpo --device): observations to it, actions back to the env
                    auto_cast_to_device=any(p.device.type != "cpu" for p in getattr(policy, "parameters", list)()),
                )
            used = len(wave_seeds) * group_size
            first = wave * per_wave
            wave_rows, wave_episodes = _split(
                trajectory[:used], wave_seeds, group_size, group_offset + first, policy, keep_keys
            )
            rows += wave_rows
            episodes.append(wave_episodes)
    finally:
        if own_env and not env.is_closed:
            env.close()
    return torch.cat(rows), torch.cat(episodes)


class _EpisodeSeededSampling(TensorDictModuleBase):
    """Runs ``policy`` with torch's random stream seeded from (``seed``, episode tag, step tag) of its input.

    In a collector worker the policy's random draws would follow the worker's
    own stream, so a rollout would depend on which worker played it and on
    what that worker played before. Here each decision draws from
    ``torch.manual_seed(mix_seed(seed, tags, steps))`` inside
    ``torch.random.fork_rng`` (the caller's stream is left as it was): a
    rollout is a function of its episode tag alone, whatever the worker count.
    The rows of a batched input are drawn jointly from one seed of all their
    tags (one env per collector worker: one row).
    """

    def __init__(self, policy, *, seed: int = 0, tag_key: NestedKey = schema.SEED_TAG_KEY,
                 step_key: NestedKey = schema.STEP_TAG_KEY) -> None:
        super().__init__()
        self.policy = policy
        self.seed = int(seed)
        self.tag_key, self.step_key = tag_key, step_key
        self.in_keys = [*getattr(policy, "in_keys", []), tag_key, step_key]
        self.out_keys = list(getattr(policy, "out_keys", []))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tags, steps = tensordict.get(self.tag_key, None), tensordict.get(self.step_key, None)
        if tags is None or steps is None:
            raise KeyError(
                f"_EpisodeSeededSampling: the input has no episode tag {self.tag_key!r} / step tag {self.step_key!r}; "
                "run it behind talker_rl.collectors.ScheduledSeeds (the SeededCollector's workers)."
            )
        seed = mix_seed(self.seed, tags.reshape(-1).long(), steps.reshape(-1).long())
        cuda = sorted({p.device.index or 0 for p in self.policy.parameters() if p.device.type == "cuda"})
        with torch.random.fork_rng(devices=cuda):
            torch.manual_seed(seed)
            return self.policy(tensordict)


def collect_groups_on_collector(
    policy,
    make_base: Callable[[], EnvBase],
    *,
    seeds: Sequence[int],
    group_size: int,
    max_steps: int,
    evidence: Callable[[], object] | None = None,
    execute: int | None = None,
    success_weight: float = 1.0,
    format_weight: float = 0.1,
    group_offset: int = 0,
    keep_keys: Sequence[NestedKey] = (),
    workers: int = 1,
    backend: Literal["local", "multi", "ray"] = "multi",
    sample_seed: int = 0,
    frames_per_worker: int = 16,
    render_threads: int = 1,
    torch_threads: int = 1,
    restarts: int = 0,
    ray_address: str | None = None,
    device: str | torch.device = "cpu",
) -> tuple[TensorDictBase, TensorDictBase]:
    """:func:`collect_groups` on torchrl's collectors: the group rollouts in ``workers`` worker processes.

    The ``len(seeds) * group_size`` rollouts are the episodes of a
    :class:`~talker_rl.collectors.SeededCollector` (``backend="multi"``:
    :class:`~torchrl.collectors.MultiSyncCollector`; ``"ray"``:
    :class:`~torchrl.collectors.distributed.RayCollector`; ``"local"``: one
    :class:`~torchrl.collectors.Collector` in this process). Rollout ``m`` of
    group ``g`` is the episode tagged with its trajectory id
    ``(group_offset + g) * group_size + m``, whose env is reset with
    ``seeds[g]`` (:class:`~talker_rl.collectors.ScheduledSeeds` ``env_seeds``):
    the ``M`` rollouts of a group start from one initial state whichever
    worker plays them. Each worker env holds the transforms of
    :func:`make_group_env` (evidence, ``StepCounter(max_steps)``, the sparse
    reward, the running reward sum, chunk execution); the collector's
    auto-reset is harmless, because episodes are assembled by tag and the
    call returns only once every rollout of every group has ended, all under
    the policy the call was given (one policy version per call: the
    collector is built for the call and shut down after it).

    Sampling: the policy runs under ``InteractionType.RANDOM`` in the
    workers, each decision's draws seeded from (``sample_seed``, trajectory
    id, env step), so the rollouts -- tokens, log-probs, rewards -- are the
    same for any ``workers`` and ``backend`` (a function of the seeds, the
    ids and the weights), and the ``M`` rollouts of a group differ by their
    ids. The batched path of :func:`collect_groups` draws from this
    process's stream instead: the two paths give the same groups in
    distribution, the same episodes only for a greedy policy.

    Args:
        policy (TensorDictModule): as for :func:`collect_groups` (e.g. a
            :class:`TemperatureSampling`); sent to the workers (picklable).
        make_base (callable): builds one base env, in each worker (picklable).

    Keyword Args:
        seeds, group_size, max_steps, evidence, execute, success_weight,
        format_weight, group_offset, keep_keys: as for :func:`collect_groups`.
        workers (int): worker envs. Default 1.
        backend (str): ``"multi"`` (default), ``"ray"`` or ``"local"``.
        sample_seed (int): mixed into every decision's sampling seed. Default 0.
        frames_per_worker, render_threads, torch_threads, restarts,
        ray_address, device: of the :class:`~talker_rl.collectors.SeededCollector`.

    Returns:
        ``(decisions, episodes)``, as :func:`collect_groups` (episodes in
        trajectory-id order).

    Raises:
        ValueError: for ``group_size < 2``, no seed, a negative seed or
            ``group_offset``, ``max_steps < 1``, a policy that writes no
            tokens or log-probs; the collector's errors (``workers``,
            ``backend``, ...).
        talker_rl.collectors.WorkerDiedError: a worker died and ``restarts`` are spent.

    Examples:
        >>> import functools
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from talker_rl.envs import make_env
        >>> class Table(VLAWrapperBase):  # uniform logits, whatever the observation
        ...     def __init__(self):
        ...         super().__init__(None, action_dim=4, chunk_size=2, action_head="tokens", vocab_size=4,
        ...                          action_tokenizer=UniformActionTokenizer(4, low=-1.0, high=1.0, action_dim=4),
        ...                          output_mode="both", log_probs_mode="token")
        ...         self.table = torch.nn.Parameter(torch.zeros(2, 4, 4))
        ...     def _predict_logits(self, td):
        ...         return self.table.expand(*td.batch_size, 2, 4, 4)
        >>> make = functools.partial(make_env, "testing:point", image_size=16)
        >>> decisions, episodes = collect_groups_on_collector(Table(), make, seeds=[7, 8], group_size=2, max_steps=5,
        ...                                                   backend="local")
        >>> episodes["group_id"].tolist(), episodes["seed"].tolist(), episodes["decisions"].tolist()
        ([0, 0, 1, 1], [7, 7, 8, 8], [3, 3, 3, 3])
        >>> again, _ = collect_groups_on_collector(Table(), make, seeds=[7, 8], group_size=2, max_steps=5,
        ...                                        backend="local")
        >>> bool((again["vla_action", "tokens"] == decisions["vla_action", "tokens"]).all())  # seeded draws
        True
    """
    from talker_rl.collectors import SeededCollector

    group_size, seeds = _check_groups(group_size, seeds, max_steps)
    if min(seeds) < 0 or int(group_offset) < 0:
        raise ValueError(f"seeds and group_offset must be >= 0, got seeds={seeds}, group_offset={group_offset}.")
    first = int(group_offset)
    ids = [(first + g) * group_size + m for g in range(len(seeds)) for m in range(group_size)]
    env_seeds = [seeds[g] for g in range(len(seeds)) for _ in range(group_size)]
    transforms = _GroupTransforms(
        evidence, max_steps, execute, success_weight, format_weight,
        tool_calls=getattr(policy, "parsed_key", None) is not None,  # a ToolCallingPolicy writes parse flags
    )
    collector = SeededCollector(
        make_base, ids, env_seeds=env_seeds, workers=workers, backend=backend,
        policy=_EpisodeSeededSampling(policy, seed=sample_seed), transforms=transforms,
        exploration_type="random", frames_per_worker=frames_per_worker, render_threads=render_threads,
        torch_threads=torch_threads, restarts=restarts, ray_address=ray_address, device=device,
    )
    with torch.no_grad(), collector:
        played = collector.collect()
    rows, stats = [], []
    _check_tokens(next(iter(played.values())), policy)
    for traj, episode in played.items():
        group = traj // group_size
        row, stat = _episode(episode, group, traj, seeds[group - first], policy, keep_keys)
        rows.append(row)
        stats.append(stat)
    return torch.cat(rows), _episode_table(stats)


def _policy_keys(policy) -> tuple:
    keys = getattr(policy, "tensor_keys", None)
    tokens_key = keys.action_tokens if keys is not None else schema.ACTION_TOKENS_KEY
    log_probs_key = keys.log_probs if keys is not None else schema.ACTION_LOG_PROBS_KEY
    return tokens_key, log_probs_key


def _check_tokens(trajectory, policy) -> None:
    for key, what in zip(_policy_keys(policy), ("tokens", "log-probs")):
        if trajectory.get(key, None) is None:
            raise ValueError(
                f"the policy wrote no action {what} at {key!r}; use a token policy that samples under "
                "InteractionType.RANDOM (e.g. TemperatureSampling(InContextVLA))."
            )


def _split(trajectory, wave_seeds, group_size, first_group, policy, keep_keys):
    """Decision rows and episode statistics of one wave ``[n, T]``."""
    _check_tokens(trajectory, policy)
    nxt = trajectory.get("next")
    n, length = trajectory.shape[:2]
    done = nxt.get(schema.DONE_KEY).reshape(n, length, -1).any(-1)
    last = _first_done(done)
    if bool((last >= length).any()):
        bad = (last >= length).nonzero().squeeze(-1).tolist()
        raise ValueError(
            f"episodes of workers {bad} did not end within {length} decisions; max_steps must bound the episode "
            "(make_group_env's StepCounter(max_steps) truncates it at max_steps env steps)."
        )
    rows, stats = [], []
    for j in range(n):
        group = first_group + j // group_size
        row, stat = _episode(trajectory[j, : int(last[j]) + 1], group, group * group_size + j % group_size,
                             wave_seeds[j // group_size], policy, keep_keys)
        rows.append(row)
        stats.append(stat)
    return rows, _episode_table(stats)


def _episode(trajectory, group: int, traj: int, seed: int, policy, keep_keys):
    """The decision rows ``[T]`` and the statistics of one finished episode ``trajectory`` ``[T]`` (its last
    decision ends it)."""
    tokens_key, log_probs_key = _policy_keys(policy)
    nxt = trajectory.get("next")
    end = trajectory.shape[0]
    done = nxt.get(schema.DONE_KEY).reshape(end, -1).any(-1)
    horizon = trajectory.get(tokens_key).shape[-2]
    executed = (nxt.get("step_count") - trajectory.get("step_count")).reshape(end, 1)
    pad = torch.arange(horizon).expand(end, horizon) >= executed
    running = nxt.get(schema.EPISODE_REWARD_KEY, None)
    if running is not None:
        # each decision's reward: the growth of the episode's running reward over its env steps
        running = running.reshape(end, -1)[..., :1].float()
        reward = running - torch.cat([torch.zeros_like(running[:1]), running[:-1]], 0)
    else:  # an env without the running sum: the outer steps' own rewards
        reward = nxt.get(schema.REWARD_KEY).reshape(end, -1)[..., :1].float()
    # a ToolCallingPolicy names what a stored decision needs (the caption it read, the call token and log-prob)
    replay = getattr(policy, "replay_keys", ())
    in_keys = [k for k in (*getattr(policy, "in_keys", []), *replay) if trajectory.get(k, None) is not None]
    row = trajectory.select(tokens_key, log_probs_key, *in_keys, *keep_keys)
    total = reward.sum()
    row.set(schema.ACTION_IS_PAD_KEY, pad)
    row.set(schema.GROUP_ID_KEY, torch.full((end, 1), group, dtype=torch.int64))
    row.set(schema.TRAJ_IDS_KEY, torch.full((end,), traj, dtype=torch.int64))
    row.set(("next", schema.REWARD_KEY), reward)
    row.set(("next", schema.DONE_KEY), done.unsqueeze(-1))
    row.set((schema.GRPO_KEY, "episode_reward"), total.expand(end, 1).clone())
    # tools run by the policy's calls (written at each decision), else the env's evidence counters
    calls = trajectory.get(getattr(policy, "count_key", schema.TOOL_CALL_COUNT_KEY), None)
    tool_calls = nxt.get(schema.TOOL_CALLS_KEY, None)
    format_ok = nxt.get(schema.FORMAT_OK_KEY, None)
    if calls is not None:
        n_calls = int(calls.sum())
    else:
        n_calls = 0 if tool_calls is None else int(tool_calls[end - 1].sum())
    stat = {
        "group_id": group, "traj_id": traj, "seed": int(seed), "reward": float(total),
        "success": bool(nxt.get(schema.SUCCESS_KEY)[end - 1].any()),
        "format_ok": True if format_ok is None else bool(format_ok[end - 1].all()),
        "decisions": end, "steps": int(nxt.get("step_count")[end - 1]), "tool_calls": n_calls,
    }
    return row, stat


def _episode_table(stats: list[dict]) -> TensorDictBase:
    """The per-episode TensorDict ``[N]`` (keys :data:`EPISODE_KEYS`) of a list of :func:`_episode` statistics."""
    dtypes = {"reward": torch.float32, "success": torch.bool, "format_ok": torch.bool}
    return TensorDict(
        {k: torch.tensor([stat[k] for stat in stats], dtype=dtypes.get(k, torch.int64)) for k in EPISODE_KEYS},
        batch_size=[len(stats)],
    )
