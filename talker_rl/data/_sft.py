"""SFT data: a TorchRL replay buffer over the demo storage that yields training samples.

:func:`make_sft_buffer` returns an :class:`SFTDataset`: the
:class:`~torchrl.data.TensorDictReplayBuffer` of :func:`~talker_rl.data.load_demos`
(the memory-mapped storage: nothing is loaded into RAM until a row is
sampled) and a :class:`~torchrl.envs.transforms.Compose` of torchrl transforms
applied to every sample, so that every ``sample()`` is a batch ready for a
teacher-forced loss (the transforms run after the buffer's own, because they
read the storage ``"index"`` that ``TensorDictReplayBuffer.sample`` writes):

1. :class:`~talker_rl.data.DecodeStrings` (already there): instructions and captions back as strings.
2. :class:`GatherActionChunks`: the action chunk of ``chunk_size`` steps that
   starts at each sampled step, ``("vla_action", "chunk")`` ``[B, H, A]``, and
   ``action_is_pad`` ``[B, H]``. Chunks never cross an episode: they are
   computed once with torchrl's :class:`~torchrl.envs.transforms.ActionChunkTransform`
   over the action and episode columns only (``N x H x A`` floats; no image is read).
3. ``relative_actions`` only (a :class:`~talker_rl.modules.RelativeActionChunk`,
   the policy's ``relative_actions``): the chunk relative to the row's own
   state, ``("relative_action", "chunk")``; the tokens then encode it and
   ``("vla_action", "chunk")`` stays the demos' absolute chunk.
   :class:`~torchrl.envs.transforms.ActionTokenizerTransform`: the target
   bins ``("vla_action", "tokens")`` ``[B, H, A]``.
4. ``captions="none"`` only: :class:`BlankCaptions` (plain behaviour cloning).
5. ``augment`` (optional): an image augmentation transform.
6. ``transforms``: whatever the caller appends, typically
   :class:`~talker_rl.modules.PromptTransform` (prompt building).

Sampling is uniform with replacement over every demo step and draws from the
buffer's own ``torch.Generator`` (``generator=``), so saving
``generator.get_state()`` with a checkpoint and restoring it gives the same
batches again: resumption is exact.

Prefetching (``prefetch=1``, off by default): the replay buffer samples the
next batch (index draw, memory-mapped read, string decoding) in a background
thread while the caller trains on the current one; the SFT transforms still
run in the calling thread. The batches are the same as without prefetching
(one prefetch thread draws the indices from the generator in order), but
the generator runs one draw ahead of the batches consumed, so for an exact
resume save :meth:`SFTDataset.generator_state` (the state before the next
batch's draw), not ``generator.get_state()``. Refused (``ValueError``):
``prefetch > 1`` (several threads would draw from one generator in an
unreproducible order) and an ``augment`` transform drawing from the same
generator (its draws in the calling thread would interleave with the
prefetch thread's in an unreproducible order; give it its own generator).
"""
from __future__ import annotations

import collections
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = [
    "GatherActionChunks",
    "BlankCaptions",
    "SFTDataset",
    "make_sft_buffer",
    "storage_column",
    "has_captions",
    "teacher_forced_accuracy",
]


def storage_column(buffer, key: NestedKey) -> torch.Tensor:
    """One column of a replay buffer's storage (``[N, ...]``), read without touching the others.

    Raises:
        KeyError: when the storage has no such column.
    """
    storage = buffer.storage
    data = getattr(storage, "_storage", None)  # the memory-mapped TensorDict of a TensorStorage
    length = len(storage)
    if isinstance(data, TensorDictBase):
        value = data.get(key, None)
        if value is None:
            raise KeyError(f"the demo storage has no column {key!r}; available: {list(data.keys(True, True))}.")
        return torch.as_tensor(value[:length]).clone()
    # any other storage: read the rows in bounded chunks
    parts = [buffer[torch.arange(i, min(i + 4096, length))].get(key) for i in range(0, length, 4096)]
    return torch.cat(parts)


def has_captions(buffer) -> bool:
    """Whether the demos behind ``buffer`` carry a caption column (they were annotated)."""
    decode = buffer._transform[0] if len(buffer._transform) else None
    names = getattr(decode, "vocabularies", {})
    caption = schema.CAPTION_KEY if isinstance(schema.CAPTION_KEY, str) else "/".join(schema.CAPTION_KEY)
    return caption in names


