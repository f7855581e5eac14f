"""InContextVLA: a causal-LM VLA that reads injected evidence and decodes an action chunk in parallel.

Data contract (canonical keys of :mod:`talker_rl.schema`, shapes without batch dims ``*B``):

==============================  ===========================================  ====================================
key                             read / written                               meaning
==============================  ===========================================  ====================================
``("observation", "image")``    read, uint8 ``[3, H, W]``                    evidence camera
``("observation", "state")``    read, float ``[S]`` (when ``state_dim``)     proprio
``"language_instruction"``      read, str                                    task instruction
``schema.CAPTION_KEY``          read, str (``evidence="inject"``)            ``<spatial>...</spatial>`` or ``""``
``("vla_action", "tokens")``    written, int64 ``[H, A]``                    action bins in ``[0, num_bins)``
``("vla_action", "chunk")``     written, float ``[H, A]``                    decoded bin centres
``("vla_action", "log_probs")`` written, float ``[H, A]``                    log-prob of every action token
``"generated_caption"``         written, str (``evidence="generate"``)       the evidence the policy wrote
``("tool_call", "logits")``     written, float ``[2]`` (``tool_calls``)      act (0) or call the tools (1)
``("tool_call", "token")``      written, int64 ``[]`` (``tool_calls``)       the call decision
``("tool_call", "log_prob")``   written, float ``[]`` (``tool_calls``)       its log-probability
==============================  ===========================================  ====================================

Logits only (losses): ``policy(td, logits_only=True)`` (or a policy built
with ``logits_only=True``) samples nothing and writes the action logits
``("vla_action", "logits")`` ``[*B, H, A, num_bins]``. When the tensordict
carries prompts (``("prompt", "input_ids" | "attention_mask" |
"segment_ids")`` ``[*B, L]``, written by
:class:`~talker_rl.modules.PromptTransform`) this is a teacher-forced pass
over them, which also writes ``("prompt", "text_logits")`` ``[*B, L, vocab]``
(position ``i`` predicts token ``i + 1``): the keys
:class:`~talker_rl.objectives.MaskedBCLoss` reads. When the tensordict also
carries ``("prompt", "text_logits_positions")`` ``[*B, P]`` (the loss writes
the positions it supervises), the LM head runs at those ``P`` positions only
and ``("prompt", "selected_text_logits")`` ``[*B, P, vocab]`` is written
instead: the same logits, without the ``[*B, L, vocab]`` tensor that costs
more than the backbone when ``L`` is long and few positions are supervised. Without prompts the
policy builds its acting prompt from the instruction and the caption (the
logits of :meth:`forward`, e.g. for GRPO's log-probs).

Architecture: the prompt of :class:`~talker_rl.modules.PromptBuilder`
(``[instruction, image, state, evidence, separator, action queries]``) is
embedded -- text with the backbone's input embeddings, the image with a
vision encoder (:mod:`talker_rl.modules._vision`), the state with a small MLP,
the ``H * A`` action positions with learned query embeddings -- and run once
through a ``transformers`` causal LM (no generation): the final hidden state at
action position ``j`` gives the logits of action token ``j`` through a linear
head over ``num_bins`` bins (OpenVLA-OFT-style parallel decoding; the
attention stays causal, so query ``j`` also sees queries ``< j``, which carry
no action information). Text logits (for schemes (a)/(b) and for Gen-CoT) come
from the backbone's own LM head.

In ``evidence="generate"`` mode (Gen-CoT, scheme (a)) :meth:`forward` first
writes the evidence token by token with a KV cache (greedy, or sampled under
``InteractionType.RANDOM``) until it emits ``<sep>``, then decodes the actions
from that cache in one more pass. It runs without gradients; recompute
differentiable log-probs with :meth:`log_prob`, which teacher-forces the
stored ``"generated_caption"`` (re-tokenised: the written text, not its ids, is
stored, so the values match the acting pass whenever the text re-tokenises to
the ids that were sampled, as the BPE's own outputs normally do).

Tool calls (``tool_calls=True``, off by default): a call head
``nn.Linear(width, 2)`` reads the final hidden state at the last position
*before the evidence segment* (the state token, or the last image token when
``state_dim=None``) and writes the 2-way call logits at
``schema.TOOL_CALL_LOGITS_KEY``; an acting pass also writes the call token
(greedy under ``InteractionType.DETERMINISTIC``, sampled under ``RANDOM``)
and its log-probability. The attention being causal, that position never sees
the caption, so the decision cannot depend on the evidence it asks for, in the
acting pass, in the teacher-forced pass of SFT (whose prompts hold the demos'
captions) and in :meth:`log_prob` on stored rows, all with one forward pass
and no second, caption-free prompt. On a caption-free prompt this position is
the one just before the separator. :class:`~talker_rl.modules.ToolCallingPolicy`
runs the tools on the rows that call and acts again on the caption.

Checkpoints (:meth:`save_pretrained`): ``config.json`` (every constructor
argument, the backbone and vision configs), ``model.safetensors`` (all weights)
and ``tokenizer/``. Loading never unpickles and never runs remote code.
"""
from __future__ import annotations

import inspect
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import InteractionType
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla import UniformActionTokenizer
from torchrl.modules.vla import VLAWrapperBase

from talker_rl import schema
from talker_rl.schema import ATTENTION_MASK_KEY, GENERATED_CAPTION_KEY, INPUT_IDS_KEY, SEGMENT_IDS_KEY
from talker_rl.modules._prompt import (
    SEGMENT_ACTION,
    SEGMENT_IMAGE,
    SEGMENT_INSTRUCTION,
    SEGMENT_STATE,
    TEXT_LOGITS_KEY,
    PromptBuilder,
    Scheme,
    check_scheme,
)
from talker_rl.modules._numbers import NumberEmbedding, number_token_values
from talker_rl.modules._relative import RelativeActionChunk
from talker_rl.modules._tokenizer import SPECIAL_TOKENS, ensure_prompt_tokens, load_default_tokenizer
from talker_rl.modules._vision import (
    PatchImageEncoder,
    _hf_config_dict,
    _hf_config_from_dict,
    vision_encoder_from_config,
)

__all__ = ["InContextVLA", "default_backbone_config"]

_FORMAT = "talker_rl.InContextVLA"
_ACTION_DECODES = ("argmax", "local-mean")
_FORMAT_VERSION = 1
_CONFIG_FILE = "config.json"
_WEIGHTS_FILE = "model.safetensors"
_TOKENIZER_DIR = "tokenizer"


def default_backbone_config(
    vocab_size: int,
    *,
    hidden_size: int = 128,
    num_layers: int = 4,
    num_heads: int = 4,
    max_length: int = 256,
):
    """The small Qwen2 causal-LM config of the default policy (trains on a CPU).

    Args:
        vocab_size (int): text vocabulary (``len(tokenizer)``).

    Keyword Args:
        hidden_size (int): width. Defaults to 128.
        num_layers (int): decoder layers. Defaults to 4.
        num_heads (int): attention heads (``hidden_size`` must be divisible). Defaults to 4.
        max_length (int): context length (``max_position_embeddings``). Defaults to 256.

    Raises:
        ValueError: when ``hidden_size`` is not divisible by ``num_heads``.

    Examples:
        >>> cfg = default_backbone_config(1026, hidden_size=64, num_layers=2, num_heads=2)
        >>> cfg.model_type, cfg.num_hidden_layers
        ('qwen2', 2)
    """
    from transformers import Qwen2Config

    if hidden_size % num_heads:
        raise ValueError(f"hidden_size ({hidden_size}) must be divisible by num_heads ({num_heads}).")
    return Qwen2Config(
        vocab_size=int(vocab_size),
        hidden_size=int(hidden_size),
        intermediate_size=4 * int(hidden_size),
        num_hidden_layers=int(num_layers),
        num_attention_heads=int(num_heads),
        num_key_value_heads=int(num_heads),
        max_position_embeddings=int(max_length),
        tie_word_embeddings=True,
        attention_dropout=0.0,
        use_sliding_window=False,
    )


