"""GRPOLoss and GroupRelativeAdvantage: the trajectory-level RL stage (paper Eq. 6-8).

Data layout: one row per decision (an action chunk the policy sampled), with
the stored tokens, their behaviour log-probs (written by the policy at
sampling time), the advantage of the trajectory the decision belongs to
(:class:`GroupRelativeAdvantage` on complete trajectories) and, for the KL
anchor, the reference log-probs (or the loss computes them with its frozen
copy of the initial policy).

Why not :class:`torchrl.objectives.llm.GRPOLoss`: it reads LLM histories
(``("tokens", "full")``, prompt / assistant masks of an ``LLMWrapperBase``)
and ragged sequences, where a VLA decision is a fixed ``[H, A]`` block of
parallel-decoded action tokens next to evidence tokens that are never
sampled. The estimators are the same: the k3 KL (``exp(d) - d - 1``), the
ESS and the clip fraction are computed as there.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import Transform
from torchrl.modules.vla import VLAWrapperBase
from torchrl.objectives import LossModule

from talker_rl import schema
from talker_rl.objectives.functional import group_relative_advantage, group_statistics, grpo_objective, k3_kl

__all__ = ["GRPOLoss", "GroupRelativeAdvantage"]


def _masked_row_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over the masked tokens of each row, then over rows with >= 1 token (as :func:`grpo_objective`)."""
    counts = mask.sum(-1)
    rows = torch.where(mask, values, torch.zeros_like(values)).sum(-1) / counts.clamp_min(1).to(values.dtype)
    used = (counts > 0).to(values.dtype)
    return (rows * used).sum() / used.sum().clamp_min(1.0)


