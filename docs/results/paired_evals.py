"""Paired outcomes of two sets of eval cells on the same seeded episodes (cells under different roots).

``talker-rl experiment compare`` pairs the cells of two grids under one root; this reads eval cell folders
directly, for grids whose cells live under different roots.

Run: ``python docs/results/paired_evals.py --a A_SEED0 A_SEED1 ... --b B_SEED0 B_SEED1 ... [--outcome O] [--json OUT]``:
the ``i``-th cell of ``--a`` is paired with the ``i``-th of ``--b`` (one training seed each), episodes matched
by episode seed. Prints per pair and pooled: successes, both / only A / only B / neither, and the exact
two-sided McNemar p-value of the pooled discordant episodes. ``--outcome first_grasp_target`` pairs another
binary outcome instead of ``success``: whether the episode's first grasp went for the named object
(``first_grasp_slot == 0`` in results.json); ``--outcome first_grasp_slot=K`` whether it went for object slot ``K``
(e.g. the object a redirected caption describes: ``--evidence-override redirect_target=K``).
"""
from __future__ import annotations

import argparse
import json
from math import comb
from pathlib import Path


def outcomes(cell: str, outcome: str = "success") -> dict[int, bool]:
    """``{episode seed: outcome}`` of an eval cell folder (its ``out/results.json``)."""
    results = json.loads((Path(cell) / "out" / "results.json").read_text())
    episodes = results["episodes"] if isinstance(results, dict) else results
    if outcome == "first_grasp_target" or outcome.startswith("first_grasp_slot="):
        slot = 0 if outcome == "first_grasp_target" else int(outcome.split("=", 1)[1])
        if any("first_grasp_slot" not in e for e in episodes):
            raise SystemExit(f"{cell}'s results.json has no first_grasp_slot (evaluated before the field existed).")
        return {int(e["seed"]): e["first_grasp_slot"] == slot for e in episodes}
    return {int(e["seed"]): bool(e["success"]) for e in episodes}


def mcnemar(only_a: int, only_b: int) -> float:
    n, k = only_a + only_b, min(only_a, only_b)
    return min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--a", nargs="+", required=True)
    parser.add_argument("--b", nargs="+", required=True)
    parser.add_argument("--outcome", default="success",
                        help="success (default), first_grasp_target, or first_grasp_slot=K")
    parser.add_argument("--json", default=None, help="write the table here")
    args = parser.parse_args()
    if args.outcome not in ("success", "first_grasp_target") and not (
        args.outcome.startswith("first_grasp_slot=") and args.outcome.split("=", 1)[1].isdigit()
    ):
        raise SystemExit(f"Unknown --outcome {args.outcome!r}: success, first_grasp_target or first_grasp_slot=K.")
    if len(args.a) != len(args.b):
        raise SystemExit(f"--a has {len(args.a)} cells and --b {len(args.b)}: pair them one to one.")
    rows, pooled = [], [0, 0, 0, 0]
    for cell_a, cell_b in zip(args.a, args.b):
        a, b = outcomes(cell_a, args.outcome), outcomes(cell_b, args.outcome)
        if a.keys() != b.keys():
            raise SystemExit(f"{cell_a} and {cell_b} ran different episodes.")
        counts = [sum(a[s] and b[s] for s in a), sum(a[s] and not b[s] for s in a),
                  sum(b[s] and not a[s] for s in a), sum(not a[s] and not b[s] for s in a)]
        pooled = [x + y for x, y in zip(pooled, counts)]
        rows.append({"a": cell_a, "b": cell_b, "episodes": len(a), "a_successes": sum(a.values()),
                     "b_successes": sum(b.values()), "both_only_a_only_b_neither": counts})
        print(f"{Path(cell_a).name} vs {Path(cell_b).name}: A {sum(a.values())}/{len(a)}, B {sum(b.values())}/{len(b)}, "
              f"both / only A / only B / neither {counts}")
    p = mcnemar(pooled[1], pooled[2])
    print(f"pooled: A {pooled[0] + pooled[1]}, B {pooled[0] + pooled[2]} of {sum(pooled)}; both / only A / only B / "
          f"neither {pooled}; exact McNemar p = {p:.2g}")
    if args.json:
        Path(args.json).write_text(json.dumps({"outcome": args.outcome, "pairs": rows, "pooled": pooled,
                                               "mcnemar_p": p}, indent=1))


if __name__ == "__main__":
    main()
