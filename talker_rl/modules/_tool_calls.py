"""ToolCallingPolicy: policy-driven tool calls in the single-call-token form (paper Eq. 4, GRPO stage).

At a decision the policy first decides, without evidence, whether to call the
perception tools; the rows that call get the tools' caption and act on it,
the others act on an empty caption::

    pass (a)  policy(td, caption="")             -> call token c, action chunk (used where c = 0)
    tools     evidence(td[c = 1])                 -> caption of the calling rows (each row alone)
    pass (b)  policy(td[c = 1], caption=caption)  -> action chunk of the calling rows

The call decision is :class:`~talker_rl.modules.InContextVLA`'s call head
(``tool_calls=True``): a 2-way logit read before the evidence segment of the
prompt, so it never depends on the caption it asks for. With one tool schema
(the whole evidence pipeline behind one call), a call is one token, 0 or 1.

Format reward: a single call token always parses, so
``schema.TOOL_CALL_PARSED_KEY`` is ``True`` on every row and the format term
of :class:`~talker_rl.transforms.SparseTaskReward` is the constant
``format_weight`` (cancelled by a group-relative advantage). The format
term becomes non-trivial with the text schema (``call_schema="text"``): the
policy writes ``<call>{"tool": "locate", "objects": [...]}</call>`` or ``""``
at ``schema.TOOL_CALL_TEXT_KEY`` in pass (a), parsed by
:func:`~talker_rl.modules.parse_tool_call` against the instruction's object
queries; a call that does not parse (malformed JSON, unknown tool, an object
not in the instruction) abstains -- no tool runs, the row acts on ``""`` --
and its parse flag is ``False``, so the episode loses the format term (with
:class:`~talker_rl.modules.ToolCallRecord` in the env carrying the flag to
the reward). A parsed call runs the whole evidence pipeline (it localises
every object of the instruction, not only the ones named: the named objects
are validated, not used to restrict the caption).
"""
from __future__ import annotations

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.modules._call_schema import CALL_TOOLS, parse_tool_call

__all__ = ["ToolCallingPolicy"]


def _strings(value) -> list[str]:
    if isinstance(value, NonTensorData):
        value = value.data
    elif hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, str):
        return [value]
    out: list[str] = []
    for item in value:
        out += _strings(item)
    return out


def _nest(strings: list[str], batch_shape: torch.Size):
    if len(batch_shape) == 0:
        return NonTensorData(strings[0])
    nested = strings
    for size in reversed(batch_shape[1:]):
        nested = [nested[i : i + size] for i in range(0, len(nested), size)]
    return NonTensorStack.from_list(nested)


