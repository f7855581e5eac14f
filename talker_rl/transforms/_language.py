"""Object queries from the task instruction."""
from __future__ import annotations

from typing import Literal

import torch
from tensordict import NonTensorData, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.tools._instructions import parse_instruction
from talker_rl.transforms._base import (
    _flat_strings,
    _get,
    _get_many,
    _nontensor_data,
    _same_layout,
    _set_many,
    _leaf_spec,
    _require,
    _set_spec,
    _store,
    _string_spec,
    _string_stack,
)
from talker_rl.schema import OBJECT_QUERIES_KEY

__all__ = ["InstructionParser", "RedirectTarget"]


class InstructionParser(Transform):
    """Parses the instruction into ``K`` object-query slots.

    Reads ``"language_instruction"`` (a str per env) and writes::

        "object_queries"            str  [*B, K]   NonTensorStack, "" in unused slots
        ("evidence", "objects", "mask")  bool [*B, K]   slot holds a query

    with the queries of :func:`~talker_rl.tools.parse_instruction` (target
    first, then destination, then landmarks), truncated to ``max_objects``.
    Parsing is cached per distinct text, so running it every step costs a
    dictionary look-up (a pure function of the text: no episode state; an env
    step whose instruction equals the previous step's copies the previous
    outputs from the step's input). Row-wise on stored data. The queries are
    written at the root because torchrl 0.14.1's ParallelEnv cannot carry
    strings inside a sub-tensordict.

    Keyword Args:
        max_objects (int): the number of slots ``K``. Default 4.
        on_error (Literal["raise", "empty"]): for an empty or unparseable
            instruction: ``"raise"`` (default) the parser's ValueError,
            ``"empty"`` no queries (every slot unused, so every tool abstains).
        instruction_key (NestedKey): input. Default ``schema.INSTRUCTION_KEY``.
        queries_key (NestedKey): output strings. Default ``"object_queries"``.
        mask_key (NestedKey): output mask. Default ``schema.OBJECTS_MASK_KEY``.

    Raises:
        ValueError: for ``max_objects < 1``, an unknown ``on_error``, or (with
            ``on_error="raise"``) an empty / unparseable instruction.
        KeyError: when the instruction is missing.

    Examples:
        >>> from tensordict import TensorDict
        >>> from talker_rl.transforms import InstructionParser
        >>> td = TensorDict({})
        >>> _ = td.set_non_tensor("language_instruction", "put the white mug on the left plate")
        >>> td = InstructionParser(max_objects=3)(td)
        >>> print(td.get("object_queries").tolist(), td["evidence", "objects", "mask"].tolist())
        ['white mug', 'left plate', ''] [True, True, False]
    """

    def __init__(
        self,
        *,
        max_objects: int = 4,
        on_error: Literal["raise", "empty"] = "raise",
        instruction_key: NestedKey = schema.INSTRUCTION_KEY,
        queries_key: NestedKey = OBJECT_QUERIES_KEY,
        mask_key: NestedKey = schema.OBJECTS_MASK_KEY,
    ) -> None:
        if int(max_objects) < 1:
            raise ValueError(f"max_objects must be >= 1, got {max_objects}.")
        if on_error not in ("raise", "empty"):
            raise ValueError(f"on_error must be 'raise' or 'empty', got {on_error!r}.")
        super().__init__(in_keys=[instruction_key], out_keys=[queries_key, mask_key])
        self.max_objects = int(max_objects)
        self.on_error = on_error
        self.instruction_key = instruction_key
        self.queries_key = queries_key
        self.mask_key = mask_key

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        _set_spec(observation_spec, self.queries_key, _string_spec(observation_spec, self.max_objects))
        _set_spec(
            observation_spec,
            self.mask_key,
            _leaf_spec(observation_spec, (self.max_objects,), torch.bool),
        )
        return observation_spec

    def queries(self, text: str) -> list[str]:
        """The ``K`` query slots of one instruction (``""`` in unused slots)."""
        try:
            found = parse_instruction(text)
        except ValueError:
            if self.on_error == "raise":
                raise
            found = []
        found = found[: self.max_objects]
        return found + [""] * (self.max_objects - len(found))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        value = _require(self, next_tensordict, self.instruction_key, "instruction_key")
        batch_shape = next_tensordict.batch_size
        texts = tuple(str(text) for text in _flat_strings(value, batch_shape))
        cached = self.__dict__.get("_cache")
        if cached is None or cached[0] != (texts, tuple(batch_shape)):
            rows = [self.queries(text) for text in texts]
            mask = torch.tensor([[bool(q) for q in row] for row in rows], dtype=torch.bool)
            # the instruction rarely changes: the outputs are built once per distinct batch
            cached = (
                (texts, tuple(batch_shape)),
                _string_stack(rows, batch_shape),
                mask.reshape(*batch_shape, self.max_objects).to(next_tensordict.device),
            )
            self.__dict__["_cache"] = cached
        next_tensordict.set(self.queries_key, cached[1])
        next_tensordict.set(self.mask_key, cached[2])
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # the instruction rarely changes within an episode: then the previous step's
        # queries and mask are the answer (a pure function of the instruction)
        before, queries, mask = _get_many(tensordict, (self.instruction_key, self.queries_key, self.mask_key))
        before = _nontensor_data(before)
        now = _nontensor_data(_get(next_tensordict, self.instruction_key))
        if isinstance(before, str) and isinstance(now, str) and before == now:
            if queries is not None and isinstance(mask, torch.Tensor) and mask.shape[:-1] == next_tensordict.batch_size:
                if _same_layout(tensordict, next_tensordict):
                    return _store(next_tensordict, (self.queries_key, self.mask_key), (queries, mask))
                return _set_many(next_tensordict, ((self.queries_key, queries), (self.mask_key, mask)))
        return self._call(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)


