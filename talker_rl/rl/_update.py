"""The GRPO update of one iteration: advantages on whole groups, a replay buffer, epochs of minibatches.

:func:`decision_buffer` stores an iteration's decision rows in a torchrl
:class:`~torchrl.data.ReplayBuffer` over a :class:`~torchrl.data.LazyTensorStorage`
with a :class:`~torchrl.data.replay_buffers.SamplerWithoutReplacement`
drawing from a given ``torch.Generator``: iterating the buffer is one epoch
over every decision in a random order, and the generator's state (saved in
the training checkpoint) makes the minibatches reproducible.
:func:`grpo_update` computes the group-relative advantages on the whole
iteration first (:class:`~talker_rl.objectives.GroupRelativeAdvantage`: a
group's advantage needs all of its trajectories, so it cannot be a
per-sample buffer transform), then runs ``epochs`` passes of
:class:`~talker_rl.objectives.GRPOLoss` + clipped AdamW steps over the buffer.

All-equal rewards in a group (all episodes succeed, or all fail): the
advantages of its decisions are exactly 0, so their clipped-surrogate term is
0 and only the KL anchor acts on them; ``zero_variance_fraction`` counts
them (1.0 when no group carries a learning signal; the optimizer still steps,
on the KL term alone). A non-finite reward raises a ``ValueError`` before any
step.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["decision_buffer", "grpo_update", "UPDATE_METRICS"]

#: Metrics returned by :func:`grpo_update` (means over the minibatches of every epoch).
UPDATE_METRICS = (
    "loss_objective", "loss_kl_to_ref", "clip_fraction", "kl_to_ref", "ess", "group_reward_std",
    "zero_variance_fraction", "grad_norm",
)


def decision_buffer(decisions: TensorDictBase, *, batch_size: int, generator: torch.Generator | None = None):
    """A replay buffer holding ``decisions`` ``[D]``; iterating it is one shuffled epoch of ``batch_size`` minibatches.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rb = decision_buffer(TensorDict({"x": torch.arange(5)}, [5]), batch_size=2,
        ...                      generator=torch.Generator().manual_seed(0))
        >>> sorted(int(x) for batch in rb for x in batch["x"])
        [0, 1, 2, 3, 4]
    """
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers import SamplerWithoutReplacement

    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}.")
    size = decisions.batch_size.numel()
    if decisions.batch_dims != 1 or size == 0:
        raise ValueError(f"decisions must be a non-empty [D] TensorDict, got batch size {tuple(decisions.batch_size)}.")
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(size),
        sampler=SamplerWithoutReplacement(drop_last=False),
        batch_size=int(batch_size),
        generator=generator,
    )
    buffer.extend(decisions)
    return buffer


def grpo_update(
    loss_module,
    optimizer: torch.optim.Optimizer,
    decisions: TensorDictBase,
    *,
    epochs: int = 1,
    batch_size: int = 64,
    generator: torch.Generator | None = None,
    grad_clip: float = 1.0,
    advantage=None,
    device: torch.device | str | None = None,
    distributed=None,
    ddp_module=None,
) -> dict[str, float]:
    """Advantages, then ``epochs`` passes of minibatch GRPO steps over the iteration's decisions.

    Args:
        loss_module (GRPOLoss): the loss (its actor shares the optimizer's parameters).
        optimizer (torch.optim.Optimizer): steps the actor's parameters.
        decisions (TensorDictBase): ``[D]`` rows of :func:`~talker_rl.rl.collect_groups`.

    Keyword Args:
        epochs (int): passes over the decisions. Default 1.
        batch_size (int): decisions per minibatch (one optimizer step each). Default 64.
        generator (torch.Generator, optional): the buffer sampler's generator.
        grad_clip (float): gradient-norm clipping (0: none). Default 1.0.
        advantage (GroupRelativeAdvantage, optional): default ``GroupRelativeAdvantage()``.
        device (torch.device or str, optional): where each minibatch goes
            (the loss's device; the buffer stays where the decisions are). Default: not moved.
        distributed (DistributedContext, optional): under ``torchrun``
            (:func:`talker_rl.distributed.init_distributed`): every rank holds
            the same ``decisions`` (the iteration's, gathered) and the same
            ``generator`` state, so all draw the same minibatches; each rank
            computes the loss of its contiguous shard of every minibatch,
            weighted by ``world_size * shard_rows / minibatch_rows`` (the
            loss is a mean over rows: the all-reduced gradient is that of the
            whole minibatch, exactly so when every row has a ratio token, as
            every collected decision does). A rank whose shard is empty (a last minibatch
            smaller than the world) joins the reduction with weight 0.
        ddp_module (DistributedDataParallel): with ``distributed``, the
            loss wrapped as ``DistributedDataParallel(LossForDDP(loss_module))``
            (built once by the caller: its construction is collective).

    Returns:
        dict: the means of :data:`UPDATE_METRICS` over every minibatch, plus
        ``optim_steps``.

    Raises:
        ValueError: for ``epochs < 1`` or ``batch_size < 1``, a non-finite
            reward or a group of one trajectory; ``distributed`` of several
            ranks without ``ddp_module``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from talker_rl.objectives import GRPOLoss
        >>> table = torch.nn.Parameter(torch.zeros(1, 2))  # one token, 2 choices
        >>> actor = TensorDictModule(lambda obs: table.expand(obs.shape[0], 1, 2), ["obs"], [("vla_action", "logits")])
        >>> actor.table = table
        >>> loss = GRPOLoss(actor, beta=0.0)
        >>> rows = TensorDict({"obs": torch.zeros(4, 1), "vla_action": {"tokens": torch.tensor([[1], [0], [1], [0]]),
        ...     "log_probs": torch.full((4, 1), -0.6931)}, "group_id": torch.zeros(4, 1, dtype=torch.long),
        ...     "collector": {"traj_ids": torch.arange(4)}, "next": {"reward": torch.tensor([[1.0], [0.0], [1.0], [0.0]])}},
        ...     batch_size=[4])
        >>> metrics = grpo_update(loss, torch.optim.SGD([table], lr=1.0), rows, batch_size=4)
        >>> bool(table[0, 1] > table[0, 0]), metrics["zero_variance_fraction"]
        (True, 0.0)
    """
    from talker_rl.objectives import GroupRelativeAdvantage

    if int(epochs) < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}.")
    sharded = distributed is not None and distributed.enabled
    if sharded and ddp_module is None:
        raise ValueError(
            f"distributed has world size {distributed.world_size} but ddp_module is None: pass "
            "ddp_module=DistributedDataParallel(LossForDDP(loss_module)) (talker_rl.distributed.LossForDDP)."
        )
    advantage = GroupRelativeAdvantage() if advantage is None else advantage
    decisions = advantage(decisions)
    buffer = decision_buffer(decisions, batch_size=batch_size, generator=generator)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    sums: dict[str, float] = {}
    steps = 0
    for _ in range(int(epochs)):
        for batch in buffer:
            weight = None
            if sharded:
                rows = int(batch.batch_size[0])
                mine = torch.tensor_split(torch.arange(rows), distributed.world_size)[distributed.rank]
                weight = distributed.world_size * mine.numel() / rows
                if mine.numel() == 0:  # every rank must join the gradient all-reduce
                    mine, weight = torch.arange(1), 0.0
                batch = batch[mine]
            if device is not None:
                batch = batch.to(device, non_blocking=True)
            out = (ddp_module if sharded else loss_module)(batch)
            total = out["loss_objective"] + out["loss_kl_to_ref"]
            if weight is not None:
                total = total * weight
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(params, float(grad_clip) if grad_clip > 0 else float("inf"))
            optimizer.step()
            steps += 1
            values = {k: float(out[k].detach()) for k in UPDATE_METRICS if k != "grad_norm"}
            values["grad_norm"] = float(grad_norm)
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + v
    metrics = {k: sums[k] / max(steps, 1) for k in UPDATE_METRICS}
    if sharded:  # the ranks' shard metrics, averaged (the same steps and gradient norm on every rank)
        summed = distributed.all_reduce_sum(torch.tensor([metrics[k] for k in UPDATE_METRICS], dtype=torch.float64))
        metrics = {k: float(v) / distributed.world_size for k, v in zip(UPDATE_METRICS, summed)}
    metrics["optim_steps"] = steps
    return metrics
