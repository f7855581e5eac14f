"""Scripted-expert success rates over seeded episodes.

Usage: .venv/bin/python benchmarks/experts.py [--episodes 50] [--envs ...]

Episode i of each env is played with seed i, without rendering (experts read the
simulator state). Prints task, episodes, success % and mean episode length.
"""
from __future__ import annotations

import argparse
import time

import talker_rl  # noqa: F401
import torch
from tqdm.auto import tqdm

from talker_rl.envs import make_env
from talker_rl.envs.experts import make_expert

DEFAULT_ENVS = [
    "robosuite:Lift",
    "robosuite:PickPlaceCan",
    "robosuite:PickPlaceBread",
    "robosuite:PickPlaceCereal",
    "robosuite:PickPlaceMilk",
    "robosuite:Stack",
    "g1-tabletop:pick-place",
    # grounding tasks: the instruction names one of several look-alike objects
    "g1-tabletop:pick-named",
    "g1-tabletop:stack-named",
    "robosuite:PickPlaceNamed",
    "metaworld:pick-place-v3",
    "metaworld:reach-v3",
    "metaworld:drawer-open-v3",
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--envs", nargs="*", default=DEFAULT_ENVS)
    args = parser.parse_args()
    rows = []
    for name in args.envs:
        env = make_env(name, render=False)
        expert = make_expert(env)
        successes, lengths = 0, []
        start = time.perf_counter()
        for episode in tqdm(range(args.episodes), desc=name, leave=False):
            env.set_seed(episode)
            with torch.no_grad():
                rollout = env.rollout(env.max_episode_steps, policy=expert, break_when_any_done=True)
            successes += bool(rollout["next", "success"].any())
            lengths.append(rollout.shape[0])
        env.close()
        rows.append((name, args.episodes, 100.0 * successes / args.episodes, sum(lengths) / len(lengths), time.perf_counter() - start))
    print(f"{'task':<28} {'episodes':>8} {'success %':>10} {'mean steps':>11} {'seconds':>8}")
    for name, episodes, rate, steps, seconds in rows:
        print(f"{name:<28} {episodes:>8} {rate:>10.1f} {steps:>11.1f} {seconds:>8.1f}")


if __name__ == "__main__":
    main()
