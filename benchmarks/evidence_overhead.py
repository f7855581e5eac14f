"""Cost of the evidence pipeline: env steps/s raw vs wrapped, and per-keyframe cost of each tool.

For each env, the same seeded action sequence is run bare and through
``TransformedEnv(env, make_evidence_pipeline(backend="oracle"))`` at the
default gate (initial frame, gripper change, every 10 steps), side by side in
one process, on **one env instance**: the bare env and the wrapped env (its
``base_env`` is that instance) are stepped in rounds of one block of
``--block`` steps each (bare, wrapped, and bare again as the control, in a new
seeded random order every round), each from its own TensorDict, so that load
drift on a shared machine hits them alike, and each one's mean step time over
all blocks is reported. One instance and shuffled rounds, because in a fixed
rotation the roles were not alike: of identical point envs stepped in a fixed
order, one (the one after the first-created env's block) came out 15-20 %
slower every time, and on one instance the role stepped second did
(llvmpipe; ``LP_NUM_THREADS`` 0 or 1 alike); the wrapped env used to be that
role. The mean, not the median block: the slow blocks are not spread evenly
over the roles; the control row (the same instance stepped bare again)
prints the floor. Actions move the end
effector randomly and toggle the gripper every ``--gripper-every`` steps (a
pick-and-place-like schedule: a scripted expert changes its gripper a few
times per episode, not every step); every role steps the same actions, so the
gripper command does not change between blocks.

Printed per env: raw and wrapped steps/s, the amortised overhead in percent of
a raw (rendering) step, the keyframe fraction, the mean wall time of a wrapped
step on keyframes and on other steps, and per tool the backend wall time per
call (from ``("evidence", "tool_time")`` / ``("evidence", "tool_calls")``) and
each transform's mean time per step and per keyframe.

Run: ``python benchmarks/evidence_overhead.py [--envs point lift] [--steps 200] [--image-size 128]``.
"""
from __future__ import annotations

import argparse
import random
import time
from collections import defaultdict

import torch
from torchrl.envs import TransformedEnv

from talker_rl import schema
from talker_rl.transforms import make_evidence_pipeline
from talker_rl.schema import OBJECT_QUERIES_KEY, TOOL_NAMES, TOOL_TIME_KEY
from talker_rl.transforms._base import _context_row, _image_row


def make_env(name: str, image_size: int):
    if name == "point":
        from talker_rl.testing import PointTabletopEnv

        return PointTabletopEnv(image_size=image_size, max_episode_steps=10_000)
    if name == "lift":
        from talker_rl.envs import RobosuiteEnv

        return RobosuiteEnv("Lift", image_size=image_size, max_episode_steps=10_000)
    if name == "g1":
        from talker_rl.envs import g1_tabletop

        return g1_tabletop(image_size=image_size, max_episode_steps=10_000)
    raise ValueError(f"Unknown env {name!r}. Available: ['point', 'lift', 'g1'].")


