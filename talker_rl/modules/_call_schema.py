"""The text schema of tool calls, ``<call>{"tool": "locate", "objects": [...]}</call>``, and its format record.

A policy that writes its tool calls as text (rather than the single call
token of :class:`~talker_rl.modules.InContextVLA`'s call head) emits, at a
decision, either ``""`` (act directly) or one call::

    <call>{"tool": "locate", "objects": ["red cube"]}</call>

:func:`parse_tool_call` checks it: exactly one ``<call>...</call>`` block
(surrounding whitespace allowed, nothing else), a JSON object with exactly
the keys ``"tool"`` (one of the known tools) and ``"objects"`` (a non-empty
list of distinct non-empty strings, each one of the instruction's object
queries when those are given). Anything else does not parse: the call
*abstains* (:class:`~talker_rl.modules.ToolCallingPolicy` runs no tool and
injects no evidence on that row) and the decision's parse flag
``schema.TOOL_CALL_PARSED_KEY`` is ``False``, so the episode loses the format
term of :class:`~talker_rl.transforms.SparseTaskReward` (paper Eq. 5).

:class:`ToolCallRecord` is the env side: the policy writes the parse flag in
the step's input (it acts before the env steps), the reward reads it in the
step's outcome; the transform declares the flag in the env's state spec (so
a batched env sends it to its workers: torchrl 0.14.1's ``ParallelEnv``
transmits spec keys only) and copies it into ``"next"``.
"""
from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "CALL_OPEN", "CALL_CLOSE", "CALL_TOOLS", "ParsedCall", "parse_tool_call", "format_tool_call", "ToolCallRecord",
    "CallTargetFromCaption",
]

CALL_OPEN = "<call>"
CALL_CLOSE = "</call>"
#: Tools a text call may name. ``"locate"`` runs the evidence pipeline (localise the objects, depth, relations).
CALL_TOOLS: tuple[str, ...] = ("locate",)

_BLOCK = re.compile(r"\s*<call>(.*)</call>\s*", re.DOTALL)


@dataclass(frozen=True)
class ParsedCall:
    """The outcome of :func:`parse_tool_call` on one decision's call text.

    Attributes:
        emitted: the policy wrote a call (non-blank text).
        ok: the call parsed (``False`` whenever ``emitted`` is ``False``: no call is not a parsed call).
        tool: the tool named (``None`` unless ``ok``).
        objects: the objects named, in the order written (empty unless ``ok``).
        error: why the call did not parse (``""`` when it parsed or none was emitted).
    """

    emitted: bool
    ok: bool
    tool: str | None = None
    objects: tuple[str, ...] = field(default_factory=tuple)
    error: str = ""

    @property
    def format_ok(self) -> bool:
        """The decision keeps the format reward: no call, or a call that parsed."""
        return self.ok or not self.emitted


def _normal(text: str) -> str:
    return " ".join(text.lower().split())


