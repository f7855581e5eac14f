"""Rollout throughput of seeded collection with 1 and 2 worker processes, side by side in one run.

Usage: .venv/bin/python benchmarks/collect_scaling.py [--env robosuite:Lift] [--episodes 4] [--image-size 96]
       [--frames-per-worker 16] [--render-threads 1] [--torch-threads 1] [--backend multi|ray]

For each worker count, :class:`talker_rl.collectors.SeededCollector` plays the
same seeded episodes (seeds ``0 .. episodes-1``) of the evidence-wrapped env
(the oracle evidence pipeline and caption renderer of the default
``EvidenceConfig``, running inside the workers) with the env's scripted
expert, on torchrl's ``MultiSyncCollector`` (or ``RayCollector``). Throughput
is counted from the first collector batch to the last (the worker start-up,
imports and env construction excluded): every env step the workers played in
between (filler steps after the last episode included) over the wall time.
Also checks that both runs gave the same episodes (seed, length, success).
Last line: ``speedup 2 workers / 1 worker = X.XX``. On a machine with fewer
free cores than workers the speedup stays near 1: quote the load with it.
"""
from __future__ import annotations

import argparse
import functools
import os
import time

import talker_rl  # noqa: F401  (headless rendering defaults)

from talker_rl.collectors import SeededCollector
from talker_rl.data import EvidenceConfig, build_evidence
from talker_rl.envs import make_env


def run(args, workers: int) -> tuple[float, dict]:
    make = functools.partial(make_env, args.env, image_size=args.image_size)
    evidence = functools.partial(build_evidence, EvidenceConfig().to_dict())
    collector = SeededCollector(
        make, list(range(args.episodes)), workers=workers, backend=args.backend, expert={}, transforms=evidence,
        frames_per_worker=args.frames_per_worker, render_threads=args.render_threads,
        torch_threads=args.torch_threads,
    )
    with collector:
        episodes = collector.collect()
    log = collector.batch_log
    frames = sum(n for _, n in log[1:])
    seconds = log[-1][0] - log[0][0] if len(log) > 1 else float("nan")
    outcome = {seed: (ep.shape[0], bool(ep["next", "success"].any())) for seed, ep in episodes.items()}
    return frames / seconds, outcome


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="robosuite:Lift")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--frames-per-worker", type=int, default=16)
    parser.add_argument("--render-threads", type=int, default=1)
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--backend", choices=["multi", "ray"], default="multi")
    args = parser.parse_args()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{args.env}, evidence-wrapped (oracle), {args.image_size} px, {args.episodes} seeded expert episodes, "
          f"{args.backend} backend, {os.cpu_count()} cores, load average {load:.1f} at start")
    rates, outcomes = {}, {}
    for workers in (1, 2):
        start = time.perf_counter()
        rates[workers], outcomes[workers] = run(args, workers)
        print(f"{workers} worker(s): {rates[workers]:8.1f} rollout steps/s  ({time.perf_counter() - start:.0f} s "
              f"wall incl. start-up; episodes (steps, success): {list(outcomes[workers].values())})")
    print(f"same episodes for 1 and 2 workers: {outcomes[1] == outcomes[2]}")
    print(f"speedup 2 workers / 1 worker = {rates[2] / rates[1]:.2f}")


if __name__ == "__main__":
    main()