class GatherActionChunks(Transform):
    """Write the action chunk starting at each sampled storage row (a replay-buffer transform).

    Args:
        chunks (Tensor): ``[N, H, A]``, chunk of every storage row.
        is_pad (Tensor): ``[N, H]``, padded steps past the episode's end.

    Keyword Args:
        index_key (NestedKey): the sampled storage indices (written by
            :class:`~torchrl.data.TensorDictReplayBuffer`). Defaults to ``"index"``.
        chunk_key, is_pad_key (NestedKey): output keys. Default to the torchrl VLA schema keys.

    Raises:
        ValueError: when the two tables disagree.

    Examples:
        >>> t = GatherActionChunks(torch.arange(12.).reshape(3, 2, 2), torch.tensor([[0, 0], [0, 1], [1, 1]]).bool())
        >>> out = t(TensorDict({"index": torch.tensor([1, 0])}, batch_size=[2]))
        >>> out["vla_action", "chunk"][0].tolist(), out["action_is_pad"][0].tolist()
        ([[4.0, 5.0], [6.0, 7.0]], [False, True])
    """

    def __init__(
        self,
        chunks: torch.Tensor,
        is_pad: torch.Tensor,
        *,
        index_key: NestedKey = "index",
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        is_pad_key: NestedKey = schema.ACTION_IS_PAD_KEY,
    ) -> None:
        if chunks.ndim != 3 or tuple(is_pad.shape) != tuple(chunks.shape[:2]):
            raise ValueError(
                f"chunks must be [N, H, A] and is_pad [N, H], got {tuple(chunks.shape)} and {tuple(is_pad.shape)}."
            )
        super().__init__(in_keys=[index_key], out_keys=[chunk_key, is_pad_key])
        self.chunks = chunks
        self.is_pad = is_pad.bool()
        self.index_key, self.chunk_key, self.is_pad_key = index_key, chunk_key, is_pad_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.index_key, None)
        if index is None:
            raise KeyError(
                f"{type(self).__name__}: {self.index_key!r} is missing; sample from a TensorDictReplayBuffer "
                "(it writes the storage indices) or pass index_key=..."
            )
        index = index.long()
        tensordict.set(self.chunk_key, self.chunks[index])
        tensordict.set(self.is_pad_key, self.is_pad[index])
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class BlankCaptions(Transform):
    """Set every caption to ``""`` (plain behaviour cloning on annotated or plain demos).

    Examples:
        >>> out = BlankCaptions()(TensorDict({}, batch_size=[2]))
        >>> out.get("caption").tolist()
        ['', '']
    """

    def __init__(self, caption_key: NestedKey = schema.CAPTION_KEY) -> None:
        super().__init__(in_keys=[], out_keys=[caption_key])
        self.caption_key = caption_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        count = int(tensordict.batch_size.numel())
        blank = NonTensorStack(*[""] * count)
        tensordict.set(self.caption_key, blank.reshape(tensordict.batch_size) if tensordict.ndim != 1 else blank)
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class SFTDataset:
    """Training samples drawn from the demo replay buffer, with the SFT transforms applied.

    ``sample()`` draws ``batch_size`` storage rows uniformly with replacement
    from :attr:`buffer` (the :class:`~torchrl.data.TensorDictReplayBuffer` of
    :func:`~talker_rl.data.load_demos`, which writes the storage ``"index"``
    of every row) and applies :attr:`transform` (a
    :class:`~torchrl.envs.transforms.Compose`: chunk gathering, tokenisation,
    caption blanking, augmentation, caller transforms). ``rows(index)`` does
    the same for given rows (full passes over the data).

    Built by :func:`make_sft_buffer`; attributes: ``buffer``, ``transform``,
    ``generator`` (the sampler's RNG: save :meth:`generator_state` for an
    exact resume), ``action_dim``, ``state_dim``, ``has_captions``, ``prefetch``,
    ``batch_size`` (rows of a global batch), ``augment``, ``device`` (where
    the batches go), ``rank`` / ``world_size`` (set by :meth:`shard`).
    """

    def __init__(self, buffer, transform, *, generator, action_dim: int, state_dim: int | None, has_captions: bool,
                 prefetch: int = 0, batch_size: int | None = None, augment=None, device=None):
        self.buffer = buffer
        self.transform = transform
        self.generator = generator
        self.action_dim = int(action_dim)
        self.state_dim = state_dim
        self.has_captions = bool(has_captions)
        self.prefetch = int(prefetch)
        self.batch_size = buffer.batch_size if batch_size is None else int(batch_size)
        self.augment = augment
        self.device = None if device is None else torch.device(device)
        self.rank, self.world_size = 0, 1
        # with prefetching: the generator state before each index draw not yet consumed by sample()
        self._states: collections.deque = collections.deque()
        self._lock = threading.Lock()
        if self.prefetch:
            sampler = buffer.sampler
            draw = sampler.sample

            def recorded(*args, **kwargs):
                with self._lock:
                    self._states.append(self.generator.get_state())
                    return draw(*args, **kwargs)

            sampler.sample = recorded

    def __len__(self) -> int:
        return len(self.buffer)

    def sample(self) -> TensorDictBase:
        """One training batch ``[batch_size]`` (this rank's ``[batch_size / world_size]`` shard after :meth:`shard`)."""
        if self.world_size > 1:
            return self._sample_shard()
        data = self.buffer.sample()
        if self.prefetch:
            with self._lock:
                self._states.popleft()  # the draw of this batch
        return self._to_device(self.transform(data))

    def shard(self, rank: int, world_size: int) -> SFTDataset:
        """Make :meth:`sample` return rank ``rank``'s disjoint shard of each global batch (``torchrun``).

        Every rank draws the same ``batch_size`` indices from its generator
        (seeded alike on every rank, so the generators stay equal) and
        reads, transforms and returns rows ``[rank * b, (rank + 1) * b)``
        with ``b = batch_size / world_size``. The union of the shards is the
        batch one process draws, and the generator state does not depend on
        the world size. An augmentation gets its randomness per batch from a
        seed drawn from that generator plus the rank (its own generator is
        re-seeded), so its draws do not desynchronise the ranks; these are
        other (equally random) shifts than in one process. ``world_size=1``
        restores the plain sampling. Returns ``self``.

        Raises:
            ValueError: when ``batch_size`` is not a multiple of
                ``world_size``, ``rank`` is outside ``[0, world_size)``, with
                prefetching (``prefetch=1``: the prefetch thread samples whole
                batches), or with an augmentation drawing from the sampler's
                generator (give it its own ``torch.Generator``).

        Examples:
            >>> import tempfile
            >>> from torchrl.data.vla import UniformActionTokenizer
            >>> from talker_rl.scripts.collect import CollectConfig, collect
            >>> root = tempfile.mkdtemp()
            >>> _ = collect(CollectConfig(env="testing:point", episodes=2, out=root, image_size=32, logger="none",
            ...                           videos=0), progress=False)
            >>> def rows(rank, world):
            ...     data = make_sft_buffer(root, chunk_size=2, captions="none", batch_size=4,
            ...         generator=torch.Generator().manual_seed(0),
            ...         action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4))
            ...     return data.shard(rank, world).sample()["index"].tolist()
            >>> rows(0, 2) + rows(1, 2) == rows(0, 1)
            True
        """
        from talker_rl.distributed import shard_slice

        rank, world_size = int(rank), int(world_size)
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank={rank}, world_size={world_size}.")
        shard_slice(self.batch_size, rank=rank, world_size=world_size)
        if world_size > 1 and self.prefetch:
            raise ValueError(
                f"prefetch=1 cannot be sharded over {world_size} ranks (the prefetch thread samples whole batches); "
                "pass prefetch=0 (train-sft --prefetch 0) under torchrun."
            )
        if world_size > 1 and getattr(self.augment, "generator", None) is self.generator:
            raise ValueError(
                "an augment transform drawing from the sampler's generator cannot be sharded (its draws would "
                "desynchronise the ranks' generators); give it its own torch.Generator."
            )
        self.rank, self.world_size = rank, world_size
        return self

    def _sample_shard(self) -> TensorDictBase:
        from talker_rl.distributed import shard_slice

        index, _ = self.buffer.sampler.sample(self.buffer.storage, self.batch_size)
        generator = getattr(self.augment, "generator", None)
        if generator is not None:
            seed = int(torch.randint(2**62, (), generator=self.generator))
            generator.manual_seed(seed + self.rank)
        return self.rows(torch.as_tensor(index)[shard_slice(self.batch_size, rank=self.rank, world_size=self.world_size)])

    def _to_device(self, data: TensorDictBase) -> TensorDictBase:
        if self.device is None or self.device.type == "cpu":  # the storage's rows are CPU tensors already
            return data
        return data.to(self.device, non_blocking=True)

    def generator_state(self) -> torch.Tensor:
        """The generator state that replays the next batch (save it for an exact resume).

        Without prefetching, ``generator.get_state()``; with it, the state
        recorded before the draw of the prefetched (not yet returned) batch.
        Restore it with ``generator.set_state`` on a fresh dataset before its
        first ``sample()``.
        """
        with self._lock:
            return self._states[0].clone() if self._states else self.generator.get_state()

    def rows(self, index: torch.Tensor) -> TensorDictBase:
        """The training samples of storage rows ``index`` ``[n]``."""
        data = self.buffer[index]
        data.set("index", torch.as_tensor(index))
        return self._to_device(self.transform(data))