def _key_json(key: NestedKey | None):
    return key if key is None or isinstance(key, str) else list(key)


def _key_from_json(value):
    return value if value is None or isinstance(value, str) else tuple(value)


def write_stored_call_log_prob(out: TensorDictBase, tensordict: TensorDictBase, call_logits: torch.Tensor | None,
                               keys) -> TensorDictBase:
    """Write the log-probability of the call token stored in ``tensordict`` under ``call_logits`` into ``out``.

    Shared by :meth:`InContextVLA.log_prob` and
    :meth:`talker_rl.rl.TemperatureSampling.log_prob` (with tempered logits).
    Nothing is written without call logits or without a stored call token.
    ``keys`` holds ``tool_call`` and ``tool_call_log_prob``.
    """
    token = tensordict.get(keys.tool_call, None)
    if call_logits is not None and token is not None:
        log_probs = call_logits.float().log_softmax(-1)
        out.set(keys.tool_call_log_prob, log_probs.gather(-1, token.long().unsqueeze(-1)).squeeze(-1))
    return out


def write_call_token(out: TensorDictBase, call_logits: torch.Tensor, keys, *, sample: bool) -> TensorDictBase:
    """Write a call token drawn from ``call_logits`` and its log-probability into ``out``.

    Shared by :meth:`InContextVLA.forward` and
    :meth:`talker_rl.rl.TemperatureSampling.forward` (with tempered logits):
    sampled when ``sample`` (``InteractionType.RANDOM``), the argmax otherwise.
    ``keys`` holds ``tool_call`` and ``tool_call_log_prob``.
    """
    log_probs = call_logits.float().log_softmax(-1)
    if sample:
        token = torch.distributions.Categorical(logits=log_probs.detach()).sample()
    else:
        token = call_logits.detach().argmax(-1)
    out.set(keys.tool_call, token)
    out.set(keys.tool_call_log_prob, log_probs.gather(-1, token.unsqueeze(-1)).squeeze(-1))
    return out