class ToolCallingPolicy(TensorDictModuleBase):
    """A policy that decides per row whether to call the evidence tools, then acts (see the module docstring).

    ``forward(td)`` on a batch ``[*B]`` (or a single row ``[]``):

    1. runs ``policy`` with empty captions: the call decision of every row
       (greedy under ``InteractionType.DETERMINISTIC``, sampled under
       ``RANDOM``) and the action chunk of the rows that do not call;
    2. on the rows that call (or, with ``heuristic_gate=True``, whose
       heuristic keyframe flag ``keyframe_key`` is set: policy calls OR
       keyframes), runs the evidence tools and the caption renderer on those
       rows alone (no time dim: each row from its own observation), then
       ``policy`` again on those rows with their caption;
    3. writes the executed pass's action outputs (tokens, chunk, log-probs,
       and logits when the policy returns them), the caption the policy read
       at the policy's caption key (``""`` on the rows that did not call),
       the call logits, token and log-probability of pass 1
       (``schema.TOOL_CALL_*_KEY``), ``schema.TOOL_CALL_PARSED_KEY`` (bool
       ``[*B, 1]``: ``True`` for a call token, which always parses; with text
       calls ``False`` where a call did not parse), the call text (text
       schema) and the tool
       invocations of the decision at ``schema.TOOL_CALL_COUNT_KEY`` (int64
       ``[*B]``, 1 where the tools ran: a policy call or a forced keyframe;
       the call token alone says whether the policy asked).

    The values are exactly those of the policy: a calling row gets the
    outputs of ``policy`` called on those rows with the rendered caption, a
    non-calling row those of ``policy`` on the batch with empty captions.
    Only the caption of the evidence pipeline's outputs is kept (the
    per-object tensors exist for the calling rows only). The rows need the
    raw inputs of the tools (for the oracle tools: depth, segmentation,
    camera, robot and privileged keys of the env), so wrap the env without
    the evidence tools (with ``heuristic_gate=True``, a
    :class:`~talker_rl.transforms.KeyframeGate` alone writes the flag).

    Args:
        policy: a token VLA policy with a call head
            (``InContextVLA(..., tool_calls=True)``) and a caption key; a
            policy without one calls only on heuristic keyframes (needs
            ``heuristic_gate=True``).
        evidence: an :class:`~talker_rl.data.EvidenceConfig` (or dict of its
            fields), built with :func:`~talker_rl.data.build_evidence` without
            time dim; or a torchrl ``Transform`` that writes the caption at
            ``evidence_caption_key`` on a batch of rows.

    Keyword Args:
        heuristic_gate (bool): also run the tools on rows whose
            ``keyframe_key`` is set. Defaults to False.
        keyframe_key (NestedKey): the heuristic flag, bool ``[*B, 1]``.
            Defaults to ``schema.KEYFRAME_KEY``.
        evidence_caption_key (NestedKey): where ``evidence`` writes the
            caption. Defaults to ``schema.CAPTION_KEY``.
        parsed_key, count_key (NestedKey): outputs. Default
            ``schema.TOOL_CALL_PARSED_KEY`` and ``schema.TOOL_CALL_COUNT_KEY``.
        call_schema (str): ``"token"`` (default: the policy's call head
            decides) or ``"text"`` (the policy writes its call as text at
            ``text_key``, parsed with :func:`~talker_rl.modules.parse_tool_call`;
            see the module docstring).
        text_key (NestedKey): the call text of ``call_schema="text"``.
            Default ``schema.TOOL_CALL_TEXT_KEY``.
        tools (sequence of str): the tool names a text call may use. Default ``("locate",)``.

    Raises:
        ValueError: when the policy reads no caption, has neither a call head
            nor ``heuristic_gate=True`` (``call_schema="token"``), does not
            list ``text_key`` in its ``out_keys`` (``call_schema="text"``), for
            an unknown ``call_schema``, or when the evidence config carries
            captions over non-keyframes (``non_keyframe="carry"``: a
            stateless row cannot carry).
        TypeError: when ``evidence`` is neither a config nor a Transform.

    Examples:
        >>> import torch
        >>> from talker_rl.modules import InContextVLA, ToolCallingPolicy
        >>> from talker_rl.testing import PointTabletopEnv
        >>> _ = torch.manual_seed(0)
        >>> policy = InContextVLA(action_dim=4, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1,
        ...                       num_heads=2, image_patch_size=4, image_grid_size=2, tool_calls=True).eval()
        >>> with torch.no_grad():
        ...     _ = policy.call_head.bias.copy_(torch.tensor([0.0, 1e4]))  # always call
        ...     _ = policy.call_head.weight.zero_()
        >>> env = PointTabletopEnv(image_size=16)
        >>> _ = env.set_seed(0)
        >>> td = env.reset().expand(2).clone()
        >>> out = ToolCallingPolicy(policy, {"seed": 0})(td)
        >>> print(out["tool_call", "token"].tolist(), out["tool_call", "count"].tolist())
        [1, 1] [1, 1]
        >>> print([c.startswith("<spatial>") for c in out["caption"]], out["vla_action", "chunk"].shape)
        [True, True] torch.Size([2, 2, 4])
    """

    def __init__(
        self,
        policy,
        evidence,
        *,
        heuristic_gate: bool = False,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        evidence_caption_key: NestedKey = schema.CAPTION_KEY,
        parsed_key: NestedKey = schema.TOOL_CALL_PARSED_KEY,
        count_key: NestedKey = schema.TOOL_CALL_COUNT_KEY,
        call_schema: str = "token",
        text_key: NestedKey = schema.TOOL_CALL_TEXT_KEY,
        tools=CALL_TOOLS,
    ) -> None:
        super().__init__()
        keys = getattr(policy, "_tensor_keys", None)
        caption_key = getattr(keys, "caption", None)
        if caption_key is None:
            raise ValueError(
                f"policy {type(policy).__name__} reads no caption (caption_key=None): a tool call would have no "
                "effect. Build it with a caption key (InContextVLA's default)."
            )
        if call_schema not in ("token", "text"):
            raise ValueError(f"call_schema must be 'token' or 'text', got {call_schema!r}.")
        self.call_schema = call_schema
        self.text_key = text_key
        self.tools = tuple(tools)
        if call_schema == "text" and text_key not in list(policy.out_keys):
            raise ValueError(
                f"call_schema='text' reads the call text the policy writes at {text_key!r}, but policy "
                f"{type(policy).__name__} does not list it in its out_keys. Use a policy that writes its calls as "
                "text, or call_schema='token' for a call head."
            )
        self.has_call_head = call_schema == "token" and bool(getattr(policy, "tool_calls", False))
        if call_schema == "token" and not self.has_call_head and not heuristic_gate:
            raise ValueError(
                f"policy {type(policy).__name__} has no call head and heuristic_gate=False: nothing would ever call "
                "the tools. Build the policy with tool_calls=True or pass heuristic_gate=True."
            )
        if isinstance(evidence, Transform):
            transforms = evidence
        else:
            from talker_rl.data._annotate import EvidenceConfig, build_evidence

            if not isinstance(evidence, (EvidenceConfig, dict)):
                raise TypeError(
                    f"evidence must be an EvidenceConfig, a dict of its fields or a torchrl Transform, got "
                    f"{type(evidence).__name__}."
                )
            config = EvidenceConfig.from_dict(evidence)
            if config.non_keyframe != "empty":
                raise ValueError(
                    f"evidence has non_keyframe={config.non_keyframe!r}: a row that does not call gets an empty "
                    "caption here, not the last keyframe's. Use non_keyframe='empty' (the policy must be trained on it)."
                )
            transforms = build_evidence(config)
        self.policy = policy
        # not a submodule: the tools' weights are no policy parameters (optimisers, losses, state dicts)
        object.__setattr__(self, "evidence", transforms)
        self.heuristic_gate = bool(heuristic_gate)
        self.keyframe_key = keyframe_key
        self.caption_key = caption_key
        self.evidence_caption_key = evidence_caption_key
        self.parsed_key = parsed_key
        self.count_key = count_key
        self.call_keys = (
            [keys.tool_call_logits, keys.tool_call, keys.tool_call_log_prob] if self.has_call_head else []
        )
        self.text_keys = [text_key] if call_schema == "text" else []
        self.action_keys = [k for k in policy.out_keys if k not in self.call_keys and k not in self.text_keys]
        self.policy_in_keys = [k for k in policy.in_keys if k != caption_key]
        self.in_keys = self.policy_in_keys + ([keyframe_key] if self.heuristic_gate else [])
        self.out_keys = [*self.action_keys, caption_key, *self.call_keys, *self.text_keys, parsed_key, count_key]

    @property
    def tensor_keys(self):
        """The wrapped policy's keys (``action_tokens``, ``log_probs``, ``caption``, ``tool_call``, ...)."""
        return self.policy.tensor_keys

    @property
    def replay_keys(self) -> list[NestedKey]:
        """What a stored decision needs to recompute its log-probs: the policy's inputs (with the caption
        read), the action tokens and log-probs and the call token and log-prob."""
        keys = self.policy.tensor_keys
        return [
            *self.policy_in_keys, self.caption_key, keys.action_tokens, keys.log_probs, *self.call_keys[1:],
            *self.text_keys,
        ]

    def _parse_texts(self, flat: TensorDictBase, first: TensorDictBase, batch: int):
        """Parse the call text of every row against its instruction's objects: ``(texts, parsed calls)``."""
        from talker_rl.tools import parse_instruction

        texts = _strings(first.get(self.text_key))
        instructions = _strings(flat.get(self.policy.tensor_keys.instruction))
        if len(texts) != batch or len(instructions) != batch:
            raise ValueError(
                f"the policy wrote {len(texts)} call texts at {self.text_key!r} for {batch} rows (and the rows carry "
                f"{len(instructions)} instructions); write one str per row, '' for no call."
            )
        parsed = []
        for text, instruction in zip(texts, instructions):
            try:
                objects = parse_instruction(instruction)
            except ValueError:
                objects = []  # no object in the instruction: any named object fails to parse
            parsed.append(parse_tool_call(text, tools=self.tools, objects=objects))
        return texts, parsed

    def _policy_pass(self, rows: TensorDictBase, captions: list[str]) -> TensorDictBase:
        data = rows.select(*self.policy_in_keys, strict=False)
        data.set(self.caption_key, NonTensorStack(*captions))
        return self.policy(data)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Decide, call the tools on the calling rows, act; write the outputs into ``tensordict``.

        Raises:
            KeyError: with ``heuristic_gate=True``, when ``keyframe_key`` is missing.
            ValueError: when the evidence transforms do not write one caption per calling row.
        """
        batch_shape = tensordict.batch_size
        if tensordict.batch_dims == 0:
            flat = tensordict.unsqueeze(0)
        elif tensordict.batch_dims > 1:
            flat = tensordict.reshape(-1)
        else:
            flat = tensordict
        batch = flat.batch_size[0]
        first = self._policy_pass(flat, [""] * batch)
        texts, format_ok = None, torch.ones(batch, dtype=torch.bool)
        if self.has_call_head:
            run = first.get(self.call_keys[1]).reshape(batch).bool()
        elif self.call_schema == "text":
            texts, calls = self._parse_texts(flat, first, batch)
            run = torch.tensor([c.ok for c in calls], dtype=torch.bool)  # an unparsed call abstains
            format_ok = torch.tensor([c.format_ok for c in calls], dtype=torch.bool)
        else:
            run = torch.zeros(batch, dtype=torch.bool)
        if self.heuristic_gate:
            keyframe = flat.get(self.keyframe_key, None)
            if keyframe is None:
                raise KeyError(
                    f"{type(self).__name__}: heuristic_gate=True reads the keyframe flag {self.keyframe_key!r}, which "
                    "is missing. Wrap the env with a KeyframeGate, pass keyframe_key=<your key>, or heuristic_gate=False."
                )
            run = run | keyframe.reshape(batch, -1).any(-1).to(run.device)
        rows = run.nonzero().squeeze(-1)
        captions = [""] * batch
        outputs = {key: first.get(key) for key in self.action_keys}
        if rows.numel():
            calling = flat[rows.cpu()]
            with torch.no_grad():
                annotated = self.evidence(calling)
            rendered = _strings(annotated.get(self.evidence_caption_key))
            if len(rendered) != rows.numel():
                raise ValueError(
                    f"the evidence transforms wrote {len(rendered)} captions at {self.evidence_caption_key!r} for "
                    f"{rows.numel()} calling rows; end them with a CaptionRenderer (build_evidence does)."
                )
            second = self._policy_pass(calling, rendered)
            for i, text in zip(rows.tolist(), rendered):
                captions[i] = text
            for key in self.action_keys:
                value = outputs[key].clone()
                value[rows.to(value.device)] = second.get(key).to(value.dtype)
                outputs[key] = value
        if self.has_call_head:
            for key in self.call_keys:
                outputs[key] = first.get(key)
        device = run.device
        outputs[self.parsed_key] = format_ok.reshape(batch, 1).to(device)
        outputs[self.count_key] = run.long()
        for key, value in outputs.items():
            tensordict.set(key, value.reshape(torch.Size(batch_shape) + value.shape[1:]))
        tensordict.set(self.caption_key, _nest(captions, batch_shape))
        if texts is not None:
            tensordict.set(self.text_key, _nest(texts, batch_shape))
        return tensordict