def make_sft_buffer(
    demos: str | Path,
    *,
    chunk_size: int,
    action_tokenizer,
    batch_size: int,
    generator: torch.Generator | None = None,
    captions: Literal["demos", "none"] = "demos",
    augment: Transform | None = None,
    transforms: Sequence[Transform] = (),
    prefetch: int = 0,
    device: torch.device | str | None = None,
    relative_actions: Transform | None = None,
) -> SFTDataset:
    """The SFT dataset over a demo directory's replay buffer (see the module docstring).

    Args:
        demos: a directory written by ``talker-rl collect`` or :func:`~talker_rl.data.annotate_demos`.

    Keyword Args:
        chunk_size (int): actions per training target ``H``.
        action_tokenizer (UniformActionTokenizer): bins of the targets (the policy's).
        batch_size (int): rows per ``sample()``.
        generator (torch.Generator, optional): the sampler's RNG (exact resume:
            save its state). Defaults to a fresh generator seeded with 0.
        captions (str): ``"demos"``: the demos' captions (annotated demos
            required, see Raises); ``"none"``: every caption ``""`` (plain BC).
        augment (Transform, optional): image augmentation applied to every sample.
        transforms (sequence of Transform): appended last (e.g. ``PromptTransform``).
        prefetch (int): ``1``: the replay buffer samples the next batch in a
            background thread (``TensorDictReplayBuffer(prefetch=1)``); ``0``
            (default): no prefetching. The batches are the same either way;
            see the module docstring for resuming with it.
        device (torch.device or str, optional): where ``sample()`` and
            ``rows()`` put the batches (the policy's device). Defaults to
            None: left on the CPU, where the storage is.
        relative_actions (RelativeActionChunk, optional): tokenize the chunk
            relative to each row's state (the policy's ``relative_actions``,
            None for a policy of absolute actions). Defaults to None.

    Returns:
        An :class:`SFTDataset`.

    Raises:
        FileNotFoundError, RuntimeError: from :func:`~talker_rl.data.load_demos`.
        ValueError: for ``chunk_size < 1``, ``batch_size < 1``, an action
            tokenizer whose ``action_dim`` differs from the demos', or
            ``captions="demos"`` on demos without captions; ``prefetch`` not
            0 or 1, or ``prefetch=1`` with an ``augment`` that draws from
            ``generator`` (both break the reproducibility of the batches).

    Examples:
        >>> import tempfile
        >>> from torchrl.data.vla import UniformActionTokenizer
        >>> from talker_rl.scripts.collect import CollectConfig, collect
        >>> root = tempfile.mkdtemp()
        >>> _ = collect(CollectConfig(env="testing:point", episodes=2, out=root, image_size=32, logger="none",
        ...                           videos=0), progress=False)
        >>> data = make_sft_buffer(root, chunk_size=4, captions="none", batch_size=3,
        ...                        action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4))
        >>> batch = data.sample()
        >>> batch["vla_action", "tokens"].shape, batch["action_is_pad"].shape, batch.get("caption").tolist()
        (torch.Size([3, 4, 4]), torch.Size([3, 4]), ['', '', ''])
    """
    from torchrl.envs.transforms import ActionChunkTransform, ActionTokenizerTransform, Compose

    from talker_rl.data._demos import EPISODE_KEY, load_demos

    if int(chunk_size) < 1 or int(batch_size) < 1:
        raise ValueError(f"chunk_size and batch_size must be >= 1, got {chunk_size} and {batch_size}.")
    if captions not in ("demos", "none"):
        raise ValueError(f"Unknown captions {captions!r}. Available: ['demos', 'none'].")
    if int(prefetch) not in (0, 1):
        raise ValueError(
            f"prefetch must be 0 or 1, got {prefetch}: with more prefetch threads the batches would be drawn from the "
            "sampler's generator in an unreproducible order (no exact resume). Use prefetch=1."
        )
    if int(prefetch) and augment is not None and generator is not None and getattr(augment, "generator", None) is generator:
        raise ValueError(
            "prefetch=1 with an augment transform drawing from the sampler's generator: the prefetch thread's index "
            "draws and the augmentation's draws would interleave in an unreproducible order. Give the augmentation "
            "its own torch.Generator, or pass prefetch=0."
        )
    buffer = load_demos(demos, batch_size=int(batch_size))
    captioned = has_captions(buffer)
    if captions == "demos" and not captioned:
        raise ValueError(
            f"the demos in {str(demos)!r} have no captions, so an In-Context policy would silently train as plain "
            "behaviour cloning. Annotate them first (`talker-rl data-engine --demos DIR --write-to OUT`, or "
            "talker_rl.data.annotate_demos) and train on OUT, or pass captions='none' (train-sft --evidence none) "
            "to train plain BC on purpose."
        )
    actions = storage_column(buffer, schema.ACTION_KEY).float()
    episodes = storage_column(buffer, EPISODE_KEY).reshape(-1)
    try:
        state_dim = int(storage_column(buffer, schema.STATE_KEY).shape[-1])
    except KeyError:
        state_dim = None
    dim = getattr(action_tokenizer, "action_dim", None)
    if dim is not None and int(dim) != actions.shape[-1]:
        raise ValueError(
            f"the action tokenizer has action_dim={dim} but the demos' actions have {actions.shape[-1]} dimensions; "
            "build it with the demos' action size."
        )
    steps = actions.shape[0]
    # an episode ends where the next row belongs to another one: chunks stop there
    done = torch.ones(steps, 1, dtype=torch.bool)
    done[:-1, 0] = episodes[1:] != episodes[:-1]
    chunked = ActionChunkTransform(int(chunk_size))(
        TensorDict({schema.ACTION_KEY: actions, ("next", "done"): done}, batch_size=[steps])
    )
    parts = [GatherActionChunks(chunked.get(schema.ACTION_CHUNK_KEY), chunked.get(schema.ACTION_IS_PAD_KEY))]
    token_source = schema.ACTION_CHUNK_KEY
    if relative_actions is not None:
        if state_dim is None:
            raise ValueError(
                f"relative_actions tokenizes the chunk relative to the state, but the demos in {str(demos)!r} store no "
                f"{schema.STATE_KEY!r}; collect them with the state or train on absolute actions."
            )
        parts.append(relative_actions)
        token_source = relative_actions.out_key
    parts.append(ActionTokenizerTransform(action_tokenizer, in_key=token_source, out_key=schema.ACTION_TOKENS_KEY))
    if captions == "none":
        parts.append(BlankCaptions())
    if augment is not None:
        parts.append(augment)
    parts += list(transforms)
    generator = generator if generator is not None else torch.Generator().manual_seed(0)
    if int(prefetch):
        # load_demos takes no prefetch: the same storage, sampler and transform in a prefetching buffer
        from torchrl.data import TensorDictReplayBuffer

        buffer = TensorDictReplayBuffer(storage=buffer.storage, sampler=buffer.sampler, transform=buffer.transform,
                                        batch_size=int(batch_size), prefetch=int(prefetch))
    buffer.set_rng(generator)
    return SFTDataset(
        buffer, Compose(*parts), generator=generator, action_dim=actions.shape[-1], state_dim=state_dim,
        has_captions=captioned, prefetch=int(prefetch), batch_size=int(batch_size), augment=augment, device=device,
    )


