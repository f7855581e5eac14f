"""The shared base of the evidence transforms: state in the TensorDict, forward modes, seeds.

Every transform of the package follows the three rules of torchrl's
:class:`~torchrl.envs.StepCounter`, :class:`~torchrl.envs.RewardSum` and
:class:`~torchrl.envs.InitTracker`:

* **State lives in the TensorDict.** What a transform needs from the previous
  step (the last evidence, the tool counters, the gate's counters) is read
  from the step's input TensorDict and written into the next one, and it is
  declared in the observation spec so that ``step_mdp`` carries it. The
  instance holds configuration and backends only: stepping the same
  TensorDict twice gives the same output, a rollout can branch from any saved
  TensorDict, and ``"_reset"`` masks reset exactly the rows they mark.
* **Rows are independent unless time is declared** (``forward``: replay-buffer
  samples, stored data). By default every row is annotated from its own
  content alone. With ``time_dim`` (a batch dim read as time) or ``traj_key``
  (a trajectory id per row, e.g. ``("collector", "traj_ids")`` or a
  ``SliceSampler``'s ``traj_key``) evidence is carried along time, restarting
  at the first row of each series, after a ``("next", "done")`` row and where
  the trajectory id changes; never across trajectories.
* **Seeds flow from the data.** Random draws are functions of the episode
  seed and step written by :class:`~talker_rl.transforms.EpisodeSeed` (or,
  without them, of the row's own content) and of the transform's ``seed``, so
  ``env.set_seed`` determines them, replays reproduce them and rows of a
  replay-buffer sample draw what they drew online.

:class:`_KeyframeToolTransform` is the base of the tool transforms (they call
their backend on keyframe rows only and carry the last evidence forward
otherwise); :class:`_DerivedEvidenceTransform` of the pure functions of the
evidence (depth samples, relations).
"""
from __future__ import annotations

import functools
import hashlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, NonTensor, Unbounded
from torchrl.envs.transforms import Transform

from talker_rl import schema

_RESET_KEY = "_reset"

# (shape without batch dims, dtype, fill value of an empty / abstained entry)
Field = tuple[tuple[int, ...], torch.dtype, Any]

# batches up to this many rows take the Python-number fast paths (one env, a few envs)
_FEW_ROWS = 8
_COUNTER_DTYPES = (torch.int64, torch.float32)  # tool_calls, tool_time


# -- helpers shared by every transform of the package ----------------------------
def _numpy(tensor: torch.Tensor) -> np.ndarray:
    """``tensor.detach().cpu().numpy()``: a view for a plain CPU tensor (a copy otherwise)."""
    if tensor.is_cpu and not tensor.requires_grad:
        try:
            return tensor.numpy()
        except (RuntimeError, TypeError):  # conjugate / negative bit views, bfloat16
            pass
    tensor = tensor.detach().cpu().resolve_conj().resolve_neg()
    return (tensor.float() if tensor.dtype is torch.bfloat16 else tensor).numpy()  # numpy has no bfloat16


def _any(value) -> bool:
    """``bool(value.any())``, at a Python call's cost for a plain CPU tensor (a keyframe flag
    ``[*B, 1]`` is read several times per env step: torch's and numpy's ``any`` cost more)."""
    if type(value) is torch.Tensor and value.is_cpu:
        if value.numel() == 1:
            return bool(value.item())
        return bool(np.count_nonzero(_numpy(value)))  # nonzero: what any tests
    return bool(value.any())


def _key_str(key: NestedKey) -> str:
    return repr(key if isinstance(key, str) else tuple(key))


def _require(transform: Transform, td: TensorDictBase, key: NestedKey, arg: str):
    """``td.get(key)`` or a KeyError naming the transform, the key and the argument."""
    value = _get(td, key)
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


def _string_spec(observation_spec: Composite, width: int | None):
    shape = tuple(observation_spec.shape) + (() if width is None else (width,))
    return NonTensor(shape=shape, example_data="", device=observation_spec.device)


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
        fast = _str_tolist(value)
        value = value.tolist() if fast is None else fast
    if len(batch_shape) == 0:
        return [value]
    rows = value
    for _ in range(len(batch_shape) - 1):
        rows = [item for sub in rows for item in sub]
    return list(rows)


def _str_tolist(value):
    """``value.tolist()`` for the string entries this package writes (stacks of str
    ``NonTensorData`` along dim 0), read from the entries' own dicts (``tolist`` walks
    tensorclass accessors: it cost more than a detector call); None for anything else."""
    if type(value) is NonTensorData:
        if value._tensordict.batch_size:
            return None
        data = value._non_tensordict.get("data")
        return data if isinstance(data, str) else None
    if type(value) is not NonTensorStack or value.stack_dim != 0:
        return None
    out = []
    for item in value.tensordicts:
        row = _str_tolist(item)
        if row is None:
            return None
        out.append(row)
    return out


def _nontensor_data(value):
    """``value.data`` for a ``NonTensorData`` (read from its own dict), else ``value``."""
    if type(value) is NonTensorData:
        data = value._non_tensordict.get("data", _RESET_KEY)  # _RESET_KEY: a sentinel here
        if data is not _RESET_KEY:
            return data
    return value.data if isinstance(value, NonTensorData) else value


def _flat_list(nested: list, dims: int) -> list:
    """The leaves of a ``tolist()`` of a ``[*B, X]`` tensor (``dims`` batch dims), in row order."""
    for _ in range(dims):
        nested = [x for row in nested for x in row]
    return nested


def _nest(rows: list, batch_shape: torch.Size) -> list:
    """Inverse of :func:`_flat_strings`: a flat list of rows nested as ``batch_shape``."""
    if len(batch_shape) == 0:
        return rows[0]
    nested = rows
    for size in reversed(batch_shape[1:]):
        nested = [nested[i : i + size] for i in range(0, len(nested), size)]
    return nested


_EMPTY_STACKS: dict = {}


