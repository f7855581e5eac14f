"""Caption data-engine throughput: captions/s and round-trip filter checks/s in one process.

Usage: .venv/bin/python benchmarks/captions.py [--tuples 300] [--seed 0]

Draws ``--tuples`` random evidence tuples (1-2 arms, 0-3 objects from the
detector / VLM / abstained, some with several matches, image sizes 64-224)
and times, in one process:

* ``pool``: :meth:`CaptionEngine.pool` from an :class:`EvidenceTuple` --
  realise candidates over the slot grammar, round-trip filter every one,
  keep the 24 distinct survivors. Reported as captions (pool entries) per
  second; the engine's per-tuple memo is bypassed (every tuple is new).
* ``pool from TensorDict``: the same, starting from one step's TensorDict
  (includes reading the evidence keys), as :class:`CaptionRenderer` does.
* ``filter``: :meth:`RoundTripFilter.check` alone on the pooled captions
  (parse + check), per second.

Both wall-clock and process CPU time are reported: on a shared machine the CPU
rate is the one to compare with the target (>= 5,000 captions/s).
"""
from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "captions"))

from talker_rl import schema  # noqa: E402
from talker_rl.captions import CaptionEngine, EvidenceTuple, RoundTripFilter  # noqa: E402


def as_step(t: EvidenceTuple) -> TensorDict:
    """One step's TensorDict holding the evidence of ``t`` (the key contract)."""
    nan = float("nan")
    k = max(len(t.objects), 1)
    td = TensorDict({
        schema.IMAGE_KEY: torch.zeros(3, *t.image_size, dtype=torch.uint8),
        schema.GRIPPER_UV_KEY: torch.tensor([list(g.uv) if g.uv else [nan, nan] for g in t.grippers]),
        schema.GRIPPER_VISIBLE_KEY: torch.tensor([g.uv is not None for g in t.grippers]),
        schema.GRIPPER_DEPTH_KEY: torch.tensor([nan if g.depth is None else g.depth for g in t.grippers]),
        schema.OBJECTS_UV_KEY: torch.tensor([list(o.uv) if o.uv else [nan, nan] for o in t.objects] or [[nan, nan]]),
        schema.OBJECTS_DEPTH_KEY: torch.tensor([nan if o.depth is None else o.depth for o in t.objects] or [nan]),
        schema.OBJECTS_SCORE_KEY: torch.tensor([o.score for o in t.objects] or [0.0]),
        schema.OBJECTS_SOURCE_KEY: torch.tensor([o.source for o in t.objects] or [0]),
        schema.OBJECTS_MASK_KEY: torch.tensor([True] * len(t.objects) or [False]),
    }, batch_size=[])
    td.set("object_queries", NonTensorStack(*([o.name for o in t.objects] or [""])))
    td.set("object_descriptions", NonTensorStack(*([o.description or "" for o in t.objects] or [""])))
    assert td.get(schema.OBJECTS_UV_KEY).shape[0] == k
    return td


def timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    count = fn()
    return count, time.perf_counter() - wall, time.process_time() - cpu


def main(argv: list[str] | None = None) -> int:
    from _caption_strategies import random_tuple

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tuples", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    tuples = list(dict.fromkeys(random_tuple(rng) for _ in range(args.tuples)))  # distinct tuples only
    steps = [as_step(t) for t in tuples]
    CaptionEngine(seed=99).pool(tuples[0])  # warm the caches of the lexicon matcher

    engine = CaptionEngine(seed=args.seed)
    pools: list[list[str]] = []

    def pool_from_tuples():
        pools.extend(engine.pool(t) for t in tuples)
        return sum(map(len, pools))

    engine_td = CaptionEngine(seed=args.seed + 1)

    def pool_from_steps():
        return sum(len(engine_td.pool(td)) for td in steps)

    checker = RoundTripFilter()

    def filter_checks():
        n = 0
        for t, pool in zip(tuples, pools):
            table, geometry = checker.table(t), checker.geometry(t)
            for text in pool:
                checker.check(t, text, table=table, geometry=geometry)
                n += 1
        return n

    rows = [("pool (captions/s)", *timed(pool_from_tuples)),
            ("pool from TensorDict (captions/s)", *timed(pool_from_steps)),
            ("filter (checks/s)", *timed(filter_checks))]
    distinct = [len(set(p)) for p in pools]
    sys.stdout.write(f"{len(tuples)} distinct random tuples, pool size 24, python {sys.version.split()[0]}\n")
    sys.stdout.write(f"{'':36}{'count':>8}{'wall /s':>12}{'CPU /s':>12}\n")
    for name, count, wall, cpu in rows:
        sys.stdout.write(f"{name:36}{count:>8}{count / wall:>12,.0f}{count / cpu:>12,.0f}\n")
    sys.stdout.write(
        f"candidates checked while pooling: {engine.filter.checked}, rejected: {engine.filter.rejected} "
        f"({100 * engine.filter.rejection_rate:.2f} %)\n"
        f"pools with >= 20 distinct of 24: {100 * sum(d >= 20 for d in distinct) / len(distinct):.1f} %; "
        f"filter rejections on pooled captions: {checker.rejected}\n"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