@torch.no_grad()
def teacher_forced_accuracy(policy, loss_fn, dataset, *, batch_size: int) -> dict:
    """Loss and action-token accuracy over every row of an :class:`SFTDataset` (teacher-forced, no sampling).

    Args:
        policy (nn.Module): the trained module (put in eval mode for the pass).
        loss_fn: a :class:`~talker_rl.objectives.MaskedBCLoss` (``reduction="mean"``) over it.
        dataset (SFTDataset): the rows.

    Keyword Args:
        batch_size (int): rows per pass.

    Returns:
        ``{"action_accuracy"}`` over the action tokens and ``{"loss_action"}``
        over the action tokens and separators.
    """
    was_training = policy.training
    policy.eval()
    steps = len(dataset)
    correct = actions = nll = supervised = 0.0
    for start in range(0, steps, batch_size):
        rows = torch.arange(start, min(start + batch_size, steps))
        out = loss_fn(dataset.rows(rows))
        count = float(out["num_action_tokens"])  # action tokens + one separator per row
        nll += float(out["loss_action"]) * count
        supervised += count
        correct += float(out["action_accuracy"]) * (count - rows.numel())
        actions += count - rows.numel()
    policy.train(was_training)
    return {"action_accuracy": correct / max(actions, 1.0), "loss_action": nll / max(supervised, 1.0)}