def _string_stack(rows: list, batch_shape: torch.Size):
    """The non-tensor entry of flat ``rows`` (a str or a list of str per row)."""
    if all(not any(row) if isinstance(row, list) else not row for row in rows):
        # all empty (a VLM not asked, a caption not injected): one shared, never-mutated entry
        key = (tuple(batch_shape), len(rows[0]) if rows and isinstance(rows[0], list) else None)
        cached = _EMPTY_STACKS.get(key)
        if cached is None:
            cached = _EMPTY_STACKS[key] = _string_stack_uncached(rows, batch_shape)
        return cached
    return _string_stack_uncached(rows, batch_shape)


def _string_stack_uncached(rows: list, batch_shape: torch.Size):
    nested = _nest(rows, batch_shape)
    if isinstance(nested, str):
        return NonTensorData(nested)
    return NonTensorStack.from_list(nested)


def _reset_rows(tensordict: TensorDictBase | None, batch_shape: torch.Size) -> torch.Tensor:
    """Flat bool ``[n]``: the rows a reset call resets (all when no ``"_reset"`` mask)."""
    n = batch_shape.numel()
    reset = None if tensordict is None else tensordict.get(_RESET_KEY, None)
    if reset is None:
        return torch.ones(n, dtype=torch.bool)
    if reset.numel() % max(n, 1) or reset.shape[: len(batch_shape)] != batch_shape:
        raise ValueError(
            f"the '_reset' mask has shape {tuple(reset.shape)}, which does not start with the "
            f"batch shape {tuple(batch_shape)} of the reset data. Pass a mask of shape "
            f"[*batch, 1] (True where an env resets)."
        )
    return reset.reshape(n, -1).any(-1).cpu()


def _check_batch(transform: Transform, tensordict: TensorDictBase | None, other: TensorDictBase) -> None:
    """A ValueError when the step's input and output TensorDicts disagree on the batch."""
    # batch sizes first: is_empty walks the keys, and this runs in every transform of every step
    if tensordict is not None and tensordict.batch_size != other.batch_size and not tensordict.is_empty():
        raise ValueError(
            f"{type(transform).__name__}: the input tensordict has batch size "
            f"{tuple(tensordict.batch_size)} but the step's output has "
            f"{tuple(other.batch_size)}. Step the env with a tensordict of the env's batch "
            f"size (env.batch_size), e.g. the output of env.reset()."
        )


@functools.lru_cache(maxsize=1024)
def _split_key(key: NestedKey) -> tuple[tuple, str]:
    key = (key,) if isinstance(key, str) else tuple(key)
    return key[:-1], key[-1]


def _node(td: TensorDictBase, parent: tuple):
    """The plain sub-TensorDict at ``parent`` (``td`` for the root), or None."""
    if not parent:
        return td
    if type(td) is TensorDict:  # walk the plain entry dicts (what TensorDict.get does)
        node = td
        for part in parent:
            node = node._tensordict.get(part, None)
            if type(node) is not TensorDict:
                return None
        return node
    node = td.get(parent, None)
    return node if type(node) is TensorDict else None


def _create_node(td: TensorDictBase, parent: tuple):
    """``_node(td, parent)``, creating the missing sub-TensorDicts as a nested-key
    ``TensorDict.set`` does (``empty()`` of the parent: its batch size, device and
    names); None where that is not a plain, unlocked TensorDict path."""
    node = td
    for part in parent:
        if type(node) is not TensorDict or node._is_locked:
            return None
        child = node._tensordict.get(part, None)
        if child is None:
            child = node._create_nested_str(part)
        node = child
    return node if type(node) is TensorDict else None


def _get_many(td: TensorDictBase | None, keys) -> list:
    """``[td.get(key, None) for key in keys]``, looking each parent up once.

    On a plain ``TensorDict`` node a leaf is read from its entry dict, which is
    what ``TensorDict.get`` returns for a str key (without its key parsing: this
    runs several times on every env step)."""
    if td is None:
        return [None] * len(keys)
    nodes: dict = {}
    out = []
    for key in keys:
        parent, leaf = _split_key(tuple(key) if type(key) is list else key)
        if parent in nodes:
            node = nodes[parent]
        else:
            node = nodes[parent] = _node(td, parent)
        if node is None:
            out.append(td.get(key, None))
        elif type(node) is TensorDict:
            out.append(node._tensordict.get(leaf, None))
        else:
            out.append(node.get(leaf, None))
    return out


def _get(td: TensorDictBase | None, key: NestedKey):
    """``_get_many(td, (key,))[0]``: one key (most reads of a step are of one key)."""
    if td is None:
        return None
    parent, leaf = _split_key(tuple(key) if type(key) is list else key)
    node = _node(td, parent)
    if node is None:
        return td.get(key, None)
    if type(node) is TensorDict:
        return node._tensordict.get(leaf, None)
    return node.get(leaf, None)


def _set_many(td: TensorDictBase, items, *, validated: bool = False) -> TensorDictBase:
    """``td.set(key, value)`` for each item, setting leaves on their parent node
    (a nested-key set costs about twice as much; this runs on every env step).

    ``validated=True`` is for values that already satisfy ``td``'s batch size and
    device (entries read from a TensorDict of the same batch size and device, or
    tensors built as ``[*td.batch_size, ...]`` on ``td.device``): on an unlocked
    plain ``TensorDict`` node they are stored as ``TensorDict.set`` would store them,
    without its per-value validation, which on a fast env costs more than the rest
    of a step without keyframe."""
    nodes: dict = {}
    for key, value in items:
        parent, leaf = _split_key(tuple(key) if type(key) is list else key)
        node = nodes.get(parent)
        if node is None:
            node = nodes[parent] = _node(td, parent)
        if node is None and validated:
            node = nodes[parent] = _create_node(td, parent)
        if node is None:
            td.set(key, value)
            nodes[parent] = _node(td, parent)
        elif validated and type(node) is TensorDict and not node._is_locked:
            node._tensordict[leaf] = value
        else:
            node.set(leaf, value)
    return td


