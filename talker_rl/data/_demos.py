"""Scripted demonstrations on disk: resumable collection and one-call loading.

Layout of a demo directory::

    DIR/storage/              every consolidated episode, in one block (below)
    DIR/episodes/ep_000000/   episode.json (index, seed, steps, success); until the
    DIR/episodes/ep_000001/   next consolidation, also the episode's own block
    ...                       (written to a temporary name, then renamed: an episode
                              is either complete on disk or absent)
    DIR/manifest.json         env, seeds, per-episode success / steps, and the
                              episodes the storage holds

A *block* holds every value once::

    BLOCK/rows/         memory-mapped TensorDict [N], one row per step: the root
                        entries and the ("next", ...) entries that are not simply
                        the root entry of the following step (reward, done, ...)
    BLOCK/final/        memory-mapped TensorDict [E]: the ("next", ...) entries
                        left out of the rows, at the last step of each episode
    BLOCK/block.json    the ("next", key) entries rebuilt on read, the dtype of
                        every compacted column, the string vocabularies and the
                        episodes (index, first row, steps)

Three things keep it small, and every read undoes them, so that readers get the
values the writer was given:

* ``("next", key)`` equal to ``key`` one row later within the episode (the
  observations of a rollout) is stored once: :class:`DemoStorage` rebuilds it
  from the following row, or from ``final`` at an episode's last step.
* Integer image columns (the instance segmentation, int64 in the key contract)
  are stored in the smallest integer dtype that holds their values and
  restored to their dtype on read.
* Strings (instructions, object names, captions) are stored as integer codes
  into the block's vocabularies (a string column and its ``("next", ...)``
  twin share one), and decoded back on every read by :class:`DecodeStrings`,
  the buffer's transform: torchrl 0.14.1's ``LazyMemmapStorage`` keeps only
  the first string of a ``NonTensorStack`` (``["a", "", "b"]`` reads back as
  ``["a", "a", "a"]``).

Episode ``i`` is always played with seed ``seed + i``, so an interrupted run
that is started again skips the episodes already on disk and plays exactly the
missing ones: nothing is duplicated or lost, and the result equals that of an
uninterrupted run. Directories written by earlier versions (full episodes
under ``episodes/`` beside a ``LazyMemmapStorage`` dump in ``storage/``) are
still read, and rewritten in this layout by the next :meth:`DemoWriter.consolidate`.
"""
from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey, is_non_tensor
from torchrl.data import TensorStorage
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "DecodeStrings",
    "DemoStorage",
    "EPISODE_KEY",
    "EpisodeRecord",
    "DemoWriter",
    "iter_episodes",
    "load_demos",
    "load_episode",
    "read_manifest",
    "check_memmap_sizes",
]

#: Per-step episode index (int64, no feature dim), the trajectory key of SliceSampler.
EPISODE_KEY = "episode"

_EPISODES = "episodes"
_STORAGE = "storage"
_MANIFEST = "manifest.json"
_RECORD = "episode.json"
_BLOCK = "block.json"
_ROWS = "rows"
_FINAL = "final"
#: Root of the integer string codes inside a block.
_CODES_KEY = "_string_codes"
#: Integer columns with at least this many values per step are stored compactly
#: (images such as the segmentation; scalars like the episode index are not).
_COMPACT_MIN_VALUES = 64
_INT_DTYPES = (torch.int8, torch.uint8, torch.int16, torch.int32, torch.int64)
# Written by versions before the block layout.
_LEGACY_STRINGS = "strings.json"
_LEGACY_EPISODE_META = "meta.json"


def _key_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _path(key: NestedKey) -> str:
    return "/".join(_key_tuple(key))


def _code_key(key: NestedKey) -> tuple[str, str]:
    return (_CODES_KEY, _path(key))


def _flatten(nested) -> list[str]:
    if isinstance(nested, str):
        return [nested]
    return [item for part in nested for item in _flatten(part)]


