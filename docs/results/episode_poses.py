"""Print the cube's initial pose of each held-out Lift episode, grouped by how many policies solved it.

Run: ``python docs/results/episode_poses.py RESULTS.json [RESULTS.json ...]``: the ``results.json`` of
``talker-rl eval`` runs of several policies on the same seeded robosuite Lift episodes (docs/recipe.md,
round 6: the three 200-demo training seeds). For k = 0 .. number of runs: the episodes solved by exactly k
runs, their mean cube x and y (m, from the env's ``("privileged", "object_pos")`` after the seeded reset) and
the mean distance of the cube's yaw from the nearest face-aligned angle (degrees, 0..45).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("results", nargs="+")
    parser.add_argument("--image-size", type=int, default=84)
    args = parser.parse_args()

    from talker_rl import schema
    from talker_rl.envs import RobosuiteEnv

    runs = [{int(r["seed"]): bool(r["success"]) for r in json.loads(Path(p).read_text())["episodes"]}
            for p in args.results]
    seeds = sorted(runs[0])
    env = RobosuiteEnv("Lift", image_size=args.image_size)
    groups: dict[int, list] = {k: [] for k in range(len(runs) + 1)}
    for seed in seeds:
        env.set_seed(seed)
        td = env.reset()
        x, y = td.get(schema.OBJECT_POS_KEY).reshape(-1, 3)[0, :2].tolist()
        sim, cube = env._env.sim, env._env.cube
        w, qx, qy, qz = sim.data.body_xquat[sim.model.body_name2id(cube.root_body)]
        yaw = math.degrees(math.atan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))
        off_face = abs(((yaw + 45) % 90) - 45)
        groups[sum(run[seed] for run in runs)].append((x, y, off_face))
    env.close()
    print("solved by k runs | episodes | mean x (mm) | mean y (mm) | mean yaw off a face (deg)")
    for k, rows in groups.items():
        if rows:
            mean = [sum(r[i] for r in rows) / len(rows) for i in range(3)]
            print(f"k={k} | {len(rows)} | {1000 * mean[0]:+.1f} | {1000 * mean[1]:+.1f} | {mean[2]:.1f}")


if __name__ == "__main__":
    main()
