"""MaskedBCLoss: behaviour cloning on the supervised positions of a prompt (paper Eq. 1-3).

The loss follows torchrl's :class:`~torchrl.objectives.LossModule`
conventions: the actor is made functional (``loss.actor_network_params``),
every key it reads is an :class:`_AcceptedKeys` field (``set_keys``), it
reduces with ``reduction`` and works on batches of any shape ``*B``. The
forward has no data-dependent Python branch (shapes only), so it can be
``vmap``-ed and compiled, except for one opt-out shortcut: with an actor that
declares ``reads_text_logits_positions`` (:class:`~talker_rl.modules.InContextVLA`)
the loss writes the prompt positions it supervises at ``text_logits_positions``
``[*B, P]`` (P: the most supervised positions of a row, read from the data) and
reads the actor's ``selected_text_logits`` ``[*B, P, vocab]`` there instead of
the ``[*B, L, vocab]`` text logits; ``select_text_positions=False`` turns it off
(for ``vmap`` / ``torch.compile``). Both give the same terms.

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

* ``loss_call`` (``call_coef > 0`` only): the cross-entropy of the policy's
  2-way call logits ``call_logits`` ``[*B, 2]`` against the call target
  ``call_target`` (default ``schema.KEYFRAME_KEY``, bool ``[*B, 1]`` or
  ``[*B]``: the demos' keyframes become tool calls, 1 = call), times
  ``call_coef``; one token per sample, so both normalizations give the
  per-sample cross-entropy. The actor must write the call logits in its
  teacher-forced pass (``InContextVLA(..., tool_calls=True)`` does, from the
  positions before the evidence segment: the caption of the keyframe rows is
  in the prompt, but the call logit never sees it).

* ``loss_target`` (``target_coef > 0`` only): an auxiliary regression of the
  named object's pixel. The actor writes its estimate ``target_uv`` ``[*B, 2]``
  normalised to ``[-1, 1]`` (``InContextVLA(..., target_head=True)``); the
  target is the demos' evidence for object slot ``target_slot`` (0: the object
  the instruction names) at ``target_pixels`` ``[*B, K, 2]`` in pixels,
  normalised by the width and height of the image at ``target_image``
  (``2 * u / W - 1``). Per sample: the Huber loss (``beta = 0.05``, about 2 px
  at 84 px) summed over the two coordinates, times ``target_coef``; rows whose
  target is not finite (the tools abstained, an empty slot) are left out
  (``group_mean``: the mean over the rows that have one). For a policy that
  must reach the named object, it is a direct signal to locate it, where the
  action tokens' loss gives only an indirect one.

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

``label_sigma`` (bins, default 0): with ``label_sigma > 0`` an action token's
target is not the one-hot label bin but a discretised Gaussian of that standard
deviation centred on it (the "HL-Gauss" histogram loss of Imani & White 2018
and Farebrother et al. 2024), so that predicting a neighbouring bin costs less
than a far one: the action bins are ordered values, not unrelated classes. The
nll becomes the cross-entropy ``-sum_j q_j log p_j``; separators and evidence
tokens keep their one-hot targets.

Diagnostics (detached scalars over the batch, never losses):

* ``action_accuracy``: fraction of supervised action tokens whose argmax bin is the label.
* ``action_bin_error``: mean absolute distance in bins between the argmax and the label of the supervised action tokens.
* ``separator_accuracy``: fraction of supervised separators predicted exactly.
* ``text_accuracy``: fraction of supervised evidence tokens predicted exactly (0 under scheme (c)).
* ``num_action_tokens``: supervised action tokens plus separators.
* ``num_text_tokens``: supervised evidence tokens (0 under scheme (c)).
* ``call_accuracy`` (``call_coef > 0`` only): fraction of samples whose argmax call decision is the target.
* ``target_pixel_error`` (``target_coef > 0`` only): mean distance in pixels between the estimated and the
  evidence's target pixel, over the rows that have one.
* ``num_target_rows`` (``target_coef > 0`` only): rows with a finite target.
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
_TARGET_BETA = 0.05  # Huber threshold of loss_target, in normalised units (about 2 px at 84 px)
_NORMALIZATIONS = ("group_mean", "sum")


def _supervised_positions(used: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The supervised positions of each row of ``used`` ``[*B, L - 1]``, ascending: ``(positions, valid)``
    ``[*B, P]`` with ``P`` the most of any row; a shorter row is padded with position 0, marked invalid."""
    width = used.shape[-1]
    count = int(used.sum(-1).max()) if used.numel() else 0
    order = torch.arange(width, device=used.device).expand_as(used)
    # unsupervised positions sort after every supervised one, each keeping its order
    positions = torch.where(used, order, order + width).sort(-1).values[..., :count]
    valid = positions < width
    return torch.where(valid, positions, torch.zeros_like(positions)), valid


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
        label_sigma (float): standard deviation in bins of the Gaussian
            action targets (0, the default: one-hot; see the module docstring).
        call_coef (float): weight of ``loss_call``, the call-token term (0,
            the default: not computed, nothing about calls is read).
        target_coef (float): weight of ``loss_target``, the target-pixel term
            (0, the default: not computed, nothing about targets is read).
        target_slot (int): the object slot of ``target_pixels`` to regress.
            Defaults to 0 (the named object).
        select_text_positions (bool): ask an actor that declares
            ``reads_text_logits_positions`` for the text logits at the
            supervised positions only (the module docstring). Default True;
            False for ``vmap`` / ``torch.compile``.

    Raises:
        ValueError: on an unknown scheme, reduction or normalization, a
            negative ``text_coef``, ``label_sigma``, ``call_coef`` or
            ``target_coef``, a negative ``target_slot``, or
            ``use_text_logits=False`` with a text scheme.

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

        Teaching the call token (a policy with a call head; the keyframes are the calls):

        >>> caller = InContextVLA(action_dim=2, chunk_size=2, hidden_size=32, num_layers=1, num_heads=2,
        ...                       image_patch_size=4, image_grid_size=2, tool_calls=True)
        >>> td["evidence", "keyframe"] = torch.tensor([[True], [False]])
        >>> out = MaskedBCLoss(caller, scheme="inject-supervise-text", call_coef=0.5)(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_")), out["loss_call"].shape
        (['loss_action', 'loss_call', 'loss_text'], torch.Size([]))

        Locating the named object (a policy with a target head; the evidence's pixels are the targets):

        >>> locator = InContextVLA(action_dim=2, chunk_size=2, hidden_size=32, num_layers=1, num_heads=2,
        ...                        image_patch_size=4, image_grid_size=2, target_head=True)
        >>> td["evidence", "objects", "uv"] = torch.tensor([[[4.0, 12.0]], [[float("nan"), float("nan")]]])
        >>> out = MaskedBCLoss(locator, scheme="inject-supervise-text", target_coef=1.0)(td)
        >>> int(out["num_target_rows"]), out["loss_target"].shape  # the second row's tools abstained
        (1, torch.Size([]))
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
            text_logits_positions: written by the loss for an actor that reads
                it, int64 ``[*B, P]``. Defaults to ``("prompt", "text_logits_positions")``.
            selected_text_logits: written by such an actor, ``[*B, P, vocab]``.
                Defaults to ``("prompt", "selected_text_logits")``.
            labels, label_mask, segment_ids: the prompts ``[*B, L]`` (text terms only).
            call_target: the call targets, bool or 0/1 ``[*B, 1]`` or ``[*B]``
                (read only with ``call_coef > 0``). Defaults to ``("evidence", "keyframe")``.
            call_logits: written by the actor, ``[*B, 2]`` (read only with
                ``call_coef > 0``). Defaults to ``("tool_call", "logits")``.
            target_pixels: the evidence's object pixels, float ``[*B, K, 2]``
                (read only with ``target_coef > 0``). Defaults to ``("evidence", "objects", "uv")``.
            target_image: the image whose width and height normalise them,
                ``[*B, C, H, W]`` (its shape only). Defaults to ``("observation", "image")``.
            target_uv: written by the actor, ``[*B, 2]`` in ``[-1, 1]``.
                Defaults to ``("vla_action", "target_uv")``.
        """

        action_target: NestedKey = schema.ACTION_TOKENS_KEY
        action_is_pad: NestedKey = schema.ACTION_IS_PAD_KEY
        action_logits: NestedKey = schema.ACTION_LOGITS_KEY
        text_logits: NestedKey = schema.TEXT_LOGITS_KEY
        text_logits_positions: NestedKey = schema.TEXT_LOGITS_POSITIONS_KEY
        selected_text_logits: NestedKey = schema.SELECTED_TEXT_LOGITS_KEY
        labels: NestedKey = schema.LABELS_KEY
        label_mask: NestedKey = schema.LABEL_MASK_KEY
        segment_ids: NestedKey = schema.SEGMENT_IDS_KEY
        call_target: NestedKey = schema.KEYFRAME_KEY
        call_logits: NestedKey = schema.TOOL_CALL_LOGITS_KEY
        target_pixels: NestedKey = schema.OBJECTS_UV_KEY
        target_image: NestedKey = schema.IMAGE_KEY
        target_uv: NestedKey = schema.TARGET_UV_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_action",
        "loss_text",
        "action_accuracy",
        "action_bin_error",
        "separator_accuracy",
        "text_accuracy",
        "num_action_tokens",
        "num_text_tokens",
        "loss_call",
        "call_accuracy",
        "loss_target",
        "target_pixel_error",
        "num_target_rows",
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
        label_sigma: float = 0.0,
        call_coef: float = 0.0,
        target_coef: float = 0.0,
        target_slot: int = 0,
        select_text_positions: bool = True,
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
        if not float(label_sigma) >= 0:
            raise ValueError(f"label_sigma must be >= 0 bins (0: one-hot targets), got {label_sigma}.")
        self.label_sigma = float(label_sigma)
        if not float(call_coef) >= 0:
            raise ValueError(f"call_coef must be >= 0 (0: no call-token term), got {call_coef}.")
        self.call_coef = float(call_coef)
        if not float(target_coef) >= 0:
            raise ValueError(f"target_coef must be >= 0 (0: no target-pixel term), got {target_coef}.")
        self.target_coef = float(target_coef)
        if isinstance(target_slot, bool) or not isinstance(target_slot, int) or target_slot < 0:
            raise ValueError(f"target_slot must be an object slot index >= 0 (0: the named object), got {target_slot!r}.")
        self.target_slot = target_slot
        self.use_text_logits = bool(use_text_logits)
        self.text_coef = float(text_coef)
        self.reduction = reduction
        self.normalization = normalization
        self._call_logits_only = isinstance(actor_network, VLAWrapperBase)
        self.select_text_positions = bool(select_text_positions) and bool(
            getattr(actor_network, "reads_text_logits_positions", False)
        )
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
        if self.call_coef > 0:
            read.append(keys.call_target)
        if self.target_coef > 0:
            read += [keys.target_pixels, keys.target_image]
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

    def _soft_targets(self, labels: torch.Tensor, num_bins: int) -> torch.Tensor:
        """Discretised Gaussian targets ``[*B, H, A, num_bins]`` centred on the label bins."""
        bins = torch.arange(num_bins, device=labels.device, dtype=torch.float32)
        logits = -0.5 * ((bins - labels.unsqueeze(-1).float()) / self.label_sigma) ** 2
        return logits.softmax(-1)

    def _target_uv(self, tensordict: TensorDictBase, batch_shape: tuple) -> tuple:
        """``(target [*B, 2] in [-1, 1], has_target [*B], half size [2] in pixels)`` of the target slot."""
        keys = self.tensor_keys
        pixels = self._get(
            tensordict, keys.target_pixels, "target_pixels",
            "Train on annotated demos (`talker-rl data-engine --write-to`): their evidence holds the object pixels "
            "[*B, K, 2]",
        )
        image = self._get(tensordict, keys.target_image, "target_image", "The image [*B, C, H, W] normalises them")
        if tuple(pixels.shape[: len(batch_shape)]) != batch_shape or pixels.dim() != len(batch_shape) + 2 \
                or pixels.shape[-1] != 2:
            raise ValueError(
                f"{keys.target_pixels!r} (target_pixels) must be shaped [*B, K, 2] with *B = {list(batch_shape)}, "
                f"got {tuple(pixels.shape)}."
            )
        if pixels.shape[-2] <= self.target_slot:
            raise ValueError(
                f"target_slot={self.target_slot} but {keys.target_pixels!r} holds {pixels.shape[-2]} object slots; "
                f"pass a slot in [0, {pixels.shape[-2] - 1}]."
            )
        if tuple(image.shape[: len(batch_shape)]) != batch_shape or image.dim() != len(batch_shape) + 3:
            raise ValueError(
                f"{keys.target_image!r} (target_image) must be shaped [*B, C, H, W] with *B = {list(batch_shape)}, "
                f"got {tuple(image.shape)}."
            )
        height, width = image.shape[-2:]
        uv = pixels[..., self.target_slot, :].float()
        scale = torch.tensor([width / 2.0, height / 2.0], device=uv.device)
        has_target = torch.isfinite(uv).all(-1)
        return uv / scale - 1.0, has_target, scale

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

        call_target = None
        if self.call_coef > 0:
            call_target = self._get(
                tensordict, keys.call_target, "call_target",
                "Add the call targets [*B, 1] (the demos' keyframes: annotate them with the evidence pipeline)",
            )
            if tuple(call_target.shape) not in (batch_shape, (*batch_shape, 1)):
                raise ValueError(
                    f"{keys.call_target!r} (call_target) must be shaped [*B] or [*B, 1] with *B = {list(batch_shape)}, "
                    f"got {tuple(call_target.shape)}."
                )
            call_target = (call_target.reshape(batch_shape) != 0).long()  # bool or 0/1 -> class 0 (act) / 1 (call)
        target_uv = None
        if self.target_coef > 0:
            target_uv = self._target_uv(tensordict, batch_shape)
        data = tensordict.copy()
        if self.use_text_logits:
            hint = "Build the prompts with PromptTransform(policy.prompt_builder, scheme=...)"
            labels = self._get(tensordict, keys.labels, "labels", hint)
            label_mask = self._get(tensordict, keys.label_mask, "label_mask", hint).bool()
            segments = self._get(tensordict, keys.segment_ids, "segment_ids", hint)
            shape = tuple(labels.shape)
            for name, value in (("label_mask", label_mask), ("segment_ids", segments)):
                if tuple(value.shape) != shape:
                    raise ValueError(f"{name} has shape {tuple(value.shape)} but labels has {shape}: rebuild the prompts.")
            if shape[:-1] != batch_shape:
                raise ValueError(
                    f"prompts {shape} must be [*B, L] with *B = {list(batch_shape)} (the targets' batch)."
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
            if self.select_text_positions:
                positions, valid = _supervised_positions(used)
                data.set(keys.text_logits_positions, positions)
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
        if self.label_sigma > 0:
            action_nll = -(self._soft_targets(action_labels, log_probs.shape[-1]) * log_probs).sum(-1)
        else:
            action_nll = -log_probs.gather(-1, action_labels.unsqueeze(-1)).squeeze(-1)
        # select, not multiply: a non-finite logit at an unsupervised step must not reach the loss
        action_nll = torch.where(weights, action_nll, torch.zeros_like(action_nll))
        sum_dims = (-2, -1)
        action_sum = action_nll.sum(sum_dims)
        action_count = weights.sum(sum_dims)
        predicted = action_logits.argmax(-1)
        action_hits = ((predicted == action_labels) & weights).sum()
        bin_error = torch.where(weights, (predicted - action_labels).abs(), torch.zeros_like(action_labels)).sum()

        zeros = torch.zeros(batch_shape, device=action_sum.device)
        sep_sum, sep_count, text_sum, text_count = zeros, zeros.long(), zeros, zeros.long()
        sep_hits = text_hits = torch.zeros((), dtype=torch.long, device=action_sum.device)
        if self.use_text_logits:
            if self.select_text_positions:
                selected = self._get(
                    data, keys.selected_text_logits, "selected_text_logits",
                    f"The actor {type(self.actor_network).__name__} declares reads_text_logits_positions and must "
                    "write the text logits at text_logits_positions [*B, P, vocab] (InContextVLA writes them when the "
                    "data carry prompts: build them with PromptTransform(policy.prompt_builder, scheme=...))",
                )
                if tuple(selected.shape[:-1]) != tuple(positions.shape):
                    raise ValueError(
                        f"selected text logits {tuple(selected.shape)} must be [*B, P, vocab] with [*B, P] = "
                        f"{list(positions.shape)} (the text_logits_positions)."
                    )
                # the supervised positions only: [*B, P] (padding entries masked by `valid`)
                logits, text_labels = selected, text_labels.gather(-1, positions)
                sep_mask = sep_mask.gather(-1, positions) & valid
                text_mask = text_mask.gather(-1, positions) & valid
            else:
                text_logits = self._get(data, keys.text_logits, "text_logits",
                                        f"The actor {type(self.actor_network).__name__} must write the text logits [*B, L, vocab] "
                                        "(InContextVLA writes them when the data carry prompts: build them with "
                                        "PromptTransform(policy.prompt_builder, scheme=...))")
                if tuple(text_logits.shape[:-1]) != shape:
                    raise ValueError(
                        f"prompts {shape} and text logits {tuple(text_logits.shape)} must be [*B, L] and [*B, L, vocab] "
                        f"with *B = {list(batch_shape)} (the targets' batch)."
                    )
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
        if call_target is not None:
            call_logits = self._get(
                data, keys.call_logits, "call_logits",
                f"The actor {type(self.actor_network).__name__} must write the call logits [*B, 2] in its teacher-forced "
                "pass (build InContextVLA with tool_calls=True)",
            )
            if tuple(call_logits.shape) != (*batch_shape, 2):
                raise ValueError(
                    f"call logits must be shaped [*B, 2] = {[*batch_shape, 2]}, got {tuple(call_logits.shape)}."
                )
            call_log_probs = call_logits.float().log_softmax(-1)
            call_nll = -call_log_probs.gather(-1, call_target.unsqueeze(-1)).squeeze(-1)
            out["loss_call"] = self.call_coef * self._reduce(call_nll, torch.ones_like(call_target))
            with torch.no_grad():
                out["call_accuracy"] = (call_logits.argmax(-1) == call_target).float().mean()
        if target_uv is not None:
            target_norm, has_target, scale = target_uv
            estimate = self._get(
                data, keys.target_uv, "target_uv",
                f"The actor {type(self.actor_network).__name__} must write its target estimate [*B, 2] in its "
                "teacher-forced pass (build InContextVLA with target_head=True)",
            )
            if tuple(estimate.shape) != (*batch_shape, 2):
                raise ValueError(
                    f"the target estimate must be shaped [*B, 2] = {[*batch_shape, 2]}, got {tuple(estimate.shape)}."
                )
            estimate = estimate.float()
            target_norm, has_target, scale = (t.to(estimate.device) for t in (target_norm, has_target, scale))
            safe = torch.where(has_target.unsqueeze(-1), target_norm, estimate.detach())  # no NaN into the graph
            huber = torch.nn.functional.smooth_l1_loss(estimate, safe, reduction="none", beta=_TARGET_BETA).sum(-1)
            huber = torch.where(has_target, huber, torch.zeros_like(huber))
            out["loss_target"] = self.target_coef * self._reduce(huber, has_target.long())
            with torch.no_grad():
                error = ((estimate - safe) * scale).norm(dim=-1)
                out["target_pixel_error"] = torch.where(has_target, error, torch.zeros_like(error)).sum() / (
                    has_target.sum().clamp(min=1)
                )
                out["num_target_rows"] = has_target.sum().float()
        with torch.no_grad():
            out["action_accuracy"] = action_hits.float() / action_count.sum().clamp(min=1)
            out["action_bin_error"] = bin_error.float() / action_count.sum().clamp(min=1)
            out["separator_accuracy"] = sep_hits.float() / sep_count.sum().clamp(min=1)
            out["text_accuracy"] = text_hits.float() / text_count.sum().clamp(min=1)
            out["num_action_tokens"] = group_count.sum().float()
            out["num_text_tokens"] = text_count.sum().float()
        return TensorDict(out, batch_size=[])
