"""Where a G1 tabletop policy closes its gripper, against the scripted expert on the same seeded episodes.

Run: ``python docs/results/g1_reach.py POLICY [--env g1-tabletop:pick-named] [--seed 10000] [--episodes 4]
[--max-steps 250] [--replan-every 4]``: plays the held-out episodes ``seed + i`` with the expert (no rendering)
and with the policy as ``talker-rl eval`` does (greedy; BC: empty captions, In-Context: the oracle evidence
pipeline), and prints per episode and player: steps, the arm nearest the named object, the closest that
arm's grip site came to the object (cm) and when, the step of its first close command and the distance then,
and how high the object was lifted. recipe.md round 10: the joint-target policies close 12-16 cm off the object.
"""
from __future__ import annotations

import argparse
import functools

import numpy as np


def summary(tag: str, eef: np.ndarray, obj: np.ndarray, closed: np.ndarray) -> str:
    """``eef`` ``[T, arms, 3]``, ``obj`` ``[T, 3]`` (the named object), ``closed`` ``[T, arms]`` bool."""
    dist = np.linalg.norm(eef - obj[:, None], axis=-1)
    arm = int(np.argmin(dist.min(0)))
    closes = np.flatnonzero(closed[:, arm])
    first = int(closes[0]) if len(closes) else -1
    at_close = f"{100 * dist[first, arm]:.1f}" if first >= 0 else "-"
    return (f"{tag}: steps {len(eef)}, arm {arm}, start {100 * dist[0, arm]:.1f} cm, closest "
            f"{100 * dist[:, arm].min():.1f} cm at step {int(dist[:, arm].argmin())}, first close at step "
            f"{first if first >= 0 else '-'} ({at_close} cm), lifted {100 * (obj[:, 2] - obj[0, 2]).max():.1f} cm")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("policy")
    parser.add_argument("--env", default="g1-tabletop:pick-named")
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=250)
    parser.add_argument("--replan-every", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    import torch

    from talker_rl import schema
    from talker_rl.envs import make_env
    from talker_rl.envs.experts import make_expert
    from talker_rl.evaluation import EvalPolicy, StepRecorder, make_eval_env, run_episodes
    from talker_rl.evaluation._checkpoint import load_policy
    from talker_rl.evaluation._evaluate import _TaskEnv, _worker_transforms, caption_mode

    torch.set_num_threads(args.threads)
    seeds = [args.seed + i for i in range(args.episodes)]
    env = make_env(args.env, render=False, max_episode_steps=args.max_steps)
    expert = make_expert(env)
    for seed in seeds:
        env.set_seed(seed)
        with torch.no_grad():
            rollout = env.rollout(args.max_steps, policy=expert, break_when_any_done=True)
        print(summary(f"expert {seed} (success {bool(rollout['next', 'success'].any())})",
                      rollout[schema.EEF_POS_KEY].numpy(), rollout[schema.OBJECT_POS_KEY][:, 0].numpy(),
                      ~rollout["next", *schema.GRIPPER_OPEN_KEY].numpy().astype(bool)))
    env.close()

    loaded = load_policy(args.policy)
    mode = caption_mode(loaded["kind"], "auto", loaded.get("evidence"), path=loaded["path"])
    size = tuple(loaded["image_size"]) if loaded.get("image_size") else 0
    evidence = None
    if mode == "pipeline":  # as talker-rl eval: the recorded evidence settings, keyframes on this run's decisions
        recorded = loaded["evidence"]
        recorded = recorded.to_dict() if hasattr(recorded, "to_dict") else dict(recorded)
        evidence = functools.partial(_worker_transforms, {**recorded, "decision_every": args.replan_every}, "env")
    eval_env, workers = make_eval_env(_TaskEnv(args.env, size, args.max_steps), num_envs=1, record=True,
                                      evidence=evidence)
    traces = {}

    def keep(index, worker):
        steps = next(t for t in worker.transform if isinstance(t, StepRecorder)).steps
        traces[index] = [torch.stack([s.get(key) for s in steps]).numpy()
                         for key in (schema.EEF_POS_KEY, schema.OBJECT_POS_KEY, schema.GRIPPER_OPEN_KEY)]

    policy = EvalPolicy(loaded["policy"], caption_mode=mode, execute=args.replan_every or None)
    try:
        rows = run_episodes(eval_env, workers, policy, seeds=seeds, max_steps=args.max_steps, on_episode=keep)
    finally:
        eval_env.close()
    for index, seed in enumerate(seeds):
        eef, obj, grip_open = traces[index]
        print(summary(f"policy {seed} (success {bool(rows[index]['success'])})", eef.reshape(len(eef), -1, 3),
                      obj.reshape(len(obj), -1, 3)[:, 0], ~grip_open.reshape(len(grip_open), -1).astype(bool)))


if __name__ == "__main__":
    main()
