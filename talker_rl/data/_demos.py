"""Scripted demonstrations on disk: resumable collection and one-call loading.

Layout of a demo directory::

    DIR/episodes/ep_000000/   one episode, a memory-mapped TensorDict [T]
    DIR/episodes/ep_000001/   (written to a temporary name, then renamed: an
    ...                        episode is either complete on disk or absent)
    DIR/storage/              all episodes in a TorchRL LazyMemmapStorage
                              (``storage.dumps``), rebuilt after collection
    DIR/strings.json          the vocabulary of every string column (see below)
    DIR/manifest.json         env, seeds, per-episode success / steps / offset

Episode ``i`` is always played with seed ``seed + i``, so an interrupted run
that is started again skips the episodes already on disk and plays exactly the
missing ones: nothing is duplicated or lost, and the result equals that of an
uninterrupted run.

Strings (instructions, object names, captions) are stored in the replay-buffer
storage as int64 codes into ``strings.json``, and decoded back on every read
by :class:`DecodeStrings`, the buffer's transform: torchrl 0.14.1's
``LazyMemmapStorage`` keeps only the first string of a ``NonTensorStack``
(``["a", "", "b"]`` reads back as ``["a", "a", "a"]``).
"""
from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey, is_non_tensor
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "DecodeStrings",
    "EPISODE_KEY",
    "EpisodeRecord",
    "DemoWriter",
    "iter_episodes",
    "load_demos",
    "load_episode",
    "read_manifest",
]

#: Per-step episode index (int64, no feature dim), the trajectory key of SliceSampler.
EPISODE_KEY = "episode"

_EPISODES = "episodes"
_STORAGE = "storage"
_MANIFEST = "manifest.json"
_STRINGS = "strings.json"
#: Root of the int64 string codes inside the storage.
_CODES_KEY = "_string_codes"


def _code_key(key: NestedKey) -> tuple[str, str]:
    key = (key,) if isinstance(key, str) else tuple(key)
    return (_CODES_KEY, "/".join(key))


def _flatten(nested) -> list[str]:
    if isinstance(nested, str):
        return [nested]
    return [item for part in nested for item in _flatten(part)]


def _encode_strings(data: TensorDictBase) -> tuple[TensorDictBase, dict[str, list[str]]]:
    """Replace every string leaf of ``data`` by int64 codes; return the vocabularies."""
    vocabularies: dict[str, list[str]] = {}
    string_keys = [
        key for key in data.keys(include_nested=True, leaves_only=False)
        if is_non_tensor(data.get(key))
    ]
    for key in string_keys:
        value = data.get(key)
        shape = tuple(value.batch_size)
        flat = _flatten(value.tolist()) if hasattr(value, "tolist") else [value.data]
        if len(flat) == 1 and len(shape) and shape[0] > 1:  # a NonTensorData broadcast over steps
            flat = flat * int(torch.Size(shape).numel())
        vocabulary = sorted(set(flat))
        index = {text: i for i, text in enumerate(vocabulary)}
        codes = torch.tensor([index[text] for text in flat], dtype=torch.int64).reshape(shape)
        name = _code_key(key)[1]
        vocabularies[name] = vocabulary
        data = data.exclude(key)
        data.set(_code_key(key), codes)
    return data, vocabularies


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


@dataclass
class EpisodeRecord:
    """One row of the manifest."""

    index: int
    seed: int
    steps: int
    success: bool


def _episode_dir(root: Path, index: int) -> Path:
    return root / _EPISODES / f"ep_{index:06d}"