class DecodeStrings(Transform):
    """Turn the int64 string codes of a demo storage back into strings.

    The transform of the replay buffer returned by :func:`load_demos`: every
    read (``sample()``, ``rb[idx]``) gets its instructions, object names and
    captions back as ``NonTensorStack`` leaves at their original keys.

    Args:
        vocabularies: ``{"key/path": [str, ...]}``, as in ``strings.json``.
    """

    def __init__(self, vocabularies: dict[str, Sequence[str]]) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.vocabularies = {name: list(words) for name, words in vocabularies.items()}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        codes = tensordict.get(_CODES_KEY, None)
        if codes is None:
            return tensordict
        tensordict = tensordict.exclude(_CODES_KEY)
        for name, vocabulary in self.vocabularies.items():
            ids = codes.get(name, None)
            if ids is None:
                continue
            words = [vocabulary[i] for i in ids.reshape(-1).tolist()]
            nested = torch.arange(len(words)).reshape(ids.shape).tolist() if ids.ndim else 0
            strings = _nest(words, nested)
            key = tuple(name.split("/"))
            if ids.ndim == 0:
                tensordict.set_non_tensor(key, strings)
            else:
                tensordict.set(key, NonTensorStack.from_list(strings))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def _nest(words: list[str], positions):
    if isinstance(positions, int):
        return words[positions]
    return [_nest(words, p) for p in positions]


class DemoStorage(TensorStorage):
    """A TorchRL :class:`~torchrl.data.TensorStorage` over a demo block that
    rebuilds, on every read, what the writer left out.

    The rows ``[N]`` hold one entry per step; every read (``get``, ``storage[idx]``,
    and so ``rb.sample()`` and ``rb[idx]``) returns them with

    * each ``("next", key)`` of ``next_keys`` rebuilt: the row's successor's
      ``key`` inside an episode, ``final[e][key]`` at the last step of episode
      ``e`` (rows are grouped by episode, in order, as ``episode_key`` says);
    * each column of ``dtypes`` cast back to its dtype.

    Nothing is copied before a read: the rows stay memory-mapped.

    Args:
        rows (TensorDictBase): ``[N]``, the stored rows (with ``episode_key``).
        final (TensorDictBase): ``[E]``, the ``key`` entries of ``next_keys``
            at the last step of each of the ``E`` episodes.

    Keyword Args:
        next_keys (Sequence[tuple[NestedKey, NestedKey]]): ``(next_key, key)``
            pairs; ``next_key`` is rebuilt from ``key``.
        dtypes (Mapping[NestedKey, torch.dtype]): the dtype each compacted
            column is restored to.
        episode_key (NestedKey): the per-row episode index. Default ``"episode"``.

    Raises:
        ValueError: when ``final`` does not hold one row per episode of ``rows``.

    Examples:
        >>> rows = TensorDict({"obs": torch.tensor([0, 1, 2, 10, 11]),
        ...                    "episode": torch.tensor([0, 0, 0, 1, 1])}, batch_size=[5])
        >>> final = TensorDict({"obs": torch.tensor([3, 12])}, batch_size=[2])
        >>> storage = DemoStorage(rows, final, next_keys=[(("next", "obs"), "obs")])
        >>> storage[:]["next", "obs"].tolist()
        [1, 2, 3, 11, 12]
        >>> storage[torch.tensor([2, 3])]["next", "obs"].tolist()
        [3, 11]
    """

    def __init__(
        self,
        rows: TensorDictBase,
        final: TensorDictBase,
        *,
        next_keys: Sequence[tuple[NestedKey, NestedKey]] = (),
        dtypes: Mapping[NestedKey, torch.dtype] | None = None,
        episode_key: NestedKey = EPISODE_KEY,
    ) -> None:
        super().__init__(storage=rows)
        episode = torch.as_tensor(rows.get(episode_key)).reshape(-1)
        last = torch.ones(episode.shape[0], dtype=torch.bool)
        last[:-1] = episode[1:] != episode[:-1]
        if final.shape[:1] != torch.Size([int(last.sum())]):
            raise ValueError(
                f"final must hold one row per episode: the rows hold {int(last.sum())} episodes, "
                f"final has batch_size={tuple(final.batch_size)}."
            )
        self._final = final
        self._last = last
        self._final_row = torch.cumsum(last.long(), 0) - 1
        self.next_keys = [(_key_tuple(a), _key_tuple(b)) for a, b in next_keys]
        self.dtypes = {_key_tuple(k): v for k, v in (dtypes or {}).items()}

    def get(self, index) -> TensorDictBase:
        # a shallow copy: ``td[:]`` is ``td`` itself, and the stored rows must stay as they are
        data = super().get(index).clone(False)
        if self.next_keys:
            rows = torch.arange(len(self))[index]
            flat = rows.reshape(-1)
            last = self._last[flat]
            roots = [key for _, key in self.next_keys]
            # the successor row inside the episode; the episode's final entry at its end
            source = self._storage.select(*roots)[torch.where(last, flat, flat + 1)]
            if bool(last.any()):
                source[last] = self._final.select(*roots)[self._final_row[flat[last]]]
            source = source.reshape(rows.shape)
            for next_key, key in self.next_keys:
                data.set(next_key, source.get(key))
        for key, dtype in self.dtypes.items():
            value = data.get(key, None)
            if value is not None and value.dtype != dtype:
                data.set(key, value.to(dtype))
        return data