def _store(td: TensorDictBase, keys: tuple, values) -> TensorDictBase:
    """``_set_many(td, zip(keys, values), validated=True)`` with the leaves of each parent
    node stored in one pass (keys grouped once per key tuple: on every env step, the
    per-key work of a set dominated steps without keyframe). For values that satisfy
    ``td``'s batch size and device, as ``validated=True`` requires."""
    try:
        groups = _group_indices(keys)
    except TypeError:  # a list key (unhashable)
        return _set_many(td, zip(keys, values), validated=True)
    values = values if type(values) in (list, tuple) else list(values)
    for parent, leaves, indices in groups:
        node = _node(td, parent) if parent else td
        if node is None:
            node = _create_node(td, parent)
        if type(node) is TensorDict and not node._is_locked:
            entries = node._tensordict
            for leaf, i in zip(leaves, indices):
                entries[leaf] = values[i]
        else:  # a locked or non-plain node: the general path
            _set_many(td, [(keys[i], values[i]) for i in indices], validated=True)
    return td


@functools.lru_cache(maxsize=256)
def _group_indices(keys: tuple) -> tuple:
    """``keys`` grouped by parent node, in first-seen order, with their positions:
    ``((parent, (leaf, ...), (index, ...)), ...)``."""
    groups: dict = {}
    for i, key in enumerate(keys):
        parent, leaf = _split_key(key)
        leaves, indices = groups.setdefault(parent, ([], []))
        leaves.append(leaf)
        indices.append(i)
    return tuple((parent, tuple(leaves), tuple(indices)) for parent, (leaves, indices) in groups.items())


@functools.lru_cache(maxsize=256)
def _group_keys(keys: tuple) -> tuple:
    """``keys`` grouped by parent node, in first-seen order: ``((parent, (leaf, ...)), ...)``."""
    groups: dict = {}
    for key in keys:
        parent, leaf = _split_key(key)
        groups.setdefault(parent, []).append(leaf)
    return tuple((parent, tuple(leaves)) for parent, leaves in groups.items())


def _copy_many(
    source: TensorDictBase, target: TensorDictBase, keys: tuple, groups: tuple | None = None
) -> TensorDictBase | None:
    """``_set_many(target, zip(keys, _get_many(source, keys)), validated=_same_layout(...))``
    with one dict update per parent node: the same objects, stored as that would store
    them. None, with nothing written, when ``source`` lacks one of the keys. ``groups``:
    ``_group_keys(keys)``, when the caller holds it."""
    if groups is None:
        groups = _group_keys(keys)
    found = []
    for parent, leaves in groups:
        node = _node(source, parent)
        if type(node) is TensorDict:
            entries = node._tensordict
            values = [entries.get(leaf, None) for leaf in leaves]
        else:
            values = [source.get((*parent, leaf) if parent else leaf, None) for leaf in leaves]
        if any(value is None for value in values):
            return None
        found.append(values)
    validated = _same_layout(source, target)
    for (parent, leaves), values in zip(groups, found):
        node = _node(target, parent) if validated else None
        if node is None and validated:
            node = _create_node(target, parent)
        if validated and type(node) is TensorDict and not node._is_locked:
            node._tensordict.update(zip(leaves, values))
        else:
            full = [(*parent, leaf) if parent else leaf for leaf in leaves]
            _set_many(target, zip(full, values), validated=validated)
    return target


def _same_layout(td: TensorDictBase | None, other: TensorDictBase) -> bool:
    """Entries of ``td`` can be stored in ``other`` without validation (same batch, device)."""
    return td is not None and td.batch_size == other.batch_size and td.device == other.device


def _rows(td: TensorDictBase, key: NestedKey, rows: torch.Tensor) -> torch.Tensor:
    """The given flat rows (distinct, sorted) of a tensor entry, ``[len(rows), *tail]``; a
    view of the entry when they are all its rows: do not write into it."""
    value = _get(td, key)
    if value is None:
        value = td.get(key)  # TensorDict's own error for a missing key
    dims = td.batch_dims
    # one batch dim: the entry is [n, *tail] already (no reshape, which costs a torch call)
    flat = value if dims == 1 and value.dim() > 0 else value.reshape(-1, *value.shape[dims:])
    if rows.numel() == flat.shape[0]:
        # rows are distinct and sorted (keyframe rows): all of them is the entry itself, a view
        # (the callers copy before writing), without an index copy
        return flat
    return flat[rows.to(value.device)]


def _flat_tensor(td: TensorDictBase | None, key: NestedKey, shape: tuple[int, ...]):
    """``td[key]`` as ``[n, *shape]`` (CPU), or None when absent or of another shape."""
    if td is None:
        return None
    value = td.get(key, None)
    if not isinstance(value, torch.Tensor) or tuple(value.shape[td.batch_dims :]) != tuple(shape):
        return None
    return value.reshape(-1, *shape).cpu()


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
    dims = len(batch_shape)
    names = [name for name, key in keys.items() if key is not None]
    values = _get_many(td, [keys[name] for name in names])  # each parent looked up once
    for name, value in zip(names, values):
        if value is None:
            continue
        if isinstance(value, torch.Tensor):
            if value.is_cpu and not value.requires_grad and value.dtype is not torch.bfloat16:
                # the same view as reshape / index / .numpy() in torch, at numpy's cost (no
                # batch dim: the entry itself; one: its row)
                array = value.numpy()
                if dims == 1 and array.ndim:
                    array = array[row]
                elif dims or not array.ndim:
                    array = array.reshape(n, *array.shape[dims:])[row]
            else:
                array = value.reshape(n, *value.shape[dims:])[row].cpu().numpy()
            if name in ("depth", "segmentation") and array.ndim == 3 and array.shape[0] == 1:
                array = array[0]
            context[name] = array
        else:
            context[name] = list(_flat_strings(value, batch_shape)[row])
    return context


def _image_row(td: TensorDictBase, key: NestedKey, row: int, batch_shape) -> np.ndarray:
    image = _get(td, key)
    if image is None:
        image = td.get(key)  # TensorDict's own error for a missing key
    n = batch_shape.numel()
    if image.is_cpu and not image.requires_grad:
        # numpy's reshape / index / transpose: the same strided view, at numpy's cost
        array = image.numpy()
        if len(batch_shape) == 0:
            return array.transpose(1, 2, 0)
        return array.reshape(n, *array.shape[len(batch_shape) :])[row].transpose(1, 2, 0)
    return image.reshape(n, *image.shape[len(batch_shape) :])[row].permute(1, 2, 0).cpu().numpy()


