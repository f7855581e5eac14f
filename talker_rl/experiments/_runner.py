"""The resumable runner: one folder per cell, a ``done.json`` marker written last.

Layout of ``<root>/<cell-id>/``:
    ``cell.json``   written first: the stage, the exact ``talker-rl`` command, every
                    field of its config, the input cells, the grid labels, and the CPU
                    kernels it runs on (:func:`talker_rl._kernels.cpu_kernels`: a seeded
                    cell repeats its numbers on the same kernels).
    ``out/``        what the command writes (demos, annotated demos, the train-sft run,
                    the evaluation's ``results.json``).
    ``done.json``   written last, atomically (temporary file, fsync, rename): the result
                    (and the kernels again).
                    Only cells with it count; aggregation reads it (and, for the
                    paired comparison, a finished eval cell's ``out/results.json``).

A cell folder without ``done.json`` is the leftover of a killed or failed run: it is
removed and the cell redone, except a train cell whose ``cell.json`` is unchanged,
which train-sft resumes from its latest intact checkpoint (its documented resume:
the same weights as an uninterrupted run, also after a ``SIGKILL``). A cell runs once
the cells it needs are done (collect before annotate before train before eval); ``jobs > 1``
runs that many cells at a time in worker processes (forkserver), an eval cell starting as
soon as its own train cell is done, while other train cells still run. Another runner on the
same root is refused (``<root>/.runner.lock``). Every start, finish, failure and clean-up is appended to
``<root>/events.jsonl``.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import time
from datetime import datetime, timezone
from pathlib import Path

from talker_rl._kernels import cpu_kernels
from talker_rl.experiments._plan import STAGES, Cell, plan_cells

__all__ = ["run_experiment", "read_done", "cell_state", "experiment_status", "run_cell", "DONE_FILE", "CELL_FILE"]

DONE_FILE = "done.json"
CELL_FILE = "cell.json"
_LOCK = ".runner.lock"
_EVENTS = "events.jsonl"
_log = logging.getLogger("talker_rl.experiments")


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _atomic_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as stream:
        stream.write(json.dumps(data, indent=1, default=str))
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(tmp, path)


def _event(root: Path, cell_id: str, event: str, **extra) -> None:
    with open(root / _EVENTS, "a") as stream:
        stream.write(json.dumps({"time": _now(), "pid": os.getpid(), "cell": cell_id, "event": event, **extra}) + "\n")


def read_done(directory: str | Path, cell_id: str | None = None) -> dict | None:
    """The ``done.json`` of a cell folder, or ``None`` when the cell is not finished.

    A marker that does not parse, or names another cell, counts as not finished.

    Examples:
        >>> import tempfile
        >>> read_done(tempfile.mkdtemp()) is None
        True
    """
    path = Path(directory) / DONE_FILE
    try:
        done = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(done, dict) or (cell_id is not None and done.get("id") != cell_id):
        return None
    return done


def cell_state(cell: Cell, root: str | Path) -> str:
    """``"done"`` (``done.json``), ``"unfinished"`` (a folder without it) or ``"pending"`` (no folder)."""
    directory = cell.directory(root)
    if read_done(directory, cell.id) is not None:
        return "done"
    return "unfinished" if directory.exists() else "pending"


def _cell_record(cell: Cell) -> dict:
    return {"id": cell.id, "stage": cell.stage, "command": cell.command, "config": cell.config,
            "options": cell.options, "needs": list(cell.needs), "labels": cell.labels}


def _run_stage(cell: Cell, progress: bool) -> dict:
    """Run the cell's command through its Python entry (the same config the CLI would build); its result."""
    config = cell.config
    if cell.stage == "collect":
        from talker_rl.scripts.collect import CollectConfig, collect

        summary = collect(CollectConfig(**config), progress=progress)
        return {k: summary[k] for k in ("episodes", "success_rate", "steps", "bytes") if k in summary}
    if cell.stage == "annotate":
        from talker_rl.scripts.data_engine import DataEngineConfig
        from talker_rl.scripts.data_engine import run as annotate

        summary = annotate(DataEngineConfig(**config))
        return {k: v for k, v in summary.items() if isinstance(v, (int, float, str)) and k != "table"}
    if cell.stage == "train":
        from talker_rl.scripts.train_sft import TrainSFTConfig
        from talker_rl.scripts.train_sft import run as train

        summary = train(TrainSFTConfig(**config), progress=progress)
        return {"policy": summary["policy"], "steps": summary["steps"], "start_step": summary["start_step"],
                "kind": summary["kind"], "final_action_accuracy": summary["final_action_accuracy"],
                "metrics": summary["metrics"]}
    from talker_rl.scripts.evaluate import EvalConfig
    from talker_rl.scripts.evaluate import run as evaluate

    # exactly what `talker-rl eval` runs (its progress bar included)
    summary = evaluate(EvalConfig(**config))
    task = summary["tasks"][cell.labels["task"]]
    return {**task, "results": summary["results"], "protocol": summary["protocol"]}