def _episode_runs(episode: torch.Tensor) -> list[list[int]]:
    """``[[index, first row, steps], ...]`` of consecutive runs of an episode column."""
    runs: list[list[int]] = []
    for row, value in enumerate(episode.reshape(-1).tolist()):
        if runs and runs[-1][0] == value and runs[-1][1] + runs[-1][2] == row:
            runs[-1][2] += 1
        else:
            runs.append([int(value), row, 1])
    return runs


def _twin(name: str) -> str:
    return name[len("next/"):] if name.startswith("next/") else "next/" + name


def _string_columns(data: TensorDictBase) -> dict[NestedKey, tuple[list[str], tuple[int, ...]]]:
    """``{key: (strings, shape)}`` of every string leaf of ``data``, flattened in row-major order."""
    columns = {}
    for key in data.keys(include_nested=True, leaves_only=False):
        value = data.get(key)
        if not is_non_tensor(value):
            continue
        shape = tuple(value.batch_size)
        flat = _flatten(value.tolist()) if hasattr(value, "tolist") else [value.data]
        if len(flat) == 1 and len(shape) and shape[0] > 1:  # a NonTensorData broadcast over steps
            flat = flat * int(torch.Size(shape).numel())
        columns[key] = (flat, shape)
    return columns


def _encode_strings(data: TensorDictBase, vocabularies: Mapping[str, Sequence[str]]) -> TensorDictBase:
    """Replace every string leaf of ``data`` by int64 codes into ``vocabularies`` (``{"key/path": [...]}``)."""
    for key, (flat, shape) in _string_columns(data).items():
        index = {text: i for i, text in enumerate(vocabularies[_path(key)])}
        codes = torch.tensor([index[text] for text in flat], dtype=torch.int64)
        data = data.exclude(key)
        data.set(_code_key(key), codes.reshape(shape))
    return data