class DemoWriter:
    """Writes episodes under ``root`` and knows which ones are already there.

    Args:
        root: the demo directory (created if missing).

    Keyword Args:
        env_name (str): recorded in the manifest; a resumed run must match it.
        seed (int): base seed; episode ``i`` uses ``seed + i``.

    Raises:
        ValueError: when ``root`` holds demos of another env or base seed
            (resuming them would mix two datasets).
    """

    def __init__(self, root: str | Path, *, env_name: str, seed: int) -> None:
        self.root = Path(root)
        self.env_name = str(env_name)
        self.seed = int(seed)
        (self.root / _EPISODES).mkdir(parents=True, exist_ok=True)
        manifest = self.root / _MANIFEST
        if manifest.exists():
            previous = json.loads(manifest.read_text())
            if previous.get("env") != self.env_name or previous.get("seed") != self.seed:
                raise ValueError(
                    f"{self.root} holds demos of env={previous.get('env')!r} seed="
                    f"{previous.get('seed')!r}, not env={self.env_name!r} seed={self.seed!r}. "
                    "Use another --out directory or the same --env/--seed to resume."
                )
        # Leftovers of an episode interrupted while being written.
        for partial in (self.root / _EPISODES).glob("*.partial"):
            shutil.rmtree(partial)
        self._write_manifest()

    def episode_seed(self, index: int) -> int:
        return self.seed + int(index)

    def completed(self) -> list[int]:
        """Indices of the episodes complete on disk, sorted."""
        return sorted(
            int(path.name[3:])
            for path in (self.root / _EPISODES).glob("ep_*")
            if path.is_dir() and not path.name.endswith(".partial")
        )

    def write_episode(self, index: int, trajectory: TensorDictBase) -> EpisodeRecord:
        """Store one episode (a rollout TensorDict ``[T]``) atomically."""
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
        trajectory.memmap(prefix=partial)
        success = bool(trajectory.get(("next", schema.SUCCESS_KEY)).any())
        record = EpisodeRecord(index=int(index), seed=self.episode_seed(index), steps=steps, success=success)
        (partial / "episode.json").write_text(json.dumps(asdict(record)))
        partial.rename(final)
        self._write_manifest()
        return record

    def records(self) -> list[EpisodeRecord]:
        return [
            EpisodeRecord(**json.loads((_episode_dir(self.root, i) / "episode.json").read_text()))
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
            "episodes": [asdict(r) for r in records],
            "storage_episodes": storage_episodes
            if storage_episodes is not None
            else previous.get("storage_episodes"),
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(manifest, indent=1))
        tmp.replace(path)

    def consolidate(self) -> int:
        """Rebuild ``storage/`` from every complete episode; returns its length."""
        from torchrl.data import LazyMemmapStorage

        indices = self.completed()
        if not indices:
            raise ValueError(f"{self.root} holds no complete episode to consolidate.")
        data = torch.cat([load_episode(self.root, i).to_tensordict() for i in indices], dim=0)
        data, vocabularies = _encode_strings(data)
        (self.root / _STRINGS).write_text(json.dumps(vocabularies))
        storage_dir = self.root / _STORAGE
        if storage_dir.exists():
            shutil.rmtree(storage_dir)
        scratch = self.root / (_STORAGE + ".scratch")
        if scratch.exists():
            shutil.rmtree(scratch)
        storage = LazyMemmapStorage(data.shape[0], scratch_dir=scratch)
        storage.set(torch.arange(data.shape[0]), data)
        storage.dumps(storage_dir)
        del storage
        shutil.rmtree(scratch, ignore_errors=True)
        self._write_manifest(storage_episodes=indices)
        return data.shape[0]


def read_manifest(root: str | Path) -> dict:
    """The manifest of a demo directory.

    Raises:
        FileNotFoundError: when ``root`` is not a demo directory.
    """
    path = Path(root) / _MANIFEST
    if not path.exists():
        raise FileNotFoundError(
            f"{root} is not a demo directory (no {_MANIFEST}); create one with `talker-rl collect --out {root}`."
        )
    return json.loads(path.read_text())


def load_episode(root: str | Path, index: int) -> TensorDict:
    """One stored episode as a (memory-mapped) TensorDict ``[T]``.

    Raises:
        FileNotFoundError: when the episode is not on disk.
    """
    path = _episode_dir(Path(root), index)
    if not path.is_dir():
        raise FileNotFoundError(f"episode {index} is not stored under {root} ({path} is missing).")
    return TensorDict.load_memmap(path)


def iter_episodes(root: str | Path) -> Iterator[TensorDict]:
    for record in read_manifest(root)["episodes"]:
        yield load_episode(root, record["index"])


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
            of this length with :class:`~torchrl.data.SliceSampler` (keyed by
            ``"episode"``, never crossing episodes).
        sampler_factory (callable, optional): build another sampler instead.

    Returns:
        The replay buffer over ``root/storage`` (memory-mapped: nothing is
        copied into RAM until sampled), whose :class:`DecodeStrings`
        transform restores the string columns on every read.

    Raises:
        FileNotFoundError: when ``root`` is not a demo directory.
        RuntimeError: when the storage is missing or older than the episodes
            (an interrupted collection): rerun the same collect command.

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
    length = sum(r["steps"] for r in manifest["episodes"])
    storage = LazyMemmapStorage(length)
    storage.loads(root / _STORAGE)
    sampler = None
    if sampler_factory is not None:
        sampler = sampler_factory()
    elif slice_len is not None:
        sampler = SliceSampler(slice_len=int(slice_len), traj_key=EPISODE_KEY, strict_length=False)
    vocabularies = json.loads((root / _STRINGS).read_text()) if (root / _STRINGS).exists() else {}
    kwargs = {"storage": storage, "batch_size": batch_size, "transform": DecodeStrings(vocabularies)}
    if sampler is not None:
        kwargs["sampler"] = sampler
    return TensorDictReplayBuffer(**kwargs)