def actions(env, steps: int, gripper_every: int, seed: int) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    out = []
    for t in range(steps):
        action = low + (high - low) * torch.rand(low.shape, generator=generator)
        action = action * 0.3  # small moves: stay in view
        closed = (t // gripper_every) % 2 == 1
        action[-1] = high[-1] if closed else low[-1]
        out.append(action)
    return out


class _Timed:
    """Wraps a transform's ``_step`` to accumulate its wall time, split by keyframe."""

    def __init__(self, transform):
        self.transform = transform
        self.total = 0.0
        self.keyframe = 0.0
        self.inner = transform._step
        transform._step = self

    def __call__(self, tensordict, next_tensordict):
        start = time.perf_counter()
        out = self.inner(tensordict, next_tensordict)
        elapsed = time.perf_counter() - start
        self.total += elapsed
        keyframe = out.get(schema.KEYFRAME_KEY, None)
        if keyframe is not None and bool(keyframe.any()):
            self.keyframe += elapsed
        return out


def backend_costs(pipeline, td, repeats: int = 30) -> dict[str, float]:
    """Milliseconds per call of each backend on one frame (the VLM too, which the
    cascade rarely needs with the oracle detector)."""
    keys = {
        "depth": schema.DEPTH_KEY, "segmentation": schema.SEGMENTATION_KEY,
        "object_ids": schema.OBJECT_IDS_KEY, "object_names": schema.OBJECT_NAMES_KEY,
        "object_pos": schema.OBJECT_POS_KEY, "intrinsics": schema.INTRINSICS_KEY,
        "extrinsics": schema.EXTRINSICS_KEY,
    }
    image = _image_row(td, schema.IMAGE_KEY, 0, td.batch_size)
    context = _context_row(td, keys, 0, td.batch_size)
    queries = [q for q in td.get(OBJECT_QUERIES_KEY).tolist() if q]
    by_name = {type(t).__name__: t for t in pipeline}
    calls = {
        "depth": lambda: by_name["DepthEstimation"].backend(image, context),
        "detector": lambda: by_name["ObjectDetection"].backend(image, queries, context),
        "vlm": lambda: by_name["VLMLocator"].backend(image, queries[0], context),
    }
    out = {}
    for tool, call in calls.items():
        call()
        start = time.perf_counter()
        for _ in range(repeats):
            call()
        out[tool] = 1e3 * (time.perf_counter() - start) / repeats
    return out


class _Stepper:
    """Steps one env through the action sequence, one block at a time."""

    def __init__(self, env, *, wrapped: bool):
        self.env, self.wrapped = env, wrapped
        env.set_seed(0)
        self.td = env.reset()
        self.step_times: list[float] = []
        self.keyframes: list[bool] = []

    def block(self, actions) -> float:
        outputs = []
        start = time.perf_counter()
        for action in actions:
            t0 = time.perf_counter()
            out = self.env.step(self.td.set("action", action))
            self.step_times.append(time.perf_counter() - t0)
            self.td = out["next"]
            outputs.append(self.td)
        elapsed = time.perf_counter() - start
        # the keyframe flags are read after the clock stops: bookkeeping, not env cost
        if self.wrapped:
            self.keyframes.extend(bool(td[schema.KEYFRAME_KEY].any()) for td in outputs)
        return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["point", "lift"])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--period", type=int, default=10)
    parser.add_argument("--gripper-every", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--block", type=int, default=10, help="steps per alternating block")
    args = parser.parse_args()
    torch.set_num_threads(1)

    rows = []
    for name in args.envs:
        # one instance stepped bare, wrapped and bare again in alternating blocks (ABCABC...): the
        # machine's load drifts, and each round of blocks sees the same load and the same renderer
        raw_env = make_env(name, args.image_size)
        pipeline = make_evidence_pipeline(backend="oracle", period=args.period)
        wrapped_env = TransformedEnv(raw_env, pipeline)
        sequence = actions(raw_env, args.steps, args.gripper_every, args.seed)
        envs = ((raw_env, False), (wrapped_env, True), (raw_env, False))
        for env, is_wrapped in envs:
            _Stepper(env, wrapped=is_wrapped).block(sequence[:3])  # warm-up (renderer, caches)
        steppers = [_Stepper(env, wrapped=is_wrapped) for env, is_wrapped in envs]
        wrapped = steppers[1]
        elapsed = [0.0, 0.0, 0.0]
        rounds = random.Random(args.seed)
        for start in range(0, len(sequence), args.block):
            chunk = sequence[start : start + args.block]
            # a new order every round: the role stepped second in a fixed rotation came out slower
            for i in rounds.sample(range(len(steppers)), len(steppers)):
                elapsed[i] += steppers[i].block(chunk)
        raw_step, wrapped_step, control_step = (total / len(sequence) for total in elapsed)
        step_times, keyframes, last = wrapped.step_times, wrapped.keyframes, wrapped.td
        # per-transform times in a second, instrumented pass (the timers cost time themselves,
        # so they stay out of the overhead figures above)
        timed = _Stepper(wrapped_env, wrapped=True)
        timers = [_Timed(t) for t in pipeline]
        timed.block(sequence)
        n_kf = sum(keyframes)
        kf_times = [s for s, k in zip(step_times, keyframes) if k]
        other = [s for s, k in zip(step_times, keyframes) if not k]
        calls = last[schema.TOOL_CALLS_KEY].reshape(-1, len(TOOL_NAMES)).sum(0)
        seconds = last[TOOL_TIME_KEY].reshape(-1, len(TOOL_NAMES)).sum(0)
        rows.append(
            {
                "env": name,
                "raw_sps": 1.0 / raw_step,
                "wrapped_sps": 1.0 / wrapped_step,
                "overhead": (wrapped_step - raw_step) / raw_step * 100,
                "control": (control_step - raw_step) / raw_step * 100,
                "kf_frac": n_kf / len(sequence),
                "kf_ms": 1e3 * sum(kf_times) / max(1, len(kf_times)),
                "other_ms": 1e3 * sum(other) / max(1, len(other)),
                "raw_ms": 1e3 * raw_step,
                "tools": {
                    tool: (int(calls[i]), 1e3 * float(seconds[i]) / max(1, int(calls[i])))
                    for i, tool in enumerate(TOOL_NAMES)
                },
                "micro": backend_costs(pipeline, last),
                "transforms": [
                    (type(t.transform).__name__, 1e3 * t.total / len(sequence), 1e3 * t.keyframe / max(1, n_kf))
                    for t in timers
                ],
            }
        )
        wrapped_env.close()  # closes raw_env, its base

    print(f"\nEvidence pipeline overhead ({args.steps} steps, {args.image_size} px, oracle tools, "
          f"gate period {args.period}, gripper toggled every {args.gripper_every} steps; "
          f"mean over alternating {args.block}-step blocks on one env instance; control: the same instance "
          f"stepped bare again)\n")
    header = f"{'env':<7}{'raw steps/s':>12}{'wrapped':>10}{'overhead':>10}{'control':>9}{'keyframes':>11}{'raw ms':>9}{'kf ms':>9}{'other ms':>10}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['env']:<7}{r['raw_sps']:>12.1f}{r['wrapped_sps']:>10.1f}{r['overhead']:>9.1f}%{r['control']:>8.1f}%"
            f"{100 * r['kf_frac']:>10.1f}%{r['raw_ms']:>9.2f}{r['kf_ms']:>9.2f}{r['other_ms']:>10.2f}"
        )
    for r in rows:
        print(f"\n[{r['env']}] backend cost per call: in the run (tool_time / tool_calls) | on one frame")
        for tool, (n, ms) in r["tools"].items():
            print(f"  {tool:<10} calls {n:>4}   {ms:8.3f} ms/call | {r['micro'][tool]:8.3f} ms/call")
        print(f"[{r['env']}] transform wall time: mean ms per step | per keyframe (keyframe steps only)")
        for name, per_step, per_kf in r["transforms"]:
            print(f"  {name:<18} {per_step:8.3f} | {per_kf:8.3f}")


if __name__ == "__main__":
    main()
