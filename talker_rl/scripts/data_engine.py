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
per episode (plus the round-trip rejection rate). ``--schedule`` picks a row
of the gating sweep (``initial``, ``gripper_change``, ``periodic``,
``every_decision``; it overrides ``--period`` except for ``periodic``) and
``--centroid-noise-px`` the Gaussian noise on the located centroids of the
robustness study (``--noise-score-decay-px`` lowers their scores with it).

With ``--write-to OUT`` the captioned demos are written to ``OUT`` (the same
episodes plus ``"caption"``) together with ``OUT/annotation.json``, the
complete evidence configuration; ``talker-rl train-sft --demos OUT`` then
trains an In-Context policy with no other step, and the checkpoint carries
that configuration to ``talker-rl eval``. Without ``--write-to`` nothing is
written but the optional ``--out`` summary.

Data safety: the outputs are checked before any work (:func:`check_outputs`):
``--write-to`` and ``--out`` may not lie inside ``--demos`` (nor ``--demos``
inside ``--write-to``), and an existing ``--write-to`` folder or ``--out``
file is refused unless ``--overwrite`` is given (the old one is then moved
aside to ``<path>.old-<timestamp>``, never deleted). The annotated demos are
written to ``<write-to>.partial`` and renamed into place at the end, and the
summary through a temporary file: a failed or killed run leaves no
half-written output that refuses its corrected form.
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
    overwrite: bool = False
    """move an existing --write-to folder / --out file aside to <path>.old-<timestamp> (default: refuse)"""
    device: str = "auto"
    """where the transformers models of --backend hf run: auto (CUDA when available, else CPU), cpu, cuda, cuda:N or mps (not recorded in annotation.json)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.demos:
            raise ValueError("demos is required: pass --demos DIR (a directory written by `talker-rl collect`).")
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0 (0 = all), got {self.episodes}.")
        if self.examples < 0:
            raise ValueError(f"examples must be >= 0, got {self.examples}.")
        from talker_rl._device import resolve_device

        resolve_device(self.device, argument="--device")  # ValueError naming the fix: no such device here

    def evidence(self) -> EvidenceConfig:
        """The evidence configuration part of the arguments."""
        return EvidenceConfig(**{f.name: getattr(self, f.name) for f in fields(EvidenceConfig)})


def check_outputs(config: DataEngineConfig) -> None:
    """Refuse outputs that would overwrite the demos or an existing result (before any work).

    Raises:
        ValueError: when ``--write-to`` or ``--out`` lies inside ``--demos``
            (e.g. ``--out <demos>/manifest.json``), ``--demos`` lies inside
            ``--write-to``, ``--out`` lies inside ``--write-to`` or equals
            it, or an output exists and ``--overwrite`` is not given.
    """
    from talker_rl.scripts._safety import is_inside

    demos = Path(config.demos)
    for flag, value in (("--write-to", config.write_to), ("--out", config.out)):
        if value and is_inside(value, demos):
            raise ValueError(
                f"{flag} {value} lies inside --demos {config.demos}: it would overwrite the demos. "
                f"Pass a {flag} outside the demo directory."
            )
    if config.write_to and is_inside(demos, config.write_to):
        raise ValueError(
            f"--demos {config.demos} lies inside --write-to {config.write_to}: writing there would replace the "
            "demos being read. Pass another --write-to."
        )
    if config.write_to and config.out and is_inside(config.out, config.write_to):
        raise ValueError(
            f"--out {config.out} lies inside --write-to {config.write_to}: pass a summary file outside the "
            "annotated demos."
        )
    if config.overwrite:
        return
    write_to = Path(config.write_to) if config.write_to else None
    if write_to is not None and write_to.exists() and (not write_to.is_dir() or any(write_to.iterdir())):
        raise ValueError(
            f"--write-to {write_to} already exists; pass --overwrite to move it aside to "
            f"{write_to.name}.old-<timestamp> (nothing is deleted), or another --write-to."
        )
    if config.out and Path(config.out).exists():
        raise ValueError(
            f"--out {config.out} already exists; pass --overwrite to move it aside to "
            f"{Path(config.out).name}.old-<timestamp>, or another --out."
        )


def run(config: DataEngineConfig) -> dict:
    """Annotate the demos of ``config.demos`` (writing them to ``--write-to`` if set); return the statistics.

    Returns:
        The summary of :func:`~talker_rl.data.annotate_demos` plus
        ``"seconds"``, ``"config"`` (the arguments) and ``"moved_aside"``
        (the old outputs ``--overwrite`` moved aside).

    Raises:
        FileNotFoundError: when ``config.demos`` is not a demo directory.
        ValueError: for outputs refused by :func:`check_outputs`.
    """
    import shutil

    from talker_rl._device import resolve_device
    from talker_rl.data import annotate_demos, read_manifest
    from talker_rl.scripts._safety import atomic_write_text, move_aside

    check_outputs(config)
    read_manifest(config.demos)  # a missing or corrupt demo directory fails before anything is written
    start = time.perf_counter()
    target = partial = None
    if config.write_to:
        target = Path(config.write_to)
        partial = target.with_name(target.name + ".partial")
        if partial.exists():  # the leftover of a failed or killed run of this command
            shutil.rmtree(partial)
    try:
        summary = annotate_demos(
            config.demos, partial, config.evidence(), episodes=config.episodes, examples=config.examples,
            device=resolve_device(config.device, argument="--device"),
        )
    except BaseException:
        if partial is not None:
            shutil.rmtree(partial, ignore_errors=True)
        raise
    moved = []
    if target is not None:
        if target.exists():
            if any(target.iterdir()) if target.is_dir() else True:
                moved.append(str(move_aside(target)))  # check_outputs: only with --overwrite
            else:
                target.rmdir()  # an empty folder holds nothing
        partial.rename(target)
        summary["target"] = str(target)
    summary.update(seconds=time.perf_counter() - start, config=asdict(config))
    if config.out:
        if Path(config.out).exists():
            moved.append(str(move_aside(config.out)))
        summary["moved_aside"] = moved
        atomic_write_text(config.out, json.dumps(summary, indent=1))
    summary["moved_aside"] = moved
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
