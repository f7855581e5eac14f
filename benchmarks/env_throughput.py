"""Env steps per second with and without rendering, side by side in one run.

Usage: .venv/bin/python benchmarks/env_throughput.py [--steps 100] [--image-size 128] [--envs ...]
       [--render-preset fast|quality]

For each env, the same seeded random-action episode is stepped twice: with the
evidence camera rendering RGB + depth + segmentation every step (at the env's
default ``fast`` render preset unless ``--render-preset`` says otherwise), and
with rendering off. Prints ``<env> <rendered steps/s> <unrendered steps/s>
<ratio>x`` per env. Both runs of an env are measured back to back in one
process, so the ratio holds even where the absolute numbers are noisy (a shared
CPU).
"""
from __future__ import annotations

import argparse
import time

import talker_rl  # noqa: F401  (headless rendering defaults)
import torch

from talker_rl.envs import make_env

DEFAULT_ENVS = [
    "robosuite:Lift", "robosuite:PickPlaceCan", "robosuite:Stack", "g1-tabletop:pick-place", "metaworld:pick-place-v3",
]


def steps_per_second(name: str, steps: int, image_size: int, render: bool, preset: str = "fast") -> float:
    env = make_env(name, image_size=image_size, render=render, render_preset=preset, max_episode_steps=10**6)
    try:
        env.set_seed(0)
        td = env.reset()
        generator = torch.Generator().manual_seed(0)
        low, high = env.action_spec.space.low, env.action_spec.space.high
        actions = low + (high - low) * torch.rand((steps, *low.shape), generator=generator)
        start = time.perf_counter()
        for action in actions:
            td = env.step(td.set("action", action))["next"]
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--envs", nargs="*", default=DEFAULT_ENVS)
    parser.add_argument("--render-preset", choices=["fast", "quality"], default="fast")
    args = parser.parse_args()
    print(f"{'env':<28} {'render steps/s':>15} {'no-render steps/s':>18} {'ratio':>7}   ({args.image_size} px, RGB+depth+seg, {args.render_preset} preset, {args.steps} steps)")
    for name in args.envs:
        rendered = steps_per_second(name, args.steps, args.image_size, render=True, preset=args.render_preset)
        plain = steps_per_second(name, args.steps, args.image_size, render=False)
        print(f"{name:<28} {rendered:>15.1f} {plain:>18.1f} {plain / rendered:>6.1f}x")


if __name__ == "__main__":
    main()