def run_cell(cell: Cell, root: str | Path, *, progress: bool = False) -> dict:
    """Run one cell in its folder and write its ``done.json`` last; return the marker.

    A leftover folder without marker is removed first (a train cell with the same
    ``cell.json`` is resumed by train-sft instead).

    Raises:
        RuntimeError: when an input cell is not done.
        Exception: whatever the stage's command raises (the folder stays without marker).
    """
    root = Path(root)
    directory = cell.directory(root)
    done = read_done(directory, cell.id)
    if done is not None:
        return done
    for need in cell.needs:
        if read_done(root / need, need) is None:
            raise RuntimeError(f"cell {cell.id} needs {need}, which is not done.")
    record = {**_cell_record(cell), "kernels": cpu_kernels()}
    if directory.exists():
        keep = False
        if cell.stage == "train":
            try:
                previous = json.loads((directory / CELL_FILE).read_text())
                keep = previous["config"] == cell.config
            except (OSError, json.JSONDecodeError, KeyError, TypeError):
                keep = False
            if keep and previous.get("kernels", record["kernels"]) != record["kernels"]:
                # resuming is still exact up to the checkpoint; the steps after it run on other kernels
                _log.warning("cell %s started on other CPU kernels (%s) than this process runs (%s): the resumed "
                             "steps will not repeat the first run's floats", cell.id, previous["kernels"],
                             record["kernels"])
        if not keep:
            shutil.rmtree(directory)
        _event(root, cell.id, "resumed" if keep else "cleaned")
        _log.warning("cell %s was left unfinished: %s", cell.id, "resumed by train-sft" if keep else "redone")
    directory.mkdir(parents=True, exist_ok=True)
    _atomic_json(directory / CELL_FILE, {**record, "started": _now()})
    _event(root, cell.id, "start")
    _log.info("cell %s: %s", cell.id, cell.command)
    tick = time.perf_counter()
    try:
        result = _run_stage(cell, progress)
    except BaseException as error:
        _event(root, cell.id, "failed", error=f"{type(error).__name__}: {error}")
        raise
    seconds = time.perf_counter() - tick
    done = {"id": cell.id, "stage": cell.stage, "command": cell.command, "labels": cell.labels,
            "result": result, "seconds": seconds, "finished": _now(), "kernels": record["kernels"]}
    _atomic_json(directory / DONE_FILE, done)
    _event(root, cell.id, "done", seconds=round(seconds, 3))
    return done


def _watch_parent(pid: int, level: int = logging.WARNING) -> None:
    """Worker initializer: exit when the runner is gone (a SIGKILLed runner must not leave cells running).

    Also sends the worker's stdout to stderr (the runner's stdout holds the CLI's summary only)
    and keeps torchrl's own logger at the runner's level.
    """
    import sys
    import threading

    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    logging.getLogger("torchrl").setLevel(level)

    def watch():
        while True:
            time.sleep(1.0)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _worker(cell: Cell, root: str, threads: int) -> dict:
    if threads:
        import torch

        torch.set_num_threads(threads)
    return run_cell(cell, root, progress=False)


