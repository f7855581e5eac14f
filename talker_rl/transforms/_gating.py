"""Keyframe gating and the shared "skip on non-keyframes, carry evidence forward" mechanism.

:class:`KeyframeGate` decides at each step whether the tools run
(``("evidence", "keyframe")``). Every tool transform derives from
:class:`_KeyframeToolTransform`: on a keyframe row it calls its backend and
remembers the result; on any other row it writes the remembered result again,
without calling the backend. Evidence therefore always describes the last
keyframe, and the amortised cost per step stays near that of the bare env.

Two modes, as for every torchrl transform:

* **env** (``reset`` / ``step`` of a :class:`~torchrl.envs.TransformedEnv`):
  the last evidence is kept inside the transform, one row per env of the batch
  (like :class:`~torchrl.envs.CatFrames`), so it works the same in a
  :class:`~torchrl.envs.SerialEnv`, a :class:`~torchrl.envs.ParallelEnv` worker
  or around a batched env, and partial resets (``"_reset"`` masks) clear only
  the rows they reset.
* **forward** (replay-buffer samples, stored trajectories, a plain call): no
  state. The last batch dim is read as time; the backend runs on the rows whose
  keyframe flag is set (all rows when the TensorDict has no keyframe key) and
  later rows of the same time series carry the last keyframe's evidence. Rows
  before the first keyframe get the empty evidence (NaN pixels, score 0).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, NonTensor, Unbounded
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.transforms._keys import STEPS_SINCE_KEYFRAME_KEY, TOOL_NAMES, TOOL_TIME_KEY

__all__ = ["KeyframeGate"]

_RESET_KEY = "_reset"

# (shape without batch dims, dtype, fill value of an empty / abstained entry)
Field = tuple[tuple[int, ...], torch.dtype, Any]


# -- helpers shared by every transform of the package ----------------------------
def _key_str(key: NestedKey) -> str:
    return repr(key if isinstance(key, str) else tuple(key))


def _require(transform: Transform, td: TensorDictBase, key: NestedKey, arg: str):
    """``td.get(key)`` or a KeyError naming the transform, the key and the argument."""
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"{type(transform).__name__}: required key {_key_str(key)} is not in the "
            f"tensordict. Wrap an env that writes it, put the transform that writes it "
            f"earlier in the pipeline, or pass {arg}=<the key your data uses>."
        )
    return value


def _set_spec(observation_spec: Composite, key: NestedKey, spec) -> None:
    """Set a (nested) spec, creating the intermediate Composites with the batch shape."""
    key = (key,) if isinstance(key, str) else tuple(key)
    node = observation_spec
    for part in key[:-1]:
        if part not in node.keys():
            node[part] = Composite(shape=observation_spec.shape, device=observation_spec.device)
        node = node[part]
    node[key[-1]] = spec


def _leaf_spec(observation_spec: Composite, shape: tuple[int, ...], dtype: torch.dtype):
    full = (*observation_spec.shape, *shape)
    device = observation_spec.device
    if dtype is torch.bool:
        return Categorical(2, shape=full, dtype=torch.bool, device=device)
    return Unbounded(shape=full, dtype=dtype, device=device)


def _string_spec(observation_spec: Composite, width: int):
    return NonTensor(
        shape=(*observation_spec.shape, width), example_data="", device=observation_spec.device
    )


def _spec_shape(transform: Transform, observation_spec: Composite, key: NestedKey, arg: str):
    """Shape (without batch dims) of an input spec, or a KeyError naming it."""
    try:
        spec = observation_spec[key]
    except KeyError:
        raise KeyError(
            f"{type(transform).__name__}: the env has no spec for the required key "
            f"{_key_str(key)}. Use an env that writes it, put the transform that writes it "
            f"earlier, or pass {arg}=<the key your env uses>."
        ) from None
    return tuple(spec.shape[len(observation_spec.shape):])


def _flat_strings(value, batch_shape: torch.Size) -> list:
    """Rows of a non-tensor entry, flattened over the batch dims (one item per row)."""
    if isinstance(value, str):
        return [value] * batch_shape.numel()
    if isinstance(value, (NonTensorData, NonTensorStack)):
        value = value.tolist()
    if len(batch_shape) == 0:
        return [value]
    rows = value
    for _ in range(len(batch_shape) - 1):
        rows = [item for sub in rows for item in sub]
    return list(rows)


def _nest(rows: list, batch_shape: torch.Size) -> list:
    """Inverse of :func:`_flat_strings`: a flat list of rows nested as ``batch_shape``."""
    if len(batch_shape) == 0:
        return rows[0]
    nested = rows
    for size in reversed(batch_shape[1:]):
        nested = [nested[i : i + size] for i in range(0, len(nested), size)]
    return nested


def _string_stack(rows: list[list[str]], batch_shape: torch.Size) -> NonTensorStack:
    return NonTensorStack.from_list(_nest(rows, batch_shape))


def _reset_rows(tensordict: TensorDictBase | None, batch_shape: torch.Size) -> torch.Tensor:
    """Flat bool ``[n]``: the rows a reset call resets (all when no ``"_reset"`` mask)."""
    n = batch_shape.numel()
    reset = None if tensordict is None else tensordict.get(_RESET_KEY, None)
    if reset is None:
        return torch.ones(n, dtype=torch.bool)
    return reset.reshape(n, -1).any(-1).cpu()


def _episode_starts(td: TensorDictBase) -> torch.Tensor:
    """Bool ``[*B]``: rows that start an episode, reading the last batch dim as time.

    A row starts an episode when it is the first of its time series or the
    previous row's ``("next", "done")`` is set.
    """
    shape = td.batch_size
    starts = torch.zeros(shape, dtype=torch.bool)
    if len(shape) == 0:
        return torch.ones((), dtype=torch.bool)
    starts[..., 0] = True
    done = td.get(("next", schema.DONE_KEY), None)
    if done is not None and shape[-1] > 1:
        done = done.reshape(*shape, -1).any(-1).cpu()
        starts[..., 1:] |= done[..., :-1]
    return starts


def _rows(td: TensorDictBase, key: NestedKey, rows: torch.Tensor) -> torch.Tensor:
    """The given flat rows of a tensor entry, ``[len(rows), *tail]``."""
    value = td.get(key)
    tail = value.shape[td.batch_dims :]
    return value.reshape(-1, *tail)[rows.to(value.device)]


def _check_image(transform: Transform, image: torch.Tensor, batch_dims: int, arg: str) -> None:
    if not isinstance(image, torch.Tensor) or image.dtype != torch.uint8:
        raise TypeError(
            f"{type(transform).__name__}: {arg} must hold a uint8 RGB image [*B, 3, H, W], "
            f"got dtype {getattr(image, 'dtype', type(image))}. Convert with "
            f"(image * 255).clamp(0, 255).to(torch.uint8) or point {arg} at the uint8 image."
        )
    tail = tuple(image.shape[batch_dims:])
    if len(tail) != 3 or tail[0] != 3:
        raise ValueError(
            f"{type(transform).__name__}: {arg} must have shape [*B, 3, H, W] (channels "
            f"first), got {tuple(image.shape)} for batch dims {batch_dims}. Permute a "
            f"[H, W, 3] image with .permute(2, 0, 1)."
        )


def _context_row(td: TensorDictBase, keys: Mapping[str, NestedKey], row: int, batch_shape) -> dict:
    """Simulator context of one flat row for oracle backends (only the keys present)."""
    context: dict[str, Any] = {}
    n = batch_shape.numel()
    for name, key in keys.items():
        if key is None:
            continue
        value = td.get(key, None)
        if value is None:
            continue
        if isinstance(value, torch.Tensor):
            array = value.reshape(n, *value.shape[len(batch_shape) :])[row].cpu().numpy()
            if name in ("depth", "segmentation") and array.ndim == 3 and array.shape[0] == 1:
                array = array[0]
            context[name] = array
        else:
            context[name] = list(_flat_strings(value, batch_shape)[row])
    return context


def _image_row(td: TensorDictBase, key: NestedKey, row: int, batch_shape) -> np.ndarray:
    image = td.get(key)
    n = batch_shape.numel()
    return image.reshape(n, *image.shape[len(batch_shape) :])[row].permute(1, 2, 0).cpu().numpy()


# -- the keyframe mechanism -------------------------------------------------------
class _KeyframeToolTransform(Transform):
    """Base of the tool transforms: runs :meth:`_compute` on keyframe rows only.

    Subclasses define:

    * ``_fields(td)`` / ``_spec_fields(observation_spec)``: tensor outputs as
      ``{key: (shape, dtype, empty_fill)}`` (shapes without batch dims);
    * ``_string_fields()``: root string outputs ``{key: width}`` (``""`` when empty);
    * ``_compute(td, rows)``: ``(tensors, strings, calls, seconds)`` for the flat
      ``rows`` (LongTensor ``[N]``): tensors ``{key: [N, *shape]}``, strings
      ``{key: list of N lists}``, calls / seconds ``[N, len(tool_slots)]`` or ``None``;
    * ``tool_slots``: the indices in :data:`TOOL_NAMES` whose calls they count.
    """

    tool_slots: tuple[int, ...] = ()

    def __init__(
        self,
        *,
        in_keys: Sequence[NestedKey],
        out_keys: Sequence[NestedKey],
        keyframe_key: NestedKey,
        tool_calls_key: NestedKey = schema.TOOL_CALLS_KEY,
        tool_time_key: NestedKey = TOOL_TIME_KEY,
    ) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))
        self.keyframe_key = keyframe_key
        self.tool_calls_key = tool_calls_key
        self.tool_time_key = tool_time_key
        self._memory: dict | None = None

    # -- subclass interface ---------------------------------------------------
    def _fields(self, td: TensorDictBase) -> dict[NestedKey, Field]:
        raise NotImplementedError

    def _spec_fields(self, observation_spec: Composite) -> dict[NestedKey, Field]:
        raise NotImplementedError

    def _string_fields(self) -> dict[NestedKey, int]:
        return {}

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        raise NotImplementedError

    # -- specs ------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, (shape, dtype, _) in self._spec_fields(observation_spec).items():
            _set_spec(observation_spec, key, _leaf_spec(observation_spec, shape, dtype))
        for key, width in self._string_fields().items():
            _set_spec(observation_spec, key, _string_spec(observation_spec, width))
        if self.tool_slots:
            num_tools = (len(TOOL_NAMES),)
            _set_spec(
                observation_spec,
                self.tool_calls_key,
                _leaf_spec(observation_spec, num_tools, torch.int64),
            )
            _set_spec(
                observation_spec,
                self.tool_time_key,
                _leaf_spec(observation_spec, num_tools, torch.float32),
            )
        return observation_spec

    # -- memory -------------------------------------------------------------------
    def _empty(self, n: int, fields: dict[NestedKey, Field]) -> dict:
        out: dict = {
            key: torch.full((n, *shape), fill, dtype=dtype) for key, (shape, dtype, fill) in fields.items()
        }
        for key, width in self._string_fields().items():
            out[key] = [[""] * width for _ in range(n)]
        if self.tool_slots:
            out[self.tool_calls_key] = torch.zeros(n, len(TOOL_NAMES), dtype=torch.int64)
            out[self.tool_time_key] = torch.zeros(n, len(TOOL_NAMES), dtype=torch.float32)
        return out

    def _keyframes(self, td: TensorDictBase, n: int) -> torch.Tensor:
        keyframe = td.get(self.keyframe_key, None)
        if keyframe is None:
            return torch.ones(n, dtype=torch.bool)
        return keyframe.reshape(n, -1).any(-1).cpu()

    def _run(self, td: TensorDictBase, rows: torch.Tensor, memory: dict) -> None:
        """Compute the given flat rows and store them into ``memory`` (counters add up)."""
        if rows.numel() == 0:
            return
        tensors, strings, calls, seconds = self._compute(td, rows)
        # copy on write: tensors already handed out to TensorDicts are never mutated
        for key, value in tensors.items():
            memory[key] = memory[key].clone()
            memory[key][rows] = value.to(memory[key].dtype).cpu()
        for key, value in strings.items():
            memory[key] = list(memory[key])
            for i, row in enumerate(rows.tolist()):
                memory[key][row] = list(value[i])
        if self.tool_slots and calls is not None:
            slots = torch.tensor(self.tool_slots)
            for key, delta in ((self.tool_calls_key, calls.to(torch.int64)), (self.tool_time_key, seconds.float())):
                memory[key] = memory[key].clone()
                memory[key][rows[:, None], slots] += delta

    def _write(self, td: TensorDictBase, memory: dict, batch_shape: torch.Size) -> TensorDictBase:
        device = td.device
        cache = self.__dict__.setdefault("_string_cache", {})
        for key, value in memory.items():
            if isinstance(value, list):
                # the stack of an unchanged list is reused (strings are never mutated)
                cached = cache.get(key)
                if cached is None or cached[0] is not value:
                    cached = cache[key] = (value, _string_stack(value, batch_shape))
                td.set(key, cached[1])
                continue
            value = value.reshape(*batch_shape, *value.shape[1:])
            if device is not None:
                value = value.to(device)
            if self.tool_slots and key in (self.tool_calls_key, self.tool_time_key):
                # one slot per tool, each owned by one transform: keep the others' slots
                current = td.get(key, None)
                if current is not None and current.shape == value.shape:
                    merged = current.clone()
                    slots = list(self.tool_slots)
                    merged[..., slots] = value[..., slots]
                    value = merged
            td.set(key, value)
        return td

    def _gated(self, td: TensorDictBase, reset: torch.Tensor | None) -> TensorDictBase:
        batch_shape = td.batch_size
        n = batch_shape.numel()
        fields = self._fields(td)
        keyframes = self._keyframes(td, n)
        memory = self._memory
        if memory is None or next(iter(memory.values())).__len__() != n:
            memory = self._memory = self._empty(n, fields)
            if reset is None:
                # stepped without a reset seen by this transform: no evidence to carry
                keyframes = torch.ones(n, dtype=torch.bool)
        if reset is not None:
            empty = self._empty(int(reset.sum()), fields)
            idx = reset.nonzero().squeeze(-1)
            for key, value in empty.items():
                if isinstance(value, list):
                    memory[key] = list(memory[key])
                    for i, row in enumerate(idx.tolist()):
                        memory[key][row] = value[i]
                else:
                    memory[key] = memory[key].clone()
                    memory[key][idx] = value
            keyframes = keyframes & reset
        self._run(td, keyframes.nonzero().squeeze(-1), memory)
        return self._write(td, memory, batch_shape)

    # -- torchrl hooks ----------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._gated(next_tensordict, reset=None)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._gated(next_tensordict, reset=None)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = _reset_rows(tensordict, tensordict_reset.batch_size)
        return self._gated(tensordict_reset, reset=reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Annotate a TensorDict without env state (replay-buffer samples, trajectories).

        The last batch dim is read as time: the backend runs on keyframe rows
        (every row when there is no keyframe key) and the following non-keyframe
        rows of the same series carry that evidence; tool counters accumulate
        along time and restart where ``("next", "done")`` ends an episode.
        """
        batch_shape = tensordict.batch_size
        n = batch_shape.numel()
        fields = self._fields(tensordict)
        keyframes = self._keyframes(tensordict, n)
        computed = self._empty(n, fields)
        self._run(tensordict, keyframes.nonzero().squeeze(-1), computed)
        if len(batch_shape) == 0:
            if not bool(keyframes[0]):
                computed = self._empty(1, fields)
            return self._write(tensordict, computed, batch_shape)
        steps = batch_shape[-1]
        series = n // steps
        t = torch.arange(steps).expand(series, steps)
        marked = torch.where(keyframes.reshape(series, steps), t, torch.full_like(t, -1))
        source_t = marked.cummax(-1).values  # last keyframe at or before t, -1 if none
        has_source = source_t >= 0
        source = (torch.arange(series)[:, None] * steps + source_t.clamp_min(0)).reshape(-1)
        empty = self._empty(n, fields)
        has_source = has_source.reshape(-1)
        carried: dict = {}
        for key, value in computed.items():
            if self.tool_slots and key in (self.tool_calls_key, self.tool_time_key):
                continue
            if isinstance(value, list):
                carried[key] = [
                    value[s] if ok else empty[key][i]
                    for i, (s, ok) in enumerate(zip(source.tolist(), has_source.tolist()))
                ]
            else:
                mask = has_source.reshape(-1, *([1] * (value.ndim - 1)))
                carried[key] = torch.where(mask, value[source], empty[key])
        if self.tool_slots:
            starts = _episode_starts(tensordict).reshape(series, steps)
            for key in (self.tool_calls_key, self.tool_time_key):
                delta = computed[key].reshape(series, steps, -1)
                total = torch.zeros_like(delta)
                running = torch.zeros_like(delta[:, 0])
                for step in range(steps):
                    running = torch.where(starts[:, step, None], torch.zeros_like(running), running)
                    running = running + delta[:, step]
                    total[:, step] = running
                carried[key] = total.reshape(n, -1)
        return self._write(tensordict, carried, batch_shape)


