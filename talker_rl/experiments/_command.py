"""``talker-rl experiment ACTION --config experiments/NAME.toml``: the paper's grids, resumable, aggregated.

Actions::

    run (default)  run every unfinished cell of the grid (collect -> data-engine ->
                   train-sft -> eval), then aggregate. One folder per cell under
                   --root (default: the config's root, runs/experiments) with
                   cell.json (its exact command and config), out/ and a done.json
                   written last. Killed at any moment and started again, it redoes
                   only the unfinished cells (a half-written cell is removed and
                   redone, never counted; a train cell resumes from train-sft's
                   latest intact checkpoint). --jobs N: N cells at a time, one
                   process each, each started once the cells it needs are done
                   (an eval cell does not wait for the other train cells);
                   --background: detach, log to
                   <root>/<name>.log, return the pid at once.
    aggregate      write <results>/<name>.json (the config's layout), _per_seed.json,
                   .md and .png from the finished eval cells (pooled rate = total
                   successes / total episodes over seeds, 95 % Wilson intervals).
    compare        pair this grid (A) with --against B (another config, cells in the same
                   root) episode by episode: for each task, demos, variant and method both
                   have, the episodes both / only A / only B / neither solve and the exact
                   McNemar p; writes <results>/<A>_vs_<B>.json and .md (ablations of a
                   setting no sweep covers: the demos' expert, a train-sft flag).
    plan           the cells per stage and the estimated wall time on this machine.
    status         done / unfinished / pending cells per stage.

The config format and the shipped grids are described in docs/experiments.md.
"""
from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

__all__ = ["ExperimentCommandConfig", "run", "add_arguments", "ACTIONS"]

#: The actions of ``talker-rl experiment``.
ACTIONS = ("run", "aggregate", "compare", "plan", "status")


@dataclass
class _Flags:
    """The flags of ``talker-rl experiment`` (the action is positional)."""

    config: str = ""
    """experiment config file (experiments/*.toml or .json; required)"""
    root: str = ""
    """folder of the cell directories (default: the config's root)"""
    results: str = ""
    """folder of the aggregated files (default: the config's results, docs/results)"""
    jobs: int = 1
    """cells run at the same time, one process each, each once the cells it needs are done (1: in this process)"""
    threads: int = 1
    """torch threads of each worker process (--jobs > 1 or --isolate; 0: torch's default)"""
    isolate: bool = True
    """run: every cell in a fresh process (no state carried between cells); --no-isolate: in this process"""
    until: Literal["collect", "annotate", "train", "eval"] = "eval"
    """run: the last stage to run"""
    keep_going: bool = False
    """run: after a failed cell, run the cells that do not need it (then fail)"""
    aggregate: bool = True
    """run: aggregate when every cell ran"""
    background: bool = False
    """run: detach, write the log to <root>/<name>.log and return its pid"""
    against: str = ""
    """compare: the reference experiment config (B) whose cells --config's (A) are paired with"""


@dataclass
class ExperimentCommandConfig(_Flags):
    """Arguments of ``talker-rl experiment``."""

    action: Literal["run", "aggregate", "compare", "plan", "status"] = "run"
    """what to do: run, aggregate, compare, plan or status"""

    def __post_init__(self) -> None:
        if not self.config:
            raise ValueError("config must be set: pass --config experiments/NAME.toml (see docs/experiments.md).")
        if self.action not in ACTIONS:
            raise ValueError(f"Unknown action {self.action!r}. Available: {list(ACTIONS)}.")
        if self.action == "compare" and not self.against:
            raise ValueError("compare needs --against experiments/REFERENCE.toml (the grid B that --config is paired with).")
        if self.against and self.action != "compare":
            raise ValueError(f"--against is read by compare only, got action {self.action!r}.")
        if self.jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {self.jobs}.")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}.")
        if self.until not in ("collect", "annotate", "train", "eval"):
            raise ValueError(f"Unknown until {self.until!r}. Available: ['collect', 'annotate', 'train', 'eval'].")

    def aggregate_command(self) -> str:
        """The command line that regenerates the aggregated files."""
        words = ["talker-rl", "experiment", "aggregate", "--config", self.config]
        if self.root:
            words += ["--root", self.root]
        if self.results:
            words += ["--results", self.results]
        return shlex.join(words)


def _plan_table(experiment, estimate: dict) -> str:
    lines = ["| stage | cells | estimated hours |", "|---|---|---|"]
    for stage, row in estimate["stages"].items():
        lines.append(f"| {stage} | {row['cells']} | {row['seconds'] / 3600:.2f} |")
    lines.append(f"| total | {sum(r['cells'] for r in estimate['stages'].values())} | {estimate['total_h']:.2f} |")
    return "\n".join(lines)


