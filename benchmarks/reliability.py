"""Reliability: fuzz every text parser we own, then soak the oracle evidence pipeline and watch memory.

1. **Fuzz**: ``--cases`` inputs per parser (default 100,000), the real examples
   first, then seeded mutations of them (cuts, splices, duplicated spans,
   inserted JSON / markup / unicode pieces, numbers swapped for NaN, Infinity,
   1e309, out-of-image values ...) and random noise, from
   ``tests/fuzz/_inputs.py`` (the generator the CI fuzz tests share). Each
   input must keep its parser's contract:

   * :func:`talker_rl.tools.parse_locator_answer`: never raises for a str;
     coordinates only from a well-formed answer (an independent oracle
     decides), in the image, confidence in [0, 1];
   * :func:`talker_rl.tools.parse_instruction`: only ``ValueError``; else a
     non-empty list of distinct queries made of the instruction's words;
   * :func:`talker_rl.captions.parse_spatial_caption`: never raises; claims
     of the documented kinds with finite numbers, a subject in every claim of
     a well-formed parse.

   Any other exception or broken property is a violation (printed, exit 1).
2. **Soak**: ``--soak-episodes`` seeded episodes (default 200; the issue asks
   for 1,000) of ``talker_rl.testing.PointTabletopEnv`` through
   ``TransformedEnv(env, make_evidence_pipeline())`` (simulator oracles,
   keyframe gate), random actions, ``--episode-steps`` steps each. An episode
   is *lost* when its rollout raises or comes back without its steps or
   evidence. Resident memory (``/proc/self/statm``) is sampled every
   ``--sample-every`` episodes (default 50); the reported growth is the last
   sample minus the first one (taken after the first ``--sample-every``
   episodes, so one-time allocations and caches are excluded). Bound: growth
   under ``--max-growth-mib`` (default 20 MiB for the whole soak), else exit 1.
3. **Faults** (``F`` counts every fault injected):

   * ``--worker-faults`` episodes (default 10) whose simulator raises or
     returns NaN (alternately) at step 3, among as many healthy ones, through
     ``make_eval_env`` + ``run_episodes`` (2 serial workers, the
     :class:`~talker_rl.evaluation.SimFaultGuard` fault policy): each faulted
     episode must come back as a failed row with its ``fault``, every other
     one unfaulted; an episode with no row is *lost*;
   * ``--backend-faults`` detector calls (default 20) that raise, every other
     call of a :class:`~talker_rl.tools.GuardedBackend` inside the oracle
     pipeline, over seeded episodes: each must be counted by the guard, and
     every episode must play all its steps (else it is lost);
   * ``--kills`` SIGKILLs (default 2) of a ``talker-rl collect`` subprocess at
     seeded random times, then the command run to its end: every episode
     index must be in the manifest exactly once (each missing or duplicated
     one is *lost*).

The last line reads ``fuzzed N inputs, injected F faults, lost L episodes,
memory growth X MiB``.

Run: ``python benchmarks/reliability.py [--cases 100000] [--soak-episodes 200] [--episode-steps 20]``.
"""
from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fuzz"))

import torch  # noqa: E402