class _DerivedEvidenceTransform(Transform):
    """Base of the transforms computed from evidence only (depth samples, relations).

    Their inputs are carried forward by the tool transforms, so on an env step
    where no row is a keyframe their outputs cannot change: the last outputs
    are written again instead of being recomputed (``skip_non_keyframes``).
    Resets and ``forward`` always compute.
    """

    def __init__(self, *, in_keys, out_keys, keyframe_key: NestedKey, skip_non_keyframes: bool) -> None:
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.keyframe_key = keyframe_key
        self.skip_non_keyframes = bool(skip_non_keyframes)

    def _compute_all(self, td: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def _remember(self, td: TensorDictBase) -> TensorDictBase:
        self.__dict__["_last"] = (td.batch_size, {key: td.get(key) for key in self.out_keys})
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._compute_all(next_tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        last = self.__dict__.get("_last")
        keyframe = next_tensordict.get(self.keyframe_key, None)
        if (
            self.skip_non_keyframes
            and last is not None
            and keyframe is not None
            and last[0] == next_tensordict.batch_size
            and not bool(keyframe.any())
        ):
            for key, value in last[1].items():
                next_tensordict.set(key, value)
            return next_tensordict
        return self._remember(self._compute_all(next_tensordict))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._remember(self._compute_all(tensordict_reset))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._compute_all(tensordict)


# -- the gate ----------------------------------------------------------------------
class KeyframeGate(Transform):
    """Marks the steps at which the evidence tools run.

    A step is a keyframe when it is the first of an episode (``initial``), when
    any arm's gripper opens or closes (``on_gripper_change``), when ``period``
    steps have passed since the last keyframe, or when the policy asked for
    fresh evidence (``request_key`` set in the step's input). Writes::

        ("evidence", "keyframe")              bool  [*B, 1]
        ("evidence", "steps_since_keyframe")  int64 [*B, 1]   0 on a keyframe

    Every tool transform placed after the gate reads the keyframe flag, calls
    its backend only on keyframe rows and carries the last evidence forward on
    the others.

    In an env the gate keeps, per env of the batch, the gripper state of the
    last step and the steps since the last keyframe (partial resets clear the
    reset rows only). Called on a TensorDict (``forward``: replay-buffer
    samples, stored trajectories), it reads the last batch dim as time and
    episodes as ending where ``("next", "done")`` is set.

    Keyword Args:
        period (int | None): a keyframe at the latest every ``period`` steps
            (counted from the last keyframe); ``None`` disables the periodic
            trigger. Default 10.
        on_gripper_change (bool): a keyframe when any gripper's open state
            changes. Default True.
        initial (bool): the first step of each episode (the reset) is a
            keyframe. Default True.
        request_key (NestedKey | None): an optional bool ``[*B, 1]`` entry of
            the step's input (e.g. written by a policy that learnt when to call
            the tools); a keyframe wherever it is set. Default None.
        keyframe_key (NestedKey): output flag. Default ``schema.KEYFRAME_KEY``.
        steps_key (NestedKey): output counter. Default
            ``("evidence", "steps_since_keyframe")``.
        gripper_open_key (NestedKey): the env's gripper state ``[*B, A]``.
            Default ``schema.GRIPPER_OPEN_KEY``.

    Raises:
        ValueError: when ``period`` is not ``None`` and below 1.
        KeyError: when ``on_gripper_change`` is set and the gripper state is
            missing.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import KeyframeGate
        >>> env = TransformedEnv(PointTabletopEnv(image_size=32), KeyframeGate(period=3))
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(7, lambda td: td.set("action", torch.tensor([0.0, 0.0, 0.0, -1.0])))
        >>> print(rollout["evidence", "keyframe"].squeeze(-1).tolist())
        [True, False, False, True, False, False, True]
    """

    def __init__(
        self,
        *,
        period: int | None = 10,
        on_gripper_change: bool = True,
        initial: bool = True,
        request_key: NestedKey | None = None,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        steps_key: NestedKey = STEPS_SINCE_KEYFRAME_KEY,
        gripper_open_key: NestedKey = schema.GRIPPER_OPEN_KEY,
    ) -> None:
        if period is not None and int(period) < 1:
            raise ValueError(f"period must be >= 1 or None, got {period}.")
        in_keys = [gripper_open_key] if on_gripper_change else []
        super().__init__(in_keys=in_keys, out_keys=[keyframe_key, steps_key])
        self.period = None if period is None else int(period)
        self.on_gripper_change = bool(on_gripper_change)
        self.initial = bool(initial)
        self.request_key = request_key
        self.keyframe_key = keyframe_key
        self.steps_key = steps_key
        self.gripper_open_key = gripper_open_key
        self._steps: torch.Tensor | None = None
        self._gripper: torch.Tensor | None = None

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.on_gripper_change:
            _spec_shape(self, observation_spec, self.gripper_open_key, "gripper_open_key")
        _set_spec(observation_spec, self.keyframe_key, _leaf_spec(observation_spec, (1,), torch.bool))
        _set_spec(observation_spec, self.steps_key, _leaf_spec(observation_spec, (1,), torch.int64))
        return observation_spec

    def _gripper_state(self, td: TensorDictBase) -> torch.Tensor | None:
        if not self.on_gripper_change:
            return None
        value = _require(self, td, self.gripper_open_key, "gripper_open_key")
        return value.reshape(td.batch_size.numel(), -1).cpu().bool()

    def _write(self, td: TensorDictBase, keyframes: torch.Tensor, steps: torch.Tensor):
        shape = (*td.batch_size, 1)
        td.set(self.keyframe_key, keyframes.reshape(shape).to(td.device))
        td.set(self.steps_key, steps.reshape(shape).to(td.device))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict_reset.batch_size
        n = batch_shape.numel()
        reset = _reset_rows(tensordict, batch_shape)
        gripper = self._gripper_state(tensordict_reset)
        if self._steps is None or self._steps.numel() != n:
            self._steps = torch.zeros(n, dtype=torch.int64)
            self._gripper = gripper
        self._steps[reset] = 0
        if gripper is not None:
            self._gripper[reset] = gripper[reset]
        keyframes = torch.full((n,), self.initial, dtype=torch.bool) & reset
        return self._write(tensordict_reset, keyframes, self._steps.clone())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = next_tensordict.batch_size
        n = batch_shape.numel()
        gripper = self._gripper_state(next_tensordict)
        if self._steps is None or self._steps.numel() != n:
            # stepped without a reset seen by this transform: start here
            self._steps = torch.zeros(n, dtype=torch.int64)
            self._gripper = gripper
            keyframes = torch.full((n,), self.initial, dtype=torch.bool)
        else:
            keyframes = torch.zeros(n, dtype=torch.bool)
        steps = self._steps + 1
        if self.period is not None:
            keyframes |= steps >= self.period
        if gripper is not None:
            keyframes |= (gripper != self._gripper).any(-1)
            self._gripper = gripper
        if self.request_key is not None:
            request = tensordict.get(self.request_key, None)
            if request is not None:
                keyframes |= request.reshape(n, -1).any(-1).cpu().bool()
        self._steps = torch.where(keyframes, torch.zeros_like(steps), steps)
        return self._write(next_tensordict, keyframes, self._steps.clone())

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._step(next_tensordict.empty(), next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Keyframes of a stored trajectory (last batch dim = time)."""
        batch_shape = tensordict.batch_size
        n = batch_shape.numel()
        gripper = self._gripper_state(tensordict)
        request = None
        if self.request_key is not None and tensordict.get(self.request_key, None) is not None:
            request = tensordict.get(self.request_key).reshape(n, -1).any(-1).cpu().bool()
        steps_total = batch_shape[-1] if len(batch_shape) else 1
        series = n // steps_total
        starts = _episode_starts(tensordict).reshape(series, steps_total)
        keyframes = torch.zeros(series, steps_total, dtype=torch.bool)
        since = torch.zeros(series, steps_total, dtype=torch.int64)
        if gripper is not None:
            gripper = gripper.reshape(series, steps_total, -1)
        if request is not None:
            request = request.reshape(series, steps_total)
        running = torch.zeros(series, dtype=torch.int64)
        for t in range(steps_total):
            start = starts[:, t]
            steps = running + 1
            kf = torch.zeros(series, dtype=torch.bool)
            if self.period is not None:
                kf |= steps >= self.period
            if gripper is not None and t > 0:
                kf |= (gripper[:, t] != gripper[:, t - 1]).any(-1)
            if request is not None:
                kf |= request[:, t]
            kf = torch.where(start, torch.full_like(kf, self.initial), kf)
            running = torch.where(start | kf, torch.zeros_like(steps), steps)
            keyframes[:, t] = kf
            since[:, t] = running
        return self._write(tensordict, keyframes, since)
