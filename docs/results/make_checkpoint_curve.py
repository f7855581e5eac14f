"""Write docs/results/<NAME>.json and .png: held-out success against training step, from evaluations of checkpoints.

Run: ``python docs/results/make_checkpoint_curve.py NAME --eval SEED STEP RESULTS.json [--eval ...] --command "..."``.
Each ``--eval`` names one ``talker-rl eval`` of a training run's checkpoint (``--policy RUN/checkpoints/step-N``, or
the run itself for its last step): the training seed, the step and its ``results.json``. All evaluations must share
the protocol (episodes, seeds, horizon, replanning; checked). Per step: the success count per seed and pooled over
the seeds with its 95 % Wilson interval; the PNG plots the pooled rate with its interval and each seed's rate.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from talker_rl.evaluation import wilson_interval

_PROTOCOL = ("episodes_per_task", "seeds", "max_steps", "replan_every", "caption_mode", "instructions")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("name", help="output stem under docs/results/")
    parser.add_argument("--eval", nargs=3, action="append", required=True, metavar=("SEED", "STEP", "RESULTS"),
                        help="a training seed, the checkpoint's step and the results.json of its evaluation")
    parser.add_argument("--command", required=True, help="the talker-rl eval command (CHECKPOINT for the policy)")
    parser.add_argument("--title", default="")
    parser.add_argument("--out-dir", default=str(Path(__file__).parent))
    args = parser.parse_args()

    protocol = None
    by_step: dict[int, dict[int, dict]] = defaultdict(dict)
    for seed, step, path in args.eval:
        results = json.loads(Path(path).read_text())
        shared = {k: results["protocol"].get(k) for k in _PROTOCOL}
        if protocol is None:
            protocol = shared
        elif shared != protocol:
            raise ValueError(f"{path} has protocol {shared}, the first evaluation {protocol}: evaluate every "
                             "checkpoint on the same episodes.")
        if int(seed) in by_step[int(step)]:
            raise ValueError(f"--eval gives seed {seed} at step {step} twice; give each (seed, step) once.")
        wins = sum(bool(row["success"]) for row in results["episodes"])
        by_step[int(step)][int(seed)] = {"successes": wins, "episodes": len(results["episodes"]),
                                         "checkpoint": results["checkpoint"], "results": path}
    steps = []
    for step in sorted(by_step):
        seeds = by_step[step]
        wins = sum(s["successes"] for s in seeds.values())
        n = sum(s["episodes"] for s in seeds.values())
        low, high = wilson_interval(wins, n)
        steps.append({"step": step, "successes": wins, "episodes": n, "rate": wins / n, "wilson95": [low, high],
                      "per_seed": {str(k): v for k, v in sorted(seeds.items())}})
    out = {"protocol": protocol, "steps": steps, "command": args.command,
           "regenerate": "python docs/results/make_checkpoint_curve.py " + args.name + " "
           + " ".join(f"--eval {s} {t} {p}" for s, t, p in args.eval) + " --command '...'"}
    out_dir = Path(args.out_dir)
    (out_dir / f"{args.name}.json").write_text(json.dumps(out, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6.0, 3.8))
    xs = [s["step"] for s in steps]
    rates = [100 * s["rate"] for s in steps]
    lows = [100 * (s["rate"] - s["wilson95"][0]) for s in steps]
    highs = [100 * (s["wilson95"][1] - s["rate"]) for s in steps]
    axes.errorbar(xs, rates, yerr=[lows, highs], marker="o", capsize=4, color="black", label="pooled (95 % Wilson)")
    seeds = sorted({int(k) for s in steps for k in s["per_seed"]})
    for seed in seeds:
        points = [(s["step"], 100 * s["per_seed"][str(seed)]["successes"] / s["per_seed"][str(seed)]["episodes"])
                  for s in steps if str(seed) in s["per_seed"]]
        axes.plot(*zip(*points), marker=".", linestyle="--", alpha=0.6, label=f"seed {seed}")
    axes.set_xlabel("training step of the evaluated checkpoint")
    axes.set_ylabel("held-out success (%)")
    axes.set_ylim(0, 100)
    axes.set_title(args.title or args.name, fontsize=10)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out_dir / f"{args.name}.png", dpi=120)


if __name__ == "__main__":
    main()
