"""Success of an env's scripted expert over seeded episodes, without rendering.

Run: ``python docs/results/expert_success.py ENV [--episodes 20] [--seed 0] [--json OUT]``: plays episodes with
``env.set_seed(seed + i)`` (the seeds ``talker-rl collect`` gives its episodes), the expert of
:func:`talker_rl.envs.experts.make_expert`, until success or the env's horizon; prints one line per episode
(seed, success, steps, the named object) and the total, and writes them as JSON with ``--json``.
"""
from __future__ import annotations

import argparse
import json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("env")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import torch

    from talker_rl import schema
    from talker_rl.envs import make_env
    from talker_rl.envs.experts import make_expert

    torch.set_num_threads(1)
    env = make_env(args.env, render=False)
    expert = make_expert(env)
    rows = []
    try:
        for i in range(args.episodes):
            env.set_seed(args.seed + i)
            rollout = env.rollout(env.max_episode_steps, policy=expert, break_when_any_done=True)
            rows.append({"seed": args.seed + i, "success": bool(rollout["next", schema.SUCCESS_KEY][-1].item()),
                         "steps": int(rollout.shape[0]), "target": rollout[0][schema.OBJECT_NAMES_KEY][0]})
            print(rows[-1], flush=True)
    finally:
        env.close()
    summary = {"env": args.env, "episodes": len(rows), "successes": sum(r["success"] for r in rows),
               "mean_steps": sum(r["steps"] for r in rows) / max(1, len(rows)), "per_episode": rows}
    print(f"{args.env}: expert {summary['successes']}/{summary['episodes']}, mean steps {summary['mean_steps']:.1f}")
    if args.json:
        with open(args.json, "w") as handle:
            handle.write(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
