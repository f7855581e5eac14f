"""Multi-process training with ``torchrun``: the process group, the rank's device, exact DDP loss weights.

``torchrun --nproc_per_node N talker-rl train-sft ...`` starts ``N`` processes
with the environment variables ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK``
(and ``MASTER_ADDR`` / ``MASTER_PORT``). :func:`init_distributed` reads them,
joins the process group (``nccl`` on CUDA, ``gloo`` on CPU) and returns a
:class:`DistributedContext`: the rank, the world size and this rank's device
(``cuda:LOCAL_RANK`` on a CUDA machine). Without those variables it returns
the single-process context (rank 0 of 1) and starts nothing, so every command
runs unchanged without ``torchrun``.

Global batches: ``--batch-size`` is the number of samples of one optimizer
step over every rank and micro-batch. Every rank draws the same global batch
indices from the same seeded generator and keeps its own disjoint shard
(:func:`shard_slice`); it splits its shard into ``--grad-accum-steps``
micro-batches. The data of a step therefore do not depend on the world size
or on the accumulation, and neither does the sampler state a checkpoint
saves: a run resumes with another world size.

Exact gradients (:func:`token_weights`): :class:`~talker_rl.objectives.MaskedBCLoss`
averages each term over its supervised tokens, and their number differs
between shards (padded chunk steps at an episode's end, caption lengths).
DDP averages the ranks' gradients and accumulation adds the micro-batches'
ones, so each micro-batch's term is weighted by its share of the global token
count (``world_size * n_micro / N_global``): the sum is then the gradient of
the global batch's token mean, as in one process with the whole batch (equal
up to the order of the floating-point sums).

Examples:
    >>> ctx = init_distributed("cpu", environ={})
    >>> ctx.rank, ctx.world_size, ctx.is_main, ctx.enabled, ctx.device
    (0, 1, True, False, device(type='cpu'))
    >>> shard_slice(8, rank=1, world_size=2)
    slice(4, 8, None)
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from talker_rl._device import resolve_device

__all__ = [
    "DistributedContext",
    "init_distributed",
    "shard_slice",
    "token_counts",
    "token_weights",
    "LossForDDP",
]

_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK")


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a ``torchrun`` job (rank 0 of 1 without one).

    Attributes:
        rank (int): global rank. world_size (int): processes in the job.
        local_rank (int): rank on this node (picks ``cuda:local_rank``).
        device (torch.device): the device this rank trains on.
        backend (str or None): ``"nccl"``, ``"gloo"`` or None (one process).
        owns_group (bool): whether :func:`init_distributed` created the process
            group (then :meth:`close` destroys it).
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        """Whether several processes train together."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the only one that writes logs, checkpoints and the policy."""
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every rank (no-op in one process)."""
        if self.enabled:
            torch.distributed.barrier()

    def all_reduce_sum(self, values: torch.Tensor) -> torch.Tensor:
        """The elementwise sum of ``values`` over the ranks (``values`` itself in one process)."""
        if not self.enabled:
            return values
        values = values.detach().to(self.device, torch.float64).clone()
        torch.distributed.all_reduce(values)
        return values.cpu()

    def close(self) -> None:
        """Leave the process group if :func:`init_distributed` created it."""
        if self.owns_group and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _env_int(environ: Mapping[str, str], name: str) -> int:
    value = environ[name]
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"the environment variable {name}={value!r} is not an integer; launch with torchrun.") from None


def init_distributed(device: str | torch.device | None = "auto", *, environ: Mapping[str, str] | None = None,
                     argument: str = "--device") -> DistributedContext:
    """Join the ``torchrun`` process group when launched by it; resolve this rank's device.

    Args:
        device: ``--device`` (see :func:`talker_rl._device.resolve_device`).
            Under ``torchrun`` on CUDA, ``auto`` / ``cuda`` become
            ``cuda:LOCAL_RANK`` (one GPU per process).

    Keyword Args:
        environ (Mapping, optional): the environment to read (default ``os.environ``).
        argument (str): the flag's name in error messages.

    Returns:
        DistributedContext: rank 0 of 1 on ``device`` without ``torchrun``.

    Raises:
        ValueError: for a device this machine lacks (from ``resolve_device``),
            partial or inconsistent torchrun variables (``RANK`` without
            ``WORLD_SIZE``, ``RANK >= WORLD_SIZE``), a ``cuda:N`` device under
            torchrun other than ``cuda:LOCAL_RANK``, or more local ranks than GPUs.

    Examples:
        >>> init_distributed("cpu", environ={"RANK": "0"})
        Traceback (most recent call last):
        ...
        ValueError: torchrun variables incomplete: RANK is set but WORLD_SIZE, LOCAL_RANK are not; launch with torchrun (which sets all three) or unset them.
    """
    environ = os.environ if environ is None else environ
    resolved = resolve_device(device, argument=argument)
    present = [name for name in _ENV if name in environ]
    if not present or (set(present) == {"WORLD_SIZE"} and environ["WORLD_SIZE"] == "1"):
        return DistributedContext(device=resolved)
    missing = [name for name in _ENV if name not in environ]
    if missing:
        raise ValueError(
            f"torchrun variables incomplete: {', '.join(present)} {'is' if len(present) == 1 else 'are'} set but "
            f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} not; launch with torchrun (which sets all "
            "three) or unset them."
        )
    rank, world, local = (_env_int(environ, name) for name in _ENV)
    if world < 1 or not 0 <= rank < world or local < 0:
        raise ValueError(f"inconsistent torchrun variables RANK={rank}, WORLD_SIZE={world}, LOCAL_RANK={local}: "
                         "need 0 <= RANK < WORLD_SIZE and LOCAL_RANK >= 0.")
    if resolved.type == "cuda":
        count = torch.cuda.device_count()
        if local >= count:
            raise ValueError(
                f"LOCAL_RANK={local} but this node has {count} CUDA device(s): start at most {count} processes per "
                f"node (torchrun --nproc_per_node {count}) or pass {argument} cpu."
            )
        if resolved.index is not None and resolved.index != local:
            raise ValueError(
                f"{argument}={device!r} under torchrun: each process uses the GPU of its LOCAL_RANK "
                f"(this one: cuda:{local}); pass {argument} cuda (or auto)."
            )
        resolved = torch.device("cuda", local)
        torch.cuda.set_device(resolved)
    if world == 1:
        return DistributedContext(rank=rank, world_size=1, local_rank=local, device=resolved)
    backend = "nccl" if resolved.type == "cuda" else "gloo"
    owns = not torch.distributed.is_initialized()
    if owns:
        torch.distributed.init_process_group(backend=backend, rank=rank, world_size=world)
    elif torch.distributed.get_world_size() != world or torch.distributed.get_rank() != rank:
        raise ValueError(
            f"a process group of world size {torch.distributed.get_world_size()} (rank "
            f"{torch.distributed.get_rank()}) is already initialised, but RANK={rank}, WORLD_SIZE={world}."
        )
    else:
        backend = torch.distributed.get_backend()
    return DistributedContext(rank=rank, world_size=world, local_rank=local, device=resolved, backend=backend,
                              owns_group=owns)


def shard_slice(total: int, *, rank: int, world_size: int, what: str = "batch_size") -> slice:
    """The rows of ``rank``'s disjoint shard of ``total`` rows.

    Raises:
        ValueError: when ``total`` is not a multiple of ``world_size`` (the
            shards would differ in size; the message names the fix).

    Examples:
        >>> shard_slice(6, rank=0, world_size=3), shard_slice(6, rank=2, world_size=3)
        (slice(0, 2, None), slice(4, 6, None))
        >>> shard_slice(5, rank=0, world_size=2)
        Traceback (most recent call last):
        ...
        ValueError: batch_size=5 is not a multiple of 2 (the shards must have equal sizes): pass a multiple of 2, e.g. 6.
    """
    if total % world_size:
        raise ValueError(
            f"{what}={total} is not a multiple of {world_size} (the shards must have equal sizes): pass a multiple "
            f"of {world_size}, e.g. {(total // world_size + 1) * world_size}."
        )
    size = total // world_size
    return slice(rank * size, (rank + 1) * size)


def token_counts(loss_fn, batch) -> dict[str, torch.Tensor]:
    """The supervised-token count of each term of a :class:`~talker_rl.objectives.MaskedBCLoss` on ``batch``.

    Read from the data alone (before any forward), with the loss's keys:
    ``loss_action`` counts the unpadded action tokens and the separators,
    ``loss_text`` the evidence tokens (text schemes), ``loss_call`` one per
    sample, ``loss_target`` the rows with a finite target pixel. They equal the
    loss's ``num_action_tokens`` / ``num_text_tokens`` / ``num_target_rows``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from talker_rl.objectives import MaskedBCLoss
        >>> from talker_rl.modules import InContextVLA
        >>> policy = InContextVLA(action_dim=2, chunk_size=2, hidden_size=32, num_layers=1, num_heads=2)
        >>> batch = TensorDict({"vla_action": {"tokens": torch.zeros(2, 2, 2, dtype=torch.long)},
        ...                     "action_is_pad": torch.tensor([[False, True], [False, False]])}, [2])
        >>> {k: int(v) for k, v in token_counts(MaskedBCLoss(policy, use_text_logits=False), batch).items()}
        {'loss_action': 6}
    """
    from talker_rl.schema import SEGMENT_EVIDENCE, SEGMENT_SEPARATOR

    keys = loss_fn.tensor_keys
    target = batch.get(keys.action_target)
    is_pad = batch.get(keys.action_is_pad, None)
    if is_pad is None:
        actions = torch.tensor(target.numel())
    else:
        actions = (~is_pad.bool()).sum() * target.shape[-1]
    counts = {"loss_action": actions}
    if loss_fn.use_text_logits:
        mask = batch.get(keys.label_mask).bool()[..., 1:]
        segments = batch.get(keys.segment_ids)[..., 1:]
        counts["loss_action"] = actions + (mask & (segments == SEGMENT_SEPARATOR)).sum()
        if loss_fn.supervises_text:
            counts["loss_text"] = (mask & (segments == SEGMENT_EVIDENCE)).sum()
    if getattr(loss_fn, "call_coef", 0.0) > 0:
        counts["loss_call"] = torch.tensor(target.shape[:-2].numel())
    if getattr(loss_fn, "target_coef", 0.0) > 0:  # the rows with a finite target pixel
        pixels = batch.get(keys.target_pixels)[..., loss_fn.target_slot, :]
        counts["loss_target"] = torch.isfinite(pixels).all(-1).sum()
    return {k: v.detach().cpu().long() for k, v in counts.items()}


def token_weights(counts: list[dict[str, torch.Tensor]], ctx: DistributedContext) -> list[dict[str, float]]:
    """The weight of each loss term of each local micro-batch, for an exact global token mean.

    Args:
        counts: :func:`token_counts` of this rank's micro-batches.
        ctx: the run's :class:`DistributedContext` (its world size averages
            the ranks' gradients).

    Returns:
        per micro-batch, ``{term: world_size * n_term / N_term}`` with
        ``N_term`` the count over every micro-batch of every rank (all-reduced);
        ``1 / len(counts)`` for each term when all counts are equal; 0 for a
        term no rank supervises.

    Examples:
        >>> counts = [{"loss_action": torch.tensor(6)}, {"loss_action": torch.tensor(2)}]
        >>> token_weights(counts, DistributedContext())
        [{'loss_action': 0.75}, {'loss_action': 0.25}]
    """
    names = list(counts[0])
    local = torch.tensor([[float(c[name]) for name in names] for c in counts], dtype=torch.float64)
    totals = ctx.all_reduce_sum(local.sum(0))
    weights = []
    for row in local:
        weights.append({
            name: float(ctx.world_size * row[i] / totals[i]) if float(totals[i]) > 0 else 0.0
            for i, name in enumerate(names)
        })
    return weights


class LossForDDP(torch.nn.Module):
    """A loss module as :class:`~torch.nn.parallel.DistributedDataParallel` can wrap it.

    DDP's hooks reduce the gradients only for a forward that ran through the
    DDP wrapper, and it looks for the output tensors in plain containers: the
    forward returns the loss's ``TensorDict`` as a ``dict``. Its parameters
    are the loss's (those of the policy).

    Examples:
        >>> loss = LossForDDP(torch.nn.Linear(2, 1))
        >>> sorted(loss(torch.zeros(1, 2)))
        ['output']
    """

    def __init__(self, loss_fn: torch.nn.Module) -> None:
        super().__init__()
        self.loss_fn = loss_fn

    def forward(self, *args, **kwargs) -> dict:
        out = self.loss_fn(*args, **kwargs)
        if isinstance(out, torch.Tensor):
            return {"output": out}
        return dict(out.items())
