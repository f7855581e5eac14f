"""Peak resident memory of ``train-sft`` for 20 and 80 demos, side by side.

Usage: .venv/bin/python benchmarks/train_sft_memory.py [--demos 20,80] [--image-size 96] [--steps 30]

train-sft samples from the demos' memory-mapped TorchRL replay buffer
(:func:`talker_rl.data.make_sft_buffer`): only sampled rows are read, so its
memory must not grow with the number of demos beyond the page cache of the
storage rows it touches. For each count the script collects the demos of the
point env (``testing:point``, fast to render; images, depth and segmentation
at ``--image-size`` make the storage large) into a temporary directory, then
runs ``train-sft`` (tiny model, ``--steps`` steps, batch 16, ``--evidence
none``) in a fresh subprocess and reads its ``/proc/self/status`` at the end:

* ``VmHWM``: peak resident set (anonymous memory + mapped file pages).
* ``RssAnon``: anonymous (heap) memory at the end: what a full load into RAM would inflate.
* ``RssFile``: file-backed pages mapped at the end (the storage's page cache, shared, reclaimable).

A full load of the storage would add about the storage size to ``RssAnon``;
the table prints the storage size for comparison.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = r"""
import json, sys
from talker_rl.scripts.train_sft import TrainSFTConfig, run
demos, out, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
run(TrainSFTConfig(demos=demos, out=out, evidence="none", steps=steps, batch_size=16, chunk_size=4, hidden_size=32,
                   num_layers=1, num_heads=2, image_patch_size=8, image_grid_size=2, logger="none",
                   checkpoint_every=10**6, threads=1), progress=False)
status = {}
for line in open("/proc/self/status"):
    name, _, value = line.partition(":")
    if name in ("VmHWM", "RssAnon", "RssFile"):
        status[name] = int(value.split()[0]) / 1024.0  # MiB
print(json.dumps(status))
"""


def _size_mib(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--demos", default="20,80", help="comma-separated demo counts")
    parser.add_argument("--image-size", type=int, default=96, help="camera size of the demos")
    parser.add_argument("--steps", type=int, default=30, help="train-sft steps per run")
    args = parser.parse_args(argv)
    from talker_rl.scripts.collect import CollectConfig, collect

    rows = []
    with tempfile.TemporaryDirectory() as root:
        for count in [int(c) for c in args.demos.split(",")]:
            demos = Path(root) / f"demos-{count}"
            collect(CollectConfig(env="testing:point", episodes=count, out=str(demos), image_size=args.image_size,
                                  logger="none", videos=0), progress=False)
            result = subprocess.run(
                [sys.executable, "-c", _CHILD, str(demos), str(Path(root) / f"run-{count}"), str(args.steps)],
                capture_output=True, text=True,
            )
            if result.returncode:
                raise RuntimeError(f"train-sft on {count} demos failed:\n{result.stderr[-3000:]}")
            status = json.loads(result.stdout.strip().splitlines()[-1])
            rows.append((count, _size_mib(demos / "storage"), status))
    print(f"train-sft peak memory, point env {args.image_size} px, {args.steps} steps, batch 16 (MiB)")
    print(f"{'demos':>6} {'storage':>9} {'VmHWM':>9} {'RssAnon':>9} {'RssFile':>9}")
    for count, storage, status in rows:
        print(f"{count:>6} {storage:>9.1f} {status['VmHWM']:>9.1f} {status['RssAnon']:>9.1f} {status['RssFile']:>9.1f}")
    if len(rows) >= 2:
        (c0, s0, a), (c1, s1, b) = rows[0], rows[-1]
        print(f"{c1} vs {c0} demos: storage +{s1 - s0:.1f} MiB, VmHWM {b['VmHWM'] - a['VmHWM']:+.1f} MiB, "
              f"RssAnon {b['RssAnon'] - a['RssAnon']:+.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