def parse_tool_call(
    text: str, *, tools: Sequence[str] = CALL_TOOLS, objects: Sequence[str] | None = None
) -> ParsedCall:
    """Parse one decision's call text (see the module docstring); never raises on a malformed call.

    Args:
        text (str): what the policy wrote at the decision (``""``: no call).

    Keyword Args:
        tools (sequence of str): the tool names a call may use. Default :data:`CALL_TOOLS`.
        objects (sequence of str, optional): the object queries of the
            instruction; when given, every named object must be one of them
            (compared case- and whitespace-insensitively; ``""`` entries ignored).

    Returns:
        ParsedCall: ``emitted`` / ``ok`` / ``tool`` / ``objects`` / ``error``.

    Raises:
        TypeError: when ``text`` is not a str (a caller bug, not a policy error).

    Examples:
        >>> parse_tool_call('<call>{"tool": "locate", "objects": ["red cube"]}</call>', objects=["red cube"])
        ParsedCall(emitted=True, ok=True, tool='locate', objects=('red cube',), error='')
        >>> parse_tool_call("").format_ok, parse_tool_call("").ok
        (True, False)
        >>> bad = parse_tool_call('<call>{"tool": "locate", "objects": ["blue ball"]}</call>', objects=["red cube"])
        >>> bad.ok, bad.format_ok, bad.error
        (False, False, "object 'blue ball' is not in the instruction (['red cube'])")
    """
    if not isinstance(text, str):
        raise TypeError(f"text must be a str (the policy's call text, '' for no call), got {type(text).__name__}.")
    if not text.strip():
        return ParsedCall(emitted=False, ok=False)

    def fail(error: str) -> ParsedCall:
        return ParsedCall(emitted=True, ok=False, error=error)

    match = _BLOCK.fullmatch(text)
    if match is None or CALL_OPEN in match.group(1) or CALL_CLOSE in match.group(1):
        return fail(f"not exactly one {CALL_OPEN}...{CALL_CLOSE} block")
    try:
        payload = json.loads(match.group(1))
    except json.JSONDecodeError as error:
        return fail(f"malformed JSON ({error.msg})")
    if not isinstance(payload, dict) or set(payload) != {"tool", "objects"}:
        keys = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
        return fail(f"the call must be a JSON object with keys ['objects', 'tool'], got {keys}")
    tool, named = payload["tool"], payload["objects"]
    if tool not in tuple(tools):
        return fail(f"unknown tool {tool!r} (known: {list(tools)})")
    if not isinstance(named, list) or not named or not all(isinstance(o, str) and o.strip() for o in named):
        return fail("objects must be a non-empty list of non-empty strings")
    if len({_normal(o) for o in named}) != len(named):
        return fail("objects are named twice")
    if objects is not None:
        known = [o for o in objects if o]
        allowed = {_normal(o) for o in known}
        for name in named:
            if _normal(name) not in allowed:
                return fail(f"object {name!r} is not in the instruction ({known})")
    return ParsedCall(emitted=True, ok=True, tool=tool, objects=tuple(named))


def format_tool_call(tool: str, objects: Sequence[str]) -> str:
    """The schema text of a call (what a policy writes; :func:`parse_tool_call` reads it back).

    Examples:
        >>> text = format_tool_call("locate", ["red cube", "plate"])
        >>> text
        '<call>{"tool": "locate", "objects": ["red cube", "plate"]}</call>'
        >>> parse_tool_call(text).objects
        ('red cube', 'plate')
    """
    return f"{CALL_OPEN}{json.dumps({'tool': tool, 'objects': list(objects)})}{CALL_CLOSE}"


class ToolCallRecord(Transform):
    """Carries the policy's per-decision call parse flag into the step's outcome, for the reward.

    The policy (a :class:`~talker_rl.modules.ToolCallingPolicy`) writes
    ``parsed_key`` (bool ``[*B, 1]``) next to its action; on the env step the
    transform copies it into ``"next"``, where
    :class:`~talker_rl.transforms.SparseTaskReward` (placed after it) reads it.
    Declared in the state spec (input, so batched envs transmit it) and the
    observation spec (output), as torchrl's ``StepCounter`` declares its
    count; ``True`` at reset and whenever the input lacks it (no call made).

    Keyword Args:
        parsed_key (NestedKey): the flag. Default ``schema.TOOL_CALL_PARSED_KEY``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import SparseTaskReward
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=2),
        ...                      Compose(ToolCallRecord(), SparseTaskReward(format_weight=0.5)))
        >>> _ = env.set_seed(0)
        >>> def bad_call(td):  # a policy whose every call fails to parse
        ...     return td.set("action", torch.zeros(4)).set(("evidence", "tool_call_parsed"), torch.tensor([False]))
        >>> env.rollout(5, bad_call)["next", "reward"].squeeze(-1).tolist()  # no success, format term lost
        [0.0, 0.0]
    """

    def __init__(self, *, parsed_key: NestedKey = schema.TOOL_CALL_PARSED_KEY) -> None:
        super().__init__(in_keys=[], out_keys=[parsed_key])
        self.parsed_key = parsed_key

    def _flag(self, tensordict: TensorDictBase | None, shape: torch.Size) -> torch.Tensor:
        value = None if tensordict is None else tensordict.get(self.parsed_key, None)
        if value is None:
            return torch.ones((*shape, 1), dtype=torch.bool)
        return value.reshape(*shape, -1).all(-1, keepdim=True).bool()

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        flag = self._flag(tensordict, next_tensordict.batch_size)
        next_tensordict.set(self.parsed_key, flag.to(next_tensordict.device))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        flag = torch.ones((*tensordict_reset.batch_size, 1), dtype=torch.bool, device=tensordict_reset.device)
        tensordict_reset.set(self.parsed_key, flag)
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On stored steps: copy each row's flag into ``("next", parsed_key)`` (``True`` where absent)."""
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise KeyError(
                "ToolCallRecord: forward writes the flag under 'next'; the tensordict has no 'next' entry. "
                "Pass stored transitions (env.rollout / collector output)."
            )
        next_td.set(self.parsed_key, self._flag(tensordict, next_td.batch_size).to(next_td.device))
        return tensordict

    def _spec(self, parent: Composite) -> Categorical:
        return Categorical(2, shape=(*parent.shape, 1), dtype=torch.bool, device=parent.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.parsed_key] = self._spec(observation_spec)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        state = input_spec["full_state_spec"]
        if state is None:
            state = Composite(shape=input_spec.shape, device=input_spec.device)
        state[self.parsed_key] = self._spec(state)
        input_spec["full_state_spec"] = state
        return input_spec


