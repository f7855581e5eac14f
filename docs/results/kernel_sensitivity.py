"""How much the CPU kernels change a seeded training run: train-sft twice, once with a pinning variable set, and
count the weights that differ.

Run: ``python docs/results/kernel_sensitivity.py --demos DEMOS --set ATEN_CPU_CAPABILITY=default [--set ...]
[--steps 150]``. Both runs use the train cell of ``experiments/recipe_baseline_bc.toml`` (its flags, seed 0, one
thread) cut to ``--steps``; the reference run has none of the ``--set`` variables, the other has them all
(docs/experiments.md, "Reproducing a cell on another machine"). Prints the number of weights that differ and the
largest difference.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

_FLAGS = ["--evidence", "none", "--scheme", "inject-action-only", "--batch-size", "32", "--hidden-size", "64",
          "--num-layers", "2", "--num-heads", "4", "--normalize-state", "--label-sigma", "2.0", "--action-decode",
          "local-mean", "--number-embedding", "--checkpoint-every", "500", "--threads", "1", "--seed", "0"]


def _train(demos: str, steps: int, out: Path, overrides: dict) -> Path:
    from talker_rl._kernels import KERNEL_PIN_VARIABLES

    env = {k: v for k, v in os.environ.items() if k not in KERNEL_PIN_VARIABLES}
    env.update(overrides)
    command = [sys.executable, "-m", "talker_rl.cli", "train-sft", "--demos", demos, "--out", str(out),
               "--steps", str(steps), *_FLAGS]
    done = subprocess.run(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode:
        raise RuntimeError(f"train-sft failed ({done.returncode}): {done.stderr[-3000:]}")
    return out / "policy" / "model.safetensors"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", required=True, help="the demos of recipe_baseline_bc's collect cell")
    parser.add_argument("--set", action="append", required=True, metavar="VARIABLE=VALUE")
    parser.add_argument("--steps", type=int, default=150)
    args = parser.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)

    from safetensors.torch import load_file

    with tempfile.TemporaryDirectory() as tmp:
        reference = load_file(_train(args.demos, args.steps, Path(tmp) / "reference", {}))
        changed = load_file(_train(args.demos, args.steps, Path(tmp) / "changed", overrides))
    differing = sum(int((reference[k] != changed[k]).sum()) for k in reference)
    total = sum(reference[k].numel() for k in reference)
    largest = max(float((reference[k].float() - changed[k].float()).abs().max()) for k in reference)
    print(f"{' '.join(args.set)}: {differing} of {total} weights differ after {args.steps} steps, "
          f"largest difference {largest:.2g}")


if __name__ == "__main__":
    main()