class GRPOLoss(LossModule):
    """Clipped group-relative policy loss with a k3 KL anchor to the SFT policy (paper Eq. 8).

    The actor is called on a copy of the input (``logits_only=True`` for a
    :class:`~torchrl.modules.vla.VLAWrapperBase`, a plain call for any other
    :class:`~tensordict.nn.TensorDictModule`) and must write the logits of the
    stored tokens at ``action_logits`` ``[*B, *T, V]``; the stored tokens
    ``[*B, *T]`` index them. Token dims ``*T`` (``[H, A]`` for a chunk, plus
    tool-call tokens where a policy emits them) are flattened to ``L``.
    Tokens that enter the ratio: those of chunk steps not flagged in
    ``action_is_pad`` ``[*B, H]`` and, when present, set in
    ``generated_mask`` ``[*B, *T]``; evidence tokens are never sampled, so
    they never enter.

    Tool-call decisions (a :class:`~talker_rl.modules.ToolCallingPolicy`
    over a policy with a call head): when the data carries the call token
    ``tool_call`` ``[*B]``, it is one more token of the row, next to the
    action tokens, in the ratio, the KL and every diagnostic. Its behaviour
    log-prob is read at ``tool_call_log_prob``, the current one from the
    2-way call logits the actor writes at ``tool_call_logits`` ``[*B, 2]``
    (in the same forward as the action logits), the reference one at
    ``ref_tool_call_log_prob`` or from the frozen copy; ``tool_call_mask``
    ``[*B]`` (optional, default all true) says which rows' call enters.

    The reference policy is the actor's parameters when the loss is built
    (``create_target_params``: a frozen copy in ``target_actor_network_params``),
    i.e. the SFT checkpoint the GRPO run starts from, unless the data already
    carries ``ref_log_probs`` (then those are used as they are).

    Terms:

    * ``loss_objective``: ``-min(r A, clip(r, 1 - eps, 1 + eps) A)``, mean over
      the ratio tokens of each row, then over rows.
    * ``loss_kl_to_ref``: ``beta`` times the k3 KL estimate, aggregated alike.
      Their sum is :func:`~talker_rl.objectives.functional.grpo_objective`.

    Diagnostics (detached):

    * ``clip_fraction``: fraction of ratio tokens whose ratio lies outside
      ``[1 - eps, 1 + eps]``.
    * ``kl_to_ref``: the mean k3 estimate (not scaled by ``beta``).
    * ``ess``: effective sample size of the per-row importance weights
      ``w = exp(sum of token log-ratios)``, ``(sum w)^2 / sum w^2 / rows`` in
      ``(0, 1]``; 1 when current and behaviour policies agree.
    * ``num_tokens``: ratio tokens in the batch.
    * ``group_reward_std``, ``zero_variance_fraction``: mean within-group
      reward standard deviation and fraction of rows from zero-variance groups,
      when :class:`GroupRelativeAdvantage` wrote them (NaN otherwise).

    Args:
        actor_network (TensorDictModule): the policy (e.g. an
            :class:`~talker_rl.modules.InContextVLA` loaded from the SFT checkpoint).

    Keyword Args:
        clip_epsilon (float): ratio clipping range. Default 0.2.
        beta (float): KL-anchor weight. Default 0.01 (paper, appendix G).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"`` (per-row
            losses ``[*B]``, see :func:`~talker_rl.objectives.functional.grpo_objective`).

    Raises:
        ValueError: on an invalid ``clip_epsilon``, ``beta`` or ``reduction``.
        KeyError: when a read key is missing from the input (named with its
            ``set_keys`` field).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> head = torch.nn.Linear(3, 2 * 5)  # 2 tokens per decision, 5 bins each
        >>> actor = TensorDictModule(lambda x: head(x).unflatten(-1, (2, 5)), ["obs"], [("vla_action", "logits")])
        >>> actor.head = head
        >>> loss = GRPOLoss(actor, beta=0.01)
        >>> td = TensorDict({"obs": torch.randn(4, 3), "advantage": torch.tensor([[1.0], [-1.0], [0.5], [-0.5]]),
        ...                  "vla_action": {"tokens": torch.randint(5, (4, 2))}}, batch_size=[4])
        >>> with torch.no_grad():
        ...     td["vla_action", "log_probs"] = head(td["obs"]).unflatten(-1, (2, 5)).log_softmax(-1).gather(
        ...         -1, td["vla_action", "tokens"].unsqueeze(-1)).squeeze(-1)
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_kl_to_ref', 'loss_objective']
        >>> round(out["loss_objective"].item(), 4), round(out["ess"].item(), 4), round(out["kl_to_ref"].item(), 4)
        (0.0, 1.0, 0.0)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss (remap with :meth:`set_keys`).

        Attributes:
            advantage: trajectory advantage per decision ``[*B, 1]``.
            action_tokens: the sampled tokens ``[*B, *T]``.
            action_logits: logits the actor writes ``[*B, *T, V]``.
            sample_log_prob: behaviour log-probs of the tokens ``[*B, *T]``.
            ref_log_prob: reference log-probs ``[*B, *T]`` (computed when absent).
            action_is_pad: chunk steps that were never executed ``[*B, H]`` (optional).
            generated_mask: tokens that enter the ratio ``[*B, *T]`` (optional).
            tool_call: the sampled call token ``[*B]`` (optional: absent, no call term).
            tool_call_log_prob: its behaviour log-prob ``[*B]`` (required with ``tool_call``).
            tool_call_logits: the call logits the actor writes ``[*B, 2]``.
            ref_tool_call_log_prob: its reference log-prob ``[*B]`` (computed when absent).
            tool_call_mask: rows whose call enters the ratio ``[*B]`` (optional).
            group_reward_std, zero_variance_group: group diagnostics (optional).
        """

        advantage: NestedKey = schema.ADVANTAGE_KEY
        action_tokens: NestedKey = schema.ACTION_TOKENS_KEY
        action_logits: NestedKey = schema.ACTION_LOGITS_KEY
        sample_log_prob: NestedKey = schema.ACTION_LOG_PROBS_KEY
        ref_log_prob: NestedKey = schema.REF_LOG_PROBS_KEY
        action_is_pad: NestedKey = schema.ACTION_IS_PAD_KEY
        generated_mask: NestedKey = schema.GENERATED_TOKEN_MASK_KEY
        tool_call: NestedKey = schema.TOOL_CALL_KEY
        tool_call_log_prob: NestedKey = schema.TOOL_CALL_LOG_PROB_KEY
        tool_call_logits: NestedKey = schema.TOOL_CALL_LOGITS_KEY
        ref_tool_call_log_prob: NestedKey = schema.REF_TOOL_CALL_LOG_PROB_KEY
        tool_call_mask: NestedKey = schema.TOOL_CALL_MASK_KEY
        group_reward_std: NestedKey = schema.GROUP_REWARD_STD_KEY
        zero_variance_group: NestedKey = schema.ZERO_VARIANCE_GROUP_KEY

    default_keys = _AcceptedKeys
    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        *,
        clip_epsilon: float = 0.2,
        beta: float = 0.01,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        if not 0.0 < float(clip_epsilon) < 1.0:
            raise ValueError(f"clip_epsilon must lie in (0, 1), got {clip_epsilon}.")
        if float(beta) < 0.0:
            raise ValueError(f"beta must be >= 0, got {beta}.")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
        super().__init__()
        self.clip_epsilon = float(clip_epsilon)
        self.beta = float(beta)
        self.reduction = reduction
        self._actor_kwargs = {"logits_only": True} if isinstance(actor_network, VLAWrapperBase) else {}
        # target params = a frozen copy of the initial (SFT) weights: the KL reference
        self.convert_to_functional(actor_network, "actor_network", create_target_params=True)
        # the reference never tracks the actor: no target updater is meant to be attached
        self._has_update_associated["actor_network"] = True

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.advantage, keys.action_tokens, keys.sample_log_prob, *self.actor_network.in_keys]

    @property
    def out_keys(self) -> list[str]:
        return [
            "loss_objective", "loss_kl_to_ref", "clip_fraction", "kl_to_ref", "ess", "num_tokens",
            "group_reward_std", "zero_variance_fraction",
        ]

    def _get(self, tensordict: TensorDictBase, field: str) -> torch.Tensor:
        key = getattr(self.tensor_keys, field)
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"GRPOLoss: required key {key!r} ({field}) is not in the input. Collect the rollouts with a "
                f"policy that writes it, or point the loss at your key with loss.set_keys({field}=...)."
            )
        return value

    def _token_log_probs(
        self, tensordict: TensorDictBase, params: TensorDictParams, tokens: torch.Tensor, call: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Log-probs of the stored action tokens ``[*B, *T]`` and call tokens ``[*B]`` (or None) in one forward."""
        with params.to_module(self.actor_network):
            out = self.actor_network(tensordict.copy(), **self._actor_kwargs)
        logits = out.get(self.tensor_keys.action_logits, None)
        if logits is None:
            raise KeyError(
                f"GRPOLoss: the actor wrote no logits at {self.tensor_keys.action_logits!r}. Use a policy that "
                f"writes action logits there, or loss.set_keys(action_logits=<its key>)."
            )
        if logits.shape[:-1] != tokens.shape:
            raise ValueError(
                f"GRPOLoss: logits {tuple(logits.shape)} do not match the stored tokens {tuple(tokens.shape)} "
                f"(expected logits [*tokens.shape, V])."
            )
        log_probs = logits.log_softmax(-1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
        if call is None:
            return log_probs, None
        call_logits = out.get(self.tensor_keys.tool_call_logits, None)
        if call_logits is None:
            raise KeyError(
                f"GRPOLoss: the data carries call tokens at {self.tensor_keys.tool_call!r} but the actor wrote no "
                f"call logits at {self.tensor_keys.tool_call_logits!r}. Use a policy with a call head "
                "(InContextVLA(..., tool_calls=True), under TemperatureSampling), or loss.set_keys(tool_call_logits=...)."
            )
        if call_logits.shape != (*call.shape, 2):
            raise ValueError(
                f"GRPOLoss: call logits {tuple(call_logits.shape)} do not match the stored call tokens "
                f"{tuple(call.shape)} (expected [*B, 2])."
            )
        call_log_probs = call_logits.log_softmax(-1).gather(-1, call.long().unsqueeze(-1)).squeeze(-1)
        return log_probs, call_log_probs

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        advantage = self._get(tensordict, "advantage")
        tokens = self._get(tensordict, "action_tokens")
        old = self._get(tensordict, "sample_log_prob")
        if advantage.ndim < 1 or advantage.shape[-1] != 1:
            raise ValueError(
                f"GRPOLoss: advantage {tuple(advantage.shape)} must be [*B, 1] with a trailing 1 (a [*B] "
                f"advantage would broadcast against the tokens). Unsqueeze it: advantage.unsqueeze(-1)."
            )
        batch_dims = advantage.ndim - 1
        batch_shape = advantage.shape[:batch_dims]
        if tokens.shape[:batch_dims] != batch_shape or old.shape != tokens.shape:
            raise ValueError(
                f"GRPOLoss: advantage {tuple(advantage.shape)} must be [*B, 1] for tokens [*B, *T] "
                f"{tuple(tokens.shape)}, with behaviour log-probs of the tokens' shape (got {tuple(old.shape)})."
            )
        token_shape = tokens.shape[batch_dims:]
        mask = torch.ones(tokens.shape, dtype=torch.bool, device=tokens.device)
        pad = tensordict.get(self.tensor_keys.action_is_pad, None)
        if pad is not None:
            pad = pad.to(torch.bool)
            mask = mask & ~pad.reshape(*pad.shape, *([1] * (tokens.ndim - pad.ndim)))
        generated = tensordict.get(self.tensor_keys.generated_mask, None)
        if generated is not None:
            mask = mask & generated.to(torch.bool)
        call = tensordict.get(self.tensor_keys.tool_call, None)
        if call is not None:
            if tuple(call.shape) != tuple(batch_shape):
                raise ValueError(
                    f"GRPOLoss: call tokens {tuple(call.shape)} at {self.tensor_keys.tool_call!r} must be [*B] = "
                    f"{list(batch_shape)} (one call decision per row)."
                )
            old_call = self._get(tensordict, "tool_call_log_prob")
            call_mask = tensordict.get(self.tensor_keys.tool_call_mask, None)
            call_mask = torch.ones_like(call, dtype=torch.bool) if call_mask is None else call_mask.to(torch.bool)
            if old_call.shape != call.shape or call_mask.shape != call.shape:
                raise ValueError(
                    f"GRPOLoss: the call's behaviour log-probs {tuple(old_call.shape)} and mask {tuple(call_mask.shape)} "
                    f"must have the call tokens' shape {tuple(call.shape)}."
                )
        log_probs, call_lp = self._token_log_probs(tensordict, self.actor_network_params, tokens, call)
        ref = tensordict.get(self.tensor_keys.ref_log_prob, None)
        ref_call = None if call is None else tensordict.get(self.tensor_keys.ref_tool_call_log_prob, None)
        if self.beta == 0.0:
            # no anchor: skip the reference forward (its KL reads 0)
            ref = log_probs.detach() if ref is None else ref
            ref_call = None if call is None else (call_lp.detach() if ref_call is None else ref_call)
        elif ref is None or (call is not None and ref_call is None):
            with torch.no_grad():
                ref_actions, ref_calls = self._token_log_probs(tensordict, self.target_actor_network_params, tokens, call)
            ref = ref_actions if ref is None else ref
            ref_call = ref_calls if ref_call is None else ref_call
        flat = (*batch_shape, token_shape.numel())
        lp, old, ref, mask = (t.reshape(flat) for t in (log_probs, old, ref, mask))
        if call is not None:
            # the call decision is one more token of the row (last column)
            lp = torch.cat([lp, call_lp.unsqueeze(-1).to(lp.dtype)], -1)
            old = torch.cat([old, old_call.unsqueeze(-1).to(old.dtype)], -1)
            ref = torch.cat([ref, ref_call.unsqueeze(-1).to(ref.dtype)], -1)
            mask = torch.cat([mask, call_mask.unsqueeze(-1).to(mask.device)], -1)
        loss_objective = grpo_objective(
            lp, old, None, advantage, mask, clip_epsilon=self.clip_epsilon, beta=0.0, reduction=self.reduction
        )
        kl = k3_kl(torch.where(mask, lp, torch.zeros_like(lp)), torch.where(mask, ref, torch.zeros_like(ref)))
        if self.reduction == "none":
            counts = mask.sum(-1).clamp_min(1).to(kl.dtype)
            loss_kl = self.beta * torch.where(mask, kl, torch.zeros_like(kl)).sum(-1) / counts
        else:
            loss_kl = self.beta * _masked_row_mean(kl, mask)
            if self.reduction == "sum":
                used = (mask.sum(-1) > 0).to(kl.dtype).sum()
                loss_kl = loss_kl * used
        with torch.no_grad():
            log_ratio = torch.where(mask, lp - old, torch.zeros_like(lp))
            outside = (log_ratio.exp() - 1.0).abs() > self.clip_epsilon
            num_tokens = mask.sum()
            clip_fraction = (outside & mask).sum().to(lp.dtype) / num_tokens.clamp_min(1).to(lp.dtype)
            row_log_w = log_ratio.sum(-1).reshape(-1)
            ess = (2 * row_log_w.logsumexp(0) - (2 * row_log_w).logsumexp(0)).exp() / row_log_w.numel()
            kl_to_ref = _masked_row_mean(kl, mask)
            nan = torch.full((), float("nan"), dtype=lp.dtype, device=lp.device)
            std = tensordict.get(self.tensor_keys.group_reward_std, None)
            zero = tensordict.get(self.tensor_keys.zero_variance_group, None)
        return TensorDict(
            {
                "loss_objective": loss_objective,
                "loss_kl_to_ref": loss_kl,
                "clip_fraction": clip_fraction,
                "kl_to_ref": kl_to_ref.detach(),
                "ess": ess,
                "num_tokens": num_tokens,
                "group_reward_std": nan if std is None else std.float().mean().detach(),
                "zero_variance_fraction": nan if zero is None else zero.float().mean().detach(),
            },
            batch_size=[],
        )


class GroupRelativeAdvantage(Transform):
    """Writes each decision's group-relative advantage from complete trajectories (paper Eq. 7).

    Reads a batch of decision rows (any batch shape, flattened) holding whole
    trajectories, as a collector returns them: the trajectory id
    (``("collector", "traj_ids")``), the group id (rollouts from the same
    instruction and initial state share one) and the per-step reward. A
    trajectory's reward ``R(tau)`` is the sum of its rows' rewards (the sparse
    reward is paid once, at the episode's end); the advantage is
    ``(R - mean) / std`` over the trajectories of the group (one value per
    trajectory, however many decisions it has), 0 in zero-variance groups.
    Written for every row: ``advantage`` ``[*B, 1]``, the group's reward
    standard deviation and a zero-variance flag (read by :class:`GRPOLoss`
    as diagnostics). Use it on collector output before extending the replay
    buffer (``collector`` postproc or a plain call); a batch holding part of a
    trajectory gives that part's reward, so keep trajectories whole.

    Keyword Args:
        reward_key, group_id_key, traj_key (NestedKey): inputs. Defaults
            ``("next", "reward")``, ``schema.GROUP_ID_KEY``, ``schema.TRAJ_IDS_KEY``.
        advantage_key, group_reward_std_key, zero_variance_key (NestedKey): outputs.
        tolerance (float): see :func:`~talker_rl.objectives.functional.group_relative_advantage`.

    Raises:
        KeyError: when an input key is missing.
        ValueError: when a trajectory's rows carry different group ids, a
            group has one trajectory, or a reward is not finite.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({  # trajectories 0, 1 (group 5) and 2, 3 (group 6); rewards at the last row
        ...     "collector": {"traj_ids": torch.tensor([0, 0, 1, 2, 3, 3])},
        ...     "group_id": torch.tensor([[5], [5], [5], [6], [6], [6]]),
        ...     "next": {"reward": torch.tensor([[0.0], [1.0], [0.0], [1.0], [0.0], [1.0]])},
        ... }, batch_size=[6])
        >>> out = GroupRelativeAdvantage()(td)
        >>> [round(a, 4) for a in out["advantage"].squeeze(-1).tolist()]
        [0.7071, 0.7071, -0.7071, 0.0, 0.0, 0.0]
    """

    def __init__(
        self,
        *,
        reward_key: NestedKey = ("next", schema.REWARD_KEY),
        group_id_key: NestedKey = schema.GROUP_ID_KEY,
        traj_key: NestedKey = schema.TRAJ_IDS_KEY,
        advantage_key: NestedKey = schema.ADVANTAGE_KEY,
        group_reward_std_key: NestedKey = schema.GROUP_REWARD_STD_KEY,
        zero_variance_key: NestedKey = schema.ZERO_VARIANCE_GROUP_KEY,
        tolerance: float = 1e-6,
    ) -> None:
        super().__init__(
            in_keys=[reward_key, group_id_key, traj_key],
            out_keys=[advantage_key, group_reward_std_key, zero_variance_key],
        )
        self.reward_key = reward_key
        self.group_id_key = group_id_key
        self.traj_key = traj_key
        self.advantage_key = advantage_key
        self.group_reward_std_key = group_reward_std_key
        self.zero_variance_key = zero_variance_key
        self.tolerance = float(tolerance)

    def _require(self, td: TensorDictBase, key: NestedKey, arg: str) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"GroupRelativeAdvantage: required key {key!r} is not in the tensordict. Collect with a "
                f"collector that writes it or pass {arg}=<your key>."
            )
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = tensordict.batch_size.numel()
        reward = self._require(tensordict, self.reward_key, "reward_key").reshape(n, -1).sum(-1).float()
        groups = self._require(tensordict, self.group_id_key, "group_id_key").reshape(n, -1)[:, 0]
        trajs = self._require(tensordict, self.traj_key, "traj_key").reshape(n, -1)[:, 0]
        unique_trajs, row_traj = torch.unique(trajs, return_inverse=True)
        num = unique_trajs.numel()
        traj_reward = torch.zeros(num, dtype=reward.dtype).index_add_(0, row_traj, reward)
        traj_group = torch.full((num,), -1, dtype=groups.dtype).scatter_(0, row_traj, groups)
        if not bool((traj_group[row_traj] == groups).all()):
            raise ValueError(
                "GroupRelativeAdvantage: rows of one trajectory carry different group ids; a trajectory "
                "belongs to exactly one group (its instruction and initial state)."
            )
        advantage = group_relative_advantage(traj_reward, traj_group, tolerance=self.tolerance)
        mean, std, _ = group_statistics(traj_reward, traj_group)
        zero = std <= self.tolerance * mean.abs().clamp_min(1.0)
        shape = (*tensordict.batch_size, 1)
        device = tensordict.device
        tensordict.set(self.advantage_key, advantage[row_traj].reshape(shape).to(device))
        tensordict.set(self.group_reward_std_key, std[row_traj].reshape(shape).to(device))
        tensordict.set(self.zero_variance_key, zero[row_traj].reshape(shape).to(device))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "GroupRelativeAdvantage needs complete trajectories and cannot run inside an env; apply it to "
            "collector output or as a replay-buffer transform."
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return observation_spec
