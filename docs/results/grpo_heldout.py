"""Held-out greedy episodes of one tool-calling policy, exactly as ``train-grpo --tool-calls --eval-episodes N`` plays them.

Run: ``python docs/results/grpo_heldout.py CHECKPOINT --env robosuite:Lift --episodes 100 --eval-seed 10000
--replan-every 4 --max-steps 120 --num-envs 8 --out X.json``

``train-grpo --eval-episodes N`` evaluates the --init policy and the trained one one after the other at the end
of the run; this script evaluates one checkpoint with the same function (``train_grpo._held_out_calls``: the
policy's own calls run the tools of its evidence record, worker i of a wave gets seed eval_seed + k), so the
SFT policy can be evaluated while GRPO trains. Writes ``{"checkpoint", "success_rate", "tool_calls_per_episode",
"per_episode": {"seed", "success", "tool_calls"}, "seconds"}``.
"""
import argparse
import json
import time
from pathlib import Path

from talker_rl.envs import make_env
from talker_rl.scripts import train_grpo
from talker_rl.scripts.train_grpo import TrainGRPOConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--env", required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--eval-seed", type=int, default=10000)
    parser.add_argument("--replan-every", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=0)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--env-backend", choices=["serial", "parallel"], default="parallel")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    start = time.perf_counter()
    loaded = train_grpo._load_init(args.checkpoint)
    policy = loaded["policy"]
    if not getattr(policy, "tool_calls", False) or not loaded.get("evidence"):
        raise ValueError(f"{args.checkpoint!r} is not an In-Context policy with a tool-call head.")
    recorded = loaded["evidence"]
    calls = recorded.to_dict() if hasattr(recorded, "to_dict") else dict(recorded)
    execute = args.replan_every or policy.chunk_size
    size = tuple(loaded["image_size"]) if loaded.get("image_size") else 0
    probe = make_env(args.env, **({"image_size": size} if size else {}))
    max_steps = args.max_steps or int(probe.max_episode_steps)
    probe.close()
    config = TrainGRPOConfig(init=args.checkpoint, env=args.env, tool_calls=True, eval_episodes=args.episodes,
                             eval_seed=args.eval_seed, num_envs=args.num_envs, group_size=args.num_envs,
                             env_backend=args.env_backend, max_steps=max_steps, replan_every=args.replan_every)
    result = train_grpo._held_out_calls(args.checkpoint, config, args.env, execute, True, calls=calls, size=size,
                                        max_steps=max_steps)
    result = {"checkpoint": args.checkpoint, **result, "seconds": time.perf_counter() - start}
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
