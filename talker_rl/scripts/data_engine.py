"""``talker-rl data-engine``: annotate saved demos with evidence and captions; print the data-engine table.

Reads top to bottom: the arguments (the demo directory, where to write, and
every field of :class:`~talker_rl.data.EvidenceConfig`), then :func:`run`,
which calls :func:`talker_rl.data.annotate_demos`: each stored episode of
``--demos`` (a directory written by ``talker-rl collect``) goes through the
evidence pipeline as a trajectory ``[T]`` (keyframe gate, gripper projection,
depth, detector -> VLM cascade, relations; the last dim read as time), one
round-trip-filtered ``<spatial>`` caption is rendered per keyframe, and the
statistics of the paper's appendix J are accumulated (defined in
:mod:`talker_rl.data._engine_stats`): episodes, annotated keyframes, detector
success %, VLM fallback %, average realisations per tuple, average injections
per episode (plus the round-trip rejection rate).

With ``--write-to OUT`` the captioned demos are written to ``OUT`` (the same
episodes plus ``"caption"``) together with ``OUT/annotation.json``, the
complete evidence configuration; ``talker-rl train-sft --demos OUT`` then
trains an In-Context policy with no other step, and the checkpoint carries
that configuration to ``talker-rl eval``. Without ``--write-to`` nothing is
written but the optional ``--out`` summary.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from talker_rl.data._annotate import EvidenceConfig

__all__ = ["DataEngineConfig", "run", "add_arguments", "main"]


@dataclass
class DataEngineConfig(EvidenceConfig):
    """Arguments of ``talker-rl data-engine`` (the evidence fields are those of EvidenceConfig)."""

    demos: str = ""
    """demo directory written by `talker-rl collect` (required)"""
    write_to: str = ""
    """write the captioned demos and annotation.json here (empty: statistics only)"""
    episodes: int = 0
    """annotate at most this many episodes (0: all of them)"""
    examples: int = 3
    """example captions to include in the summary"""
    out: str = ""
    """optional JSON file for the summary"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.demos:
            raise ValueError("demos is required: pass --demos DIR (a directory written by `talker-rl collect`).")
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0 (0 = all), got {self.episodes}.")
        if self.examples < 0:
            raise ValueError(f"examples must be >= 0, got {self.examples}.")

    def evidence(self) -> EvidenceConfig:
        """The evidence configuration part of the arguments."""
        return EvidenceConfig(**{f.name: getattr(self, f.name) for f in fields(EvidenceConfig)})


def run(config: DataEngineConfig) -> dict:
    """Annotate the demos of ``config.demos`` (writing them to ``--write-to`` if set); return the statistics.

    Returns:
        The summary of :func:`~talker_rl.data.annotate_demos` plus
        ``"seconds"`` and ``"config"`` (the arguments).

    Raises:
        FileNotFoundError: when ``config.demos`` is not a demo directory.
    """
    from talker_rl.data import annotate_demos

    start = time.perf_counter()
    summary = annotate_demos(
        config.demos, config.write_to or None, config.evidence(), episodes=config.episodes, examples=config.examples
    )
    summary.update(seconds=time.perf_counter() - start, config=asdict(config))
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