# -- seeds ------------------------------------------------------------------------
_SEED_MASK = (1 << 63) - 1


def mix_seed(*parts) -> int:
    """A 63-bit seed that is a fixed function of integers, strings and arrays (blake2b).

    Used to derive every random draw of the package from (seed, step, row,
    salt): reproducible across processes and platforms, unlike ``hash``.

    Examples:
        >>> mix_seed(0, 1) == mix_seed(0, 1), mix_seed(0, 1) == mix_seed(1, 0)
        (True, False)
    """
    digest = hashlib.blake2b(digest_size=8)
    for part in parts:
        if isinstance(part, str):
            digest.update(b"s" + part.encode())
        elif isinstance(part, (np.ndarray, torch.Tensor)):
            array = part.detach().cpu().numpy() if isinstance(part, torch.Tensor) else part
            digest.update(b"a" + np.ascontiguousarray(array).tobytes())
        else:
            digest.update(b"i" + int(part).to_bytes(16, "little", signed=True))
    return int.from_bytes(digest.digest(), "little") & _SEED_MASK


def _row_seeds(
    td: TensorDictBase,
    rows: torch.Tensor,
    *,
    salt: Sequence,
    seed_key: NestedKey | None,
    step_key: NestedKey | None,
    content_keys: Sequence[NestedKey],
) -> list[int]:
    """One seed per flat row: from (episode seed, episode step) when the data has
    them, else from the row's own content (``content_keys`` and the robot's
    state, those present): identical rows then draw identically, so put
    :class:`~talker_rl.transforms.EpisodeSeed` in front for independent draws."""
    n = td.batch_size.numel()
    content_keys = (*content_keys, schema.STATE_KEY, schema.EEF_POS_KEY)
    seed = _flat_tensor(td, seed_key, (1,)) if seed_key is not None else None
    step = _flat_tensor(td, step_key, (1,)) if step_key is not None else None
    out = []
    if seed is not None and step is not None:
        for row in rows.tolist():
            out.append(mix_seed(*salt, int(seed[row, 0]), int(step[row, 0])))
        return out
    values = []
    for key in content_keys:
        value = td.get(key, None)
        if isinstance(value, torch.Tensor):
            values.append(value.reshape(n, -1).cpu())
    for row in rows.tolist():
        out.append(mix_seed(*salt, -1, *(v[row] for v in values)))
    return out


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


# -- forward modes --------------------------------------------------------------
def _check_time_options(time_dim, traj_key) -> int | None:
    if time_dim is not None and not isinstance(time_dim, int):
        raise TypeError(f"time_dim must be an int (a batch dim) or None, got {time_dim!r}.")
    return time_dim


class _Timeline:
    """The time structure ``forward`` reads in time mode.

    ``order``: LongTensor ``[S, T]`` of flat row indices (``S`` series of ``T``
    steps); ``starts``: bool ``[S, T]``, a row starts an episode (first of its
    series, after a done row, or where the trajectory id changes).
    """

    def __init__(self, order: torch.Tensor, starts: torch.Tensor) -> None:
        self.order = order
        self.starts = starts

    def episode_start_index(self) -> torch.Tensor:
        """``[S, T]``: the time index of the episode start of each position."""
        steps = self.order.shape[1]
        t = torch.arange(steps).expand_as(self.order)
        return torch.where(self.starts, t, torch.zeros_like(t)).cummax(-1).values


def _timeline(
    transform: Transform,
    td: TensorDictBase,
    *,
    time_dim: int | None,
    traj_key: NestedKey | None,
    done_key: NestedKey = ("next", schema.DONE_KEY),
) -> _Timeline | None:
    """The timeline of ``td`` in time mode, or None in row mode (no time declared)."""
    if time_dim is None and traj_key is None:
        return None
    shape = td.batch_size
    if len(shape) == 0:
        raise ValueError(
            f"{type(transform).__name__}: time_dim={time_dim!r} / traj_key={traj_key!r} "
            f"declare a time dim, but the tensordict has no batch dims. Annotate a "
            f"trajectory [T] or [*B, T], or leave time_dim and traj_key as None."
        )
    dim = -1 if time_dim is None else time_dim
    if not -len(shape) <= dim < len(shape):
        raise ValueError(
            f"{type(transform).__name__}: time_dim={time_dim} is not a batch dim of a "
            f"tensordict with batch size {tuple(shape)}. Pass a dim in "
            f"[{-len(shape)}, {len(shape) - 1}]."
        )
    dim = dim % len(shape)
    n = shape.numel()
    index = torch.arange(n).reshape(shape).movedim(dim, -1)
    steps = shape[dim]
    order = index.reshape(-1, steps)
    starts = torch.zeros(order.shape, dtype=torch.bool)
    starts[:, 0] = True
    done = td.get(done_key, None)
    if isinstance(done, torch.Tensor) and steps > 1:
        done = done.reshape(n, -1).any(-1).cpu()[order]
        starts[:, 1:] |= done[:, :-1]
    if traj_key is not None:
        ids = td.get(traj_key, None)
        if ids is None:
            raise KeyError(
                f"{type(transform).__name__}: traj_key {_key_str(traj_key)} is not in the "
                f"tensordict. Sample with a sampler that writes trajectory ids (e.g. "
                f"SliceSampler(traj_key=...)) or pass traj_key=None."
            )
        if tuple(ids.shape[: len(shape)]) != tuple(shape) or ids[(0,) * len(shape)].numel() != 1:
            raise ValueError(
                f"{type(transform).__name__}: the trajectory ids at {_key_str(traj_key)} have "
                f"shape {tuple(ids.shape)}; they must hold one id per row of the batch "
                f"{tuple(shape)} (shape [*B] or [*B, 1])."
            )
        ids = ids.reshape(n).cpu()[order]
        if steps > 1:
            starts[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    return _Timeline(order, starts)


class _EvidenceTransform(Transform):
    """Shared forward-mode options (``time_dim``, ``traj_key``) and episode seed keys."""

    def __init__(
        self,
        *,
        in_keys,
        out_keys,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))
        self.time_dim = _check_time_options(time_dim, traj_key)
        self.traj_key = traj_key

    def _timeline(self, td: TensorDictBase) -> _Timeline | None:
        return _timeline(self, td, time_dim=self.time_dim, traj_key=self.traj_key)


