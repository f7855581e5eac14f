"""Write docs/results/grpo.json and docs/figures/grpo_curves.png from a GRPO run and its held-out evaluations.

Run: ``python docs/results/make_grpo_json.py SUMMARY.json RUN_DIR --sft-heldout SFT.json --grpo-heldout GRPO.json
--command "..." --sft-command "..." --eval-command "..."``. SUMMARY.json is the JSON object that
``train-grpo --json`` printed (the per-iteration history), RUN_DIR its ``--out`` (for ``logs/curves.png``), and
SFT.json / GRPO.json the outputs of ``docs/results/grpo_heldout.py`` for the --init policy and the trained one
(the same seeds; the function ``train-grpo --eval-episodes`` runs). Without the two files the summary's own
``eval`` entry is used. Adds Wilson intervals, the paired outcome counts and the exact McNemar p-value; the
rates themselves are the evaluations', unchanged.
"""
import argparse
import json
import math
import shutil
from pathlib import Path

from talker_rl.evaluation import wilson_interval


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: a binomial test of the discordant pairs at p = 1/2."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("summary")
    parser.add_argument("run_dir")
    parser.add_argument("--command", required=True, help="the exact train-grpo command that printed the summary")
    parser.add_argument("--sft-command", default="", help="the train-sft command of the --init policy")
    parser.add_argument("--eval-command", default="", help="the grpo_heldout.py command (CHECKPOINT for the policy)")
    parser.add_argument("--sft-heldout", default="")
    parser.add_argument("--grpo-heldout", default="")
    parser.add_argument("--task", default="")
    args = parser.parse_args()
    summary = json.loads(Path(args.summary).read_text())
    if args.sft_heldout and args.grpo_heldout:
        sft_run, grpo_run = (json.loads(Path(p).read_text()) for p in (args.sft_heldout, args.grpo_heldout))
        if sft_run["per_episode"]["seed"] != grpo_run["per_episode"]["seed"]:
            raise ValueError("the two held-out evaluations played different seeds: they cannot be paired.")
        held_out = {
            "task": args.task, "episodes": len(sft_run["per_episode"]["seed"]),
            "sft": sft_run["success_rate"], "sft_grpo": grpo_run["success_rate"],
            "tool_calls_per_episode": {"sft": sft_run["tool_calls_per_episode"],
                                       "sft_grpo": grpo_run["tool_calls_per_episode"]},
            "per_episode": {"seed": sft_run["per_episode"]["seed"],
                            "sft": sft_run["per_episode"], "sft_grpo": grpo_run["per_episode"]},
        }
    else:
        held_out = summary["eval"]
    per_episode = held_out["per_episode"]
    sft, grpo = per_episode["sft"]["success"], per_episode["sft_grpo"]["success"]
    n = len(sft)
    pairs = {
        "both": sum(a and b for a, b in zip(sft, grpo)),
        "sft_grpo_only": sum(b and not a for a, b in zip(sft, grpo)),
        "sft_only": sum(a and not b for a, b in zip(sft, grpo)),
        "neither": sum(not a and not b for a, b in zip(sft, grpo)),
    }
    pairs["mcnemar_exact_p"] = mcnemar_exact(pairs["sft_grpo_only"], pairs["sft_only"])
    root = Path(__file__).resolve().parents[1]
    result = {
        "task": held_out["task"],
        "episodes": held_out["episodes"],
        "sft": held_out["sft"],
        "sft_grpo": held_out["sft_grpo"],
        "tool_calls_per_episode": held_out["tool_calls_per_episode"],
        "command": args.command,
        "sft_command": args.sft_command,
        "eval_command": args.eval_command,
        "ci95": {"sft": list(wilson_interval(sum(sft), n)), "sft_grpo": list(wilson_interval(sum(grpo), n))},
        "paired_outcomes": pairs,
        "seeds": per_episode["seed"],
        "success_per_seed": {"sft": [int(x) for x in sft], "sft_grpo": [int(x) for x in grpo]},
        "tool_calls_per_seed": {"sft": per_episode["sft"]["tool_calls"],
                                "sft_grpo": per_episode["sft_grpo"]["tool_calls"]},
        "iterations": summary["iterations"],
        "history": summary["history"],
        "train_seconds_total": summary["seconds"],
        "curves": "docs/figures/grpo_curves.png",
    }
    (root / "results" / "grpo.json").write_text(json.dumps(result, indent=1) + "\n")
    curves = Path(args.run_dir) / "logs" / "curves.png"
    if curves.exists():
        shutil.copyfile(curves, root / "figures" / "grpo_curves.png")


if __name__ == "__main__":
    main()
