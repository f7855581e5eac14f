"""Where a Lift policy closes its gripper: the hand's offset from the cube at the first close, per episode.

Run: ``python docs/results/grasp_offsets.py POLICY [--seed 10000] [--episodes 10] [--max-steps 120]
[--replan-every 4]``: plays the seeded held-out robosuite Lift episodes ``seed + i`` as ``talker-rl eval``
does (greedy, the policy's own caption mode; BC: empty captions), records every executed step
(:class:`~talker_rl.evaluation.StepRecorder`) and prints per episode: success, policy steps, the step of
the first close command ("-" when the policy never closes: the offsets are then those of the last step), the
grip site minus the cube centre at that step (mm, world x / y / z; x points toward the ``agentview`` camera, which
sits at x = 0.5 m), the hand's y travel before it (mm) and the cube's initial y offset,
then the mean |x| and |y| offsets of the successful and the failed episodes and, per axis, the least-squares
slope and correlation of the hand's travel up to the first close against the travel the cube asked for
(cube - hand at the reset): slope 1 is a hand that goes where the cube is, slope 0 one that moves the same
distance whatever the cube's place (docs/recipe.md, round 7).
"""
from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("policy")
    parser.add_argument("--seed", type=int, default=10000)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--replan-every", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()

    import torch

    from talker_rl import schema
    from talker_rl.evaluation import EvalPolicy, StepRecorder, make_eval_env, run_episodes
    from talker_rl.evaluation._checkpoint import load_policy
    from talker_rl.evaluation._evaluate import _TaskEnv, caption_mode

    torch.set_num_threads(args.threads)
    loaded = load_policy(args.policy)
    mode = caption_mode(loaded["kind"], "auto", loaded.get("evidence"), path=loaded["path"])
    if mode == "pipeline":
        raise ValueError(f"{args.policy!r} reads evidence captions; this script plays BC-style policies (no pipeline).")
    size = tuple(loaded["image_size"]) if loaded.get("image_size") else 0
    env, workers = make_eval_env(_TaskEnv("robosuite:Lift", size, args.max_steps), num_envs=1, record=True)
    traces = []

    def keep(index, worker):
        recorder = next(t for t in worker.transform if isinstance(t, StepRecorder))
        steps = recorder.steps
        traces.append({
            "eef": torch.stack([s.get(schema.EEF_POS_KEY).reshape(-1, 3)[0] for s in steps]).numpy(),
            "cube": torch.stack([s.get(schema.OBJECT_POS_KEY).reshape(-1, 3)[0] for s in steps]).numpy(),
            "grip": torch.stack([s.get(schema.ACTION_KEY).reshape(-1)[-1] for s in steps]).numpy(),
        })

    policy = EvalPolicy(loaded["policy"], caption_mode=mode, execute=args.replan_every or None)
    try:
        rows = run_episodes(env, workers, policy, seeds=[args.seed + i for i in range(args.episodes)],
                            max_steps=args.max_steps, on_episode=keep)
    finally:
        env.close()
    print(f"{'seed':>6} {'success':>7} {'steps':>5} {'close':>5} {'dx':>5} {'dy':>5} {'dz':>5} {'y travel':>8} "
          f"{'y0':>5}   (mm; dx, dy, dz: grip site - cube at the first close)")
    groups: dict[bool, list] = {True: [], False: []}
    needed, travelled = [], []
    for row, trace in zip(rows, traces):
        offset = (trace["eef"] - trace["cube"]) * 1000
        closes = np.flatnonzero(trace["grip"] > 0)
        first = int(closes[0]) if closes.size else len(offset) - 1
        y_travel = (trace["eef"][first, 1] - trace["eef"][0, 1]) * 1000
        dx, dy, dz = offset[first]
        groups[bool(row["success"])].append((abs(dx), abs(dy)))
        needed.append((trace["cube"][0, :2] - trace["eef"][0, :2]) * 1000)
        travelled.append((trace["eef"][first, :2] - trace["eef"][0, :2]) * 1000)
        print(f"{row['seed']:>6} {str(bool(row['success'])):>7} {row['steps']:>5} "
              f"{first if closes.size else '-':>5} {dx:>5.0f} {dy:>5.0f} {dz:>5.0f} {y_travel:>8.0f} "
              f"{offset[0, 1]:>5.0f}")
    for success, values in groups.items():
        if values:
            mean = np.mean(values, axis=0)
            print(f"{'success' if success else 'failed'} ({len(values)}): "
                  f"mean |dx| {mean[0]:.0f} mm, mean |dy| {mean[1]:.0f} mm")
    needed, travelled = np.array(needed), np.array(travelled)
    if len(needed) > 1:
        for axis, name in enumerate("xy"):
            slope = np.polyfit(needed[:, axis], travelled[:, axis], 1)[0]
            corr = np.corrcoef(needed[:, axis], travelled[:, axis])[0, 1]
            print(f"{name} travel to the first close vs the cube's offset at the reset: slope {slope:.2f}, "
                  f"correlation {corr:.2f} (needed {needed[:, axis].mean():.0f} +- {needed[:, axis].std():.0f} mm, "
                  f"travelled {travelled[:, axis].mean():.0f} +- {travelled[:, axis].std():.0f} mm)")


if __name__ == "__main__":
    main()