# -- the keyframe mechanism -------------------------------------------------------
def _keyframe_rows(keyframe, n: int) -> torch.Tensor:
    """Flat bool ``[n]``: the rows whose keyframe flag is set (all rows without a flag)."""
    if keyframe is None:
        return torch.ones(n, dtype=torch.bool)
    if type(keyframe) is torch.Tensor and keyframe.is_cpu and keyframe.dtype is torch.bool and keyframe.numel() == n:
        # one flag per row: its any is the flag itself (copied: the entry is not aliased)
        return torch.from_numpy(keyframe.numpy().reshape(n).copy())
    if keyframe.is_cpu and not keyframe.requires_grad:
        return torch.from_numpy(keyframe.numpy().reshape(n, -1).any(-1))  # numpy: cheaper on [n, 1]
    return keyframe.reshape(n, -1).any(-1).cpu()


class _KeyframeToolTransform(_EvidenceTransform):
    """Base of the tool transforms: runs :meth:`_compute` on keyframe rows only.

    Subclasses define:

    * ``_fields(td)`` / ``_spec_fields(observation_spec)``: tensor outputs as
      ``{key: (shape, dtype, empty_fill)}`` (shapes without batch dims);
    * ``_string_fields()``: root string outputs ``{key: width}`` (``""`` when
      empty; width None for one str per row);
    * ``_compute(td, rows)``: ``(tensors, strings, calls, seconds)`` for the flat
      ``rows`` (LongTensor ``[N]``): tensors ``{key: [N, *shape]}``, strings
      ``{key: list of N rows}``, calls / seconds ``[N, len(tool_slots)]`` or ``None``;
    * ``tool_slots``: the indices in :data:`~talker_rl.schema.TOOL_NAMES` whose
      calls they count.

    State: the outputs themselves (and the tool counters). On an env step, a
    keyframe row is computed and every other row copies the previous step's
    outputs from the step's input TensorDict (``carry``; with ``carry=False``
    it gets the empty evidence). A reset row starts empty with zero counters.
    A non-keyframe row whose input lacks the outputs (a TensorDict that did not
    come from this pipeline, the first step of stored data) gets the empty
    evidence: NaN pixels, score 0, ``""``.

    ``forward`` (no env): in row mode every keyframe row (every row when the
    data has no keyframe flag) is computed from its own content with counters
    counting its own calls, and every other row keeps the outputs it already
    holds (or the empty evidence). In time mode (``time_dim`` / ``traj_key``)
    non-keyframe rows carry the last keyframe of their episode and counters
    accumulate along the episode.
    """

    tool_slots: tuple[int, ...] = ()
    carry: bool = True

    def __init__(
        self,
        *,
        in_keys: Sequence[NestedKey],
        out_keys: Sequence[NestedKey],
        keyframe_key: NestedKey,
        tool_calls_key: NestedKey = schema.TOOL_CALLS_KEY,
        tool_time_key: NestedKey = schema.TOOL_TIME_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        super().__init__(in_keys=in_keys, out_keys=out_keys, time_dim=time_dim, traj_key=traj_key)
        self.keyframe_key = keyframe_key
        self.tool_calls_key = tool_calls_key
        self.tool_time_key = tool_time_key

    # -- subclass interface ---------------------------------------------------
    def _fields(self, td: TensorDictBase) -> dict[NestedKey, Field]:
        raise NotImplementedError

    def _spec_fields(self, observation_spec: Composite) -> dict[NestedKey, Field]:
        raise NotImplementedError

    def _string_fields(self) -> dict[NestedKey, int | None]:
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
            num_tools = (len(schema.TOOL_NAMES),)
            _set_spec(
                observation_spec, self.tool_calls_key, _leaf_spec(observation_spec, num_tools, torch.int64)
            )
            _set_spec(
                observation_spec, self.tool_time_key, _leaf_spec(observation_spec, num_tools, torch.float32)
            )
        return observation_spec

    # -- pieces -----------------------------------------------------------------
    def _keyframes(self, td: TensorDictBase, n: int) -> torch.Tensor:
        return _keyframe_rows(_get(td, self.keyframe_key), n)

    @staticmethod
    def _empty_string(width: int | None):
        return "" if width is None else [""] * width

    def _counter_keys(self) -> tuple:
        return (self.tool_calls_key, self.tool_time_key) if self.tool_slots else ()

    def _run(self, td: TensorDictBase, rows: torch.Tensor):
        """``_compute`` on the given flat rows (nothing to compute: empty results)."""
        if rows.numel() == 0:
            return {}, {}, None, None
        return self._compute(td, rows)

    # -- the one update rule, used by step, reset and forward -----------------
    def _update(
        self,
        td: TensorDictBase,
        prev: TensorDictBase | None,
        keyframes: torch.Tensor,
        fresh: torch.Tensor,
    ) -> TensorDictBase:
        """Write the outputs of ``td`` (flat rows): keyframe rows computed, ``fresh``
        rows (episode starts) without carried state, the others carried from ``prev``."""
        batch_shape = td.batch_size
        n = batch_shape.numel()
        device = td.device
        fields = self._fields(td)
        keyframes_np = _numpy(keyframes)
        n_kf = int(np.count_nonzero(keyframes_np))
        every_row = n_kf == n  # the common keyframe step: nothing to merge, nothing carried
        # (numpy on the flat [n] masks: a handful of rows, where each torch op costs more)
        flat_rows = np.arange(n, dtype=np.int64) if every_row else np.flatnonzero(keyframes_np).astype(np.int64)
        rows = torch.from_numpy(flat_rows)
        tensors, strings, calls, seconds = self._run(td, rows)
        if every_row:
            carry = None
            carry_any = all_carry = False
        else:
            carry = (~keyframes & ~fresh) if self.carry else torch.zeros(n, dtype=torch.bool)
            carry_any = bool(carry.any())
            all_carry = carry_any and bool(carry.all())
        previous_values = _get_many(prev, [*fields, *self._string_fields()]) if carry_any else None
        # tensors built here as [*B, *shape] on td's device (or carried from a TensorDict of
        # the same batch and device) need no validation; strings go through TensorDict.set
        items = []
        string_items = []
        for i, (key, (shape, dtype, fill)) in enumerate(fields.items()):
            if every_row:
                value = tensors[key]
                if value.dtype != dtype:
                    value = value.to(dtype)
                if len(batch_shape) == 1 and value.shape == (*batch_shape, *shape):
                    # [n, *shape] is [*B, *shape] already: no reshape (a torch call per field)
                    items.append((key, value if device is None else value.to(device)))
                    continue
            else:
                previous = previous_values[i] if previous_values is not None else None
                if previous is not None and tuple(previous.shape[td.batch_dims :]) != tuple(shape):
                    previous = None
                if all_carry and previous is not None:
                    items.append((key, previous))  # nothing new: the same tensor, no copy
                    continue
                if previous is not None:
                    mask = carry.reshape(n, *([1] * len(shape)))
                    value = torch.where(mask, previous.reshape(n, *shape).cpu().to(dtype), torch.full((), fill, dtype=dtype))
                else:
                    value = torch.full((n, *shape), fill, dtype=dtype)
                if n_kf:
                    value[rows] = tensors[key].to(dtype).cpu()
            value = value.reshape(*batch_shape, *shape)
            items.append((key, value if device is None else value.to(device)))
        for i, (key, width) in enumerate(self._string_fields().items()):
            if every_row:
                out = list(strings[key])
            else:
                previous = previous_values[len(fields) + i] if previous_values is not None else None
                if all_carry and previous is not None:
                    string_items.append((key, previous))
                    continue
                old = _flat_strings(previous, batch_shape) if previous is not None else None
                if old is not None and len(old) != n:
                    old = None
                empty = self._empty_string(width)
                carried = carry.tolist()
                out = [old[r] if (old is not None and carried[r]) else empty for r in range(n)]
                for j, row in enumerate(rows.tolist()):
                    out[row] = strings[key][j]
            string_items.append((key, _string_stack(out, batch_shape)))
        if self.tool_slots:
            items += self._counter_items(td, prev, fresh, rows, calls, seconds, n_kf, every_row)
        layout = prev is None or _same_layout(prev, td)
        if layout:
            _store(td, tuple(key for key, _ in items), [value for _, value in items])
        else:
            _set_many(td, items)
        # string entries built by _string_stack ([*B, ...], no device) or carried from prev:
        # TensorDict.set stores them as they are when td has no device, so skip its validation
        if not string_items:
            return td
        return _set_many(td, string_items, validated=layout and device is None)

    def _counter_items(self, td, prev, fresh, rows, calls, seconds, n_kf: int, every_row: bool) -> list:
        """The tool counters of ``td`` (``(key, value)`` items): the previous step's
        (zero on ``fresh`` rows) plus this step's ``calls`` / ``seconds`` in the own slots."""
        batch_shape = td.batch_size
        n = batch_shape.numel()
        if n <= _FEW_ROWS:
            items = self._counter_items_few(td, prev, fresh, rows, calls, seconds, n_kf)
            if items is not None:
                return items
        device = td.device
        items = []
        slots = list(self.tool_slots)
        # consecutive slots (each tool transform owns one): a basic slice, cheaper than
        # indexing with a list, the same elements
        cols = slice(slots[0], slots[-1] + 1) if slots == list(range(slots[0], slots[-1] + 1)) else slots
        width = len(schema.TOOL_NAMES)
        # counters count the whole episode (carried evidence or not); each slot is owned
        # by one transform: the others' slots are kept as found. In numpy: [n, 3] sums,
        # the same int64 / float32 arithmetic as torch's, without its per-op dispatch
        bases = _get_many(prev, self._counter_keys())
        currents = _get_many(td, self._counter_keys())
        fresh_np = None
        for key, delta, dtype, base, current in zip(
            self._counter_keys(), (calls, seconds), (np.int64, np.float32), bases, currents
        ):
            if base is None or tuple(base.shape[td.batch_dims :]) != (width,):
                base = np.zeros((n, width), dtype=dtype)
            else:
                base = _numpy(base).reshape(n, width).astype(dtype, copy=False)
                if fresh_np is None:
                    fresh_np = _numpy(fresh)
                if fresh_np.any():
                    base = np.where(fresh_np[:, None], np.zeros((), dtype=dtype), base)
            if current is not None and tuple(current.shape[td.batch_dims :]) == (width,):
                value = _numpy(current).reshape(n, width).astype(dtype, copy=True)
                value[:, cols] = base[:, cols]
            else:
                value = base.copy()
            if delta is not None and n_kf:
                if every_row:
                    value[:, cols] += _numpy(delta).astype(dtype, copy=False)
                else:
                    value[_numpy(rows)[:, None], np.asarray(slots)] += _numpy(delta).astype(dtype, copy=False)
            value = torch.from_numpy(value.reshape(*batch_shape, width))  # numpy's reshape: cheaper
            items.append((key, value if device is None else value.to(device)))
        return items

    def _counter_items_few(self, td, prev, fresh, rows, calls, seconds, n_kf: int) -> list | None:
        """:meth:`_counter_items` for a few rows on Python numbers (numpy's per-call cost
        dominated it on a single env): the same int64 sums, and float32 sums computed in
        float64 and rounded once (exact: a float32 sum rounded from float64 is the float32
        sum). None (the numpy path) unless the counters and deltas are plain CPU tensors of
        the counters' dtypes."""
        batch_shape = td.batch_size
        dims = len(batch_shape)
        n = batch_shape.numel()
        width = len(schema.TOOL_NAMES)
        slots = self.tool_slots
        keys = self._counter_keys()
        bases = _get_many(prev, keys)
        currents = _get_many(td, keys)
        kf_rows = rows.tolist() if n_kf else ()
        fresh_rows = None
        device = td.device
        items = []
        for key, delta, dtype, np_dtype, base, current in zip(
            keys, (calls, seconds), _COUNTER_DTYPES, (np.int64, np.float32), bases, currents
        ):
            if base is not None and not (base.dim() == dims + 1 and base.shape[-1] == width):
                base = None  # another shape: zeros, as the numpy path
            if current is not None and not (current.dim() == dims + 1 and current.shape[-1] == width):
                current = None
            for value in (base, current, delta if n_kf else None):
                if value is not None and not (type(value) is torch.Tensor and value.is_cpu and value.dtype is dtype):
                    return None
            if n_kf and delta is not None and delta.shape != (n_kf, len(slots)):
                return None  # not [N, len(tool_slots)]: the numpy path (and its error)
            if base is None:
                counts = [0] * (n * width)
            else:
                counts = _flat_list(base.tolist(), dims)
                if fresh_rows is None:
                    fresh_rows = [r for r, f in enumerate(fresh.tolist()) if f]
                for r in fresh_rows:
                    counts[r * width : (r + 1) * width] = [0] * width
            if current is not None:
                value = _flat_list(current.tolist(), dims)
                for r in range(n):  # the own slots from the previous step, the others as found
                    for c in slots:
                        value[r * width + c] = counts[r * width + c]
            else:
                value = counts
            if n_kf and delta is not None:
                added = _flat_list(delta.tolist(), 1)  # [n_kf, len(slots)]
                k = len(slots)
                for i, r in enumerate(kf_rows):
                    for j, c in enumerate(slots):
                        value[r * width + c] += added[i * k + j]
            value = torch.from_numpy(np.array(value, dtype=np_dtype).reshape(*batch_shape, width))
            items.append((key, value if device is None else value.to(device)))
        return items

    # -- torchrl hooks ----------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        n = next_tensordict.batch_size.numel()
        return self._update(next_tensordict, None, self._keyframes(next_tensordict, n), torch.zeros(n, dtype=torch.bool))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, next_tensordict)
        flag = _get(next_tensordict, self.keyframe_key)
        if flag is not None and not _any(flag):
            carried = self._carry_all(tensordict, next_tensordict)
            if carried is not None:
                return carried
        n = next_tensordict.batch_size.numel()
        keyframes = _keyframe_rows(flag, n)
        # numpy's zeros: torch.zeros costs more on a handful of rows
        return self._update(next_tensordict, tensordict, keyframes, torch.from_numpy(np.zeros(n, dtype=bool)))

    def _carry_keys(self) -> list | None:
        """The outputs a step without keyframe copies from its input (None: not a plain copy)."""
        return [*self.out_keys, *self._counter_keys()] if self.carry else None

    def _carry_all(self, prev: TensorDictBase, td: TensorDictBase) -> TensorDictBase | None:
        """No keyframe in the batch: every output is the previous step's, the same
        objects (no copy, no validation); None when ``prev`` lacks one of them."""
        keys = [*self.out_keys, *self._counter_keys()]
        values = _get_many(prev, keys)
        if any(value is None for value in values):
            return None
        if not self.carry:
            empty = self.__dict__.setdefault("_empty_strings", {})
            for key, width in self._string_fields().items():
                cached = empty.get((key, td.batch_size))
                if cached is None:
                    n = td.batch_size.numel()
                    cached = empty[(key, td.batch_size)] = _string_stack([self._empty_string(width)] * n, td.batch_size)
                values[keys.index(key)] = cached
        return _set_many(td, zip(keys, values), validated=_same_layout(prev, td))

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, tensordict_reset)
        n = tensordict_reset.batch_size.numel()
        reset = _reset_rows(tensordict, tensordict_reset.batch_size)
        keyframes = self._keyframes(tensordict_reset, n) & reset
        return self._update(tensordict_reset, tensordict, keyframes, reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Annotate a TensorDict without env (replay-buffer samples, stored trajectories).

        Row mode (default): keyframe rows (all rows without a keyframe flag)
        are computed from their own content, other rows keep the outputs they
        hold (or get the empty evidence). Time mode (``time_dim`` /
        ``traj_key``): non-keyframe rows carry the last keyframe of their
        episode, counters accumulate along it.
        """
        batch_shape = tensordict.batch_size
        n = batch_shape.numel()
        keyframes = self._keyframes(tensordict, n)
        timeline = self._timeline(tensordict)
        if timeline is None:
            return self._update(tensordict, tensordict.copy(), keyframes, keyframes)
        return self._forward_time(tensordict, keyframes, timeline)

    def _forward_time(self, td: TensorDictBase, keyframes: torch.Tensor, timeline: _Timeline) -> TensorDictBase:
        batch_shape = td.batch_size
        n = batch_shape.numel()
        device = td.device
        order, starts = timeline.order, timeline.starts
        fields = self._fields(td)
        rows = keyframes.nonzero().squeeze(-1)
        tensors, strings, calls, seconds = self._run(td, rows)
        steps = order.shape[1]
        t = torch.arange(steps).expand_as(order)
        kf = keyframes[order]
        episode_start = timeline.episode_start_index()
        if self.carry:
            last = torch.where(kf, t, torch.full_like(t, -1)).cummax(-1).values
            has = last >= episode_start
        else:
            last, has = t, kf
        source = order.gather(1, last.clamp_min(0))  # flat row of the evidence used
        src_flat = torch.empty(n, dtype=torch.long)
        has_flat = torch.empty(n, dtype=torch.bool)
        src_flat[order.reshape(-1)] = source.reshape(-1)
        has_flat[order.reshape(-1)] = has.reshape(-1)
        position = torch.full((n,), -1, dtype=torch.long)  # row -> index in rows
        position[rows] = torch.arange(rows.numel())
        for key, (shape, dtype, fill) in fields.items():
            computed = torch.full((n, *shape), fill, dtype=dtype)
            if rows.numel():
                computed[rows] = tensors[key].to(dtype).cpu()
            mask = has_flat.reshape(n, *([1] * len(shape)))
            value = torch.where(mask, computed[src_flat], torch.full((), fill, dtype=dtype))
            value = value.reshape(*batch_shape, *shape)
            td.set(key, value if device is None else value.to(device))
        for key, width in self._string_fields().items():
            empty = self._empty_string(width)
            out = []
            for row in range(n):
                p = int(position[src_flat[row]])
                out.append(strings[key][p] if bool(has_flat[row]) and p >= 0 else empty)
            td.set(key, _string_stack(out, batch_shape))
        if self.tool_slots:
            slots = list(self.tool_slots)
            width = len(schema.TOOL_NAMES)
            for key, delta, dtype in (
                (self.tool_calls_key, calls, torch.int64),
                (self.tool_time_key, seconds, torch.float32),
            ):
                own = torch.zeros(n, width, dtype=dtype)
                if delta is not None and rows.numel():
                    own[rows[:, None], torch.tensor(slots)] = delta.to(dtype)
                series = own[order]  # [S, T, width]
                total = series.cumsum(1)
                before = torch.cat([torch.zeros_like(total[:, :1]), total[:, :-1]], 1)
                offset = before.gather(1, episode_start[..., None].expand_as(total))
                running = (total - offset).reshape(-1, width)
                flat = torch.empty(n, width, dtype=dtype)
                flat[order.reshape(-1)] = running
                current = _flat_tensor(td, key, (width,))
                value = flat if current is None else current.to(dtype).clone()
                value[:, slots] = flat[:, slots]
                value = value.reshape(*batch_shape, width)
                td.set(key, value if device is None else value.to(device))
        return td


class _DerivedEvidenceTransform(_EvidenceTransform):
    """Base of the transforms computed from evidence only (depth samples, relations).

    Their inputs are carried forward by the tool transforms, so on an env step
    where no row is a keyframe their outputs cannot change: the previous
    step's outputs are copied from the step's input TensorDict instead of
    being recomputed (``skip_non_keyframes``). Resets, steps without those
    outputs in the input and ``forward`` compute (row-wise, so every forward
    mode gives the same values).
    """

    def __init__(self, *, in_keys, out_keys, keyframe_key: NestedKey, skip_non_keyframes: bool) -> None:
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.keyframe_key = keyframe_key
        self.skip_non_keyframes = bool(skip_non_keyframes)

    def _compute_all(self, td: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def _carry_keys(self) -> list | None:
        """The outputs a step without keyframe copies from its input (None: recompute)."""
        return list(self.out_keys) if self.skip_non_keyframes else None

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._compute_all(next_tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, next_tensordict)
        keyframe = _get(next_tensordict, self.keyframe_key)
        if self.skip_non_keyframes and keyframe is not None and not _any(keyframe):
            previous = _get_many(tensordict, self.out_keys)
            if all(isinstance(p, torch.Tensor) for p in previous):
                return _set_many(
                    next_tensordict, zip(self.out_keys, previous), validated=_same_layout(tensordict, next_tensordict)
                )
        return self._compute_all(next_tensordict)

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, tensordict_reset)
        return self._compute_all(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._compute_all(tensordict)


def _has_keyframe(next_tensordict: TensorDictBase, key, flags: dict | None) -> bool:
    """Whether the batch has a keyframe (no flag: every row is one). ``flags`` caches it per
    keyframe key (valid while the keyframe flag is not rewritten)."""
    if flags is not None and key in flags:
        return flags[key]
    flag = _get(next_tensordict, key)
    any_keyframe = True if flag is None else _any(flag)
    if flags is not None:
        flags[key] = any_keyframe
    return any_keyframe


def _carry_config(transform: Transform):
    """``(keyframe key, carried keys)`` of a transform that copies its outputs from the
    step's input on a step without keyframe, None for one that always runs: configuration."""
    if not isinstance(transform, (_KeyframeToolTransform, _DerivedEvidenceTransform)):
        return None
    keys = transform._carry_keys()
    if keys is None:
        return None
    key = transform.keyframe_key
    return tuple(key) if type(key) is list else key, keys


def _step_carrying(
    transforms, tensordict: TensorDictBase, next_tensordict: TensorDictBase, plans: dict | None = None
) -> TensorDictBase:
    """``Compose._step`` where consecutive transforms with nothing to compute copy
    their outputs from the step's input in one pass (the same values as their own
    ``_step``; the copies are batched because on a fast env the per-key cost of a
    TensorDict ``set`` dominates a step without keyframe). ``plans`` caches what depends
    on the transforms' configuration only: which of them carry and the keys they copy."""
    pending: list = []
    # whether the batch has a keyframe, per keyframe key: read once, after the
    # transform that wrote it (a transform that runs may rewrite it, so it clears this)
    flags: dict = {}
    if plans is None:
        config = [(t, _carry_config(t)) for t in transforms]
    else:
        order = ("config", *transforms)
        config = plans.get(order)
        if config is None:
            config = plans[order] = [(t, _carry_config(t)) for t in order[1:]]

    def flush(td):
        if not pending:
            return td
        run = ("run", *(transform for transform, _ in pending))
        plan = None if plans is None else plans.get(run)
        if plan is None:
            # each key once (the counters and the object slots are outputs of several
            # transforms: the same value from the input), in the order first written
            keys = tuple(dict.fromkeys(tuple(key) if type(key) is list else key for _, group in pending for key in group))
            plan = (keys, _group_keys(keys))
            if plans is not None:
                plans[run] = plan
        copied = _copy_many(tensordict, td, *plan)
        if copied is not None:
            td = copied
        else:  # some input lacks the state: let each transform handle it
            for transform, _ in pending:
                td = transform._step(tensordict, td)
        pending.clear()
        return td

    for transform, carry in config:
        if carry is not None and not _has_keyframe(next_tensordict, carry[0], flags):
            pending.append((transform, carry[1]))
            continue
        next_tensordict = flush(next_tensordict)
        next_tensordict = transform._step(tensordict, next_tensordict)
        flags.clear()
    return flush(next_tensordict)
