"""MaskedBCLoss: behaviour cloning on the supervised positions of a prompt (paper Eq. 1-3).

The loss reads the prompts of :meth:`talker_rl.modules.InContextVLA.build_prompts`
(built here from the instruction, caption and action targets when absent) and
runs one teacher-forced pass of the policy. Only positions whose
``("prompt", "label_mask")`` is set contribute; a label anywhere else is never
read, so changing it changes neither the loss nor any gradient.

Terms (token-level means over the batch):

* ``loss_action``: cross-entropy of the action tokens (the hidden state at
  action position ``j`` against bin ``j``) and of the separator that precedes
  them (predicted from the previous position), Eq. 3. Chunk steps flagged in
  ``action_is_pad`` ``[B, H]`` are excluded.
* ``loss_text`` (schemes ``inject-supervise-text`` and ``generate`` only):
  next-token cross-entropy of the evidence tokens, the language term of
  Eq. 2, scaled by ``text_coef``.

Diagnostics (detached, not losses):

* ``action_accuracy``: fraction of supervised action tokens whose argmax bin
  is the label.
* ``separator_accuracy``: fraction of prompts whose separator is the argmax
  next token.
* ``text_accuracy``: fraction of supervised evidence tokens predicted
  exactly (schemes (a)/(b)).
* ``num_action_tokens``, ``num_text_tokens``: supervised tokens in the batch.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.objectives import LossModule

from talker_rl import schema
from talker_rl.modules._keys import (
    ATTENTION_MASK_KEY,
    INPUT_IDS_KEY,
    LABEL_MASK_KEY,
    LABELS_KEY,
    SEGMENT_IDS_KEY,
)
from talker_rl.modules._prompt import (
    SEGMENT_ACTION,
    SEGMENT_EVIDENCE,
    SEGMENT_SEPARATOR,
    Scheme,
    check_scheme,
)

__all__ = ["MaskedBCLoss"]


class MaskedBCLoss(LossModule):
    """Cross-entropy on the supervised positions of the chosen scheme.

    Args:
        actor_network (InContextVLA): the policy to train.

    Keyword Args:
        scheme (str): ``"inject-action-only"`` (c, ours: separator + actions),
            ``"inject-supervise-text"`` (b) or ``"generate"`` (a) (evidence,
            separator and actions). Defaults to ``"inject-action-only"``.
        text_coef (float): weight of ``loss_text``. Defaults to 1.

    Raises:
        ValueError: on an unknown scheme or a negative ``text_coef``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict, NonTensorStack
        >>> from talker_rl.modules import InContextVLA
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
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_text']
        >>> int(out["num_action_tokens"])  # 4 + 2 action tokens (one padded step) + 2 separators
        8
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by the loss (the prompt keys of :mod:`talker_rl.modules._keys`).

        Attributes:
            input_ids, attention_mask, labels, label_mask, segment_ids: the prompts ``[B, L]``.
            action_is_pad: padded chunk steps, bool ``[B, H]`` (optional in the data).
        """

        input_ids: NestedKey = INPUT_IDS_KEY
        attention_mask: NestedKey = ATTENTION_MASK_KEY
        labels: NestedKey = LABELS_KEY
        label_mask: NestedKey = LABEL_MASK_KEY
        segment_ids: NestedKey = SEGMENT_IDS_KEY
        action_is_pad: NestedKey = schema.ACTION_IS_PAD_KEY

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

    def __init__(self, actor_network, *, scheme: Scheme = "inject-action-only", text_coef: float = 1.0) -> None:
        super().__init__()
        self.scheme = check_scheme(scheme)
        if float(text_coef) < 0:
            raise ValueError(f"text_coef must be >= 0, got {text_coef}.")
        self.text_coef = float(text_coef)
        self.actor_network = actor_network

    @property
    def supervises_text(self) -> bool:
        return self.scheme != "inject-action-only"

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return [*self.actor_network.in_keys, keys.input_ids, keys.attention_mask, keys.labels, keys.label_mask, keys.segment_ids]

    # -- validation -------------------------------------------------------------------------
    def _prompts(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        keys = self.tensor_keys
        if tensordict.get(keys.input_ids, None) is None:
            tensordict = tensordict.copy().update(self.actor_network.build_prompts(tensordict, scheme=self.scheme))
        prompts = {}
        for name in ("input_ids", "attention_mask", "labels", "label_mask", "segment_ids"):
            value = tensordict.get(getattr(keys, name), None)
            if value is None:
                raise KeyError(
                    f"{type(self).__name__}: prompt key {getattr(keys, name)!r} ({name}) is missing. Build all prompt "
                    "keys with policy.build_prompts(td, scheme=...) or pass none of them (the loss builds them), "
                    f"or set_keys({name}=<your key>)."
                )
            prompts[name] = value
        shape = prompts["input_ids"].shape
        if len(shape) != 2 or shape[0] != tensordict.batch_size[0]:
            raise ValueError(
                f"input_ids must be shaped [B, L] with B={tensordict.batch_size[0]} (the tensordict batch), got {tuple(shape)}."
            )
        for name, value in prompts.items():
            if value.shape != shape:
                raise ValueError(f"{name} has shape {tuple(value.shape)} but input_ids has {tuple(shape)}: rebuild the prompts.")
        return prompts

    def _action_weights(self, tensordict: TensorDictBase, label_mask: torch.Tensor) -> torch.Tensor:
        policy = self.actor_network
        batch, horizon, dim = label_mask.shape[0], policy.chunk_size, policy.action_dim
        weights = label_mask[:, -horizon * dim :].reshape(batch, horizon, dim)
        is_pad = tensordict.get(self.tensor_keys.action_is_pad, None)
        if is_pad is not None:
            # A [B] or [B, H, 1] mask would broadcast silently against [B, H, A].
            if tuple(is_pad.shape) != (batch, horizon):
                raise ValueError(
                    f"{self.tensor_keys.action_is_pad!r} must be shaped [B, chunk_size] = [{batch}, {horizon}], got "
                    f"{tuple(is_pad.shape)}. Build chunks with ActionChunkTransform(chunk_size={horizon})."
                )
            weights = weights & ~is_pad.bool().unsqueeze(-1)
        return weights

    # -- the loss -----------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute the loss terms and diagnostics of a flat batch ``[B]``.

        Raises:
            KeyError: when some but not all prompt keys are present, or the
                inputs needed to build the prompts are missing.
            ValueError: on prompts of inconsistent shapes, a misshaped
                ``action_is_pad``, or evidence supervised under scheme (c).
        """
        if tensordict.batch_dims != 1:
            raise ValueError(
                f"{type(self).__name__} expects a flat batch [B], got batch_size={tuple(tensordict.batch_size)}; "
                "reshape(-1) first."
            )
        prompts = self._prompts(tensordict)
        label_mask = prompts["label_mask"].bool()
        segments = prompts["segment_ids"]
        labels = prompts["labels"]
        if not self.supervises_text and bool((label_mask & (segments == SEGMENT_EVIDENCE)).any()):
            raise ValueError(
                "the prompts supervise evidence tokens but the loss scheme is 'inject-action-only'; build them with "
                "scheme='inject-action-only' or use the loss with the prompts' scheme."
            )
        if bool(label_mask[:, 0].any()):
            raise ValueError("label_mask is set at position 0, which no position predicts.")
        policy = self.actor_network
        outputs = policy.sequence_outputs(
            tensordict,
            input_ids=prompts["input_ids"],
            attention_mask=prompts["attention_mask"],
            segment_ids=segments,
        )
        # Action tokens: the query at action position j predicts label j.
        n = policy.num_action_tokens
        action_logits = outputs.get("action_logits")
        weights = self._action_weights(tensordict, label_mask)
        action_labels = torch.where(weights, labels[:, -n:].reshape(weights.shape), 0)
        action_nll = F.cross_entropy(action_logits.flatten(0, -2), action_labels.flatten(), reduction="none")
        action_nll = action_nll.view(weights.shape) * weights
        # Text tokens (separator, evidence): position i is predicted from i - 1;
        # only supervised positions are gathered, so no other label is ever read.
        hidden = outputs.get("hidden")[:, :-1]
        target_mask = label_mask[:, 1:]
        target_segments = segments[:, 1:]
        sep_mask = target_mask & (target_segments == SEGMENT_SEPARATOR)
        text_mask = target_mask & (target_segments == SEGMENT_EVIDENCE)
        text_labels = labels[:, 1:]
        sep_logits = policy.text_logits(hidden[sep_mask])
        sep_nll = F.cross_entropy(sep_logits, text_labels[sep_mask], reduction="sum")
        num_action = weights.sum() + sep_mask.sum()
        loss_action = (action_nll.sum() + sep_nll) / num_action.clamp(min=1)
        out = {"loss_action": loss_action}
        num_text = text_mask.sum()
        text_accuracy = torch.zeros((), device=loss_action.device)
        if self.supervises_text:
            text_logits = policy.text_logits(hidden[text_mask])
            text_targets = text_labels[text_mask]
            text_nll = F.cross_entropy(text_logits, text_targets, reduction="sum") / num_text.clamp(min=1)
            out["loss_text"] = self.text_coef * text_nll
            text_accuracy = (text_logits.argmax(-1) == text_targets).float().sum() / num_text.clamp(min=1)
        with torch.no_grad():
            correct = (action_logits.argmax(-1) == action_labels) & weights
            out["action_accuracy"] = correct.sum().float() / weights.sum().clamp(min=1)
            out["separator_accuracy"] = (sep_logits.argmax(-1) == text_labels[sep_mask]).float().sum() / sep_mask.sum().clamp(min=1)
            out["text_accuracy"] = text_accuracy.detach()
            out["num_action_tokens"] = num_action.float()
            out["num_text_tokens"] = num_text.float()
        return TensorDict(out, batch_size=[])
