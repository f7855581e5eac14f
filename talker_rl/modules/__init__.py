"""Policies: the in-context VLA, its prompt assembly, tokenizer and image encoders.

* :class:`InContextVLA` -- a torchrl :class:`~torchrl.modules.vla.VLAWrapperBase`
  over a ``transformers`` causal LM that reads ``<spatial>`` evidence and
  decodes an action chunk in one forward pass (or writes the evidence itself,
  Gen-CoT).
* :class:`PromptBuilder` and the ``SEGMENT_*`` codes -- the
  ``[instruction, image, evidence, separator, actions]`` sequence and its
  supervision masks for the three schemes of :data:`SCHEMES`;
  :class:`PromptTransform` writes them on replay-buffer samples.
* :func:`load_default_tokenizer` -- the offline BPE tokenizer shipped with the package.
* :class:`PatchImageEncoder`, :class:`HFVisionEncoder` -- image tokens.
* :class:`NumberEmbedding` -- value-aware offsets of number tokens (readable coordinates).
* :class:`RelativeActionChunk` -- action chunks relative to the state (delta
  joint targets), the action representation of ``relative_action_dims``.
* :class:`PolicyEnsemble` -- several trained policies acting on the mean of their
  action-bin distributions (an ensemble of training seeds).
* :class:`ToolCallingPolicy` -- policy-driven tool calls: the policy's call
  token decides per row whether the evidence tools run before it acts.
* :func:`parse_tool_call`, :func:`format_tool_call`, :class:`ToolCallRecord`
  -- the text schema ``<call>{"tool": "locate", "objects": [...]}</call>`` and
  the env transform that carries each decision's parse flag to the reward.
"""
from talker_rl.schema import (
    ATTENTION_MASK_KEY,
    GENERATED_CAPTION_KEY,
    INPUT_IDS_KEY,
    LABEL_MASK_KEY,
    LABELS_KEY,
    PROMPT_KEY,
    PROMPT_TRUNCATED_KEY,
    SEGMENT_IDS_KEY,
)
from talker_rl.modules._numbers import NumberEmbedding, number_token_values
from talker_rl.modules._relative import RelativeActionChunk, parse_dims
from talker_rl.modules._policy import InContextVLA, default_backbone_config
from talker_rl.modules._ensemble import PolicyEnsemble
from talker_rl.modules._tool_calls import ToolCallingPolicy
from talker_rl.modules._call_schema import (
    CallTargetFromCaption,
    ParsedCall,
    ToolCallRecord,
    format_tool_call,
    parse_tool_call,
)
from talker_rl.modules._prompt import (
    IGNORE_INDEX,
    SCHEMES,
    SEGMENT_ACTION,
    SEGMENT_EVIDENCE,
    SEGMENT_IMAGE,
    SEGMENT_INSTRUCTION,
    SEGMENT_PAD,
    SEGMENT_SEPARATOR,
    SEGMENT_STATE,
    TEXT_LOGITS_KEY,
    PromptBuilder,
    PromptTransform,
    Scheme,
)
from talker_rl.modules._tokenizer import (
    DEFAULT_TOKENIZER_PATH,
    EVIDENCE_CLOSE,
    EVIDENCE_OPEN,
    SPECIAL_TOKENS,
    ensure_prompt_tokens,
    load_default_tokenizer,
    save_default_tokenizer,
    tokenizer_corpus,
    train_tokenizer,
)
from talker_rl.modules._vision import (
    HFVisionEncoder,
    PatchImageEncoder,
    SpatialSoftmaxEncoder,
    make_vision_encoder,
    vision_encoder_from_config,
)

__all__ = [
    "InContextVLA",
    "PolicyEnsemble",
    "RelativeActionChunk",
    "parse_dims",
    "default_backbone_config",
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
    "PROMPT_KEY",
    "INPUT_IDS_KEY",
    "ATTENTION_MASK_KEY",
    "LABELS_KEY",
    "LABEL_MASK_KEY",
    "SEGMENT_IDS_KEY",
    "PROMPT_TRUNCATED_KEY",
    "GENERATED_CAPTION_KEY",
    "SPECIAL_TOKENS",
    "EVIDENCE_OPEN",
    "EVIDENCE_CLOSE",
    "DEFAULT_TOKENIZER_PATH",
    "load_default_tokenizer",
    "save_default_tokenizer",
    "train_tokenizer",
    "tokenizer_corpus",
    "ensure_prompt_tokens",
    "PatchImageEncoder",
    "SpatialSoftmaxEncoder",
    "make_vision_encoder",
    "HFVisionEncoder",
    "vision_encoder_from_config",
    "NumberEmbedding",
    "number_token_values",
    "ToolCallingPolicy",
    "ParsedCall",
    "parse_tool_call",
    "format_tool_call",
    "ToolCallRecord",
    "CallTargetFromCaption",
]
