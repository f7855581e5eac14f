"""Per-decision latency and control rate of action-only, inject and Gen-CoT decisions on one model.

Usage: .venv/bin/python benchmarks/decision_latency.py [--decisions 40] [--repeats 5] [--threads 1]

One seeded InContextVLA (the default architecture: Qwen2, 4 layers, width 128,
16 image tokens, chunk 8 x 7-DoF = 56 action queries) acts at batch 1 in three
ways, as in the paper's appendix D (Table "Inference efficiency"):

* action-only: no caption; one forward pass per decision.
* inject (ours): the caption is injected on keyframes only -- every
  ``period`` decisions, the default of :class:`talker_rl.transforms.KeyframeGate`
  -- and empty otherwise (paper, "Keyframe gating"), so non-keyframes cost
  exactly an action-only pass and a keyframe one pass over a longer prompt
  (the evidence is read in parallel, never generated). The latency is the mean
  over the schedule, i.e. amortised by the gate.
* Gen-CoT: before every decision the policy writes a rationale of as many
  tokens as the injected caption, token by token with a KV cache, then
  decodes the actions from that cache.

The modes take turns at every decision, ``--repeats`` times over ``--decisions`` decisions
each (a multiple of the period, so keyframes are exactly ``1/period`` of the
schedule). Every decision is timed; the reported latency is, for each kind of
decision (keyframe with caption / without), the minimum (``--estimator
median`` for the median) time, weighted by its share of the schedule: the
amortised mean, robust to the load of a shared machine (the minimum is what
``timeit`` recommends there; the median is also printed on request). Policy compute only: the perception tools that produce the caption
on keyframes are not timed here. Weights are random: latency does
not depend on them, and the Gen-CoT rationale length is fixed
(``min_evidence_tokens = max_evidence_tokens``).
"""
from __future__ import annotations

import argparse
import inspect
import statistics
import time

import torch
from tensordict import TensorDict

from talker_rl import schema

CAPTION = (
    "<spatial>The gripper is at (128,96), depth 0.71; the open white mug is at (170,140), depth 0.79. "
    "The mug is 42 px right and 44 px below the gripper, with +0.08 depth difference indicating that it "
    "is farther away.</spatial>"
)
INSTRUCTION = "put the white mug on the left plate"


def _default_period() -> int:
    from talker_rl.transforms import KeyframeGate

    return int(inspect.signature(KeyframeGate).parameters["period"].default)


def _observation(image_size: int, state_dim: int, caption: str) -> TensorDict:
    generator = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (3, image_size, image_size), dtype=torch.uint8, generator=generator),
                "state": torch.randn(state_dim, generator=generator),
            },
            "language_instruction": INSTRUCTION,
            schema.CAPTION_KEY: caption,
        },
        batch_size=[],
    )


def _time_interleaved(schedules: dict) -> dict[str, list[float]]:
    """Wall time (seconds) of every decision of one pass, the modes taking turns at each
    decision so that they all see the same load of a shared machine."""
    times: dict[str, list[float]] = {name: [] for name in schedules}
    names = list(schedules)
    length = len(schedules[names[0]][1])
    for t in range(length):
        # rotate the order so that no mode always runs right after the same one
        for name in names[t % len(names) :] + names[: t % len(names)]:
            module, observations = schedules[name]
            td = observations[t].clone(False)
            start = time.perf_counter()
            module(td)
            times[name].append(time.perf_counter() - start)
    return times


def _amortised(observations: list[TensorDict], runs: list[list[float]], estimator) -> float:
    """Mean latency over the schedule, robust to load spikes: the ``estimator`` (min or
    median) of the times of each kind of decision (keyframe with a caption, or not),
    weighted by its share of the schedule."""
    kinds = [bool(td[schema.CAPTION_KEY]) for td in observations]
    total = 0.0
    for kind in set(kinds):
        samples = [run[i] for run in runs for i, k in enumerate(kinds) if k == kind]
        total += estimator(samples) * kinds.count(kind) / len(kinds)
    return total


def main() -> None:
    from talker_rl.modules import InContextVLA

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--decisions", type=int, default=40, help="decisions per repeat and mode")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repeats (median reported)")
    parser.add_argument("--period", type=int, default=0, help="keyframe period (0: KeyframeGate's default)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--hidden-size", type=int, default=128)
    parser.add_argument("--num-layers", type=int, default=4)
    parser.add_argument("--estimator", choices=["min", "median"], default="min",
                        help="per decision kind: min (timeit's advice on a loaded machine) or median")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    period = args.period or _default_period()
    if args.decisions % period:
        parser.error(f"--decisions ({args.decisions}) must be a multiple of the keyframe period ({period}).")
    action_dim, state_dim = 7, 8

    torch.manual_seed(0)
    policy = InContextVLA(
        action_dim=action_dim, chunk_size=8, state_dim=state_dim, hidden_size=args.hidden_size,
        num_layers=args.num_layers,
    ).eval()
    caption_tokens = len(policy.tokenizer(CAPTION, add_special_tokens=False).input_ids)
    gen_cot = policy.get_new_version(
        evidence="generate", min_evidence_tokens=caption_tokens, max_evidence_tokens=caption_tokens
    )
    empty = _observation(args.image_size, state_dim, "")
    keyframe = _observation(args.image_size, state_dim, CAPTION)
    schedules = {
        "action-only": (policy, [empty] * args.decisions),
        "inject": (policy, [keyframe if t % period == 0 else empty for t in range(args.decisions)]),
        "inject, every step": (policy, [keyframe] * args.decisions),
        "gen-cot": (gen_cot, [empty] * args.decisions),
    }
    runs: dict[str, list[list[float]]] = {name: [] for name in schedules}
    with torch.inference_mode():
        _time_interleaved({name: (m, obs[:3]) for name, (m, obs) in schedules.items()})  # warm-up
        for _ in range(args.repeats):
            for name, times in _time_interleaved(schedules).items():
                runs[name].append(times)
    estimator = min if args.estimator == "min" else statistics.median
    latency = {name: _amortised(schedules[name][1], runs[name], estimator) * 1e3 for name in schedules}
    rationale = {"action-only": 0, "inject": 0, "inject, every step": 0, "gen-cot": caption_tokens}
    print(
        f"InContextVLA {sum(p.numel() for p in policy.parameters()) / 1e6:.2f} M params, batch 1, "
        f"{args.threads} thread(s), {args.image_size} px, caption {caption_tokens} tokens, "
        f"keyframe period {period}, {args.decisions} decisions x {args.repeats} repeats, {args.estimator} per decision kind"
    )
    print(f"{'policy':<22} {'rationale tokens':>16} {'latency (ms)':>13} {'control (Hz)':>13}")
    for name in schedules:
        print(f"{name:<22} {rationale[name]:>16d} {latency[name]:>13.2f} {1e3 / latency[name]:>13.1f}")
    print(
        f"inject/action-only = {latency['inject'] / latency['action-only']:.2f}, "
        f"gen-cot/inject = {latency['gen-cot'] / latency['inject']:.2f}"
    )


if __name__ == "__main__":
    main()
