"""``talker-rl data-engine``: annotate saved demos and print the data-engine table.

Reads top to bottom: the arguments, then :func:`run`, which loads each stored
episode of ``--demos`` (a directory written by ``talker-rl collect``), runs
the evidence pipeline on the whole trajectory ``[T]`` (keyframe gate, gripper
projection, depth, detector -> VLM cascade, relations; the last dim read as
time), renders one round-trip-filtered ``<spatial>`` caption per keyframe with
:class:`~talker_rl.transforms._captions.CaptionRenderer`, and accumulates the
statistics of the paper's appendix J (defined in
:mod:`talker_rl.data._engine_stats`): episodes, annotated keyframes, detector
success %, VLM fallback %, average realisations per tuple, average injections
per episode (plus the round-trip rejection rate).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

__all__ = ["DataEngineConfig", "run", "add_arguments", "main"]


@dataclass
class DataEngineConfig:
    """Arguments of ``talker-rl data-engine``."""

    demos: str = ""
    """demo directory written by `talker-rl collect` (required)"""
    episodes: int = 0
    """annotate at most this many episodes (0: all of them)"""
    seed: int = 0
    """seed of the caption engine and the evidence pipeline"""
    pool_size: int = 24
    """realisations materialised per evidence tuple"""
    single_template: bool = False
    """render the naive fixed template instead (the ablation)"""
    backend: Literal["oracle", "hf"] = "oracle"
    """perception tools: simulator oracles or transformers models"""
    period: int = 10
    """periodic keyframe trigger in steps (0: initial and gripper changes only)"""
    cascade: Literal["cascade", "detector", "vlm"] = "cascade"
    """object localisation: detector then VLM fallback, detector only, or VLM only"""
    detector_threshold: float = 0.3
    """detector score below which the VLM fallback is asked"""
    detector_dropout: float = 0.0
    """probability that a detection is dropped (robustness studies; drives the fallback rate)"""
    vlm_describe_prob: float = 0.0
    """probability that the scripted VLM answers with a description instead of coordinates"""
    non_keyframe: Literal["empty", "carry"] = "empty"
    """caption of non-keyframe steps: empty, or the last keyframe's"""
    invalid: Literal["raise", "abstain"] = "abstain"
    """invalid evidence (NaN / out-of-image pixels): raise, or describe the object as not located"""
    examples: int = 3
    """example captions to include in the summary"""
    out: str = ""
    """optional JSON file for the summary"""

    def __post_init__(self) -> None:
        if not self.demos:
            raise ValueError("demos is required: pass --demos DIR (a directory written by `talker-rl collect`).")
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0 (0 = all), got {self.episodes}.")
        if self.pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {self.pool_size}.")
        if self.period < 0:
            raise ValueError(f"period must be >= 0 (0 = no periodic keyframes), got {self.period}.")
        if not 0.0 <= self.detector_dropout <= 1.0:
            raise ValueError(f"detector_dropout must be in [0, 1], got {self.detector_dropout}.")
        if not 0.0 <= self.vlm_describe_prob <= 1.0:
            raise ValueError(f"vlm_describe_prob must be in [0, 1], got {self.vlm_describe_prob}.")
        if self.examples < 0:
            raise ValueError(f"examples must be >= 0, got {self.examples}.")


def run(config: DataEngineConfig) -> dict:
    """Annotate the demos of ``config.demos`` and return the statistics.

    Returns:
        The :meth:`~talker_rl.data._engine_stats.DataEngineStats.summary` dict
        plus ``"env"``, ``"table"`` (the formatted table), ``"examples"``
        (example captions), ``"rejections"`` (round-trip rejection reasons) and
        ``"seconds"``.

    Raises:
        FileNotFoundError: when ``config.demos`` is not a demo directory.
    """
    import torch

    from talker_rl.captions import CaptionEngine
    from talker_rl.data import iter_episodes, read_manifest
    from talker_rl.data._engine_stats import DataEngineStats, caption_list, format_table
    from talker_rl.transforms import make_evidence_pipeline
    from talker_rl.transforms._captions import CaptionRenderer

    start = time.perf_counter()
    manifest = read_manifest(config.demos)
    pipeline = make_evidence_pipeline(
        backend=config.backend,
        period=config.period or None,
        cascade=config.cascade,
        detector_threshold=config.detector_threshold,
        detector_dropout=config.detector_dropout,
        vlm_describe_prob=config.vlm_describe_prob,
        seed=config.seed,
    )
    engine = CaptionEngine(
        seed=config.seed,
        pool_size=config.pool_size,
        single_template=config.single_template,
        invalid=config.invalid,
    )
    renderer = CaptionRenderer(engine, non_keyframe=config.non_keyframe)
    stats = DataEngineStats()
    examples: list[str] = []
    for index, episode in enumerate(iter_episodes(config.demos)):
        if config.episodes and index >= config.episodes:
            break
        with torch.no_grad():
            annotated = renderer(pipeline(episode.to_tensordict()))
        stats.add_episode(annotated, engine)
        for caption in caption_list(annotated.get(renderer.caption_key)):
            if caption and len(examples) < config.examples:
                examples.append(caption)
    stats.record_filter(engine)
    summary = stats.summary()
    summary.update(
        env=manifest.get("env", ""),
        table=format_table(summary, title=manifest.get("env", "")),
        examples=examples,
        rejections=dict(engine.filter.reasons),
        seconds=time.perf_counter() - start,
        config=asdict(config),
    )
    if config.out:
        Path(config.out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.out).write_text(json.dumps(summary, indent=1))
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, DataEngineConfig)


def main(argv: list[str] | None = None) -> int:
    """``python -m talker_rl.scripts.data_engine --demos DIR``: print the table and examples."""
    from talker_rl.scripts._args import dataclass_from_namespace

    parser = argparse.ArgumentParser(prog="talker-rl data-engine", description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        config = dataclass_from_namespace(DataEngineConfig, args)
    except ValueError as error:
        parser.error(str(error))
    summary = run(config)
    sys.stdout.write(summary["table"] + "\n")
    for caption in summary["examples"]:
        sys.stdout.write(caption + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