class InContextVLA(VLAWrapperBase):
    """In-context VLA policy (paper Eq. 3): instruction + image + evidence -> action chunk.

    Args:
        backbone: ``None`` for the default small Qwen2 built from
            :func:`default_backbone_config` (random weights); a hub id or a
            directory of any ``AutoModelForCausalLM`` (loaded offline-capable,
            ``trust_remote_code`` is never set); or a model instance.

    Keyword Args:
        action_dim (int): action dimensions ``A``.
        chunk_size (int): actions per decision ``H``. Defaults to 8.
        num_bins (int): bins per action dimension. Defaults to 256.
        action_low, action_high (float or sequence): bounds of the
            :class:`~torchrl.data.vla.UniformActionTokenizer` (per dimension
            or one value for all). Defaults to -1 and 1.
        action_tokenizer (UniformActionTokenizer, optional): use this one
            instead of building it from the bounds.
        tokenizer: a ``transformers`` fast tokenizer. Defaults to the
            backbone directory's own tokenizer, else the packaged one
            (:func:`~talker_rl.modules.load_default_tokenizer`). The prompt
            tokens are added and the embeddings resized when needed.
        vision_encoder (nn.Module, optional): maps ``[B, 3, H, W]`` images to
            ``[B, num_tokens, hidden]``. Defaults to a
            :class:`~talker_rl.modules.PatchImageEncoder`.
        state_dim (int, optional): proprio size; ``None`` ignores the state.
        state_mean, state_std (sequence of float, optional): z-score the state
            with these ``state_dim`` statistics before projecting it (the
            demos' mean and std, as robomimic and LeRobot normalise proprio);
            both or neither; saved with the checkpoint. Defaults to no normalisation.
        action_decode (str): how a greedy readout turns bin logits into the
            action chunk: ``"argmax"`` (the most likely bin's centre, the
            default) or ``"local-mean"`` (the probability-weighted mean of the
            bin centres within ``decode_window`` bins of the argmax: sub-bin
            precision without averaging across modes, such as open and closed
            gripper). The tokens and log-probs are the argmax's either way;
            sampled readouts (``InteractionType.RANDOM``) are never changed.
        decode_window (int): half-width in bins of ``"local-mean"``. Defaults to 4.
        number_embedding (bool): add a value-aware offset to the embedding
            of every number token (:class:`~talker_rl.modules.NumberEmbedding`),
            so that a policy trained from scratch can read the caption's
            coordinates. Defaults to False.
        max_length (int): context budget of the prompt. Defaults to 256.
        truncation (str): ``"caption"`` or ``"error"`` (see :class:`PromptBuilder`).
        evidence (str): ``"inject"`` reads the caption key; ``"generate"``
            (Gen-CoT) writes the evidence itself. Defaults to ``"inject"``.
        max_evidence_tokens (int): generation budget in ``"generate"`` mode. Defaults to 128.
        min_evidence_tokens (int): ``<sep>`` is forbidden before this many
            generated tokens (fixed-length rationales for latency studies). Defaults to 0.
        hidden_size, num_layers, num_heads (int): size of the default backbone.
        image_patch_size, image_grid_size (int): default vision encoder (8 and 4: 16 tokens).
        image_key, state_key, instruction_key, caption_key (NestedKey): input
            keys; ``caption_key=None`` never reads a caption (plain VLA).
        default_interaction_type (InteractionType): greedy (``DETERMINISTIC``,
            the default) or sampled (``RANDOM``) readout outside an
            exploration context.
        log_probs_mode (str): ``"token"`` (default: ``[*B, H, A]``, one per
            action token, as GRPO needs) or ``"sequence"``.
        output_mode (str): ``"both"`` (default: tokens and decoded chunk),
            ``"tokens"`` or ``"chunk"``.
        return_logits (bool): also write the action logits.
        logits_only (bool): teacher-forced pass on every call (see above);
            per call: ``policy(td, logits_only=True)``.
        tool_calls (bool): add the call head and write the call decision
            (see "Tool calls" in the module docstring). Needs
            ``evidence="inject"``. Defaults to False (checkpoints written
            before the option load with it off).
        relative_action_dims (sequence of int, optional): action dimensions
            tokenized relative to the state at the decision
            (:class:`~talker_rl.modules.RelativeActionChunk`): their bins
            encode ``(action - state) / relative_action_scale`` and the
            decoded chunk is ``state + relative_action_scale * value`` (delta
            joint targets; the grippers stay absolute). The state's same
            dimensions must be on the action's scale. Train on
            :func:`~talker_rl.data.make_sft_buffer` with
            ``relative_actions=policy.relative_actions``. Defaults to None
            (absolute actions; checkpoints written before the option load so).
        relative_action_scale (float): state units per relative unit. Defaults to 0.25.
        target_head (bool): add an auxiliary head that estimates the named
            object's pixel from the action positions' final hidden states
            (their mean, through a linear layer) and write it at
            ``("vla_action", "target_uv")`` ``[*B, 2]``, normalised to
            ``[-1, 1]`` (:data:`~talker_rl.schema.TARGET_UV_KEY`), in the
            teacher-forced pass and in acting passes that read their evidence
            (not while Gen-CoT writes it). Trained by
            :class:`~talker_rl.objectives.MaskedBCLoss` with ``target_coef > 0``
            on the demos' evidence: the action queries are made to locate the
            object the instruction names. Defaults to False (checkpoints
            written before the option load with it off).

    Raises:
        ValueError: on inconsistent sizes (action bounds or tokenizer vs
            ``action_dim``, unknown ``evidence``, ``tool_calls`` with
            ``evidence="generate"``); ``relative_action_dims`` without a
            state, or naming a dimension the action or the state lacks.

    Examples:
        >>> from tensordict import TensorDict, NonTensorStack
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <...>
        >>> policy = InContextVLA(action_dim=4, chunk_size=2, state_dim=4, hidden_size=32,
        ...                       num_layers=1, num_heads=2, image_patch_size=4, image_grid_size=2)
        >>> td = TensorDict({
        ...     "observation": {"image": torch.zeros(2, 3, 16, 16, dtype=torch.uint8), "state": torch.zeros(2, 4)},
        ...     "language_instruction": NonTensorStack("pick up the red cube", "open the drawer"),
        ...     "caption": NonTensorStack("<spatial>cube at (3,4)</spatial>", ""),
        ... }, batch_size=[2])
        >>> out = policy(td)
        >>> out["vla_action", "tokens"].shape, out["vla_action", "log_probs"].shape
        (torch.Size([2, 2, 4]), torch.Size([2, 2, 4]))
        >>> bool((out["vla_action", "chunk"].abs() <= 1).all())
        True
    """

    @dataclass
    class _AcceptedKeys(VLAWrapperBase._AcceptedKeys):
        """Policy keys: those of :class:`~torchrl.modules.vla.VLAWrapperBase` plus the evidence."""

        caption: NestedKey | None = schema.CAPTION_KEY
        generated_caption: NestedKey = GENERATED_CAPTION_KEY
        prompt_input_ids: NestedKey = INPUT_IDS_KEY
        prompt_attention_mask: NestedKey = ATTENTION_MASK_KEY
        prompt_segment_ids: NestedKey = SEGMENT_IDS_KEY
        text_logits: NestedKey = TEXT_LOGITS_KEY
        text_logits_positions: NestedKey = schema.TEXT_LOGITS_POSITIONS_KEY
        selected_text_logits: NestedKey = schema.SELECTED_TEXT_LOGITS_KEY
        tool_call_logits: NestedKey = schema.TOOL_CALL_LOGITS_KEY
        tool_call: NestedKey = schema.TOOL_CALL_KEY
        target_uv: NestedKey = schema.TARGET_UV_KEY
        tool_call_log_prob: NestedKey = schema.TOOL_CALL_LOG_PROB_KEY

    #: the teacher-forced pass reads ``text_logits_positions`` (see the module docstring): losses may ask for
    #: the text logits at the positions they supervise only
    reads_text_logits_positions = True

    def __init__(
        self,
        backbone=None,
        *,
        action_dim: int,
        chunk_size: int = 8,
        num_bins: int = 256,
        action_low: float | list[float] | torch.Tensor = -1.0,
        action_high: float | list[float] | torch.Tensor = 1.0,
        action_tokenizer: UniformActionTokenizer | None = None,
        tokenizer=None,
        vision_encoder: nn.Module | None = None,
        state_dim: int | None = None,
        state_mean: Sequence[float] | torch.Tensor | None = None,
        state_std: Sequence[float] | torch.Tensor | None = None,
        action_decode: Literal["argmax", "local-mean"] = "argmax",
        decode_window: int = 4,
        number_embedding: bool = False,
        max_length: int = 256,
        truncation: Literal["caption", "error"] = "caption",
        evidence: Literal["inject", "generate"] = "inject",
        max_evidence_tokens: int = 128,
        min_evidence_tokens: int = 0,
        hidden_size: int = 128,
        num_layers: int = 4,
        num_heads: int = 4,
        image_patch_size: int = 8,
        image_grid_size: int = 4,
        image_key: NestedKey = schema.IMAGE_KEY,
        state_key: NestedKey | None = schema.STATE_KEY,
        instruction_key: NestedKey = schema.INSTRUCTION_KEY,
        caption_key: NestedKey | None = schema.CAPTION_KEY,
        default_interaction_type: InteractionType = InteractionType.DETERMINISTIC,
        log_probs_mode: Literal["token", "sequence"] = "token",
        output_mode: Literal["both", "tokens", "chunk"] = "both",
        return_logits: bool = False,
        logits_only: bool = False,
        tool_calls: bool = False,
        relative_action_dims: Sequence[int] | None = None,
        relative_action_scale: float = 0.25,
        target_head: bool = False,
    ) -> None:
        from transformers import AutoModelForCausalLM, AutoTokenizer

        if int(action_dim) < 1 or int(chunk_size) < 1:
            raise ValueError(f"action_dim and chunk_size must be >= 1, got {action_dim} and {chunk_size}.")
        if evidence not in ("inject", "generate"):
            raise ValueError(f"evidence must be 'inject' or 'generate', got {evidence!r}.")
        if tool_calls and evidence != "inject":
            raise ValueError(
                f"tool_calls=True needs evidence='inject' (the tools' caption is injected), got evidence={evidence!r}; "
                "a Gen-CoT policy writes its own evidence and calls no tools."
            )
        if state_dim is not None and int(state_dim) < 1:
            raise ValueError(f"state_dim must be >= 1 or None, got {state_dim}.")
        if action_decode not in _ACTION_DECODES:
            raise ValueError(f"Unknown action_decode {action_decode!r}. Available: {list(_ACTION_DECODES)}.")
        if int(decode_window) < 0:
            raise ValueError(f"decode_window must be >= 0 bins, got {decode_window}.")
        if (state_mean is None) != (state_std is None):
            raise ValueError("state_mean and state_std go together: pass both (the demos' statistics) or neither.")
        if state_mean is not None and state_dim is None:
            raise ValueError("state_mean/state_std need state_dim: the policy reads no state with state_dim=None.")
        if int(min_evidence_tokens) < 0 or int(max_evidence_tokens) < int(min_evidence_tokens):
            raise ValueError(
                f"need 0 <= min_evidence_tokens <= max_evidence_tokens, got {min_evidence_tokens} and "
                f"{max_evidence_tokens}."
            )
        action_tokenizer = self._make_action_tokenizer(action_tokenizer, num_bins, action_low, action_high, int(action_dim))
        # -- backbone and tokenizer ------------------------------------------------
        backbone_source = None
        if isinstance(backbone, (str, Path)):
            backbone_source = str(backbone)
            if tokenizer is None:
                try:
                    tokenizer = AutoTokenizer.from_pretrained(backbone_source, trust_remote_code=False)
                except (OSError, ValueError):
                    tokenizer = None
            backbone = AutoModelForCausalLM.from_pretrained(backbone_source, trust_remote_code=False)
        if tokenizer is None:
            tokenizer = load_default_tokenizer()
        tokenizer = ensure_prompt_tokens(tokenizer)
        if backbone is None:
            backbone = AutoModelForCausalLM.from_config(
                default_backbone_config(
                    len(tokenizer), hidden_size=hidden_size, num_layers=num_layers, num_heads=num_heads,
                    max_length=max_length,
                )
            )
        if backbone.get_input_embeddings().num_embeddings < len(tokenizer):
            backbone.resize_token_embeddings(len(tokenizer))
        limit = getattr(backbone.config, "max_position_embeddings", None)
        if limit is not None and int(max_length) > int(limit):
            raise ValueError(
                f"max_length={max_length} exceeds the backbone's max_position_embeddings={limit}; "
                f"use max_length <= {limit}."
            )
        super().__init__(
            backbone,
            action_dim=int(action_dim),
            chunk_size=int(chunk_size),
            action_head="tokens",
            vocab_size=action_tokenizer.vocab_size,
            action_tokenizer=action_tokenizer,
            output_mode=output_mode,
            return_logits=return_logits,
            logits_only=logits_only,
            use_state=state_dim is not None,
            default_interaction_type=default_interaction_type,
            log_probs_mode=log_probs_mode,
            image_key=image_key,
            state_key=state_key,
            instruction_key=instruction_key,
        )
        self.tokenizer = tokenizer
        self.backbone_source = backbone_source
        self.state_dim = None if state_dim is None else int(state_dim)
        self.normalize_state = state_mean is not None
        if self.normalize_state:
            mean = torch.as_tensor(state_mean, dtype=torch.float32).flatten()
            std = torch.as_tensor(state_std, dtype=torch.float32).flatten()
            if mean.numel() != self.state_dim or std.numel() != self.state_dim:
                raise ValueError(
                    f"state_mean and state_std must hold state_dim={self.state_dim} values, got {mean.numel()} and "
                    f"{std.numel()}."
                )
            if not bool(torch.isfinite(mean).all()) or not bool((std > 0).all()):
                raise ValueError(f"state_std must be > 0 and both statistics finite, got std={std.tolist()}.")
            # not in the state dict: they are constructor arguments, saved in config.json
            self.register_buffer("state_mean", mean, persistent=False)
            self.register_buffer("state_std", std, persistent=False)
        self.action_decode = action_decode
        self.decode_window = int(decode_window)
        self._decode_logits: torch.Tensor | None = None
        self.evidence = evidence
        self.max_length = int(max_length)
        self.truncation = truncation
        self.max_evidence_tokens = int(max_evidence_tokens)
        self.min_evidence_tokens = int(min_evidence_tokens)
        width = backbone.get_input_embeddings().embedding_dim
        self.hidden_size = width
        self.number_embedding = NumberEmbedding(number_token_values(tokenizer), width) if number_embedding else None
        if vision_encoder is None:
            vision_encoder = PatchImageEncoder(width, patch_size=image_patch_size, grid_size=image_grid_size)
        self.vision = vision_encoder
        self.state_proj = (
            nn.Sequential(nn.Linear(self.state_dim, width), nn.GELU(), nn.Linear(width, width))
            if self.state_dim is not None
            else None
        )
        num_action_tokens = self.chunk_size * self.action_dim
        self.action_queries = nn.Parameter(torch.randn(num_action_tokens, width) * 0.02)
        self.token_head = nn.Linear(width, action_tokenizer.vocab_size)
        self.prompt_builder = PromptBuilder(
            tokenizer,
            num_image_tokens=vision_encoder.num_tokens,
            chunk_size=self.chunk_size,
            action_dim=self.action_dim,
            num_bins=action_tokenizer.vocab_size,
            use_state=self.state_dim is not None,
            max_length=self.max_length,
            truncation=truncation,
        )
        forward_params = inspect.signature(self.model.base_model.forward).parameters
        self._cache_arg = "cache" if "cache" in forward_params else "past_key_values"
        self._in_forward = False
        self._teacher_forced = False
        self._text_logits: torch.Tensor | None = None
        self._selected_text_logits: torch.Tensor | None = None
        self._generated: list[str] | None = None
        self._tensor_keys.caption = caption_key
        # built last: with tool_calls=False the module (and its random init) is exactly the one without the option
        self.tool_calls = bool(tool_calls)
        self.call_head = nn.Linear(width, 2) if self.tool_calls else None
        self._call_logits: torch.Tensor | None = None
        self._want_call = False  # inside forward / log_prob: keep the call logits of the pass
        self.relative_actions = self._make_relative_actions(relative_action_dims, relative_action_scale, state_key)
        # built after every other module: without the option the random init is exactly the one before it existed
        self.target_head = nn.Linear(width, 2) if target_head else None
        self._target_uv: torch.Tensor | None = None
        self._update_keys()

    def _make_relative_actions(self, dims, scale, state_key) -> RelativeActionChunk | None:
        if dims is None or len(dims) == 0:
            return None
        if self.state_dim is None or state_key is None:
            raise ValueError(
                f"relative_action_dims={list(dims)} tokenizes actions relative to the state, but the policy reads no "
                "state (state_dim=None or state_key=None); pass the env's state_dim."
            )
        relative = RelativeActionChunk(
            dims, scale=scale, low=self.action_tokenizer.low, high=self.action_tokenizer.high, state_key=state_key
        )
        largest = relative.dims[-1]
        if largest >= self.action_dim or largest >= self.state_dim:
            raise ValueError(
                f"relative_action_dims={relative.dims} names dimension {largest}, but the action has "
                f"action_dim={self.action_dim} and the state state_dim={self.state_dim} dimensions; name dimensions "
                "present in both (the state's on the action's scale)."
            )
        return relative

    @property
    def relative_action_dims(self) -> list[int] | None:
        """The action dimensions tokenized relative to the state (None: absolute actions)."""
        return None if self.relative_actions is None else list(self.relative_actions.dims)

    @property
    def relative_action_scale(self) -> float | None:
        """State units per relative unit (None: absolute actions)."""
        return None if self.relative_actions is None else self.relative_actions.scale

    def absolute_chunk(self, chunk: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        """The absolute action chunk of a decoded one: relative dimensions added to the tensordict's state.

        The identity for a policy without ``relative_action_dims``.

        Raises:
            KeyError: when the state is missing.
        """
        if self.relative_actions is None:
            return chunk
        state = self._require(tensordict, self._tensor_keys.state, "state_key", "Add the proprio state")
        return self.relative_actions.absolute(chunk, state.to(chunk.device))

    # -- construction helpers -------------------------------------------------------
    @staticmethod
    def _make_action_tokenizer(action_tokenizer, num_bins, low, high, action_dim) -> UniformActionTokenizer:
        if action_tokenizer is None:
            low_t = torch.as_tensor(low, dtype=torch.float32)
            high_t = torch.as_tensor(high, dtype=torch.float32)
            for name, bound in (("action_low", low_t), ("action_high", high_t)):
                if bound.ndim > 1 or (bound.ndim == 1 and bound.shape[0] != action_dim):
                    raise ValueError(
                        f"{name} has shape {tuple(bound.shape)} but action_dim={action_dim}: pass one value "
                        f"or {action_dim} values."
                    )
            action_tokenizer = UniformActionTokenizer(int(num_bins), low=low_t, high=high_t, action_dim=action_dim)
        if not isinstance(action_tokenizer, UniformActionTokenizer):
            raise TypeError(
                f"action_tokenizer must be a torchrl UniformActionTokenizer, got {type(action_tokenizer).__name__}."
            )
        if action_tokenizer.action_dim not in (None, action_dim):
            raise ValueError(
                f"action_tokenizer has action_dim={action_tokenizer.action_dim} but the policy has "
                f"action_dim={action_dim}; build the tokenizer with bounds for {action_dim} dimensions."
            )
        return action_tokenizer

    def _update_keys(self) -> None:
        super()._update_keys()
        caption = self._tensor_keys.caption
        if getattr(self, "evidence", "inject") == "inject" and caption is not None:
            self.in_keys = [*self.in_keys, caption]
        if getattr(self, "tool_calls", False):
            keys = self._tensor_keys
            self.out_keys = [*self.out_keys, keys.tool_call_logits, keys.tool_call, keys.tool_call_log_prob]
        if getattr(self, "target_head", None) is not None:
            self.out_keys = [*self.out_keys, self._tensor_keys.target_uv]

    @property
    def num_action_tokens(self) -> int:
        """``chunk_size * action_dim``: the action query positions at the end of every prompt."""
        return self.chunk_size * self.action_dim

    # -- reading the tensordict --------------------------------------------------------
    def _require(self, tensordict: TensorDictBase, key: NestedKey, arg: str, hint: str):
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"{type(self).__name__}: required key {key!r} is not in the tensordict. {hint} "
                f"(or pass {arg}=<the key your data uses>)."
            )
        return value

    @staticmethod
    def _flatten_strings(data) -> list:
        if isinstance(data, (list, tuple)):
            return [s for item in data for s in InContextVLA._flatten_strings(item)]
        return [data]

    def _strings(self, tensordict: TensorDictBase, key: NestedKey, batch: int, arg: str, hint: str) -> list[str]:
        value = self._require(tensordict, key, arg, hint)
        if isinstance(value, NonTensorData):
            value = value.data
        elif hasattr(value, "tolist"):
            value = value.tolist()
        strings = self._flatten_strings(value)
        if len(strings) == 1 and batch != 1:
            strings = strings * batch
        if len(strings) != batch:
            raise ValueError(f"{key!r} holds {len(strings)} strings for a batch of {batch} images.")
        for s in strings:
            if not isinstance(s, str):
                raise TypeError(f"{key!r} must hold strings, got {type(s).__name__}: {s!r}.")
        return strings

    def _observations(self, tensordict: TensorDictBase):
        """Images ``[B, 3, H, W]``, states ``[B, S]`` or None, and the original batch shape."""
        images = self._require(tensordict, self._tensor_keys.image, "image_key", "Add the camera image")
        if images.ndim < 3:
            raise ValueError(f"image must be shaped [*B, 3, H, W], got {tuple(images.shape)}.")
        batch_shape = images.shape[:-3]
        # inputs from a CPU env or buffer follow the policy's device (a no-op when they are there already)
        device = self.action_queries.device
        images = images.reshape(-1, *images.shape[-3:]).to(device, non_blocking=True)
        states = None
        if self.state_dim is not None:
            states = self._require(
                tensordict, self._tensor_keys.state, "state_key", "Add the proprio state or build the policy with state_dim=None"
            )
            if states.shape[-1] != self.state_dim or states.shape[:-1] != batch_shape:
                raise ValueError(
                    f"state must be shaped [*B, state_dim] = {[*batch_shape, self.state_dim]}, got "
                    f"{list(states.shape)}. Build the policy with the env's state size."
                )
            states = states.reshape(-1, self.state_dim).float().to(device, non_blocking=True)
        return images, states, batch_shape

    def _instructions(self, tensordict, batch):
        return self._strings(
            tensordict, self._tensor_keys.instruction, batch, "instruction_key", "Add the task instruction"
        )

    def _captions(self, tensordict, batch):
        key = self._tensor_keys.caption
        if key is None:
            return [""] * batch
        return self._strings(
            tensordict, key, batch, "caption_key",
            "Run the evidence pipeline (it writes the caption), write '' where nothing is injected, or build "
            "the policy with caption_key=None for a plain VLA",
        )

    # -- prompts ---------------------------------------------------------------------
    def build_prompts(
        self,
        tensordict: TensorDictBase,
        *,
        scheme: Scheme,
        action_tokens: torch.Tensor | None = None,
    ) -> TensorDict:
        """Prompts of a flat batch ``[B]``: instruction, caption and target action tokens.

        Args:
            tensordict: holds the instruction and the caption (unless
                ``caption_key=None``), and for training the targets: the
                action tokens (``("vla_action", "tokens")``, ``[B, H, A]``) or
                the continuous chunk (``("vla_action", "chunk")``, encoded
                with the policy's action tokenizer).

        Keyword Args:
            scheme (str): one of :data:`~talker_rl.modules.SCHEMES`.
            action_tokens (tensor, optional): targets overriding the tensordict's.

        Returns:
            A ``TensorDict [B]`` holding the ``("prompt", ...)`` keys of
            :mod:`talker_rl.schema`.

        Raises:
            KeyError: when the instruction or the caption is missing.
            ValueError: when the action targets do not match ``[B, chunk_size, action_dim]``.
        """
        check_scheme(scheme)
        if tensordict.ndim != 1:
            raise ValueError(f"build_prompts expects a flat batch [B], got batch_size={tuple(tensordict.batch_size)}.")
        batch = tensordict.batch_size[0]
        if action_tokens is None:
            action_tokens = tensordict.get(self._tensor_keys.action_tokens, None)
        if action_tokens is None:
            chunk = tensordict.get(self._tensor_keys.action_chunk, None)
            if chunk is not None:
                self._check_action_shape(chunk, batch, "action chunk")
                action_tokens = self.action_tokenizer.encode(chunk)
        if action_tokens is not None:
            self._check_action_shape(action_tokens, batch, "action tokens")
        return self.prompt_builder.build_batch(
            self._instructions(tensordict, batch),
            self._captions(tensordict, batch),
            action_tokens,
            scheme=scheme,
        )

    def _check_action_shape(self, value: torch.Tensor, batch: int, what: str) -> None:
        expected = (batch, self.chunk_size, self.action_dim)
        if tuple(value.shape) != expected:
            raise ValueError(
                f"{what} must be shaped [B, chunk_size, action_dim] = {list(expected)}, got "
                f"{list(value.shape)}. The action dimension must match the policy's action tokenizer "
                f"(action_dim={self.action_dim}) and the chunk length its chunk_size={self.chunk_size}."
            )

    # -- the network -------------------------------------------------------------------
    @staticmethod
    def _positions(mask: torch.Tensor) -> torch.Tensor:
        return (mask.long().cumsum(-1) - 1).clamp(min=0)

    @staticmethod
    def _mask_arg(mask: torch.Tensor) -> torch.Tensor | None:
        # No padding: let the backbone use its plain causal path.
        return None if bool(mask.all()) else mask.long()

    def _run(self, embeds, mask, positions, cache=None) -> torch.Tensor:
        kwargs = {} if cache is None else {self._cache_arg: cache, "use_cache": True}
        out = self.model.base_model(
            inputs_embeds=embeds, attention_mask=self._mask_arg(mask), position_ids=positions, **kwargs
        )
        return out.last_hidden_state

    def _embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        """Token embeddings, plus the number offsets when ``number_embedding`` is on."""
        embeds = self.model.get_input_embeddings()(input_ids)
        if self.number_embedding is not None:
            embeds = embeds + self.number_embedding(input_ids).to(embeds.dtype)
        return embeds

    def _embed_inputs(self, images, states, input_ids, segment_ids, *, with_actions: bool = True) -> torch.Tensor:
        embeds = self._embed_tokens(input_ids)
        batch = input_ids.shape[0]
        image_mask = segment_ids == SEGMENT_IMAGE
        expected = self.vision.num_tokens
        if images.shape[0] != batch or not bool((image_mask.sum(-1) == expected).all()):
            raise ValueError(
                f"prompts and images disagree: {batch} prompts with {image_mask.sum(-1).tolist()} image "
                f"positions for {images.shape[0]} images of {expected} tokens each. Build the prompts with "
                "this policy's build_prompts."
            )
        image_tokens = self.vision(images).to(embeds.dtype)
        embeds = embeds.masked_scatter(image_mask.unsqueeze(-1).expand_as(embeds), image_tokens)
        if self.state_proj is not None:
            state_mask = segment_ids == SEGMENT_STATE
            if self.normalize_state:
                states = (states - self.state_mean.to(states)) / self.state_std.to(states)
            embeds = embeds.masked_scatter(
                state_mask.unsqueeze(-1).expand_as(embeds), self.state_proj(states).to(embeds.dtype)
            )
        if with_actions:
            n = self.num_action_tokens
            queries = self.action_queries.to(embeds.dtype).expand(batch, n, -1)
            embeds = torch.cat([embeds[:, :-n], queries], dim=1)
        return embeds

    def sequence_outputs(
        self,
        tensordict: TensorDictBase,
        *,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        segment_ids: torch.Tensor,
        _observations=None,
    ) -> TensorDict:
        """Teacher-forced pass over full prompts (training, log-probs).

        Args:
            tensordict: holds the images (and states) of the flat batch ``[B]``.

        Keyword Args:
            input_ids, attention_mask, segment_ids: prompts ``[B, L]`` from
                :meth:`build_prompts`.

        Returns:
            ``TensorDict [B]`` with ``"hidden"`` ``[B, L, D]`` (final hidden
            states; text logits are :meth:`text_logits` of them, the token at
            position ``i`` being predicted from position ``i - 1``) and
            ``"action_logits"`` ``[B, H, A, num_bins]``.

        Raises:
            ValueError: when the prompts do not end with the ``H * A`` action
                positions or disagree with the images.
        """
        n = self.num_action_tokens
        if input_ids.shape != attention_mask.shape or input_ids.shape != segment_ids.shape:
            raise ValueError(
                f"input_ids {tuple(input_ids.shape)}, attention_mask {tuple(attention_mask.shape)} and "
                f"segment_ids {tuple(segment_ids.shape)} must have the same shape [B, L]."
            )
        if input_ids.shape[-1] < n or not bool((segment_ids[:, -n:] == SEGMENT_ACTION).all()):
            raise ValueError(
                f"every prompt must end with chunk_size * action_dim = {n} action positions (left padding); "
                "build the prompts with this policy's build_prompts."
            )
        images, states = _observations if _observations is not None else self._observations(tensordict)[:2]
        embeds = self._embed_inputs(images, states, input_ids, segment_ids)
        attention_mask = attention_mask.bool()
        hidden = self._run(embeds, attention_mask, self._positions(attention_mask))
        logits = self.token_head(hidden[:, -n:]).unflatten(1, (self.chunk_size, self.action_dim))
        return TensorDict({"hidden": hidden, "action_logits": logits}, batch_size=input_ids.shape[:1])

    def text_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """The backbone's LM head on hidden states: ``[..., D] -> [..., vocab]``."""
        return self.model.get_output_embeddings()(hidden)

    def call_logits(self, hidden: torch.Tensor, segment_ids: torch.Tensor) -> torch.Tensor:
        """The call head on the last position before the evidence segment: ``[B, L, D], [B, L] -> [B, 2]``.

        That position is the last instruction, image or state position of
        each (left-padded) prompt; the attention being causal, its hidden
        state is the same with and without a caption.

        Raises:
            RuntimeError: when the policy was built without ``tool_calls=True``.
        """
        if self.call_head is None:
            raise RuntimeError("this policy has no call head: build it with InContextVLA(..., tool_calls=True).")
        prefix = (segment_ids == SEGMENT_INSTRUCTION) | (segment_ids == SEGMENT_IMAGE) | (segment_ids == SEGMENT_STATE)
        positions = torch.arange(segment_ids.shape[-1], device=segment_ids.device)
        last = torch.where(prefix, positions, torch.full_like(positions, -1)).amax(-1)  # [B]
        rows = torch.arange(hidden.shape[0], device=hidden.device)
        return self.call_head(hidden[rows, last.to(hidden.device)])

    def target_uv(self, action_hidden: torch.Tensor) -> torch.Tensor:
        """The target head on the action positions' hidden states: ``[B, H * A, D] -> [B, 2]`` (normalised pixel).

        Raises:
            RuntimeError: when the policy was built without ``target_head=True``.
        """
        if self.target_head is None:
            raise RuntimeError("this policy has no target head: build it with InContextVLA(..., target_head=True).")
        return self.target_head(action_hidden.mean(-2))

    def _keep_target_uv(self, hidden: torch.Tensor, batch_shape) -> None:
        """Stash the target head's estimate of a pass inside :meth:`forward` (written with its outputs)."""
        if self.target_head is not None and self._in_forward:
            self._target_uv = self.target_uv(hidden[:, -self.num_action_tokens :]).reshape(*batch_shape, 2)

    def _teacher_forced_logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        keys = self._tensor_keys
        hint = "Build the prompts with PromptTransform(policy.prompt_builder, scheme=...) (train-sft does it on the buffer)"
        ids = self._require(tensordict, keys.prompt_input_ids, "prompt_input_ids", hint)
        mask = self._require(tensordict, keys.prompt_attention_mask, "prompt_attention_mask", hint)
        segments = self._require(tensordict, keys.prompt_segment_ids, "prompt_segment_ids", hint)
        images, states, batch_shape = self._observations(tensordict)
        if tuple(ids.shape[:-1]) != tuple(batch_shape):
            raise ValueError(
                f"prompts {tuple(ids.shape)} and images {tuple(batch_shape)} disagree on the batch shape; "
                "build the prompts on the same batch."
            )
        length = ids.shape[-1]
        ids, mask, segments = (t.to(images.device, non_blocking=True) for t in (ids, mask, segments))
        outputs = self.sequence_outputs(
            tensordict,
            input_ids=ids.reshape(-1, length),
            attention_mask=mask.reshape(-1, length),
            segment_ids=segments.reshape(-1, length),
            _observations=(images, states),
        )
        hidden = outputs.get("hidden")
        positions = tensordict.get(keys.text_logits_positions, None)
        if positions is None:
            self._text_logits = self.text_logits(hidden).reshape(*batch_shape, length, -1)
        else:
            if tuple(positions.shape[:-1]) != tuple(batch_shape) or positions.dtype != torch.int64:
                raise ValueError(
                    f"{keys.text_logits_positions!r} must be int64 [*B, P] with *B = {list(batch_shape)}, got "
                    f"{positions.dtype} {tuple(positions.shape)}."
                )
            index = positions.reshape(-1, positions.shape[-1], 1).to(hidden.device)
            if index.numel() and not bool(((index >= 0) & (index < length)).all()):
                raise ValueError(f"{keys.text_logits_positions!r} must lie in [0, {length}) (the prompt length).")
            picked = hidden.gather(1, index.expand(-1, -1, hidden.shape[-1]))  # [N, P, D]
            self._selected_text_logits = self.text_logits(picked).reshape(*batch_shape, positions.shape[-1], -1)
        if self.call_head is not None and self._want_call:
            self._call_logits = self.call_logits(outputs.get("hidden"), segments.reshape(-1, length).to(images.device))
            self._call_logits = self._call_logits.reshape(*batch_shape, 2)
        self._keep_target_uv(hidden, batch_shape)
        return outputs.get("action_logits").reshape(*batch_shape, self.chunk_size, self.action_dim, -1)

    def _action_logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        if self._teacher_forced and tensordict.get(self._tensor_keys.prompt_input_ids, None) is not None:
            return self._teacher_forced_logits(tensordict)
        images, states, batch_shape = self._observations(tensordict)
        batch = images.shape[0]
        flat = tensordict.reshape(-1) if tensordict.batch_dims > 1 else tensordict
        if tensordict.batch_dims == 0:
            flat = tensordict.unsqueeze(0)
        instructions = self._instructions(flat, batch)
        if self.evidence == "generate":
            if self._in_forward:
                logits, texts = self._generate_and_act(images, states, instructions)
                self._generated = texts
                logits = logits.reshape(*batch_shape, *logits.shape[1:])
                self._decode_logits = logits
                return logits
            captions = self._strings(
                flat, self._tensor_keys.generated_caption, batch, "generated_caption_key",
                "Gen-CoT log-probs are computed on the evidence the policy wrote in forward",
            )
        else:
            captions = self._captions(flat, batch)
        prompts = self.prompt_builder.build_batch(
            instructions, captions, None, scheme="inject-action-only", require_tags=self.evidence == "inject"
        )
        mask = prompts.get(ATTENTION_MASK_KEY).to(images.device)
        segments = prompts.get(SEGMENT_IDS_KEY).to(images.device)
        embeds = self._embed_inputs(images, states, prompts.get(INPUT_IDS_KEY).to(images.device), segments)
        hidden = self._run(embeds, mask, self._positions(mask))
        if self.call_head is not None and self._want_call:
            self._call_logits = self.call_logits(hidden, segments).reshape(*batch_shape, 2)
        self._keep_target_uv(hidden, batch_shape)
        logits = self.token_head(hidden[:, -self.num_action_tokens :])
        logits = logits.reshape(*batch_shape, self.chunk_size, self.action_dim, -1)
        if self._in_forward:
            self._decode_logits = logits
        return logits

    def decode_local_mean(self, logits: torch.Tensor) -> torch.Tensor:
        """The ``"local-mean"`` chunk of action logits ``[*B, H, A, num_bins]``: ``[*B, H, A]``.

        Per action dimension: the bin-probability-weighted mean of the bin
        centres within ``decode_window`` bins of the most likely bin.

        Examples:
            >>> policy = InContextVLA(action_dim=1, chunk_size=1, num_bins=5, hidden_size=32, num_layers=1,
            ...                       num_heads=2, action_decode="local-mean", decode_window=1)
            >>> probs = torch.tensor([0.0, 0.0, 0.5, 0.25, 0.25])  # bin centres -0.8, -0.4, 0, 0.4, 0.8
            >>> round(float(policy.decode_local_mean(probs.log().reshape(1, 1, 1, 5))), 4)  # (0.5*0 + 0.25*0.4) / 0.75
            0.1333
        """
        num_bins = logits.shape[-1]
        bins = torch.arange(num_bins, device=logits.device)
        centres = self.action_tokenizer.decode(bins.unsqueeze(-1).expand(num_bins, self.action_dim))  # [bins, A]
        centres = centres.transpose(0, 1).to(logits.device, torch.float32)  # [A, bins]
        probs = logits.float().softmax(-1)
        near = (bins - logits.argmax(-1, keepdim=True)).abs() <= self.decode_window
        weights = torch.where(near, probs, torch.zeros_like(probs))
        return (weights * centres).sum(-1) / weights.sum(-1).clamp_min(1e-12)

    def acting_logits(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action logits ``[*B, H, A, num_bins]`` of an acting pass, without sampling or decoding.

        The prompt is built from the tensordict's instruction and caption as
        :meth:`forward` builds it (never teacher-forced from stored prompts);
        :class:`~talker_rl.modules.PolicyEnsemble` mixes these.

        Raises:
            ValueError: for a policy that generates its evidence (``evidence="generate"``): its
                logits depend on the text it writes; call :meth:`forward`.

        Examples:
            >>> from tensordict import TensorDict
            >>> policy = InContextVLA(action_dim=2, chunk_size=3, num_bins=8, hidden_size=32, num_layers=1,
            ...                       num_heads=2, image_patch_size=8, image_grid_size=2)
            >>> td = TensorDict({("observation", "image"): torch.zeros(3, 16, 16, dtype=torch.uint8),
            ...                  "language_instruction": "lift the cube", "caption": ""})
            >>> print(tuple(policy.acting_logits(td).shape))
            (3, 2, 8)
        """
        if self.evidence == "generate":
            raise ValueError(
                "acting_logits needs a policy that reads its evidence; this one generates it (evidence='generate'): "
                "call forward, which writes the evidence and then acts."
            )
        teacher_forced, want_call = self._teacher_forced, self._want_call
        self._teacher_forced, self._want_call = False, False
        try:
            return self._action_logits(tensordict)
        finally:
            self._teacher_forced, self._want_call = teacher_forced, want_call

    # -- Gen-CoT ----------------------------------------------------------------------------
    @torch.no_grad()
    def _generate_and_act(self, images, states, instructions):
        from transformers import DynamicCache

        builder = self.prompt_builder
        prefix = builder.build_prefix_batch(instructions)
        device = images.device
        ids = prefix.get(INPUT_IDS_KEY).to(device)
        mask = prefix.get(ATTENTION_MASK_KEY).to(device)
        embeds = self._embed_inputs(images, states, ids, prefix.get(SEGMENT_IDS_KEY).to(device), with_actions=False)
        batch = ids.shape[0]
        budget = min(builder.evidence_budget(s) for s in instructions)
        max_new = min(self.max_evidence_tokens, budget)
        cache = DynamicCache(config=self.model.config)
        positions = self._positions(mask)
        hidden = self._run(embeds, mask, positions, cache)
        last, next_pos = hidden[:, -1], positions[:, -1] + 1
        tok = self.tokenizer
        banned = torch.tensor(
            sorted({tok.pad_token_id, tok.bos_token_id, tok.unk_token_id, builder.image_id, builder.state_id, builder.action_id} - {None}),
            device=device,
        )
        end = torch.tensor(sorted({builder.sep_id, tok.eos_token_id} - {None}), device=device)
        sample = (interaction_type() or self.default_interaction_type) == InteractionType.RANDOM
        done = torch.zeros(batch, dtype=torch.bool, device=device)
        written = []
        embed_layer = self._embed_tokens
        for step in range(max_new):
            logits = self.text_logits(last).float()
            logits[:, banned] = -torch.inf
            if step < self.min_evidence_tokens:
                logits[:, end] = -torch.inf
            nxt = torch.multinomial(logits.softmax(-1), 1).squeeze(-1) if sample else logits.argmax(-1)
            done |= torch.isin(nxt, end)
            active = ~done
            if not bool(active.any()):
                break
            written.append(torch.where(active, nxt, -1))
            mask = torch.cat([mask, active.unsqueeze(-1)], dim=-1)
            feed = torch.where(active, nxt, torch.full_like(nxt, tok.pad_token_id))
            hidden = self._run(embed_layer(feed.unsqueeze(-1)), mask, next_pos.unsqueeze(-1), cache)
            last, next_pos = hidden[:, -1], next_pos + active.long()
        n = self.num_action_tokens
        sep = embed_layer(torch.full((batch, 1), builder.sep_id, device=device))
        tail = torch.cat([sep, self.action_queries.to(sep.dtype).expand(batch, n, -1)], dim=1)
        mask = torch.cat([mask, torch.ones(batch, n + 1, dtype=torch.bool, device=device)], dim=-1)
        tail_pos = next_pos.unsqueeze(-1) + torch.arange(n + 1, device=device)
        hidden = self._run(tail, mask, tail_pos, cache)
        logits = self.token_head(hidden[:, 1:]).unflatten(1, (self.chunk_size, self.action_dim))
        rows = torch.stack(written, dim=-1).tolist() if written else [[] for _ in range(batch)]
        texts = [tok.decode([t for t in row if t >= 0], skip_special_tokens=False) for row in rows]
        return logits, texts

    def forward(self, tensordict: TensorDictBase, *, logits_only: bool = False, **kwargs) -> TensorDictBase:
        """Act: write action tokens, the decoded chunk and per-token log-probs (see the class docstring).

        In ``evidence="generate"`` mode the evidence is generated first and
        written at ``"generated_caption"``. With ``logits_only=True`` (or
        the constructor's ``logits_only``): the teacher-forced pass over the
        tensordict's prompts, writing action and text logits only.
        """
        self._generated = None
        self._text_logits = None
        self._selected_text_logits = None
        self._decode_logits = None
        self._call_logits = None
        self._target_uv = None
        self._want_call = True
        self._in_forward = True
        self._teacher_forced = bool(logits_only or self.logits_only)
        teacher_forced = self._teacher_forced
        try:
            out = super().forward(tensordict, logits_only=logits_only, **kwargs)
            decode_logits = self._decode_logits
            call_logits = self._call_logits
            target_uv = self._target_uv
        finally:
            self._in_forward = False
            self._want_call = False
            self._teacher_forced = False
            self._decode_logits = None
            self._call_logits = None
            self._target_uv = None
        if call_logits is not None:
            self._write_call(out, call_logits, sample=not teacher_forced)
        if target_uv is not None:
            out.set(self._tensor_keys.target_uv, target_uv)
        chunk_key = self._tensor_keys.action_chunk
        if (
            self.action_decode == "local-mean"
            and decode_logits is not None
            and self.num_samples is None
            and (interaction_type() or self.default_interaction_type) != InteractionType.RANDOM
            and out.get(chunk_key, None) is not None
        ):
            out.set(chunk_key, self.decode_local_mean(decode_logits.detach()))
        if self.relative_actions is not None and not teacher_forced and out.get(chunk_key, None) is not None:
            # the bins encode the step from the decision's state: the env gets absolute targets
            out.set(chunk_key, self.absolute_chunk(out.get(chunk_key), tensordict))
        if self._selected_text_logits is not None:
            selected, self._selected_text_logits = self._selected_text_logits, None
            out.set(self._tensor_keys.selected_text_logits, selected)
            return out
        if self._text_logits is not None:
            text_logits, self._text_logits = self._text_logits, None
            out.set(self._tensor_keys.text_logits, text_logits)
            return out
        if self._generated is not None:
            texts, self._generated = self._generated, None
            key = self._tensor_keys.generated_caption
            if out.batch_dims == 0:
                out.set(key, NonTensorData(texts[0]))
            else:
                nested = texts
                for size in reversed(out.batch_size[1:]):
                    nested = [nested[i : i + size] for i in range(0, len(nested), size)]
                out.set(key, NonTensorStack.from_list(nested))
        return out

    def _write_call(self, out: TensorDictBase, call_logits: torch.Tensor, *, sample: bool) -> None:
        """Write the call logits and, for an acting pass, the call token and its log-probability."""
        keys = self._tensor_keys
        out.set(keys.tool_call_logits, call_logits)
        if not sample:
            return
        random = (interaction_type() or self.default_interaction_type) == InteractionType.RANDOM
        write_call_token(out, call_logits, keys, sample=random)

    def log_prob(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        """Recompute the log-probs of stored action tokens (torchrl's ``log_prob``), and of the stored call.

        With ``tool_calls=True`` and a call token at ``schema.TOOL_CALL_KEY``
        the call's log-probability is written too (from the same pass: the
        call logits never see the stored caption), whenever the action
        logits are recomputed (not read from the tensordict).
        """
        self._call_logits = None
        self._want_call = True
        try:
            out = super().log_prob(tensordict, **kwargs)
            call_logits = self._call_logits
        finally:
            self._want_call = False
            self._call_logits = None
        return write_stored_call_log_prob(out, tensordict, call_logits, self._tensor_keys)

    # -- checkpoints --------------------------------------------------------------------------
    def config_dict(self) -> dict:
        """Everything :meth:`from_pretrained` needs to rebuild the module (JSON-serialisable)."""
        keys = self._tensor_keys
        return {
            "format": _FORMAT,
            "format_version": _FORMAT_VERSION,
            "action_dim": self.action_dim,
            "chunk_size": self.chunk_size,
            "num_bins": self.action_tokenizer.vocab_size,
            "action_low": self.action_tokenizer.low.tolist(),
            "action_high": self.action_tokenizer.high.tolist(),
            "state_dim": self.state_dim,
            "state_mean": self.state_mean.tolist() if self.normalize_state else None,
            "state_std": self.state_std.tolist() if self.normalize_state else None,
            "action_decode": self.action_decode,
            "decode_window": self.decode_window,
            "number_embedding": self.number_embedding is not None,
            "max_length": self.max_length,
            "truncation": self.truncation,
            "evidence": self.evidence,
            "max_evidence_tokens": self.max_evidence_tokens,
            "min_evidence_tokens": self.min_evidence_tokens,
            "log_probs_mode": self.log_probs_mode,
            "output_mode": self.output_mode,
            "default_interaction_type": self.default_interaction_type.name,
            "tool_calls": self.tool_calls,
            "relative_action_dims": self.relative_action_dims,
            "relative_action_scale": self.relative_action_scale,
            "target_head": self.target_head is not None,
            "keys": {
                "image_key": _key_json(keys.image),
                "state_key": _key_json(keys.state),
                "instruction_key": _key_json(keys.instruction),
                "caption_key": _key_json(keys.caption),
            },
            "backbone_source": self.backbone_source,
            "backbone_config": _hf_config_dict(self.model.config),
            "vision": self.vision.config_dict(),
        }

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json``, ``model.safetensors`` and ``tokenizer/`` under ``directory``.

        Raises:
            ValueError: when ``directory`` is an existing file.
            TypeError: when the vision encoder has no ``config_dict()``.

        Examples:
            >>> import tempfile
            >>> policy = InContextVLA(action_dim=2, chunk_size=1, hidden_size=32, num_layers=1, num_heads=2)
            >>> path = policy.save_pretrained(tempfile.mkdtemp())
            >>> sorted(p.name for p in path.iterdir())
            ['config.json', 'model.safetensors', 'tokenizer']
        """
        from safetensors.torch import save_model

        path = Path(directory)
        if path.exists() and not path.is_dir():
            raise ValueError(f"directory must be a folder, got the file {str(path)!r}.")
        if not hasattr(self.vision, "config_dict"):
            raise TypeError(
                f"the vision encoder {type(self.vision).__name__} has no config_dict(); use PatchImageEncoder "
                "or HFVisionEncoder, or add config_dict() and a branch in vision_encoder_from_config."
            )
        path.mkdir(parents=True, exist_ok=True)
        (path / _CONFIG_FILE).write_text(json.dumps(self.config_dict(), indent=1))
        save_model(self, str(path / _WEIGHTS_FILE))
        self.tokenizer.save_pretrained(str(path / _TOKENIZER_DIR))
        return path

    @classmethod
    def from_pretrained(cls, directory: str | Path, **overrides) -> InContextVLA:
        """Rebuild a policy saved by :meth:`save_pretrained` (safetensors, no pickle, no remote code).

        Args:
            directory: the checkpoint directory.

        Keyword Args:
            **overrides: constructor arguments that replace the saved ones
                and do not change the weights (e.g. ``evidence``,
                ``max_evidence_tokens``, ``default_interaction_type``).

        Raises:
            FileNotFoundError: when the directory lacks a file of the format.
            ValueError: when ``config.json`` is not an InContextVLA checkpoint
                or an override is not a constructor argument.

        Examples:
            >>> import tempfile
            >>> policy = InContextVLA(action_dim=2, chunk_size=1, hidden_size=32, num_layers=1, num_heads=2)
            >>> again = InContextVLA.from_pretrained(policy.save_pretrained(tempfile.mkdtemp()))
            >>> all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), again.state_dict().values()))
            True
        """
        from safetensors.torch import load_model
        from transformers import AutoModelForCausalLM, AutoTokenizer

        path = Path(directory)
        for name in (_CONFIG_FILE, _WEIGHTS_FILE, _TOKENIZER_DIR):
            if not (path / name).exists():
                raise FileNotFoundError(
                    f"{str(path)!r} is not an InContextVLA checkpoint: {name} is missing (write one with save_pretrained)."
                )
        config = json.loads((path / _CONFIG_FILE).read_text())
        if config.get("format") != _FORMAT:
            raise ValueError(f"{str(path / _CONFIG_FILE)!r} is not an InContextVLA config (format={config.get('format')!r}).")
        if config.get("format_version") != _FORMAT_VERSION:
            raise ValueError(
                f"checkpoint format_version {config.get('format_version')!r} is not supported (expected {_FORMAT_VERSION})."
            )
        allowed = set(inspect.signature(cls.__init__).parameters) - {"self", "backbone", "tokenizer", "vision_encoder"}
        unknown = sorted(set(overrides) - allowed)
        if unknown:
            raise ValueError(f"unknown overrides {unknown}. Available: {sorted(allowed)}.")
        tokenizer = ensure_prompt_tokens(AutoTokenizer.from_pretrained(str(path / _TOKENIZER_DIR), trust_remote_code=False))
        backbone = AutoModelForCausalLM.from_config(_hf_config_from_dict(config["backbone_config"]))
        kwargs = {
            "action_dim": config["action_dim"],
            "chunk_size": config["chunk_size"],
            "num_bins": config["num_bins"],
            "action_low": config["action_low"],
            "action_high": config["action_high"],
            "state_dim": config["state_dim"],
            # absent from checkpoints written before these options existed
            "state_mean": config.get("state_mean"),
            "state_std": config.get("state_std"),
            "action_decode": config.get("action_decode", "argmax"),
            "decode_window": config.get("decode_window", 4),
            "number_embedding": config.get("number_embedding", False),
            "max_length": config["max_length"],
            "truncation": config["truncation"],
            "evidence": config["evidence"],
            "max_evidence_tokens": config["max_evidence_tokens"],
            "min_evidence_tokens": config["min_evidence_tokens"],
            "log_probs_mode": config["log_probs_mode"],
            "output_mode": config["output_mode"],
            "default_interaction_type": InteractionType[config["default_interaction_type"]],
            "tool_calls": config.get("tool_calls", False),
            "relative_action_dims": config.get("relative_action_dims"),
            "relative_action_scale": config.get("relative_action_scale") or 0.25,
            "target_head": config.get("target_head", False),
            **{name: _key_from_json(value) for name, value in config["keys"].items()},
        }
        kwargs.update(overrides)
        policy = cls(backbone, tokenizer=tokenizer, vision_encoder=vision_encoder_from_config(config["vision"]), **kwargs)
        policy.backbone_source = config.get("backbone_source")
        load_model(policy, str(path / _WEIGHTS_FILE), strict=True)
        return policy