def _background(config: ExperimentCommandConfig, experiment) -> dict:
    root = Path(config.root or experiment.root)
    root.mkdir(parents=True, exist_ok=True)
    log = root / f"{experiment.name}.log"
    words = [sys.executable, "-m", "talker_rl.cli", "experiment", "run", "--config", config.config,
             "--jobs", str(config.jobs), "--threads", str(config.threads), "--until", config.until,
             "--keep-going" if config.keep_going else "--no-keep-going",
             "--aggregate" if config.aggregate else "--no-aggregate", "--no-background",
             "--isolate" if config.isolate else "--no-isolate"]
    if config.root:
        words += ["--root", config.root]
    if config.results:
        words += ["--results", config.results]
    with open(log, "a") as stream:
        process = subprocess.Popen(words, stdout=stream, stderr=stream, stdin=subprocess.DEVNULL,
                                   start_new_session=True)
    status = shlex.join(["talker-rl", "experiment", "status", "--config", config.config]
                        + (["--root", config.root] if config.root else []))
    return {"pid": process.pid, "log": str(log), "status_command": status,
            "table": f"experiment {experiment.name} runs in the background: pid {process.pid}, log {log}"}


def run(config: ExperimentCommandConfig) -> dict:
    """The command-line entry: the action of ``config`` on its experiment.

    Returns:
        run: the runner's summary (plus ``"files"`` when aggregated); aggregate and
        compare: ``{"files"}``; plan: the cost estimate per stage; status: the cell counts per
        stage; each with ``"table"`` (printed first).

    Raises:
        FileNotFoundError, ValueError: for a missing or invalid experiment config.
        BlockingIOError: when another runner works in the root.
        RuntimeError: when a cell failed.
    """
    from talker_rl.experiments import (
        aggregate,
        estimate_cost,
        experiment_status,
        load_experiment,
        plan_cells,
        run_experiment,
    )

    experiment = load_experiment(config.config)
    root = config.root or experiment.root
    results = config.results or experiment.results
    if config.action == "plan":
        from talker_rl.experiments import cell_state

        cells = plan_cells(experiment, root=root)
        estimate = estimate_cost(experiment, cells)
        # cells another experiment (or an earlier run) already finished in this root cost nothing more
        remaining = sum(estimate["cells"][c.id] for c in cells if cell_state(c, root) != "done")
        table = _plan_table(experiment, estimate) + f"\n\nnot yet done in {root}: {remaining / 3600:.2f} h"
        return {"experiment": experiment.name, "root": root, "stages": estimate["stages"],
                "total_h": estimate["total_h"], "remaining_h": remaining / 3600, "table": table}
    if config.action == "status":
        status = experiment_status(experiment, root=root)
        table = "\n".join(["| stage | done | unfinished | pending |", "|---|---|---|---|"] + [
            f"| {stage} | {row['done']} | {row['unfinished']} | {row['pending']} |"
            for stage, row in status["stages"].items()])
        return {**status, "table": table}
    if config.action == "compare":
        from talker_rl.experiments import compare_experiments

        words = ["talker-rl", "experiment", "compare", "--config", config.config, "--against", config.against]
        words += (["--root", config.root] if config.root else []) + (["--results", config.results] if config.results else [])
        written = compare_experiments(experiment, load_experiment(config.against), root=root, out=results,
                                      command=shlex.join(words))
        return {"files": written["files"], "table": written["table"]}
    if config.action == "aggregate":
        written = aggregate(experiment, root=root, out=results, command=config.aggregate_command())
        return {"files": written["files"], "table": written["table"]}
    if config.background:
        return _background(config, experiment)
    summary = run_experiment(experiment, root=root, jobs=config.jobs, until=config.until,
                             keep_going=config.keep_going, threads=config.threads, isolate=config.isolate)
    summary["table"] = f"experiment {experiment.name}: {summary['done']}/{summary['cells']} cells done, " \
                       f"{len(summary['ran'])} run now"
    if config.aggregate and config.until == "eval":
        written = aggregate(experiment, root=root, out=results, command=config.aggregate_command())
        summary["files"] = written["files"]
        summary["table"] = written["table"]
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    parser.add_argument("action", nargs="?", choices=ACTIONS, default="run",
                        help="run (default), aggregate, compare, plan or status")
    add_dataclass_arguments(parser, _Flags)