class RedirectTarget(Transform):
    """Points the evidence tools at another object of the scene than the one the instruction names.

    A test-time counterfactual for policies that read their evidence: the
    query slot 0 (the instruction's target, written by
    :class:`InstructionParser`) becomes the name of the scene object in slot
    ``slot`` of ``"object_names"``, so the tools locate that object and the
    caption describes it as the target, while the instruction the policy reads
    is unchanged (where the other object is queried too, in a later slot, the
    two swap). A policy that acts on the caption's location then goes for
    the other object (``first_grasp_slot == slot`` in ``talker-rl eval``'s
    rows); one that ignores it does not. Put it right after the parser
    (:func:`~talker_rl.data.build_evidence` does, for ``EvidenceConfig(redirect_target=slot)``).
    Rows are independent; nothing is carried between steps. Applied twice it
    gives the same queries (on an env step the parser carries the previous
    step's queries, already redirected, when the instruction is unchanged).

    Args:
        slot (int): the object slot (``>= 1``: slot 0 is the named object itself) whose name replaces
            the target query.

    Keyword Args:
        queries_key (NestedKey): the query slots. Default ``"object_queries"``.
        names_key (NestedKey): the scene's object names, one str per slot. Default ``"object_names"``.

    Raises:
        TypeError: for a ``slot`` that is not an int.
        ValueError: for ``slot < 1``, or a row whose scene has no object in ``slot``.
        KeyError: when the queries or the object names are missing (naming the transform and the key).

    Examples:
        >>> from tensordict import NonTensorStack, TensorDict
        >>> td = TensorDict({"language_instruction": NonTensorStack("put the red cube on the white plate"),
        ...                  "object_names": NonTensorStack(["red cube", "white plate", "green cube"])},
        ...                 batch_size=[1])
        >>> RedirectTarget(2)(InstructionParser(max_objects=2)(td.clone())).get("object_queries").tolist()
        [['green cube', 'white plate']]
        >>> RedirectTarget(1)(InstructionParser(max_objects=2)(td.clone())).get("object_queries").tolist()
        [['white plate', 'red cube']]
    """

    def __init__(
        self,
        slot: int,
        *,
        queries_key: NestedKey = OBJECT_QUERIES_KEY,
        names_key: NestedKey = schema.OBJECT_NAMES_KEY,
    ) -> None:
        if isinstance(slot, bool) or not isinstance(slot, int):
            raise TypeError(f"slot must be an int (an object slot of the scene), got {type(slot).__name__} ({slot!r}).")
        if slot < 1:
            raise ValueError(
                f"slot must be >= 1 (slot 0 is the object the instruction names: redirecting to it changes nothing), "
                f"got {slot}."
            )
        super().__init__(in_keys=[queries_key, names_key], out_keys=[queries_key])
        self.slot = slot
        self.queries_key = queries_key
        self.names_key = names_key

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = next_tensordict.batch_size
        queries = _flat_strings(_require(self, next_tensordict, self.queries_key, "queries_key"), batch_shape)
        names = _flat_strings(_require(self, next_tensordict, self.names_key, "names_key"), batch_shape)
        rows = []
        for i, (row_queries, row_names) in enumerate(zip(queries, names)):
            row_names = [row_names] if isinstance(row_names, str) else list(row_names)
            if self.slot >= len(row_names) or not row_names[self.slot]:
                raise ValueError(
                    f"RedirectTarget: row {i} has no object in slot {self.slot} (its objects: {row_names}). "
                    + (f"Pass a slot in [1, {len(row_names) - 1}]." if len(row_names) > 1 else
                       "Its scene holds the named object only: there is no other object to redirect to.")
                )
            row_queries = [row_queries] if isinstance(row_queries, str) else list(row_queries)
            other = row_names[self.slot]
            if other in row_queries[1:]:  # already queried: the two swap (a name twice has no unambiguous mention)
                row_queries[row_queries.index(other, 1)] = row_queries[0]
            rows.append([other, *row_queries[1:]])
        next_tensordict.set(self.queries_key, _string_stack(rows, batch_shape))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)
