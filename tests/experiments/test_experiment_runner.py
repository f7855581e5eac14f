"""The runner on a tiny point-env grid: a SIGKILL mid-cell, the rerun redoes only unfinished cells, done markers."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from talker_rl.experiments import DONE_FILE, cell_state, load_experiment, plan_cells, run_experiment


def _events(root: Path) -> list[dict]:
    return [json.loads(line) for line in (root / "events.jsonl").read_text().splitlines()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purpose (it runs nothing)
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_a_killed_run_resumes_and_redoes_only_unfinished_cells(tiny_config, tmp_path):
    path = tiny_config(eval_sweep={"detector_dropout": [0.6]})
    config = load_experiment(path)
    root = Path(config.root)
    cells = plan_cells(config)
    assert [c.stage for c in cells] == ["collect", "annotate", "train", "train", "eval", "eval"]
    log = open(tmp_path / "runner.log", "w")
    # --no-isolate: the cells in the runner's process (fast); the isolated workers are tested below
    process = subprocess.Popen([sys.executable, "-m", "talker_rl.cli", "experiment", "run", "--config", str(path),
                                "--no-isolate"],
                               stdout=log, stderr=log, env={**os.environ, "OMP_NUM_THREADS": "1"})
    started = []
    deadline = time.monotonic() + 150
    while not started and time.monotonic() < deadline and process.poll() is None:
        started = [d for d in root.glob("train-*") if (d / "cell.json").is_file() and not (d / DONE_FILE).exists()]
        time.sleep(0.01)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert started, (tmp_path / "runner.log").read_text()[-3000:]
    killed = started[0].name
    states = {c.id: cell_state(c, root) for c in cells}
    assert states[killed] == "unfinished" and not (root / killed / DONE_FILE).exists()
    finished = [i for i, s in states.items() if s == "done"]
    assert [c.id for c in cells[:2]] == finished[:2]  # collect and annotate were done
    stamps = {i: (root / i / DONE_FILE).stat().st_mtime_ns for i in finished}

    summary = run_experiment(config, progress=False)
    assert sorted(summary["ran"]) == sorted(set(states) - set(finished))
    assert summary["done"] == summary["cells"] == 6 and not summary["failed"]
    assert {i: (root / i / DONE_FILE).stat().st_mtime_ns for i in finished} == stamps  # not redone
    starts = [e["cell"] for e in _events(root) if e["event"] == "start"]
    assert all(starts.count(i) == 1 for i in finished) and starts.count(killed) == 2
    assert ("resumed", killed) in [(e["event"], e["cell"]) for e in _events(root)]  # train-sft resumed it

    evals = {(c.labels["method"], c.labels["eval_variant"]): c for c in cells if c.stage == "eval"}
    done = {key: json.loads((c.directory(root) / DONE_FILE).read_text()) for key, c in evals.items()}
    for key, marker in done.items():
        results = json.loads(Path(marker["result"]["results"]).read_text())
        task = results["tasks"]["testing:point"]
        assert marker["result"]["successes"] == task["successes"] and task["episodes"] == 2
        assert json.loads((evals[key].directory(root) / "cell.json").read_text())["command"] == marker["command"]
    assert done[("bc", None)]["result"]["mean_tool_calls"] == 0
    assert done[("in_context", "detector_dropout=0.6")]["result"]["mean_tool_calls"] > 0
    # the test-time change reached the evaluation's pipeline, the training annotation did not change
    protocol = done[("in_context", "detector_dropout=0.6")]["result"]["protocol"]
    assert protocol["evidence"]["detector_dropout"] == 0.6
    assert protocol["evidence_overrides"] == {"detector_dropout": 0.6}
    assert protocol["annotation"]["detector_dropout"] == 0.0
    assert json.loads((root / cells[1].id / "out" / "annotation.json").read_text())["detector_dropout"] == 0.0

    # a finished grid: nothing is run again
    assert run_experiment(config, progress=False)["ran"] == []

    # a half-written eval cell (outputs, no marker) is removed and redone; its rerun gives the same episodes
    cell = evals[("in_context", "detector_dropout=0.6")]
    before = json.loads((cell.directory(root) / "out" / "results.json").read_text())["episodes"]
    (cell.directory(root) / DONE_FILE).unlink()
    (cell.directory(root) / "out" / "stray.txt").write_text("left by a killed run")
    assert run_experiment(config, progress=False)["ran"] == [cell.id]
    assert not (cell.directory(root) / "out" / "stray.txt").exists()
    after = json.loads((cell.directory(root) / "out" / "results.json").read_text())["episodes"]
    strip = [{k: v for k, v in row.items() if k != "timing"} for row in before]
    assert strip == [{k: v for k, v in row.items() if k != "timing"} for row in after]
    assert ("cleaned", cell.id) in [(e["event"], e["cell"]) for e in _events(root)]

    # aggregation of the run
    from talker_rl.experiments import aggregate

    groups = aggregate(config)["groups"]
    assert {(g["method"], g["eval_variant"]): g["pooled"]["episodes"] for g in groups} == {
        ("bc", "detector_dropout=0.6"): 2, ("in_context", "detector_dropout=0.6"): 2}
    assert (Path(config.results) / "tiny.md").is_file()


_ORPHAN = """
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from talker_rl.experiments._runner import _watch_parent

