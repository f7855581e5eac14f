"""Evaluation statistics: success-rate intervals, per-task summaries and the summary table."""
from __future__ import annotations

import math

__all__ = ["wilson_interval", "mcnemar_exact", "first_grasp", "summarize_task", "format_summary_table"]

_Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, *, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % for the default ``z``).

    Args:
        successes (int): successful episodes.
        trials (int): episodes.

    Keyword Args:
        z (float): normal quantile. Default 1.96 (95 %).

    Raises:
        ValueError: unless ``0 <= successes <= trials`` and ``trials >= 1``.

    Examples:
        >>> [round(x, 3) for x in wilson_interval(5, 10)]
        [0.237, 0.763]
        >>> [round(x, 3) for x in wilson_interval(0, 10)]
        [0.0, 0.278]
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need trials >= 1 and 0 <= successes <= trials, got successes={successes}, trials={trials}.")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # the bounds are exactly 0 and 1 at the extremes (rounding would give 1 - 1e-16)
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value of paired outcomes (a binomial test on the discordant pairs).

    Under the null hypothesis that two policies succeed equally often on the
    same episodes, each of the ``only_a + only_b`` discordant episodes (one
    policy succeeds, the other fails) goes either way with probability 1/2:
    ``p = min(1, 2 * P[Binomial(only_a + only_b, 1/2) <= min(only_a, only_b)])``.

    Args:
        only_a (int): episodes where only the first policy succeeded.
        only_b (int): episodes where only the second one did.

    Raises:
        ValueError: for a negative count.

    Examples:
        >>> round(mcnemar_exact(15, 5), 4)
        0.0414
        >>> mcnemar_exact(0, 0), mcnemar_exact(3, 3)
        (1.0, 1.0)
    """
    if only_a < 0 or only_b < 0:
        raise ValueError(f"need discordant counts >= 0, got only_a={only_a}, only_b={only_b}.")
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def first_grasp(eef_pos, gripper_open, object_pos) -> tuple[int | None, float | None]:
    """Which object the policy went for: the object slot nearest to the grip site at the first closed gripper.

    On the grounding tasks an episode can fail after the right choice (a
    dropped object) or succeed by luck; the first grasp says whether the
    policy went for the instruction's object at all (slot 0: the named target
    in every env of :mod:`talker_rl.envs`; the other slots are distractors or
    receptacles). The first observation whose gripper is closed (any arm; the
    first such arm) decides: the slot of ``object_pos`` nearest to that arm's
    grip site, and its distance.

    Args:
        eef_pos: ``[T, A, 3]`` (or ``[T, 3]``) grip sites, one row per observation.
        gripper_open: ``[T, A]`` (or ``[T]``) bools, ``False`` once the gripper was commanded closed.
        object_pos: ``[T, K, 3]`` object slot positions (NaN: an empty slot, never chosen).

    Returns:
        ``(slot, distance)`` in metres, or ``(None, None)`` when the gripper never closed.

    Raises:
        ValueError: for inputs whose step counts or arm counts disagree.

    Examples:
        >>> import torch
        >>> eef = torch.tensor([[0.0, 0.0, 0.3], [0.2, 0.0, 0.02], [0.2, 0.0, 0.2]])
        >>> opened = torch.tensor([True, False, False])
        >>> objects = torch.tensor([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]).expand(3, 2, 3)
        >>> slot, distance = first_grasp(eef, opened, objects)
        >>> slot, round(distance, 3)
        (1, 0.02)
    """
    import torch

    eef = torch.as_tensor(eef_pos, dtype=torch.float64)
    opened = torch.as_tensor(gripper_open, dtype=torch.bool)
    objects = torch.as_tensor(object_pos, dtype=torch.float64)
    eef = eef.unsqueeze(1) if eef.dim() == 2 else eef
    opened = opened.unsqueeze(1) if opened.dim() == 1 else opened
    if not (eef.shape[0] == opened.shape[0] == objects.shape[0]) or eef.shape[1] != opened.shape[1]:
        raise ValueError(
            f"first_grasp: eef_pos {tuple(eef.shape)}, gripper_open {tuple(opened.shape)} and object_pos "
            f"{tuple(objects.shape)} must have the same steps [T] and arms [A]."
        )
    closed = (~opened).nonzero()
    if not len(closed):
        return None, None
    step, arm = (int(v) for v in closed[0])
    distances = (objects[step] - eef[step, arm]).norm(dim=-1)
    distances = torch.where(torch.isnan(distances), torch.full_like(distances, math.inf), distances)
    if not bool(torch.isfinite(distances).any()):
        return None, None
    slot = int(distances.argmin())
    return slot, float(distances[slot])


def summarize_task(rows: list[dict]) -> dict:
    """Per-task statistics of episode rows (``success``, ``steps``, ``decisions``,
    ``decisions_with_evidence``, ``tool_calls``, ``timing``, optionally ``first_grasp_slot``).

    Returns:
        ``{"episodes", "successes", "success_rate", "ci95", "mean_steps",
        "mean_decisions", "mean_decisions_with_evidence", "mean_tool_calls",
        "decision_ms", "step_ms", "first_grasps", "first_grasp_target"}``:
        the last two count the episodes whose gripper closed at all, and those
        whose first grasp went for the named object (slot 0, :func:`first_grasp`).

    Raises:
        ValueError: for no rows.

    Examples:
        >>> row = {"success": True, "steps": 10, "decisions": 3, "decisions_with_evidence": 1,
        ...        "tool_calls": {"depth": 2}, "timing": {"decision_ms": 5.0, "step_ms": 1.0}}
        >>> summarize_task([row, {**row, "success": False}])["success_rate"]
        0.5
    """
    if not rows:
        raise ValueError("summarize_task needs at least one episode row.")
    n = len(rows)
    successes = sum(bool(r["success"]) for r in rows)
    low, high = wilson_interval(successes, n)
    return {
        "episodes": n,
        "successes": successes,
        "success_rate": successes / n,
        "ci95": [low, high],
        "mean_steps": sum(r["steps"] for r in rows) / n,
        "mean_decisions": sum(r["decisions"] for r in rows) / n,
        "mean_decisions_with_evidence": sum(r["decisions_with_evidence"] for r in rows) / n,
        "mean_tool_calls": sum(sum(r["tool_calls"].values()) for r in rows) / n,
        "decision_ms": sum(r["timing"]["decision_ms"] for r in rows) / n,
        "step_ms": sum(r["timing"]["step_ms"] for r in rows) / n,
        "first_grasps": sum(r.get("first_grasp_slot") is not None for r in rows),
        "first_grasp_target": sum(r.get("first_grasp_slot") == 0 for r in rows),
    }


def format_summary_table(tasks: dict[str, dict], *, label: str = "") -> str:
    """A Markdown table of per-task summaries (:func:`summarize_task`).

    Examples:
        >>> task = {"episodes": 10, "successes": 5, "success_rate": 0.5, "ci95": [0.237, 0.763], "mean_steps": 90.0,
        ...         "mean_decisions": 12.0, "mean_decisions_with_evidence": 3.0, "mean_tool_calls": 12.0,
        ...         "decision_ms": 20.0, "step_ms": 50.0}
        >>> print(format_summary_table({"robosuite:Lift": task}).splitlines()[2])
        | robosuite:Lift | 5/10 | 50 % [24, 76] | 90.0 | 12.0 | 3.0 | 12.0 | 20.0 | 50.0 |
    """
    head = "| " + ("policy | " if label else "") + (
        "task | successes | success rate [95 % CI] | mean steps | decisions | decisions with evidence "
        "| tool calls | decision ms | step ms |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, t in tasks.items():
        low, high = t["ci95"]
        lines.append(
            "| " + (f"{label} | " if label else "")
            + f"{name} | {t['successes']}/{t['episodes']} | {100 * t['success_rate']:.0f} % [{100 * low:.0f}, "
            f"{100 * high:.0f}] | {t['mean_steps']:.1f} | {t['mean_decisions']:.1f} | "
            f"{t['mean_decisions_with_evidence']:.1f} | {t['mean_tool_calls']:.1f} | {t['decision_ms']:.1f} | "
            f"{t['step_ms']:.1f} |"
        )
    return "\n".join(lines)
