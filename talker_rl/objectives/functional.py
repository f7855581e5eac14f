"""Functional core of the GRPO stage (paper Eq. 6-8), on plain tensors.

:func:`group_relative_advantage` normalises trajectory rewards within their
group (Eq. 7); :func:`grpo_objective` is the negative of the clipped,
KL-anchored surrogate of Eq. 8 on per-token log-probabilities. Both are pure
functions without Python branching on tensor values, so they run under
``torch.vmap`` / ``torch.compile`` and can be reused outside
:class:`~talker_rl.objectives.GRPOLoss`.
"""
from __future__ import annotations

from typing import Literal

import torch

__all__ = ["group_statistics", "group_relative_advantage", "grpo_objective", "k3_kl"]


def _check_rewards(rewards: torch.Tensor, group_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(rewards, torch.Tensor) or not rewards.is_floating_point():
        raise TypeError(
            f"rewards must be a floating-point tensor [N] or [N, 1], got "
            f"{getattr(rewards, 'dtype', type(rewards))}. Convert with rewards.float()."
        )
    if not isinstance(group_ids, torch.Tensor) or group_ids.is_floating_point() or group_ids.dtype == torch.bool:
        raise TypeError(
            f"group_ids must be an integer tensor [N], got {getattr(group_ids, 'dtype', type(group_ids))}. "
            f"Give every trajectory of a group the same integer id."
        )
    flat_rewards = rewards.reshape(-1)
    flat_ids = group_ids.reshape(-1)
    if flat_rewards.shape != flat_ids.shape:
        raise ValueError(
            f"rewards and group_ids must hold one value per trajectory, got shapes "
            f"{tuple(rewards.shape)} and {tuple(group_ids.shape)}."
        )
    if not bool(torch.isfinite(flat_rewards).all()):
        bad = (~torch.isfinite(flat_rewards)).nonzero().squeeze(-1).tolist()
        raise ValueError(
            f"rewards must be finite, got NaN or inf at trajectories {bad}. Check the reward "
            f"transform (a NaN success flag or a reward read before the episode ended)."
        )
    return flat_rewards, flat_ids


def group_statistics(rewards: torch.Tensor, group_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean, standard deviation and size of each trajectory's group.

    The standard deviation is the sample one (Bessel-corrected, as
    ``torch.std``), so a group needs at least two trajectories.

    Args:
        rewards (Tensor): one reward per trajectory, float ``[N]`` or ``[N, 1]``.
        group_ids (Tensor): integer ``[N]``; trajectories sampled from the same
            instruction and initial state share an id.

    Returns:
        ``(mean, std, size)``, each ``[N]`` (float, float, int64): the
        statistics of the group each trajectory belongs to.

    Raises:
        TypeError: when ``rewards`` is not floating point or ``group_ids`` not integer.
        ValueError: on mismatched sizes, non-finite rewards, or a group of size 1.

    Examples:
        >>> import torch
        >>> mean, std, size = group_statistics(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.tensor([7, 7, 3, 3]))
        >>> mean.tolist(), [round(s, 4) for s in std.tolist()], size.tolist()
        ([0.5, 0.5, 0.0, 0.0], [0.7071, 0.7071, 0.0, 0.0], [2, 2, 2, 2])
    """
    flat_rewards, flat_ids = _check_rewards(rewards, group_ids)
    _, inverse, counts = torch.unique(flat_ids, return_inverse=True, return_counts=True)
    if bool((counts < 2).any()):
        singles = torch.unique(flat_ids)[counts < 2].tolist()
        raise ValueError(
            f"every group needs at least 2 trajectories for a group-relative advantage, got groups "
            f"of size 1 with ids {singles}. Sample M >= 2 rollouts per initial state (the paper uses M=16)."
        )
    num_groups = counts.numel()
    dtype = flat_rewards.dtype
    sums = torch.zeros(num_groups, dtype=dtype, device=flat_rewards.device).index_add_(0, inverse, flat_rewards)
    means = sums / counts.to(dtype)
    centred = flat_rewards - means[inverse]
    squares = torch.zeros_like(sums).index_add_(0, inverse, centred * centred)
    stds = (squares / (counts - 1).to(dtype)).sqrt()
    return means[inverse], stds[inverse], counts[inverse]


def group_relative_advantage(
    rewards: torch.Tensor, group_ids: torch.Tensor, *, tolerance: float = 1e-6
) -> torch.Tensor:
    """Group-relative advantage ``A_i = (R_i - mean_g) / std_g`` (paper Eq. 7).

    A group whose rewards are all equal (standard deviation at most
    ``tolerance * max(1, |mean|)``, which absorbs float round-off) carries no
    learning signal: its advantages are exactly 0, never ``0 / 0``. Count
    such groups with :func:`group_statistics` (``std`` below the tolerance);
    :class:`~talker_rl.objectives.GroupRelativeAdvantage` writes that
    diagnostic for the loss.

    Args:
        rewards (Tensor): one reward per trajectory, float ``[N]`` or ``[N, 1]``.
        group_ids (Tensor): integer ``[N]``, the group of each trajectory.

    Keyword Args:
        tolerance (float): relative threshold below which a group's standard
            deviation counts as zero. Default ``1e-6``.

    Returns:
        Tensor: the advantages, shaped like ``rewards``.

    Raises:
        TypeError, ValueError: as :func:`group_statistics`.

    Examples:
        >>> import torch
        >>> adv = group_relative_advantage(torch.tensor([1.0, 0.0, 0.0, 1.1, 1.1]), torch.tensor([0, 0, 0, 1, 1]))
        >>> [round(a, 4) for a in adv.tolist()]
        [1.1547, -0.5774, -0.5774, 0.0, 0.0]
    """
    mean, std, _ = group_statistics(rewards, group_ids)
    flat = rewards.reshape(-1)
    flat_zero = std <= tolerance * mean.abs().clamp_min(1.0)
    safe_std = torch.where(flat_zero, torch.ones_like(std), std)
    advantage = torch.where(flat_zero, torch.zeros_like(flat), (flat - mean) / safe_std)
    return advantage.reshape(rewards.shape)


def k3_kl(log_probs: torch.Tensor, ref_log_probs: torch.Tensor) -> torch.Tensor:
    """Per-token k3 estimator of ``KL(pi_theta || pi_ref)``: ``exp(d) - d - 1`` with ``d = ref - lp``.

    Non-negative, zero where the two log-probabilities agree, unbiased under
    samples of ``pi_theta`` (Schulman's "Approximating KL divergence").

    Examples:
        >>> import torch
        >>> [round(v, 4) for v in k3_kl(torch.tensor([-1.0, -2.0]), torch.tensor([-1.0, -1.0])).tolist()]
        [0.0, 0.7183]
    """
    diff = ref_log_probs - log_probs
    return diff.exp() - diff - 1.0


def grpo_objective(
    log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    ref_log_probs: torch.Tensor | None,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    *,
    clip_epsilon: float = 0.2,
    beta: float = 0.01,
    reduction: Literal["mean", "sum", "none"] = "mean",
) -> torch.Tensor:
    """The GRPO loss: the negative of the paper's Eq. 8 objective on token tensors.

    Per token ``-(min(r * A, clip(r, 1 - eps, 1 + eps) * A) - beta * KL)``
    with ``r = exp(lp - old)`` and the k3 estimator
    ``KL = exp(ref - lp) - (ref - lp) - 1`` (:func:`k3_kl`), averaged over the
    masked tokens of each row, then over the rows that hold at least one
    masked token (``reduction="mean"``); ``"sum"`` adds the row means and
    ``"none"`` returns them ``[*B]``. Only ``log_probs`` carries gradients:
    ``old_log_probs``, ``ref_log_probs`` and ``advantages`` are detached.
    Values at masked-out positions are never read (they may be NaN or inf),
    so changing them changes neither the loss nor any gradient.

    Args:
        log_probs (Tensor): current policy, float ``[*B, L]``.
        old_log_probs (Tensor): behaviour policy that sampled the tokens, ``[*B, L]``.
        ref_log_probs (Tensor | None): frozen reference (SFT) policy, ``[*B, L]``;
            ``None`` only with ``beta=0``.
        advantages (Tensor): one advantage per row, ``[*B, 1]`` (the trailing 1
            is required: a ``[*B]`` advantage would silently broadcast).
        mask (Tensor): bool ``[*B, L]``, true on the tokens the policy produced
            (action and tool-call tokens), false on evidence and padding.

    Keyword Args:
        clip_epsilon (float): clipping range ``eps`` of the ratio. Default 0.2.
        beta (float): KL-anchor weight. Default 0.01 (paper, appendix G).
        reduction (str): ``"mean"`` (default), ``"sum"`` or ``"none"``.

    Returns:
        Tensor: a scalar, or ``[*B]`` for ``reduction="none"``.

    Raises:
        ValueError: on mismatched shapes, a non-bool mask, ``clip_epsilon``
            outside ``(0, 1)``, a negative ``beta``, missing reference
            log-probs with ``beta > 0``, or an unknown ``reduction``.

    Examples:
        >>> import torch
        >>> lp = torch.log(torch.tensor([[0.5, 0.5], [0.25, 0.9]]))
        >>> old = torch.log(torch.tensor([[0.5, 0.25], [0.25, 0.9]]))
        >>> adv = torch.tensor([[1.0], [-1.0]])
        >>> mask = torch.tensor([[True, True], [True, False]])
        >>> loss = grpo_objective(lp, old, lp, adv, mask, clip_epsilon=0.2, beta=0.01)
        >>> round(loss.item(), 4)  # row 0: -(1 + 1.2) / 2, row 1: -(-1): mean -0.05
        -0.05
    """
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}.")
    if not 0.0 < float(clip_epsilon) < 1.0:
        raise ValueError(f"clip_epsilon must lie in (0, 1), got {clip_epsilon}.")
    if float(beta) < 0.0:
        raise ValueError(f"beta must be >= 0, got {beta}.")
    if ref_log_probs is None and float(beta) > 0.0:
        raise ValueError(
            f"ref_log_probs is None but beta={beta}: the KL anchor needs the reference policy's "
            f"log-probs of the sampled tokens. Pass them, or beta=0 to train without the anchor."
        )
    if mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor, got {mask.dtype}. Use mask.bool().")
    shape = log_probs.shape
    named = {"old_log_probs": old_log_probs, "mask": mask}
    if ref_log_probs is not None:
        named["ref_log_probs"] = ref_log_probs
    for name, value in named.items():
        if value.shape != shape:
            raise ValueError(
                f"{name} must have the shape of log_probs {tuple(shape)}, got {tuple(value.shape)}."
            )
    if log_probs.ndim < 1 or advantages.shape != (*shape[:-1], 1):
        raise ValueError(
            f"advantages must have shape {(*shape[:-1], 1)} (one per row of log_probs {tuple(shape)}, "
            f"trailing dim 1), got {tuple(advantages.shape)}. Unsqueeze a [*B] advantage with "
            f"advantages.unsqueeze(-1)."
        )
    # Masked positions are replaced before any arithmetic: NaN there must not
    # reach the loss nor, through exp's backward, the gradient.
    zeros = torch.zeros_like(log_probs)
    lp = torch.where(mask, log_probs, zeros)
    old = torch.where(mask, old_log_probs.detach(), zeros)
    ref = lp.detach() if ref_log_probs is None else torch.where(mask, ref_log_probs.detach(), zeros)
    adv = advantages.detach()
    ratio = (lp - old).exp()
    eps = float(clip_epsilon)
    gain = torch.minimum(ratio * adv, ratio.clamp(1.0 - eps, 1.0 + eps) * adv)
    per_token = -(gain - float(beta) * k3_kl(lp, ref))
    per_token = torch.where(mask, per_token, zeros)
    counts = mask.sum(-1)
    row_loss = per_token.sum(-1) / counts.clamp_min(1).to(per_token.dtype)
    if reduction == "none":
        return row_loss
    if reduction == "sum":
        return row_loss.sum()
    rows = (counts > 0).to(row_loss.dtype)
    return (row_loss * rows).sum() / rows.sum().clamp_min(1.0)