def experiment_status(config, *, root: str | Path | None = None) -> dict:
    """Per stage, how many cells are done, unfinished (a folder without marker) and pending.

    Returns:
        ``{"root", "stages": {stage: {"done", "unfinished", "pending"}}, "unfinished": [ids], "cells", "done"}``.

    Examples:
        >>> import tempfile
        >>> from talker_rl.experiments import ExperimentConfig
        >>> config = ExperimentConfig(name="s", tasks=["testing:point"], methods=["bc"], root=tempfile.mkdtemp())
        >>> experiment_status(config)["stages"]["train"]
        {'done': 0, 'unfinished': 0, 'pending': 1}
    """
    root = Path(config.root if root is None else root)
    cells = plan_cells(config, root=root)
    stages = {stage: {"done": 0, "unfinished": 0, "pending": 0} for stage in STAGES}
    unfinished = []
    for cell in cells:
        state = cell_state(cell, root)
        stages[cell.stage][state] += 1
        if state == "unfinished":
            unfinished.append(cell.id)
    done = sum(s["done"] for s in stages.values())
    return {"root": str(root), "cells": len(cells), "done": done, "stages": stages, "unfinished": unfinished}


class _Lock:
    """An exclusive ``flock`` on ``<root>/.runner.lock`` (released by the kernel when the process dies)."""

    def __init__(self, root: Path) -> None:
        self.path = root / _LOCK
        self.stream = None

    def __enter__(self):
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stream = open(self.path, "a+")
        try:
            fcntl.flock(self.stream, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.stream.seek(0)
            holder = self.stream.read().strip()
            self.stream.close()
            raise BlockingIOError(
                f"another experiment runner (pid {holder or '?'}) is working in {self.path.parent}: wait for it, or "
                "stop it (its cells stay resumable), then run again."
            ) from None
        self.stream.seek(0)
        self.stream.truncate()
        self.stream.write(str(os.getpid()))
        self.stream.flush()
        return self

    def __exit__(self, *exc) -> None:
        self.stream.close()


def _finished_future(call):
    """A done Future holding ``call()``'s result or exception (the in-process path of :func:`run_when_ready`)."""
    from concurrent.futures import Future

    future = Future()
    try:
        future.set_result(call())
    except Exception as error:
        future.set_exception(error)
    return future


def run_when_ready(cells, done: set, submit, *, jobs: int, keep_going: bool = False, on_finish=None,
                   raise_first: bool = False) -> tuple[list, dict, list]:
    """Start each cell as soon as every cell it needs is done, at most ``jobs`` at a time, in plan order.

    A cell of a later stage does not wait for the whole earlier stage: an eval cell starts when its
    own train cell is done, while other train cells still run (a stage-by-stage runner leaves
    ``jobs - 1`` processes idle behind the slowest cell of every stage). Among the cells that could
    start, the earliest in ``cells`` (plan order: stage, then grid order) goes first.

    Args:
        cells (list of Cell): the cells to run (not done), in plan order.
        done (set): ids of the finished cells; the cells finished here are added.
        submit (callable): ``submit(cell) -> concurrent.futures.Future`` of the cell's run.

    Keyword Args:
        jobs (int): cells running at the same time.
        keep_going (bool): after a failure, still start the cells that do not need the failed one
            (otherwise start nothing more and wait for the running ones).
        on_finish (callable, optional): called with each cell that finished (done or failed).
        raise_first (bool): re-raise a failure at once (the in-process path without ``keep_going``).

    Returns:
        ``(ran, failed, skipped)``: the ids done here in finishing order, ``{id: error}``, and the ids
        never started (a cell they need failed, or the run stopped at a failure).
    """
    from concurrent.futures import FIRST_COMPLETED, wait

    pending = list(cells)
    running: dict = {}
    ran: list = []
    failed: dict = {}
    stopped = False
    while True:
        if not stopped:
            for cell in list(pending):
                if len(running) >= jobs:
                    break
                if all(need in done for need in cell.needs):
                    pending.remove(cell)
                    running[submit(cell)] = cell
        if not running:
            break
        finished, _ = wait(running, return_when=FIRST_COMPLETED)
        for future in sorted(finished, key=lambda f: cells.index(running[f])):
            cell = running.pop(future)
            error = future.exception()
            if error is None:
                done.add(cell.id)
                ran.append(cell.id)
            else:
                failed[cell.id] = f"{type(error).__name__}: {error}"
                _log.error("cell %s failed: %s", cell.id, failed[cell.id])
                if raise_first and not keep_going:
                    raise error
                stopped = stopped or not keep_going
            if on_finish is not None:
                on_finish(cell)
    return ran, failed, [cell.id for cell in pending]


def run_experiment(config, *, root: str | Path | None = None, jobs: int = 1, until: str = "eval",
                   keep_going: bool = False, progress: bool = True, threads: int = 1, isolate: bool = False) -> dict:
    """Run every unfinished cell of an experiment, each once the cells it needs are done; finished cells stay.

    Args:
        config (ExperimentConfig): the grid.

    Keyword Args:
        root (str | Path, optional): the cells' folder (default: ``config.root``).
        jobs (int): cells run at the same time, one process each (with ``jobs > 1`` a cell starts as soon
            as the cells it needs are done, whatever their stage: :func:`run_when_ready`). Default 1.
        until (str): the last stage to run (``"collect"``, ``"annotate"``, ``"train"`` or ``"eval"``).
        keep_going (bool): after a failed cell, run the cells that do not need it, then raise.
        progress (bool): a tqdm bar over the cells (and the commands' bars with ``jobs=1``).
        threads (int): torch threads of each worker process (0: torch's default).
        isolate (bool): run every cell in a fresh process (forkserver), so that no state (imports,
            render contexts, memory) carries over between cells. Default False: with ``jobs=1`` the
            cells run in this process. Worker processes exit when the runner dies.

    Returns:
        ``{"root", "cells", "done", "ran" (ids), "failed" ({id: error}), "skipped" (ids), "seconds"}``.

    Raises:
        ValueError: for ``jobs < 1`` or an unknown ``until``.
        BlockingIOError: when another runner holds the root.
        RuntimeError: when a cell failed (after the others with ``keep_going``).
    """
    from tqdm.auto import tqdm

    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}.")
    if until not in STAGES:
        raise ValueError(f"Unknown until {until!r}. Valid stages: {list(STAGES)}.")
    root = Path(config.root if root is None else root)
    start = time.perf_counter()
    cells = [c for c in plan_cells(config, root=root) if STAGES.index(c.stage) <= STAGES.index(until)]
    ran, failed, skipped = [], {}, []
    with _Lock(root):
        done = {c.id for c in cells if cell_state(c, root) == "done"}
        todo = [c for c in cells if c.id not in done]
        bar = tqdm(total=len(cells), initial=len(done), desc=f"experiment {config.name}", unit="cell",
                   disable=not progress)
        try:
            if todo and not isolate and jobs == 1:
                def submit(cell):
                    bar.set_postfix_str(cell.id)
                    return _finished_future(lambda: run_cell(cell, root, progress=progress))

                ran, failed, skipped = run_when_ready(todo, done, submit, jobs=1, keep_going=keep_going,
                                                      on_finish=lambda cell: bar.update(1), raise_first=True)
            elif todo:
                import multiprocessing
                from concurrent.futures import ProcessPoolExecutor

                # forkserver: never fork a process that may hold an EGL context (ENVIRONMENT.md)
                with ProcessPoolExecutor(max_workers=min(jobs, len(todo)),
                                         mp_context=multiprocessing.get_context("forkserver"),
                                         initializer=_watch_parent,
                                         initargs=(os.getpid(), logging.getLogger().getEffectiveLevel()),
                                         max_tasks_per_child=1 if isolate else None) as pool:
                    ran, failed, skipped = run_when_ready(
                        todo, done, lambda cell: pool.submit(_worker, cell, str(root), threads), jobs=jobs,
                        keep_going=keep_going, on_finish=lambda cell: bar.update(1))
            bar.update(len(skipped))
        finally:
            bar.close()
    if failed:
        raise RuntimeError(f"{len(failed)} cell(s) failed ({failed}); their folders stay without done.json and are "
                           "redone by the next run.")
    return {"root": str(root), "cells": len(cells), "done": len(done), "ran": ran, "failed": failed,
            "skipped": skipped, "seconds": time.perf_counter() - start}
