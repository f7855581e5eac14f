"""How well a policy's target head locates the named object on held-out episodes (``train-sft --target-coef``).

Run: ``python docs/results/target_error.py POLICY [--env g1-tabletop-cartesian:pick-named] [--seed 10000]
[--episodes 3] [--max-steps 250] [--every 8]``: plays the held-out episodes ``seed + i`` with the scripted
expert, rendered at the policy's image size, and at every ``--every``-th step runs the policy on that
observation with an empty caption (as BC acts; an In-Context policy is read without its evidence here) and
compares its target estimate with the segmentation oracle's pixel of the named object, the labels it was
trained on. Prints per episode the mean and max pixel error and the error of always guessing the image
centre, then the pooled figures. recipe.md round 11 reads it next to ``g1_reach.py``: a head that locates the
object on new layouts while the hand still misses it puts the failure in control, not in perception.
"""
from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("policy")
    parser.add_argument("--env", default="g1-tabletop-cartesian:pick-named")
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--max-steps", type=int, default=250)
    parser.add_argument("--every", type=int, default=8, help="steps between the observations read")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    import torch
    from tensordict import NonTensorStack

    from talker_rl import schema
    from talker_rl.envs import make_env
    from talker_rl.envs.experts import make_expert
    from talker_rl.evaluation._checkpoint import load_policy
    from talker_rl.tools import SegmentationOracle
    from talker_rl.transforms import InstructionParser, ObjectDetection

    torch.set_num_threads(args.threads)
    loaded = load_policy(args.policy)
    policy = loaded["policy"]
    if getattr(policy, "target_head", None) is None:
        raise SystemExit(f"{args.policy}: the policy has no target head (train it with train-sft --target-coef).")
    size = int(loaded["image_size"][-1]) if loaded.get("image_size") else 84
    env = make_env(args.env, image_size=size, max_episode_steps=args.max_steps)
    expert = make_expert(env)
    label = [InstructionParser(), ObjectDetection(SegmentationOracle())]
    pooled, pooled_centre = [], []
    for episode in range(args.episodes):
        seed = args.seed + episode
        env.set_seed(seed)
        with torch.no_grad():
            rollout = env.rollout(args.max_steps, policy=expert, break_when_any_done=True)
        rows = rollout[:: args.every].exclude("next")
        rows.set(schema.CAPTION_KEY, NonTensorStack(*[""] * rows.shape[0]))
        for transform in label:
            rows = transform(rows)
        truth = rows[schema.OBJECTS_UV_KEY][:, 0]
        with torch.no_grad():
            estimate = policy(rows.clone())[schema.TARGET_UV_KEY]
        height, width = rows[schema.IMAGE_KEY].shape[-2:]
        scale = torch.tensor([width / 2.0, height / 2.0])
        pixels = (estimate + 1.0) * scale
        seen = torch.isfinite(truth).all(-1)
        error = (pixels - truth).norm(dim=-1)[seen].numpy()
        centre = (scale - truth).norm(dim=-1)[seen].numpy()
        pooled += error.tolist()
        pooled_centre += centre.tolist()
        print(f"episode {seed}: {int(seen.sum())} of {rows.shape[0]} observations with a visible target; target "
              f"head error mean {error.mean():.1f} px (max {error.max():.1f}), image centre {centre.mean():.1f} px "
              f"({width} x {height} px)")
    env.close()
    print(f"pooled over {len(pooled)} observations: target head {np.mean(pooled):.1f} px, image centre "
          f"{np.mean(pooled_centre):.1f} px")


if __name__ == "__main__":
    main()