import _inputs  # noqa: E402  (tests/fuzz/_inputs.py)

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def resident_mib() -> float:
    """Resident memory of this process in MiB (``/proc/self/statm``; peak RSS where there is no /proc)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 2**20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def fuzz(cases: int, seed: int) -> tuple[int, list[str]]:
    """Run the three parsers on ``cases`` inputs each; return the count and the violations."""
    parsers = [
        ("parse_locator_answer", _inputs.VLM_ANSWERS, _inputs.check_vlm),
        ("parse_instruction", _inputs.INSTRUCTIONS, _inputs.check_instruction),
        ("parse_spatial_caption", _inputs.captions(), _inputs.check_caption),
    ]
    total, violations = 0, []
    for offset, (name, pool, check) in enumerate(parsers):
        start = time.perf_counter()
        count = bad = 0
        for text in _inputs.fuzz_inputs(pool, cases, seed + offset):
            count += 1
            try:
                check(text)
            except Exception as error:  # noqa: BLE001 - every escape is a finding
                bad += 1
                if len(violations) < 20:
                    violations.append(f"{name}({text!r:.200}): {type(error).__name__}: {error!s:.200}")
        total += count
        print(f"fuzz {name}: {count} inputs ({len(pool)} real examples), {bad} violations, "
              f"{time.perf_counter() - start:.1f} s", flush=True)
    return total, violations


def soak(episodes: int, steps: int, sample_every: int, image_size: int, seed: int) -> tuple[int, list[float]]:
    """Seeded random-action episodes through the oracle evidence pipeline; return (lost, RSS samples)."""
    from torchrl.envs import TransformedEnv

    from talker_rl import schema
    from talker_rl.testing import PointTabletopEnv
    from talker_rl.transforms import make_evidence_pipeline

    env = TransformedEnv(PointTabletopEnv(image_size=image_size, max_episode_steps=steps), make_evidence_pipeline())
    lost, samples = 0, []
    start = time.perf_counter()
    try:
        for episode in range(episodes):
            try:
                env.set_seed(seed + episode)
                with torch.no_grad():
                    rollout = env.rollout(steps, break_when_any_done=True)
                complete = (
                    rollout.shape[0] >= 1
                    and bool(rollout.get(("next", "done"))[-1].all())
                    and rollout.get(schema.KEYFRAME_KEY, None) is not None
                    and bool(rollout.get(schema.KEYFRAME_KEY)[0].all())  # the initial frame is a keyframe
                )
                if not complete:
                    lost += 1
                del rollout
            except Exception as error:  # noqa: BLE001 - a lost episode, reported
                lost += 1
                print(f"soak: episode {episode} lost: {type(error).__name__}: {error!s:.200}", flush=True)
            if (episode + 1) % sample_every == 0:
                gc.collect()
                samples.append(resident_mib())
                print(f"soak: {episode + 1} episodes, resident {samples[-1]:.1f} MiB, "
                      f"{(time.perf_counter() - start) / (episode + 1):.2f} s/episode", flush=True)
    finally:
        env.close()
    return lost, samples


def worker_faults(count: int, seed: int) -> tuple[int, int]:
    """``count`` faulty episodes among ``count`` healthy ones; return (faults injected, episodes lost)."""
    import functools

    from tensordict.nn import TensorDictModule

    from talker_rl import schema
    from talker_rl.evaluation import EvalPolicy, make_eval_env, run_episodes
    from talker_rl.testing import FaultyPointEnv

    if count == 0:
        return 0, 0
    actor = TensorDictModule(lambda s: torch.tensor([0.5, 0.2, 0.0, 0.0]).expand(*s.shape[:-1], 2, 4).clone(),
                             in_keys=[schema.STATE_KEY], out_keys=[schema.ACTION_CHUNK_KEY])
    injected = lost = 0
    for i in range(count):
        fail_seed = seed + 2 * i
        make = functools.partial(FaultyPointEnv, image_size=16, max_episode_steps=8, fail_seed=fail_seed,
                                 fail_step=3, mode="raise" if i % 2 == 0 else "nan")
        env, workers = make_eval_env(make, num_envs=2)
        try:
            rows = run_episodes(env, workers, EvalPolicy(actor, caption_mode="empty"), seeds=[fail_seed, fail_seed + 1],
                                max_steps=8)
        finally:
            env.close()
        injected += 1
        faults = {row["seed"]: row["fault"] for row in rows}
        lost += 2 - len(faults)
        if faults.get(fail_seed) is None or faults.get(fail_seed + 1) is not None:
            lost += 1  # the fault was not reported where it happened, or leaked into the other worker
    print(f"faults: {injected} simulator faults in eval workers, {lost} episodes lost", flush=True)
    return injected, lost


def backend_faults(count: int, seed: int) -> tuple[int, int]:
    """Detector calls that raise (every other call) over oracle-pipeline episodes; return (injected, lost)."""
    from torchrl.envs import TransformedEnv

    from talker_rl.testing import PointTabletopEnv
    from talker_rl.tools import GuardedBackend
    from talker_rl.transforms import make_evidence_pipeline
    from talker_rl.transforms._detection import ObjectDetection

    if count == 0:
        return 0, 0

    class EveryOther:
        def __init__(self, backend) -> None:
            self.backend, self.calls, self.raised = backend, 0, 0

        def __call__(self, *args):
            self.calls += 1
            if self.calls % 2 and self.raised < count:
                self.raised += 1
                raise RuntimeError("injected backend fault")
            return self.backend(*args)

    pipeline = make_evidence_pipeline(period=1)
    detection = next(t for t in pipeline if isinstance(t, ObjectDetection))
    flaky = EveryOther(detection.backend)
    detection.backend = guard = GuardedBackend(flaky, "detector")
    env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=8), pipeline)
    lost = episodes = 0
    logging.getLogger("talker_rl").setLevel(logging.ERROR)  # the guard's warnings: counted, not printed
    try:
        while flaky.raised < count:
            env.set_seed(seed + episodes)
            episodes += 1
            try:
                with torch.no_grad():
                    rollout = env.rollout(8, break_when_any_done=False)
                lost += int(rollout.shape[0] != 8)
            except Exception as error:  # noqa: BLE001 - a lost episode, reported
                lost += 1
                print(f"faults: backend episode lost: {type(error).__name__}: {error!s:.200}", flush=True)
    finally:
        env.close()
        logging.getLogger("talker_rl").setLevel(logging.NOTSET)
    if guard.errors != flaky.raised:
        lost += 1  # a fault the guard did not count
    print(f"faults: {flaky.raised} detector faults over {episodes} episodes, {guard.errors} counted, "
          f"{lost} episodes lost", flush=True)
    return flaky.raised, lost


def kills(count: int, episodes: int, seed: int) -> tuple[int, int]:
    """SIGKILL ``talker-rl collect`` ``count`` times at random, finish it; return (kills, episodes lost or duplicated)."""
    import json
    import random
    import signal
    import subprocess
    import tempfile

    if count == 0:
        return 0, 0
    rng = random.Random(seed)
    out = Path(tempfile.mkdtemp()) / "demos"
    argv = [sys.executable, "-m", "talker_rl.cli", "collect", "--env", "testing:point", "--episodes", str(episodes),
            "--image-size", "16", "--videos", "0", "--logger", "none", "--max-steps", "6", "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done_kills = 0
    for _ in range(count):
        process = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            process.wait(timeout=rng.uniform(3.0, 8.0))
        except subprocess.TimeoutExpired:
            process.send_signal(signal.SIGKILL)
            process.wait()
            done_kills += 1
    subprocess.run(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600, check=True)
    indices = [e["index"] for e in json.loads((out / "manifest.json").read_text())["episodes"]]
    lost = len(set(range(episodes)) - set(indices)) + (len(indices) - len(set(indices)))
    print(f"faults: {done_kills} SIGKILLs of collect ({count - done_kills} runs finished first), "
          f"{len(indices)}/{episodes} episodes on disk, {lost} lost or duplicated", flush=True)
    return done_kills, lost


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", type=int, default=100_000, help="fuzz inputs per parser")
    parser.add_argument("--soak-episodes", type=int, default=200, help="episodes of the soak (the issue: 1000)")
    parser.add_argument("--episode-steps", type=int, default=20, help="steps per soak episode")
    parser.add_argument("--sample-every", type=int, default=50, help="episodes between resident-memory samples")
    parser.add_argument("--image-size", type=int, default=32, help="point-env camera size")
    parser.add_argument("--max-growth-mib", type=float, default=20.0, help="allowed resident-memory growth")
    parser.add_argument("--worker-faults", type=int, default=10, help="simulator faults injected in eval workers")
    parser.add_argument("--backend-faults", type=int, default=20, help="detector backend calls that raise")
    parser.add_argument("--kills", type=int, default=2, help="SIGKILLs of a collect subprocess")
    parser.add_argument("--kill-episodes", type=int, default=6, help="episodes of the killed collect")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.cases < 0 or args.soak_episodes < 0 or args.episode_steps < 1 or args.sample_every < 1:
        parser.error("--cases and --soak-episodes must be >= 0, --episode-steps and --sample-every >= 1")
    torch.set_num_threads(1)

    fuzzed, violations = fuzz(args.cases, args.seed)
    for line in violations:
        print("violation:", line)
    lost, samples = soak(args.soak_episodes, args.episode_steps, args.sample_every, args.image_size, args.seed)
    growth = samples[-1] - samples[0] if len(samples) >= 2 else 0.0
    injected = 0
    for injector in (lambda: worker_faults(args.worker_faults, args.seed + 100),
                     lambda: backend_faults(args.backend_faults, args.seed + 200),
                     lambda: kills(args.kills, args.kill_episodes, args.seed)):
        count, missing = injector()
        injected, lost = injected + count, lost + missing
    if samples:
        print(f"soak: {args.soak_episodes} episodes x {args.episode_steps} steps, resident MiB every "
              f"{args.sample_every} episodes: {', '.join(f'{s:.1f}' for s in samples)}; bound {args.max_growth_mib} MiB")
    failed = bool(violations) or lost > 0 or growth > args.max_growth_mib
    print(f"fuzzed {fuzzed} inputs, injected {injected} faults, lost {lost} episodes, memory growth {growth:.1f} MiB")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