def work(path):
    open(path, "w").write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("forkserver"), initializer=_watch_parent,
                               initargs=(os.getpid(),), max_tasks_per_child=1)
    pool.submit(work, sys.argv[1]).result()
"""


def test_isolated_workers_exit_when_the_runner_is_killed(tmp_path):
    (tmp_path / "orphan.py").write_text(_ORPHAN)
    marker = tmp_path / "worker.pid"
    log = tmp_path / "orphan.log"
    with log.open("w") as stderr:
        process = subprocess.Popen([sys.executable, str(tmp_path / "orphan.py"), str(marker)], stderr=stderr)
    # the forkserver imports torch twice before the worker starts: minutes on a loaded 2-core CI machine
    deadline = time.monotonic() + 300
    while not (marker.is_file() and marker.read_text()) and time.monotonic() < deadline:
        if process.poll() is not None:
            pytest.fail(f"the runner exited with {process.returncode} before its worker started: {log.read_text()}")
        time.sleep(0.05)
    if not (marker.is_file() and marker.read_text()):
        process.kill()
        pytest.fail(f"the worker did not start within 300 s: {log.read_text()}")
    worker = int(marker.read_text())
    assert _alive(worker)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    deadline = time.monotonic() + 60
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(worker)  # it would otherwise sleep on for two minutes, as a cell would run on


def test_the_cli(tiny_config, tmp_path, capsys):
    from talker_rl import cli

    path = tiny_config()
    assert cli.main(["--json", "experiment", "status", "--config", str(path)]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["cells"] == 6 and status["stages"]["train"] == {"done": 0, "unfinished": 0, "pending": 2}
    assert cli.main(["--json", "experiment", "plan", "--config", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["stages"]["eval"]["cells"] == 2
    bad = tiny_config(methods=["bc", "cot"])
    assert cli.main(["experiment", "run", "--config", str(bad)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("talker-rl experiment: error: Unknown method 'cot' in methods. Valid methods: [")
    assert not (tmp_path / "cells").exists()  # nothing was run
    with pytest.raises(SystemExit):
        cli.main(["experiment", "launch", "--config", str(path)])
    assert "invalid choice: 'launch'" in capsys.readouterr().err


class _Cell:
    def __init__(self, id, needs=()):
        self.id, self.needs = id, tuple(needs)


def _grid():
    return [_Cell("collect"), *(_Cell(f"train{i}", ["collect"]) for i in range(3)),
            *(_Cell(f"eval{i}", [f"train{i}"]) for i in range(3))]


def test_cells_start_as_soon_as_the_cells_they_need_are_done():
    """jobs=2: eval0 starts once train0 is done, while train1 (the slowest) still runs; a stage-by-stage
    runner would have kept one process idle until train1 finished."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from talker_rl.experiments import run_when_ready

    unit = 0.3
    durations = {"collect": 1, "train0": 2, "train1": 6, "train2": 2, "eval0": 1, "eval1": 1, "eval2": 1}
    log, lock = [], threading.Lock()

    def work(cell):
        with lock:
            log.append(("start", cell.id, time.monotonic()))
        time.sleep(durations[cell.id] * unit)
        with lock:
            log.append(("end", cell.id, time.monotonic()))

    cells, done = _grid(), set()
    with ThreadPoolExecutor(4) as pool:  # more threads than jobs: the scheduler alone bounds the concurrency
        ran, failed, skipped = run_when_ready(cells, done, lambda cell: pool.submit(work, cell), jobs=2)
    assert sorted(ran) == sorted(durations) and done == set(durations) and not failed and not skipped
    at = {(kind, cell): t for kind, cell, t in log}
    running = 0
    for kind, _, _ in sorted(log, key=lambda e: (e[2], e[0] == "start")):
        running += 1 if kind == "start" else -1
        assert running <= 2
    for cell in cells:
        for need in cell.needs:
            assert at[("end", need)] <= at[("start", cell.id)]
    # plan order among the startable: train2 before eval0, then eval0 before train1 ends
    assert at[("start", "train2")] <= at[("start", "eval0")] < at[("end", "train1")]


def test_a_failed_cell_skips_the_cells_that_need_it():
    from concurrent.futures import ThreadPoolExecutor

    from talker_rl.experiments import run_when_ready

    def work(cell):
        if cell.id == "train1":
            raise RuntimeError("diverged")

    with ThreadPoolExecutor(1) as pool:
        ran, failed, skipped = run_when_ready(_grid(), set(), lambda cell: pool.submit(work, cell), jobs=1,
                                              keep_going=True)
    assert failed == {"train1": "RuntimeError: diverged"} and skipped == ["eval1"]
    assert ran == ["collect", "train0", "train2", "eval0", "eval2"]
    with ThreadPoolExecutor(1) as pool:  # without keep_going: nothing starts after the failure
        ran, failed, skipped = run_when_ready(_grid(), set(), lambda cell: pool.submit(work, cell), jobs=1)
    assert ran == ["collect", "train0"] and list(failed) == ["train1"]
    assert skipped == ["train2", "eval0", "eval1", "eval2"]
    with pytest.raises(RuntimeError, match="diverged"):  # the in-process path re-raises the cell's own error
        from talker_rl.experiments._runner import _finished_future

        def run_now(cell):
            return _finished_future(lambda: work(cell))

        run_when_ready(_grid(), set(), run_now, jobs=1, raise_first=True)
