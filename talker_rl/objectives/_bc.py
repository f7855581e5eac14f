"""MaskedBCLoss: behaviour cloning on the supervised positions of a prompt (paper Eq. 1-3).

The loss follows torchrl's :class:`~torchrl.objectives.LossModule`
conventions: the actor is made functional (``loss.actor_network_params``),
every key it reads is an :class:`_AcceptedKeys` field (``set_keys``), it
reduces with ``reduction`` and works on batches of any shape ``*B``. The
forward has no data-dependent Python branch (shapes only), so it can be
``vmap``-ed and compiled.

It is policy-agnostic: the actor is any ``TensorDictModule`` that writes

* ``action_logits`` ``[*B, H, A, num_bins]``: the logits of every action
  token of the chunk, and
* ``text_logits`` ``[*B, L, vocab]`` (optional: ``use_text_logits=False``
  drops the separator and evidence terms): next-token logits of every prompt position, the
  token at position ``i + 1`` being predicted from position ``i``.

A torchrl :class:`~torchrl.modules.vla.VLAWrapperBase` policy (such as
:class:`~talker_rl.modules.InContextVLA`) is called with ``logits_only=True``
(its teacher-forced pass); any other module is called as is. The data carry
the targets: action bins ``action_target`` ``[*B, H, A]`` and the padded chunk
steps ``action_is_pad`` ``[*B, H]`` (optional), and the prompt's ``labels``,
``label_mask`` and ``segment_ids`` ``[*B, L]`` (written by
:class:`~talker_rl.modules.PromptTransform`). Only supervised positions
contribute; a label anywhere else is never used, so changing it changes
neither the loss nor any gradient.

Terms, per sample ``b`` (``nll`` = negative log-likelihood):

* ``loss_action``: the action tokens of the unpadded chunk steps and the
  separator that precedes them (Eq. 3).
* ``loss_text`` (schemes ``inject-supervise-text`` and ``generate`` only):
  the evidence tokens, the language term of Eq. 2, times ``text_coef``.

``normalization`` says how the token terms of a group are combined:

* ``"group_mean"`` (default): the mean over the supervised tokens of the
  group in the whole batch; with ``reduction="none"`` a sample's value is its
  nll sum divided by the batch's mean token count per sample, so that their
  mean is the group mean.
* ``"sum"`` (the paper's Eq. 2): the sum of the nll over the supervised
  tokens of the sample (the sequence's negative log-likelihood); ``reduction``
  then averages or sums the samples.

``reduction``: ``"mean"`` (default) and ``"sum"`` give scalars, ``"none"``
gives ``[*B]``.

Diagnostics (detached scalars over the batch, never losses):

* ``action_accuracy``: fraction of supervised action tokens whose argmax bin is the label.
* ``separator_accuracy``: fraction of supervised separators predicted exactly.
* ``text_accuracy``: fraction of supervised evidence tokens predicted exactly (0 under scheme (c)).
* ``num_action_tokens``: supervised action tokens plus separators.
* ``num_text_tokens``: supervised evidence tokens (0 under scheme (c)).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.modules.vla import VLAWrapperBase
from torchrl.objectives import LossModule

from talker_rl import schema
from talker_rl.schema import SCHEMES, SEGMENT_EVIDENCE, SEGMENT_SEPARATOR

Scheme = Literal["inject-action-only", "inject-supervise-text", "generate"]

__all__ = ["MaskedBCLoss"]

_REDUCTIONS = ("none", "mean", "sum")
_NORMALIZATIONS = ("group_mean", "sum")


class MaskedBCLoss(LossModule):
    """Cross-entropy on the supervised positions of the chosen scheme (see the module docstring).

    Args:
        actor_network (TensorDictModule): any module writing the logits read
            here (``InContextVLA``, a torchrl / LeRobot-wrapped policy, ...).

    Keyword Args:
        scheme (str): ``"inject-action-only"`` (c, ours: separator + actions),
            ``"inject-supervise-text"`` (b) or ``"generate"`` (a) (evidence,
            separator and actions). Defaults to ``"inject-action-only"``.
            Under (c) evidence labels are never read, whatever ``label_mask`` says.
        text_coef (float): weight of ``loss_text``. Defaults to 1.
        reduction (str): ``"none"``, ``"mean"`` or ``"sum"`` over the batch. Defaults to ``"mean"``.
        normalization (str): ``"group_mean"`` (token mean per group, the
            default) or ``"sum"`` (Eq. 2: sum over the supervised tokens).

    Raises:
        ValueError: on an unknown scheme, reduction or normalization, a
            negative ``text_coef``, or ``use_text_logits=False`` with a text scheme.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict, NonTensorStack
        >>> from talker_rl.modules import InContextVLA, PromptTransform
        >>> _ = torch.manual_seed(0)
        >>> policy = InContextVLA(action_dim=2, chunk_size=2, hidden_size=32, num_layers=1, num_heads=2,
        ...                       image_patch_size=4, image_grid_size=2)
        >>> loss = MaskedBCLoss(policy, scheme="inject-supervise-text")
        >>> td = TensorDict({
        ...     "observation": {"image": torch.zeros(2, 3, 16, 16, dtype=torch.uint8)},
        ...     "language_instruction": NonTensorStack("lift the cube", "lift the cube"),
        ...     "caption": NonTensorStack("<spatial>cube at (3,4)</spatial>", ""),
        ...     "vla_action": {"tokens": torch.randint(256, (2, 2, 2))},
        ...     "action_is_pad": torch.tensor([[False, False], [False, True]]),
        ... }, batch_size=[2])
        >>> td = PromptTransform(policy.prompt_builder, scheme="inject-supervise-text")(td)
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_text']
        >>> int(out["num_action_tokens"])  # 4 + 2 action tokens (one padded step) + 2 separators
        8
        >>> loss.reduction = "none"
        >>> loss(td)["loss_action"].shape
        torch.Size([2])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss.

        Attributes:
            action_target: target action bins, int64 ``[*B, H, A]``. Defaults to ``("vla_action", "tokens")``.
            action_is_pad: padded chunk steps, bool ``[*B, H]`` (optional in the data).
            action_logits: written by the actor, ``[*B, H, A, num_bins]``. Defaults to ``("vla_action", "logits")``.
            text_logits: written by the actor, ``[*B, L, vocab]`` (not read
                with ``use_text_logits=False``). Defaults to ``("prompt", "text_logits")``.
            labels, label_mask, segment_ids: the prompts ``[*B, L]`` (text terms only).
        """

        action_target: NestedKey = schema.ACTION_TOKENS_KEY
        action_is_pad: NestedKey = schema.ACTION_IS_PAD_KEY
        action_logits: NestedKey = schema.ACTION_LOGITS_KEY
        text_logits: NestedKey = schema.TEXT_LOGITS_KEY
        labels: NestedKey = schema.LABELS_KEY
        label_mask: NestedKey = schema.LABEL_MASK_KEY
        segment_ids: NestedKey = schema.SEGMENT_IDS_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_action",
        "loss_text",
        "action_accuracy",
        "separator_accuracy",
        "text_accuracy",
        "num_action_tokens",
        "num_text_tokens",
    ]
    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        *,
        scheme: Scheme = "inject-action-only",
        text_coef: float = 1.0,
        reduction: Literal["none", "mean", "sum"] = "mean",
        normalization: Literal["group_mean", "sum"] = "group_mean",
        use_text_logits: bool = True,
    ) -> None:
        super().__init__()
        if scheme not in SCHEMES:
            raise ValueError(f"Unknown scheme {scheme!r}. Available: {list(SCHEMES)}.")
        self.scheme = scheme
        if float(text_coef) < 0:
            raise ValueError(f"text_coef must be >= 0, got {text_coef}.")
        if reduction not in _REDUCTIONS:
            raise ValueError(f"Unknown reduction {reduction!r}. Available: {list(_REDUCTIONS)}.")
        if normalization not in _NORMALIZATIONS:
            raise ValueError(f"Unknown normalization {normalization!r}. Available: {list(_NORMALIZATIONS)}.")
        if not use_text_logits and scheme != "inject-action-only":
            raise ValueError(
                f"use_text_logits=False (an action-only policy) cannot supervise evidence text (scheme={scheme!r}); "
                "use scheme='inject-action-only' or a policy that writes text logits."
            )
        self.use_text_logits = bool(use_text_logits)
        self.text_coef = float(text_coef)
        self.reduction = reduction
        self.normalization = normalization
        self._call_logits_only = isinstance(actor_network, VLAWrapperBase)
        self.convert_to_functional(actor_network, "actor_network")

    @property
    def supervises_text(self) -> bool:
        """Whether evidence tokens are supervised (schemes (a) and (b))."""
        return self.scheme != "inject-action-only"

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        read = [*self.actor_network.in_keys, keys.action_target, keys.action_is_pad]
        if self.use_text_logits:
            read += [keys.labels, keys.label_mask, keys.segment_ids]
        return list(dict.fromkeys(read))

    # -- helpers (shape checks only: no data-dependent branch) -------------------------------
    def _get(self, tensordict: TensorDictBase, key: NestedKey, name: str, hint: str) -> torch.Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: key {key!r} ({name}) is missing. {hint} (or set_keys({name}=...)).")
        return value

    def _reduce(self, nll_sum: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        """Combine the per-sample nll sums ``[*B]`` of a group under ``normalization`` and ``reduction``."""
        if self.normalization == "group_mean":
            # nll_b * B / sum(count): the mean over the batch is the token mean of the group.
            per_sample = nll_sum * (max(count.numel(), 1) / count.sum().clamp(min=1).float())
        else:
            per_sample = nll_sum
        if self.reduction == "mean":
            return per_sample.mean()
        if self.reduction == "sum":
            return per_sample.sum()
        return per_sample

    # -- the loss -----------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute the loss terms and diagnostics of a batch of any shape ``*B``.

        Raises:
            KeyError: when a read key is missing (the targets, the prompts or
                the logits the actor should write).
            ValueError: on misshaped targets, pad masks, logits or prompts.
        """
        keys = self.tensor_keys
        target = self._get(
            tensordict, keys.action_target, "action_target",
            "Add the target action bins [*B, H, A] (ActionChunkTransform + ActionTokenizerTransform)",
        )
        batch_shape = tuple(target.shape[:-2])
        horizon, dim = target.shape[-2:]
        is_pad = tensordict.get(keys.action_is_pad, None)
        weights = torch.ones(target.shape, dtype=torch.bool, device=target.device)
        if is_pad is not None:
            # A [*B] or [*B, H, 1] mask would broadcast silently against [*B, H, A].
            if tuple(is_pad.shape) != (*batch_shape, horizon):
                raise ValueError(
                    f"{keys.action_is_pad!r} must be shaped [*B, chunk_size] = {[*batch_shape, horizon]}, got "
                    f"{tuple(is_pad.shape)}. Build chunks with ActionChunkTransform(chunk_size={horizon})."
                )
            weights = weights & ~is_pad.bool().unsqueeze(-1)

        data = tensordict.copy()
        with self.actor_network_params.to_module(self.actor_network):
            if self._call_logits_only:
                data = self.actor_network(data, logits_only=True)
            else:
                data = self.actor_network(data)
        action_logits = self._get(
            data, keys.action_logits, "action_logits",
            f"The actor {type(self.actor_network).__name__} must write the action logits [*B, H, A, num_bins]",
        )
        if tuple(action_logits.shape[:-1]) != tuple(target.shape):
            raise ValueError(
                f"action logits {tuple(action_logits.shape)} do not match the targets {tuple(target.shape)} "
                "([*B, H, A, num_bins] vs [*B, H, A]): the policy's chunk_size and action_dim must match the data."
            )
        # Action tokens: the labels at unsupervised (padded) steps are replaced before use.
        action_labels = torch.where(weights, target, torch.zeros_like(target))
        log_probs = action_logits.float().log_softmax(-1)
        action_nll = -log_probs.gather(-1, action_labels.unsqueeze(-1)).squeeze(-1)
        # select, not multiply: a non-finite logit at an unsupervised step must not reach the loss
        action_nll = torch.where(weights, action_nll, torch.zeros_like(action_nll))
        sum_dims = (-2, -1)
        action_sum = action_nll.sum(sum_dims)
        action_count = weights.sum(sum_dims)
        action_hits = ((action_logits.argmax(-1) == action_labels) & weights).sum()

        zeros = torch.zeros(batch_shape, device=action_sum.device)
        sep_sum, sep_count, text_sum, text_count = zeros, zeros.long(), zeros, zeros.long()
        sep_hits = text_hits = torch.zeros((), dtype=torch.long, device=action_sum.device)
        if self.use_text_logits:
            hint = "Build the prompts with PromptTransform(policy.prompt_builder, scheme=...)"
            text_logits = self._get(data, keys.text_logits, "text_logits",
                                    f"The actor {type(self.actor_network).__name__} must write the text logits [*B, L, vocab] "
                                    "(InContextVLA writes them when the data carry prompts: build them with "
                                    "PromptTransform(policy.prompt_builder, scheme=...))")
            labels = self._get(tensordict, keys.labels, "labels", hint)
            label_mask = self._get(tensordict, keys.label_mask, "label_mask", hint).bool()
            segments = self._get(tensordict, keys.segment_ids, "segment_ids", hint)
            shape = tuple(labels.shape)
            for name, value in (("label_mask", label_mask), ("segment_ids", segments)):
                if tuple(value.shape) != shape:
                    raise ValueError(f"{name} has shape {tuple(value.shape)} but labels has {shape}: rebuild the prompts.")
            if shape[:-1] != batch_shape or tuple(text_logits.shape[:-1]) != shape:
                raise ValueError(
                    f"prompts {shape} and text logits {tuple(text_logits.shape)} must be [*B, L] and [*B, L, vocab] "
                    f"with *B = {list(batch_shape)} (the targets' batch)."
                )
            # Position i predicts token i + 1; labels of unsupervised positions are replaced before use.
            target_mask = label_mask[..., 1:]
            target_segments = segments[..., 1:]
            sep_mask = target_mask & (target_segments == SEGMENT_SEPARATOR)
            if self.supervises_text:
                text_mask = target_mask & (target_segments == SEGMENT_EVIDENCE)
            else:
                text_mask = torch.zeros_like(target_mask)
            used = sep_mask | text_mask
            text_labels = torch.where(used, labels[..., 1:], torch.zeros_like(labels[..., 1:]))
            logits = text_logits[..., :-1, :]
            token_nll = -logits.float().log_softmax(-1).gather(-1, text_labels.unsqueeze(-1)).squeeze(-1)
            hits = logits.argmax(-1) == text_labels
            zero_nll = torch.zeros_like(token_nll)
            sep_sum, sep_count = torch.where(sep_mask, token_nll, zero_nll).sum(-1), sep_mask.sum(-1)
            text_sum, text_count = torch.where(text_mask, token_nll, zero_nll).sum(-1), text_mask.sum(-1)
            sep_hits, text_hits = (hits & sep_mask).sum(), (hits & text_mask).sum()

        group_count = action_count + sep_count
        out = {"loss_action": self._reduce(action_sum + sep_sum, group_count)}
        if self.supervises_text:
            out["loss_text"] = self.text_coef * self._reduce(text_sum, text_count)
        with torch.no_grad():
            out["action_accuracy"] = action_hits.float() / action_count.sum().clamp(min=1)
            out["separator_accuracy"] = sep_hits.float() / sep_count.sum().clamp(min=1)
            out["text_accuracy"] = text_hits.float() / text_count.sum().clamp(min=1)
            out["num_action_tokens"] = group_count.sum().float()
            out["num_text_tokens"] = text_count.sum().float()
        return TensorDict(out, batch_size=[])