class CallTargetFromCaption(Transform):
    """SFT call labels from annotated demos: call (1) where the stored caption is non-empty, act (0) elsewhere.

    Annotated demos store no keyframe flag, only each step's caption; with
    the evidence pipeline's ``non_keyframe="empty"`` (the default) a caption is
    non-empty exactly on the steps where the tools ran, so ``caption != ""``
    is the demos' tool call. (With ``non_keyframe="carry"`` the caption is
    carried over non-keyframes and this label would be wrong: ``train-sft
    --call-coef`` refuses such demos.) A replay-buffer transform: it writes
    bool ``[*B, 1]`` at ``target_key``, which
    :class:`~talker_rl.objectives.MaskedBCLoss` reads as its ``call_target``.

    Keyword Args:
        caption_key (NestedKey): the decoded captions (str per row). Default ``schema.CAPTION_KEY``.
        target_key (NestedKey): output. Default ``schema.TOOL_CALL_TARGET_KEY``.

    Raises:
        KeyError: when the captions are missing.

    Examples:
        >>> from tensordict import NonTensorStack, TensorDict
        >>> td = TensorDict({"caption": NonTensorStack("<spatial>cube at (3,4)</spatial>", "")}, batch_size=[2])
        >>> CallTargetFromCaption()(td)["tool_call", "target"].squeeze(-1).tolist()
        [True, False]
    """

    def __init__(
        self, *, caption_key: NestedKey = schema.CAPTION_KEY, target_key: NestedKey = schema.TOOL_CALL_TARGET_KEY
    ) -> None:
        super().__init__(in_keys=[caption_key], out_keys=[target_key])
        self.caption_key = caption_key
        self.target_key = target_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        value = tensordict.get(self.caption_key, None)
        if value is None:
            raise KeyError(
                f"CallTargetFromCaption: no captions at {self.caption_key!r}; the call labels are read from the "
                "demos' captions (annotate them with `talker-rl data-engine --write-to`) or pass caption_key=..."
            )
        from talker_rl.modules._tool_calls import _strings  # lazy: _tool_calls imports this module

        shape = tensordict.batch_size
        captions = _strings(value)
        if len(captions) != shape.numel():
            raise ValueError(
                f"CallTargetFromCaption: {len(captions)} captions at {self.caption_key!r} for a batch of "
                f"{shape.numel()} rows; one str per row expected."
            )
        target = torch.tensor([c != "" for c in captions], dtype=torch.bool).reshape(*shape, 1)
        tensordict.set(self.target_key, target.to(tensordict.device))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
