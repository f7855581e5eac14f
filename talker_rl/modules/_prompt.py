"""Prompt assembly for in-context post-training (paper Eq. 3, "In-Context Post-Training").

A prompt is the token sequence::

    <bos> instruction | <image> x P | <state> | <spatial>...</spatial> | <sep> | <action> x (H * A)
      INSTRUCTION        IMAGE        STATE        EVIDENCE              SEPARATOR   ACTION

``P`` image tokens and one proprio token are placeholders: the policy puts the
vision encoder's tokens and the projected state there. The ``H * A`` action
positions are the parallel action queries of an OpenVLA-OFT style decoder: the
hidden state at action position ``j`` predicts the ``j``-th action token
(chunk step ``j // A``, dimension ``j % A``) in one forward pass. Text
positions are predicted from the previous position, as in any causal LM.

The caption is empty on non-keyframes: then the evidence segment is absent and
the policy is a plain VLA. The supervision mask depends on the scheme:

=========================  ======================================  =========================
scheme                     supervised positions (``label_mask``)    evidence at inference
=========================  ======================================  =========================
``inject-action-only``     separator + actions  (c, ours)           given (injected)
``inject-supervise-text``  evidence + separator + actions  (b)      given (injected)
``generate``               evidence + separator + actions  (a)      written by the policy
=========================  ======================================  =========================

Schemes (a) and (b) train on the same sequence and mask; they differ only at
inference.

Context budget: a prompt never exceeds ``max_length`` tokens. With
``truncation="caption"`` (the default) an over-long caption loses its tail
but keeps its closing ``</spatial>`` tag; the instruction, image, state,
separator and action tokens are never cut. When even those do not fit,
:meth:`PromptBuilder.build` raises.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.schema import (
    ATTENTION_MASK_KEY,
    INPUT_IDS_KEY,
    LABEL_MASK_KEY,
    LABELS_KEY,
    PROMPT_TRUNCATED_KEY,
    SCHEMES,
    SEGMENT_ACTION,
    SEGMENT_EVIDENCE,
    SEGMENT_IDS_KEY,
    SEGMENT_IMAGE,
    SEGMENT_INSTRUCTION,
    SEGMENT_PAD,
    SEGMENT_SEPARATOR,
    SEGMENT_STATE,
    TEXT_LOGITS_KEY,
)
from talker_rl.modules._tokenizer import EVIDENCE_CLOSE, EVIDENCE_OPEN, SPECIAL_TOKENS, ensure_prompt_tokens

__all__ = [
    "PromptBuilder",
    "PromptTransform",
    "TEXT_LOGITS_KEY",
    "Scheme",
    "SCHEMES",
    "IGNORE_INDEX",
    "SEGMENT_PAD",
    "SEGMENT_INSTRUCTION",
    "SEGMENT_IMAGE",
    "SEGMENT_STATE",
    "SEGMENT_EVIDENCE",
    "SEGMENT_SEPARATOR",
    "SEGMENT_ACTION",
]

Scheme = Literal["inject-action-only", "inject-supervise-text", "generate"]
#: Label of positions without a target.
IGNORE_INDEX = -100


def check_scheme(scheme: str) -> str:
    if scheme not in SCHEMES:
        raise ValueError(f"Unknown scheme {scheme!r}. Available: {list(SCHEMES)}.")
    return scheme


class PromptBuilder:
    """Assemble ``[instruction, image, evidence, separator, actions]`` prompts.

    Args:
        tokenizer: a ``transformers`` fast tokenizer; the prompt tokens are
            added where missing (:func:`~talker_rl.modules.ensure_prompt_tokens`).

    Keyword Args:
        num_image_tokens (int): image placeholders per prompt (the vision
            encoder's ``num_tokens``).
        chunk_size (int): action chunk length ``H``. Defaults to 8.
        action_dim (int): action dimensions ``A``.
        num_bins (int): action-token vocabulary (labels must lie in
            ``[0, num_bins)``). Defaults to 256.
        use_state (bool): add the proprio placeholder. Defaults to ``True``.
        max_length (int): context budget in tokens. Defaults to 256.
        truncation (str): ``"caption"`` cuts the tail of an over-long caption
            (keeping ``</spatial>``); ``"error"`` raises instead.

    Raises:
        ValueError: on sizes below 1 or an unknown ``truncation``.

    Examples:
        >>> from talker_rl.modules import PromptBuilder, load_default_tokenizer, SEGMENT_ACTION
        >>> builder = PromptBuilder(load_default_tokenizer(), num_image_tokens=4, chunk_size=2, action_dim=3)
        >>> p = builder.build("pick up the red cube", "<spatial>cube at (3,4)</spatial>",
        ...                   torch.tensor([[1, 2, 3], [4, 5, 6]]), scheme="inject-action-only")
        >>> p["prompt", "labels"][p["prompt", "segment_ids"] == SEGMENT_ACTION].tolist()
        [1, 2, 3, 4, 5, 6]
        >>> int(p["prompt", "label_mask"].sum())  # the separator and the 6 action tokens
        7
    """

    def __init__(
        self,
        tokenizer,
        *,
        num_image_tokens: int,
        chunk_size: int = 8,
        action_dim: int,
        num_bins: int = 256,
        use_state: bool = True,
        max_length: int = 256,
        truncation: Literal["caption", "error"] = "caption",
    ) -> None:
        for name, value in (
            ("num_image_tokens", num_image_tokens),
            ("chunk_size", chunk_size),
            ("action_dim", action_dim),
            ("num_bins", num_bins),
            ("max_length", max_length),
        ):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if truncation not in ("caption", "error"):
            raise ValueError(f"truncation must be 'caption' or 'error', got {truncation!r}.")
        self.tokenizer = ensure_prompt_tokens(tokenizer)
        self.num_image_tokens = int(num_image_tokens)
        self.chunk_size = int(chunk_size)
        self.action_dim = int(action_dim)
        self.num_bins = int(num_bins)
        self.use_state = bool(use_state)
        self.max_length = int(max_length)
        self.truncation = truncation
        ids = self.tokenizer.convert_tokens_to_ids
        self.pad_id = self.tokenizer.pad_token_id
        self.bos_id = self.tokenizer.bos_token_id
        self.sep_id = ids(SPECIAL_TOKENS["sep"])
        self.image_id = ids(SPECIAL_TOKENS["image"])
        self.state_id = ids(SPECIAL_TOKENS["state"])
        self.action_id = ids(SPECIAL_TOKENS["action"])
        self.close_id = ids(EVIDENCE_CLOSE)
        self._text_cache: dict[str, list[int]] = {}

    # -- sizes ---------------------------------------------------------------
    @property
    def num_action_tokens(self) -> int:
        """``H * A``, the action positions at the end of every prompt."""
        return self.chunk_size * self.action_dim

    def _encode(self, text: str) -> list[int]:
        ids = self._text_cache.get(text)
        if ids is None:
            ids = self.tokenizer(text, add_special_tokens=False).input_ids
            if len(self._text_cache) < 4096:
                self._text_cache[text] = ids
        return ids

    def _prefix(self, instruction: str) -> tuple[list[int], list[int]]:
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a str, got {type(instruction).__name__}: {instruction!r}.")
        instr = [self.bos_id, *self._encode(instruction)]
        ids = instr + [self.image_id] * self.num_image_tokens
        segments = [SEGMENT_INSTRUCTION] * len(instr) + [SEGMENT_IMAGE] * self.num_image_tokens
        if self.use_state:
            ids.append(self.state_id)
            segments.append(SEGMENT_STATE)
        return ids, segments

    def evidence_budget(self, instruction: str) -> int:
        """Caption tokens that fit in ``max_length`` after everything else.

        Raises:
            ValueError: when the instruction, image, state, separator and action
                tokens alone exceed ``max_length``.
        """
        prefix, _ = self._prefix(instruction)
        fixed = len(prefix) + 1 + self.num_action_tokens
        if fixed > self.max_length:
            raise ValueError(
                f"the prompt needs {fixed} tokens without any caption (instruction with <bos> "
                f"{len(prefix) - self.num_image_tokens - int(self.use_state)}, "
                f"image {self.num_image_tokens}, state {int(self.use_state)}, separator 1, actions "
                f"{self.num_action_tokens}) but max_length={self.max_length}. Raise max_length or shorten "
                f"the instruction {instruction!r}."
            )
        return self.max_length - fixed

    def caption_ids(self, caption: str, budget: int, *, require_tags: bool = True) -> tuple[list[int], int]:
        """Token ids of ``caption`` cut to ``budget`` and the number of tokens dropped.

        ``require_tags=False`` accepts text without the ``<spatial>`` tags
        and keeps it verbatim (evidence written by a Gen-CoT policy,
        teacher-forced again); otherwise surrounding whitespace is stripped.
        """
        if not isinstance(caption, str):
            raise TypeError(f"caption must be a str, got {type(caption).__name__}: {caption!r}.")
        if require_tags:
            caption = caption.strip()
        if not caption:
            return [], 0
        if require_tags and not (caption.startswith(EVIDENCE_OPEN) and caption.endswith(EVIDENCE_CLOSE)):
            raise ValueError(
                f"caption must be '' or wrapped in {EVIDENCE_OPEN}...{EVIDENCE_CLOSE}, got "
                f"{caption[:60]!r}{'...' if len(caption) > 60 else ''}. Render it with the caption engine "
                "or wrap the text in the tags."
            )
        ids = self._encode(caption)
        if len(ids) <= budget:
            return ids, 0
        if self.truncation == "error":
            raise ValueError(
                f"caption of {len(ids)} tokens exceeds the context budget of {budget} tokens "
                f"(max_length={self.max_length}). Raise max_length, shorten the caption, or use "
                "truncation='caption'."
            )
        dropped = len(ids) - budget
        if budget >= 2:
            ids = ids[: budget - 1] + [self.close_id]
        else:
            ids = ids[:budget]
        return ids, dropped

    def _check_actions(self, action_tokens) -> list[int] | None:
        if action_tokens is None:
            return None
        tokens = torch.as_tensor(action_tokens)
        if tokens.shape != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"action_tokens must be shaped [chunk_size, action_dim] = "
                f"[{self.chunk_size}, {self.action_dim}], got {tuple(tokens.shape)}. Check that the "
                "action dimension matches the policy's action tokenizer and the chunk length."
            )
        if tokens.is_floating_point() or tokens.dtype == torch.bool:
            raise TypeError(
                f"action_tokens must be integer bin ids, got dtype {tokens.dtype}; encode continuous "
                "actions with the policy's action_tokenizer first."
            )
        if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= self.num_bins):
            raise ValueError(
                f"action_tokens must lie in [0, {self.num_bins}), got values in "
                f"[{int(tokens.min())}, {int(tokens.max())}]."
            )
        return tokens.reshape(-1).tolist()

    # -- assembly ------------------------------------------------------------
    def _build_lists(self, instruction, caption, action_tokens, scheme, require_tags=True):
        check_scheme(scheme)
        budget = self.evidence_budget(instruction)
        ids, segments = self._prefix(instruction)
        evidence, dropped = self.caption_ids(caption, budget, require_tags=require_tags)
        ids = ids + evidence + [self.sep_id] + [self.action_id] * self.num_action_tokens
        segments = (
            segments
            + [SEGMENT_EVIDENCE] * len(evidence)
            + [SEGMENT_SEPARATOR]
            + [SEGMENT_ACTION] * self.num_action_tokens
        )
        actions = self._check_actions(action_tokens)
        labels, mask = [], []
        supervise_text = scheme != "inject-action-only"
        for i, (tok, seg) in enumerate(zip(ids, segments)):
            if seg == SEGMENT_ACTION:
                labels.append(IGNORE_INDEX if actions is None else actions[i - (len(ids) - self.num_action_tokens)])
                mask.append(actions is not None)
            elif seg == SEGMENT_SEPARATOR:
                labels.append(tok)
                mask.append(True)
            elif seg == SEGMENT_EVIDENCE:
                labels.append(tok)
                mask.append(supervise_text)
            elif seg == SEGMENT_INSTRUCTION and i > 0:
                labels.append(tok)
                mask.append(False)
            else:
                labels.append(IGNORE_INDEX)
                mask.append(False)
        return ids, segments, labels, mask, dropped

    def build(self, instruction: str, caption: str, action_tokens=None, *, scheme: Scheme) -> TensorDict:
        """One prompt as an unbatched TensorDict of ``[L]`` tensors.

        Args:
            instruction (str): the task instruction.
            caption (str): ``"<spatial>...</spatial>"`` or ``""`` (no evidence).
            action_tokens (tensor, optional): target bins ``[chunk_size,
                action_dim]``; ``None`` at inference (actions unsupervised).

        Keyword Args:
            scheme (str): one of :data:`SCHEMES`.

        Returns:
            ``TensorDict`` with ``("prompt", "input_ids" | "attention_mask" |
            "labels" | "label_mask" | "segment_ids")`` of shape ``[L]`` and
            ``("prompt", "truncated_tokens")`` ``[1]``.

        Raises:
            ValueError: unknown scheme, caption without tags or too long with
                ``truncation="error"``, prompt over budget without caption,
                action tokens of the wrong shape or range.
            TypeError: non-string instruction or caption, float action tokens.
        """
        ids, segments, labels, mask, dropped = self._build_lists(instruction, caption, action_tokens, scheme)
        return TensorDict(
            {
                INPUT_IDS_KEY: torch.tensor(ids, dtype=torch.int64),
                ATTENTION_MASK_KEY: torch.ones(len(ids), dtype=torch.bool),
                LABELS_KEY: torch.tensor(labels, dtype=torch.int64),
                LABEL_MASK_KEY: torch.tensor(mask, dtype=torch.bool),
                SEGMENT_IDS_KEY: torch.tensor(segments, dtype=torch.int64),
                PROMPT_TRUNCATED_KEY: torch.tensor([dropped], dtype=torch.int64),
            },
            batch_size=[],
        )

    def build_batch(
        self,
        instructions: Sequence[str],
        captions: Sequence[str],
        action_tokens: torch.Tensor | None = None,
        *,
        scheme: Scheme,
        require_tags: bool = True,
    ) -> TensorDict:
        """A batch of prompts, left-padded to the longest one: TensorDict ``[B]`` of ``[B, L]``.

        Left padding keeps the action positions at the end of every row (the
        last ``H * A`` positions), so that the action queries line up.

        Args:
            instructions (sequence of str): ``B`` instructions.
            captions (sequence of str): ``B`` captions (``""`` where none).
            action_tokens (tensor, optional): ``[B, chunk_size, action_dim]``.

        Keyword Args:
            scheme (str): one of :data:`SCHEMES`.
            require_tags (bool): refuse captions without the ``<spatial>``
                tags. Defaults to ``True``.

        Raises:
            ValueError: when the three inputs disagree on ``B``, and every
                error of :meth:`build`.
        """
        batch = len(instructions)
        if len(captions) != batch:
            raise ValueError(f"got {batch} instructions but {len(captions)} captions; pass one caption per row ('' for none).")
        if action_tokens is not None:
            action_tokens = torch.as_tensor(action_tokens)
            if action_tokens.ndim != 3 or action_tokens.shape[0] != batch:
                raise ValueError(
                    f"action_tokens must be shaped [B={batch}, chunk_size={self.chunk_size}, "
                    f"action_dim={self.action_dim}], got {tuple(action_tokens.shape)}."
                )
        rows = [
            self._build_lists(instr, cap, None if action_tokens is None else action_tokens[i], scheme, require_tags)
            for i, (instr, cap) in enumerate(zip(instructions, captions))
        ]
        length = max(len(r[0]) for r in rows) if rows else 0
        out = {
            INPUT_IDS_KEY: torch.full((batch, length), self.pad_id, dtype=torch.int64),
            ATTENTION_MASK_KEY: torch.zeros((batch, length), dtype=torch.bool),
            LABELS_KEY: torch.full((batch, length), IGNORE_INDEX, dtype=torch.int64),
            LABEL_MASK_KEY: torch.zeros((batch, length), dtype=torch.bool),
            SEGMENT_IDS_KEY: torch.full((batch, length), SEGMENT_PAD, dtype=torch.int64),
            PROMPT_TRUNCATED_KEY: torch.zeros((batch, 1), dtype=torch.int64),
        }
        for i, (ids, segments, labels, mask, dropped) in enumerate(rows):
            start = length - len(ids)
            out[INPUT_IDS_KEY][i, start:] = torch.tensor(ids)
            out[ATTENTION_MASK_KEY][i, start:] = True
            out[LABELS_KEY][i, start:] = torch.tensor(labels)
            out[LABEL_MASK_KEY][i, start:] = torch.tensor(mask)
            out[SEGMENT_IDS_KEY][i, start:] = torch.tensor(segments)
            out[PROMPT_TRUNCATED_KEY][i, 0] = dropped
        return TensorDict(out, batch_size=[batch])

    def build_prefix_batch(self, instructions: Sequence[str]) -> TensorDict:
        """Left-padded prefixes ``<bos> instruction <image>... <state>`` for Gen-CoT generation.

        Returns:
            ``TensorDict [B]`` with input ids, attention mask and segment ids.

        Raises:
            ValueError: when a prefix leaves no room for the separator and actions.
        """
        rows = []
        for instruction in instructions:
            self.evidence_budget(instruction)
            rows.append(self._prefix(instruction))
        batch = len(rows)
        length = max(len(r[0]) for r in rows)
        ids = torch.full((batch, length), self.pad_id, dtype=torch.int64)
        mask = torch.zeros((batch, length), dtype=torch.bool)
        segments = torch.full((batch, length), SEGMENT_PAD, dtype=torch.int64)
        for i, (row_ids, row_segments) in enumerate(rows):
            start = length - len(row_ids)
            ids[i, start:] = torch.tensor(row_ids)
            mask[i, start:] = True
            segments[i, start:] = torch.tensor(row_segments)
        return TensorDict(
            {INPUT_IDS_KEY: ids, ATTENTION_MASK_KEY: mask, SEGMENT_IDS_KEY: segments}, batch_size=[batch]
        )


def string_list(value, count: int, *, key: NestedKey, what: str) -> list[str]:
    """The strings of a (nested) ``NonTensorStack`` / ``NonTensorData`` / str as a flat list of ``count``.

    A single string is broadcast to ``count`` rows.

    Raises:
        ValueError: when the number of strings is neither 1 nor ``count``.
        TypeError: when a leaf is not a str.

    Examples:
        >>> from tensordict import NonTensorStack
        >>> string_list(NonTensorStack(NonTensorStack("a", "b"), NonTensorStack("c", "d")), 4, key="k", what="x")
        ['a', 'b', 'c', 'd']
        >>> string_list("same", 2, key="k", what="x")
        ['same', 'same']
    """
    if isinstance(value, NonTensorData):
        value = value.data
    elif hasattr(value, "tolist"):
        value = value.tolist()

    def flat(item):
        if isinstance(item, (list, tuple)):
            return [s for part in item for s in flat(part)]
        return [item]

    strings = flat(value)
    if len(strings) == 1 and count != 1:
        strings = strings * count
    if len(strings) != count:
        raise ValueError(f"{key!r} ({what}) holds {len(strings)} strings for a batch of {count} rows.")
    for item in strings:
        if not isinstance(item, str):
            raise TypeError(f"{key!r} ({what}) must hold strings, got {type(item).__name__}: {item!r}.")
    return strings


class PromptTransform(Transform):
    """Write the ``("prompt", ...)`` keys of a scheme: a replay-buffer (or env) transform.

    Reads the instruction, the caption and the target action tokens of every
    row of a batch of any shape ``*B`` and writes the left-padded prompts of
    :meth:`PromptBuilder.build_batch`: ``input_ids``, ``attention_mask``,
    ``labels``, ``label_mask``, ``segment_ids`` (``[*B, L]``) and
    ``truncated_tokens`` (``[*B, 1]``). This is how training data reaches a
    teacher-forced policy pass and :class:`~talker_rl.objectives.MaskedBCLoss`;
    appended to :func:`talker_rl.data.make_sft_buffer`, prompts are built on
    every sample.

    Args:
        builder (PromptBuilder): the policy's builder (``policy.prompt_builder``).

    Keyword Args:
        scheme (str): one of :data:`SCHEMES` (decides ``label_mask``).
        instruction_key (NestedKey): defaults to ``schema.INSTRUCTION_KEY``.
        caption_key (NestedKey, optional): defaults to ``schema.CAPTION_KEY``;
            ``None`` builds every prompt with an empty caption (plain VLA).
            A row without the key raises (write ``""`` where nothing is injected).
        action_tokens_key (NestedKey): target bins ``[*B, H, A]``; when the key is
            absent, the action positions are unsupervised. Defaults to
            ``schema.ACTION_TOKENS_KEY``.
        require_tags (bool): refuse captions without ``<spatial>`` tags. Defaults to ``True``.

    Raises:
        ValueError: for an unknown scheme.

    Examples:
        >>> import torch
        >>> from tensordict import NonTensorStack, TensorDict
        >>> from talker_rl.modules import load_default_tokenizer
        >>> builder = PromptBuilder(load_default_tokenizer(), num_image_tokens=2, chunk_size=1, action_dim=2,
        ...                         use_state=False)
        >>> td = TensorDict({"language_instruction": NonTensorStack("lift the cube", "open it"),
        ...                  "caption": NonTensorStack("<spatial>cube at (3,4)</spatial>", ""),
        ...                  "vla_action": {"tokens": torch.tensor([[[1, 2]], [[3, 4]]])}}, batch_size=[2])
        >>> td = PromptTransform(builder, scheme="inject-action-only")(td)
        >>> td["prompt", "labels"][:, -2:].tolist()
        [[1, 2], [3, 4]]
        >>> td["prompt", "label_mask"].sum(-1).tolist()  # separator + 2 action tokens per row
        [3, 3]
    """

    def __init__(
        self,
        builder: PromptBuilder,
        *,
        scheme: Scheme,
        instruction_key: NestedKey = schema.INSTRUCTION_KEY,
        caption_key: NestedKey | None = schema.CAPTION_KEY,
        action_tokens_key: NestedKey = schema.ACTION_TOKENS_KEY,
        require_tags: bool = True,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.builder = builder
        self.scheme = check_scheme(scheme)
        self.instruction_key = instruction_key
        self.caption_key = caption_key
        self.action_tokens_key = action_tokens_key
        self.require_tags = bool(require_tags)

    def _require(self, tensordict: TensorDictBase, key: NestedKey, hint: str):
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__}: key {key!r} is missing. {hint}")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        count = int(batch_shape.numel())
        instructions = string_list(
            self._require(tensordict, self.instruction_key, "Add the task instruction (or pass instruction_key=...)."),
            count, key=self.instruction_key, what="instruction",
        )
        if self.caption_key is None:
            captions = [""] * count
        else:
            captions = string_list(
                self._require(
                    tensordict, self.caption_key,
                    "Annotate the demos (talker_rl.data.annotate_demos), write '' where nothing is injected, "
                    "or pass caption_key=None for a plain VLA.",
                ),
                count, key=self.caption_key, what="caption",
            )
        tokens = tensordict.get(self.action_tokens_key, None)
        if tokens is not None:
            tokens = tokens.reshape(count, *tokens.shape[len(batch_shape):])
        prompts = self.builder.build_batch(
            instructions, captions, tokens, scheme=self.scheme, require_tags=self.require_tags
        )
        tensordict.update(prompts.reshape(batch_shape) if len(batch_shape) != 1 else prompts)
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