def _last_rows(data: TensorDictBase) -> torch.Tensor:
    """Bool ``[N]``: the rows that end an episode (the episode column changes after them, or the data ends)."""
    episode = torch.as_tensor(data.get(EPISODE_KEY)).reshape(-1)
    last = torch.ones(episode.shape[0], dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    return last


def _next_twin(key: tuple[str, ...]) -> tuple[str, ...] | None:
    """The root key a ``("next", ...)`` leaf (or the code column of one) may repeat, else ``None``."""
    if key[0] == "next" and len(key) > 1:
        return key[1:]
    if key[0] == _CODES_KEY and key[1].startswith("next/"):
        return (_CODES_KEY, key[1][len("next/"):])
    return None


def _compactable(value) -> bool:
    return (
        isinstance(value, torch.Tensor)
        and value.dtype in _INT_DTYPES
        and value.ndim >= 2
        and value[0].numel() >= _COMPACT_MIN_VALUES
    )


def _write_block(path: Path, data: TensorDictBase) -> None:
    """Write rollout rows ``[N]`` (with ``EPISODE_KEY``) as a block at ``path``."""
    _write_chunks(path, lambda: iter((data,)))


def _write_chunks(path: Path, chunks: Callable[[], Iterator[TensorDictBase]]) -> int:
    """Write the rows of ``chunks()`` (each ``[n]``, ending on an episode's last step) as one block at ``path``.

    The block equals that of :func:`_write_block` on the chunks' concatenation,
    but holds one chunk in memory at a time: ``chunks`` is called three times
    (the strings; which ``("next", ...)`` columns repeat their twin and the range
    of every integer column; the writing into the memory-mapped block). Returns
    the number of rows written.

    Raises:
        ValueError: when the chunks do not hold the same keys, or one episode
            is split between two chunks.
    """
    # 1. the vocabularies (a column and its ("next", ...) twin share one) and the sizes
    strings: dict[str, set[str]] = {}
    num_rows = num_episodes = 0
    episodes = []
    for chunk in chunks():
        for key, (flat, _) in _string_columns(chunk).items():
            strings.setdefault(_path(key), set()).update(flat)
        episode = torch.as_tensor(chunk.get(EPISODE_KEY)).reshape(-1)
        if episodes and int(episode[0]) == int(episodes[-1][-1]):
            raise ValueError(
                f"episode {int(episode[0])} is split between two chunks; each chunk must end on an episode's "
                "last step."
            )
        num_rows += chunk.shape[0]
        num_episodes += int(_last_rows(chunk).sum())
        episodes.append(episode)
    vocabularies = {name: sorted(words | strings.get(_twin(name), set())) for name, words in strings.items()}
    # 2. the ("next", key) columns equal to key one row later within every episode, and the integer ranges
    leaves: set[tuple[str, ...]] | None = None
    repeats: dict[tuple[tuple[str, ...], tuple[str, ...]], bool] = {}
    row_range: dict[tuple[str, ...], tuple[int, int]] = {}
    last_range: dict[tuple[str, ...], tuple[int, int]] = {}
    leaf_dtypes: dict[tuple[str, ...], torch.dtype] = {}
    for chunk in chunks():
        data = _encode_strings(chunk, vocabularies)
        chunk_leaves = {_key_tuple(k) for k in data.keys(include_nested=True, leaves_only=True)}
        if leaves is None:
            leaves = chunk_leaves
        elif chunk_leaves != leaves:
            first = int(torch.as_tensor(chunk.get(EPISODE_KEY)).reshape(-1)[0])
            raise ValueError(
                f"every episode of a block must hold the same keys: episode {first} has "
                f"{sorted(chunk_leaves - leaves)} more and {sorted(leaves - chunk_leaves)} fewer than "
                f"episode {int(episodes[0][0])}."
            )
        last = _last_rows(data)
        inner = ~last[:-1]  # rows whose successor is the next step of the same episode
        for key in sorted(leaves):
            root = _next_twin(key)
            if root is None or root not in leaves:
                continue
            value, twin = data.get(key), data.get(root)
            # exact equality (NaN never equals itself: such columns are kept whole)
            repeats[key, root] = repeats.get((key, root), True) and (
                isinstance(value, torch.Tensor) and isinstance(twin, torch.Tensor)
                and value.shape == twin.shape and value.dtype == twin.dtype
                and torch.equal(value[:-1][inner], twin[1:][inner])
            )
        for key in leaves:
            value = data.get(key)
            if not _compactable(value):
                continue
            leaf_dtypes[key] = value.dtype
            for ranges, part in ((row_range, value), (last_range, value[last])):
                low, high = int(part.min()), int(part.max())
                if key in ranges:
                    low, high = min(low, ranges[key][0]), max(high, ranges[key][1])
                ranges[key] = (low, high)
    pairs = [pair for pair in sorted(repeats) if repeats[pair]]
    paired = {key for key, _ in pairs}
    # the smallest integer dtype holding each compactable row column (and its final entries)
    small: dict[tuple[str, ...], torch.dtype] = {}
    dtypes: dict[str, str] = {}
    for key in sorted(leaves - paired):
        if key not in row_range:
            continue
        low, high = row_range[key]
        twin = next((k for k, root in pairs if root == key), None)
        if twin is not None:
            low, high = min(low, last_range[twin][0]), max(high, last_range[twin][1])
        dtype = next(d for d in _INT_DTYPES if torch.iinfo(d).min <= low and high <= torch.iinfo(d).max)
        if dtype != leaf_dtypes[key]:
            small[key] = dtype
            dtypes[_path(key)] = str(leaf_dtypes[key]).removeprefix("torch.")
    for key, root in pairs:
        if _path(root) in dtypes:
            dtypes[_path(key)] = dtypes[_path(root)]
    # 3. each chunk's rows and final entries written in place into the memory-mapped block
    path.mkdir(parents=True, exist_ok=True)
    roots = {root for _, root in pairs}
    rows_block = final_block = None
    row = episode = 0
    for chunk in chunks():
        data = _encode_strings(chunk, vocabularies)
        ends = data[_last_rows(data)]
        final = TensorDict(batch_size=ends.batch_size)
        for key, root in pairs:
            final.set(root, ends.get(key))
        rows = data.exclude(*paired)
        for key, dtype in small.items():
            rows.set(key, rows.get(key).to(dtype))
            if key in roots:
                final.set(key, final.get(key).to(dtype))
        if rows_block is None:
            rows_block = rows[:1].expand(num_rows).memmap_like(prefix=path / _ROWS)
            final_block = final[:1].expand(num_episodes).memmap_like(prefix=path / _FINAL)
        rows_block[row:row + rows.shape[0]] = rows
        final_block[episode:episode + final.shape[0]] = final
        row, episode = row + rows.shape[0], episode + final.shape[0]
    layout = {
        "next_keys": [[list(key), list(root)] for key, root in pairs],
        "dtypes": dtypes,
        "episodes": _episode_runs(torch.cat(episodes)),
        "strings": vocabularies,
    }
    (path / _BLOCK).write_text(json.dumps(layout))
    return num_rows


def check_memmap_sizes(prefix: str | Path) -> int:
    """Check every memory-mapped file under ``prefix`` against the shape and dtype its ``meta.json`` records.

    ``TensorDict.memmap`` writes one ``<key>.memmap`` file per tensor leaf and
    one ``meta.json`` per (nested) TensorDict with each leaf's shape and
    dtype. A file shorter or longer than ``prod(shape) * itemsize`` bytes is a
    truncated or foreign store: reading it would give zeros (or garbage)
    instead of the values that were written.

    Args:
        prefix: the directory a ``TensorDict`` was memory-mapped to.

    Returns:
        The number of files checked.

    Raises:
        ValueError: naming the first file whose size does not match its
            metadata (or that is missing), or a corrupt ``meta.json``.

    Examples:
        >>> import tempfile
        >>> root = tempfile.mkdtemp()
        >>> _ = TensorDict({"a": torch.zeros(3, 2)}, batch_size=[3]).memmap(root)
        >>> check_memmap_sizes(root)
        1
    """
    checked = 0
    for meta in sorted(Path(prefix).rglob("meta.json")):
        try:
            entries = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise ValueError(f"{meta} is corrupt ({error}); the store under {prefix} cannot be read.") from error
        if not isinstance(entries, dict):
            raise ValueError(f"{meta} is corrupt (not a JSON object); the store under {prefix} cannot be read.")
        for key, entry in entries.items():
            if not isinstance(entry, dict) or "dtype" not in entry or "shape" not in entry or entry.get("is_nested"):
                continue
            try:
                dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."))
                expected = int(torch.Size(entry["shape"]).numel()) * torch.empty((), dtype=dtype).element_size()
            except (AttributeError, TypeError, ValueError) as error:
                raise ValueError(f"{meta}: entry {key!r} has an unreadable shape/dtype ({error}).") from error
            file = meta.parent / f"{key}.memmap"
            if not file.is_file():
                if expected == 0:
                    continue
                raise ValueError(
                    f"{file} is missing ({meta} records {key!r} with shape {entry['shape']}); the store is "
                    "incomplete: collect (or annotate) the demos again."
                )
            size = file.stat().st_size
            if size != expected:
                raise ValueError(
                    f"{file} holds {size} bytes but its metadata ({meta}: shape {entry['shape']}, "
                    f"{entry['dtype']}) needs {expected}: the file is truncated or corrupt. Collect (or "
                    "annotate) the demos again into a fresh --out."
                )
            checked += 1
    return checked


class _Block:
    """A block opened for reading (read-only, sizes checked): its :class:`DemoStorage` and layout."""

    def __init__(self, path: Path) -> None:
        try:
            layout = json.loads((path / _BLOCK).read_text())
        except json.JSONDecodeError as error:
            raise ValueError(f"{path / _BLOCK} is corrupt ({error}); collect the demos again.") from error
        for part in (_ROWS, _FINAL):
            check_memmap_sizes(path / part)
        self.layout = layout
        self.storage = DemoStorage(
            TensorDict.load_memmap(path / _ROWS),
            TensorDict.load_memmap(path / _FINAL),
            next_keys=[(tuple(key), tuple(root)) for key, root in layout["next_keys"]],
            dtypes={tuple(name.split("/")): getattr(torch, dtype) for name, dtype in layout["dtypes"].items()},
        )
        self.decode = DecodeStrings(layout["strings"])
        self.episodes = {index: (first, steps) for index, first, steps in layout["episodes"]}

    def episode(self, index: int) -> TensorDictBase:
        first, steps = self.episodes[index]
        return self.decode(self.storage.get(slice(first, first + steps)))


@dataclass
class EpisodeRecord:
    """One row of the manifest."""

    index: int
    seed: int
    steps: int
    success: bool


def _episode_dir(root: Path, index: int) -> Path:
    return root / _EPISODES / f"ep_{index:06d}"


def _has_data(path: Path) -> bool:
    """Whether an episode directory still holds the episode's steps (not yet consolidated)."""
    return (path / _BLOCK).is_file() or (path / _LEGACY_EPISODE_META).is_file()


def _drop_data(path: Path) -> None:
    """Remove an episode's steps, keeping its record.

    The markers that :func:`_has_data` reads go first: a process killed in the
    middle leaves an episode that counts as consolidated (its steps are in the
    storage already), never one that looks complete with files missing.
    """
    for marker in (_BLOCK, _LEGACY_EPISODE_META):
        (path / marker).unlink(missing_ok=True)
    for child in path.iterdir():
        if child.name == _RECORD:
            continue
        if child.is_dir():
            shutil.rmtree(child)
        else:
            child.unlink()


def _read_json(path: Path) -> dict:
    """A JSON object from ``path``, or a ``ValueError`` naming the file when it is corrupt."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is corrupt ({error}); it cannot be read.") from error
    if not isinstance(data, dict):
        raise ValueError(f"{path} is corrupt (a JSON {type(data).__name__}, expected an object).")
    return data


class DemoWriter:
    """Writes episodes under ``root`` and knows which ones are already there.

    :meth:`write_episode` stores one episode atomically (as its own block);
    :meth:`consolidate` moves every stored episode into ``root/storage``, the
    one copy :func:`load_demos` reads, and leaves only the episode records
    under ``episodes/``.

    Args:
        root: the demo directory (created if missing).

    Keyword Args:
        env_name (str): recorded in the manifest; a resumed run must match it.
        seed (int): base seed; episode ``i`` uses ``seed + i``.
        expert (dict, optional): how the episodes are played (the scripted
            expert's options, its noise); recorded in the manifest, and a
            resumed run must match it. A manifest written without it (older
            demos) is not checked.

    Raises:
        ValueError: when ``root`` holds episodes of another env, base seed or
            expert (resuming them would mix two datasets). A manifest that
            records no episode (left by a run that failed before its first
            one) does not block another env, seed or expert.

    Examples:
        >>> import tempfile
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = PointTabletopEnv(image_size=16)
        >>> _ = env.set_seed(0)
        >>> root = tempfile.mkdtemp()
        >>> writer = DemoWriter(root, env_name="testing:point", seed=0)
        >>> writer.write_episode(0, env.rollout(3)).steps
        3
        >>> writer.consolidate()
        3
        >>> load_episode(root, 0)["next", "observation", "image"].shape
        torch.Size([3, 3, 16, 16])
        >>> env.close()
    """

    def __init__(self, root: str | Path, *, env_name: str, seed: int, expert: dict | None = None) -> None:
        self.root = Path(root)
        self.env_name = str(env_name)
        self.seed = int(seed)
        self.expert = None if expert is None else json.loads(json.dumps(expert))  # as the manifest reads back
        (self.root / _EPISODES).mkdir(parents=True, exist_ok=True)
        manifest = self.root / _MANIFEST
        if manifest.exists():
            previous = _read_json(manifest)
            # a manifest without episodes (a run that failed before its first one) holds nothing to protect
            if (previous.get("episodes") or self.completed()) and (
                previous.get("env") != self.env_name or previous.get("seed") != self.seed
            ):
                raise ValueError(
                    f"{self.root} holds demos of env={previous.get('env')!r} seed="
                    f"{previous.get('seed')!r}, not env={self.env_name!r} seed={self.seed!r}. "
                    "Use another --out directory or the same --env/--seed to resume."
                )
            if (previous.get("episodes") or self.completed()) and "expert" in previous and self.expert is not None \
                    and previous["expert"] != self.expert:
                raise ValueError(
                    f"{self.root} holds demos played with expert options {previous['expert']}, not {self.expert}. "
                    "Use another --out directory, or the same --expert-* options to resume."
                )
        # Leftovers of an episode interrupted while being written.
        for partial in (self.root / _EPISODES).glob("*.partial"):
            shutil.rmtree(partial)
        # Leftovers of a consolidation killed while it dropped an episode's steps (markers already gone).
        for index in self.completed():
            episode = _episode_dir(self.root, index)
            if not _has_data(episode) and any(child.name != _RECORD for child in episode.iterdir()):
                _drop_data(episode)
        # Leftovers of an interrupted consolidation (see consolidate()).
        storage, old, new = (self.root / name for name in (_STORAGE, _STORAGE + ".old", _STORAGE + ".new"))
        if old.exists():
            if storage.exists():
                shutil.rmtree(old)
            else:
                old.rename(storage)
        if new.exists():
            shutil.rmtree(new)
        self._write_manifest()

    def episode_seed(self, index: int) -> int:
        return self.seed + int(index)

    def completed(self) -> list[int]:
        """Indices of the episodes complete on disk, sorted."""
        return sorted(
            int(path.name[3:])
            for path in (self.root / _EPISODES).glob("ep_*")
            if path.is_dir() and not path.name.endswith(".partial") and (path / _RECORD).is_file()
        )

    def write_episode(self, index: int, trajectory: TensorDictBase) -> EpisodeRecord:
        """Store one episode (a rollout TensorDict ``[T]``) atomically.

        Raises:
            ValueError: when ``trajectory`` has not exactly one batch dim.
        """
        if trajectory.ndim != 1:
            raise ValueError(
                f"trajectory must have one batch dim [T], got batch_size={tuple(trajectory.batch_size)}."
            )
        steps = trajectory.shape[0]
        trajectory = trajectory.clone()
        trajectory.set(EPISODE_KEY, torch.full((steps,), int(index), dtype=torch.int64))
        final = _episode_dir(self.root, index)
        partial = final.with_name(final.name + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        _write_block(partial, trajectory)
        success = bool(trajectory.get(("next", schema.SUCCESS_KEY)).any())
        record = EpisodeRecord(index=int(index), seed=self.episode_seed(index), steps=steps, success=success)
        (partial / _RECORD).write_text(json.dumps(asdict(record)))
        if final.exists():  # an episode written again replaces the old one
            shutil.rmtree(final)
        partial.rename(final)
        self._write_manifest()
        return record

    def records(self) -> list[EpisodeRecord]:
        return [
            EpisodeRecord(**json.loads((_episode_dir(self.root, i) / _RECORD).read_text()))
            for i in self.completed()
        ]

    def _write_manifest(self, *, storage_episodes: list[int] | None = None) -> None:
        records = self.records()
        previous = {}
        path = self.root / _MANIFEST
        if path.exists():
            previous = json.loads(path.read_text())
        manifest = {
            "env": self.env_name,
            "seed": self.seed,
            **({"expert": self.expert} if self.expert is not None else
               {"expert": previous["expert"]} if "expert" in previous else {}),
            "episodes": [asdict(r) for r in records],
            "storage_episodes": storage_episodes
            if storage_episodes is not None
            else previous.get("storage_episodes"),
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(manifest, indent=1))
        tmp.replace(path)

    def consolidate(self) -> int:
        """Move every complete episode into ``storage/``; returns its length (steps).

        The new storage is written beside the old one and swapped in, then the
        episodes' own copies are removed: an interrupted consolidation leaves
        every episode readable, and running it again finishes it. Episodes are
        read one at a time (three times: strings, column ranges, writing), so
        memory holds one episode, not the dataset.

        Raises:
            ValueError: when ``root`` holds no complete episode.
        """
        indices = self.completed()
        if not indices:
            raise ValueError(f"{self.root} holds no complete episode to consolidate.")
        storage = self.root / _STORAGE
        pending = [i for i in indices if _has_data(_episode_dir(self.root, i))]
        if not pending and _stored_episodes(storage) == indices:
            self._write_manifest(storage_episodes=indices)
            return sum(r.steps for r in self.records())
        new, old = self.root / (_STORAGE + ".new"), self.root / (_STORAGE + ".old")
        if new.exists():
            shutil.rmtree(new)
        # one episode in memory at a time (their concatenation would not fit for long tasks)
        reader = _EpisodeReader(self.root)
        steps = _write_chunks(new, lambda: (reader(index) for index in indices))
        if storage.exists():
            storage.rename(old)
        new.rename(storage)
        self._write_manifest(storage_episodes=indices)
        shutil.rmtree(old, ignore_errors=True)
        for index in pending:
            _drop_data(_episode_dir(self.root, index))
        return steps


def _stored_episodes(storage: Path) -> list[int] | None:
    if not (storage / _BLOCK).is_file():
        return None
    return [index for index, _, _ in json.loads((storage / _BLOCK).read_text())["episodes"]]


def read_manifest(root: str | Path) -> dict:
    """The manifest of a demo directory.

    Raises:
        FileNotFoundError: when ``root`` is not a demo directory.
        ValueError: when its manifest is corrupt.
    """
    path = Path(root) / _MANIFEST
    if not path.exists():
        raise FileNotFoundError(
            f"{root} is not a demo directory (no {_MANIFEST}); create one with `talker-rl collect --out {root}`."
        )
    return _read_json(path)


class _EpisodeReader:
    """Reads episodes of one demo directory, opening its storage once."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._storage: _Block | None = None

    def __call__(self, index: int) -> TensorDictBase:
        path = _episode_dir(self.root, index)
        if (path / _BLOCK).is_file():
            return _Block(path).episode(int(index))
        if (path / _LEGACY_EPISODE_META).is_file():
            check_memmap_sizes(path)
            return TensorDict.load_memmap(path)
        storage = self.root / _STORAGE
        if (storage / _BLOCK).is_file():
            if self._storage is None:
                self._storage = _Block(storage)
            if int(index) in self._storage.episodes:
                return self._storage.episode(int(index))
        raise FileNotFoundError(
            f"episode {index} is not stored under {self.root} (neither {path} nor "
            f"{storage} holds it)."
        )


def load_episode(root: str | Path, index: int) -> TensorDictBase:
    """One stored episode as a TensorDict ``[T]``, with every key it was written
    with: its ``("next", ...)`` observations, string columns as strings,
    integer columns in their dtype, plus ``"episode"`` (the index, per step).

    Raises:
        FileNotFoundError: when the episode is not on disk.

    Examples:
        >>> ep = load_episode("demos/robosuite-Lift", 0)  # doctest: +SKIP
        >>> ep["next", "observation", "image"].shape  # doctest: +SKIP
        torch.Size([57, 3, 96, 96])
    """
    return _EpisodeReader(root)(index)


def iter_episodes(root: str | Path) -> Iterator[TensorDictBase]:
    """Every episode of the manifest, in order, as :func:`load_episode` returns it.

    Raises:
        FileNotFoundError: when ``root`` is not a demo directory.
    """
    reader = _EpisodeReader(root)
    for record in read_manifest(root)["episodes"]:
        yield reader(record["index"])


def load_demos(
    root: str | Path,
    *,
    batch_size: int | None = None,
    slice_len: int | None = None,
    sampler_factory: Callable | None = None,
):
    """Load a demo directory as a :class:`~torchrl.data.TensorDictReplayBuffer`.

    Args:
        root: a directory written by ``talker-rl collect``.

    Keyword Args:
        batch_size (int, optional): the buffer's default sample size.
        slice_len (int, optional): when given, sample contiguous sub-trajectories
            of this length with :class:`~torchrl.data.SliceSampler` (by the
            ``"episode"`` column, never crossing episodes).
        sampler_factory (callable, optional): build another sampler instead.

    Returns:
        The replay buffer over ``root/storage``, a :class:`DemoStorage`
        (memory-mapped: nothing is copied into RAM until read), whose
        :class:`DecodeStrings` transform restores the string columns on every
        read. Every read holds the keys the episodes were written with,
        ``("next", ...)`` observations included.

    Raises:
        FileNotFoundError: when ``root`` is not a demo directory.
        RuntimeError: when the storage is missing or older than the episodes
            (an interrupted collection): rerun the same collect command.
        ValueError: when a stored file's size does not match its metadata
            (a truncated or corrupt store; the message names the file), or
            the manifest / block metadata is corrupt.

    Examples:
        >>> rb = load_demos("demos/robosuite-Lift", batch_size=4)  # doctest: +SKIP
        >>> rb.sample()["action"].shape  # doctest: +SKIP
        torch.Size([4, 7])
    """
    from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer

    root = Path(root)
    manifest = read_manifest(root)
    stored = manifest.get("storage_episodes")
    episodes = [r["index"] for r in manifest["episodes"]]
    if not (root / _STORAGE).is_dir() or stored != episodes:
        raise RuntimeError(
            f"{root}/storage is missing or does not hold the {len(episodes)} episodes on disk "
            "(interrupted collection?). Rerun the same `talker-rl collect` command to finish it."
        )
    if (root / _STORAGE / _BLOCK).is_file():
        block = _Block(root / _STORAGE)
        storage, vocabularies = block.storage, block.layout["strings"]
    else:  # a directory written before the block layout
        storage = LazyMemmapStorage(sum(r["steps"] for r in manifest["episodes"]))
        check_memmap_sizes(root / _STORAGE)
        storage.loads(root / _STORAGE)
        strings = root / _LEGACY_STRINGS
        vocabularies = json.loads(strings.read_text()) if strings.exists() else {}
    sampler = None
    if sampler_factory is not None:
        sampler = sampler_factory()
    elif slice_len is not None:
        # the episode column, given once: the sampler need not read the whole storage
        trajectories = torch.as_tensor(storage._storage.get(EPISODE_KEY)[: len(storage)]).reshape(-1).clone()
        sampler = SliceSampler(
            slice_len=int(slice_len), trajectories=trajectories, cache_values=True, strict_length=False
        )
    kwargs = {"storage": storage, "batch_size": batch_size, "transform": DecodeStrings(vocabularies)}
    if sampler is not None:
        kwargs["sampler"] = sampler
    return TensorDictReplayBuffer(**kwargs)
