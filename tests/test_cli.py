"""The command line: one line and exit status 2 per expected error (nothing left on disk), --json, --log-level."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from talker_rl import cli
from talker_rl.cli import main


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _run(argv, capsys) -> tuple[int, str, str]:
    """``main(argv)``: (status, stdout, stderr); argument errors exit through SystemExit(2)."""
    try:
        status = main(argv)
    except SystemExit as exit_:
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _unwritable(tmp_path: Path) -> Path:
    """A folder this process cannot create anything in."""
    if os.geteuid() == 0:  # root writes through permissions: /proc accepts no new file
        return Path("/proc/talker-rl-test")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    return locked / "out"


def _cases(tmp_path: Path) -> list[tuple[list[str], str]]:
    a_file = tmp_path / "a_file.txt"
    a_file.write_text("not a folder")
    empty = tmp_path / "empty"
    empty.mkdir()
    out = str(tmp_path / "out")
    return [
        (["collect", "--env", "robosuite:Liftt", "--out", out], "did you mean 'robosuite:Lift'"),
        (["collect", "--env", "lift", "--out", out], "did you mean 'robosuite:Lift'?"),
        (["eval", "--policy", str(empty), "--env", "testing:pont", "--out", out], "did you mean 'testing:point'"),
        (["quickstart", "--env", "robosuite:lift", "--out", out], "did you mean 'robosuite:Lift'?"),
        (["data-engine", "--demos", str(tmp_path / "missing")], "--demos " + str(tmp_path / "missing") + ": no such folder"),
        (["train-sft", "--demos", str(tmp_path / "missing"), "--out", out], "no such folder"),
        (["eval", "--policy", str(tmp_path / "missing")], "--policy"),
        (["data-engine", "--demos", str(a_file)], "is a file, expected a folder"),
        (["data-engine", "--demos", str(empty)], "is not a demo directory"),
        (["collect", "--env", "testing:point", "--out", str(a_file)], "--out " + str(a_file) + ": is a file"),
        (["collect", "--env", "testing:point", "--out", str(a_file / "sub")], "is a file, not a folder"),
        (["data-engine", "--demos", str(empty), "--write-to", str(a_file)], "--write-to"),
        (["data-engine", "--demos", str(empty), "--out", str(empty)], "is a folder, expected a file name"),
        (["collect", "--env", "testing:point", "--out", str(_unwritable(tmp_path))], "cannot write in"),
        (["collect", "--episodes", "-1", "--out", out], "episodes must be >= 1, got -1"),
        (["collect", "--episodes", "many", "--out", out], "argument --episodes: invalid int value: 'many'"),
        (["collect", "--image-size", "8", "--out", out], "image_size must be >= 16"),
        (["eval", "--policy", str(empty), "--episodes", "0"], "episodes must be >= 1, got 0"),
        (["train-sft", "--demos", str(empty), "--out", out, "--hidden-size", "30", "--num-heads", "4"],
         "hidden_size (30) must be divisible by num_heads (4)"),
        (["train-sft", "--demos", str(empty), "--out", out, "--lr", "-1"], "lr must be > 0"),
        (["collect", "--render-preset", "ugly"], "argument --render-preset: invalid choice"),
        (["collect", "--log-level", "LOUD"], "argument --log-level: invalid choice"),
        (["no-such-command"], "invalid choice: 'no-such-command'"),
    ]


def test_every_documented_error_is_one_line_status_2_and_leaves_nothing(tmp_path, capsys):
    cases = _cases(tmp_path)
    before = _tree(tmp_path)
    for argv, expected in cases:
        status, out, err = _run(argv, capsys)
        command = argv[0] if argv[0] in cli.COMMANDS else None
        assert status == 2, (argv, status, err)
        assert out == "", (argv, out)
        assert err.endswith("\n") and err.count("\n") == 1, (argv, err)
        assert "Traceback" not in err
        prefix = f"talker-rl {command}: error: " if command else "talker-rl: error: "
        assert err.startswith(prefix), (argv, err)
        assert expected in err, (argv, err)
        assert _tree(tmp_path) == before, argv  # nothing created, nothing changed
    assert not Path("demos").exists() or Path("demos").is_dir()


def test_as_a_process_status_2_one_line_and_debug_shows_the_traceback(tmp_path):
    argv = [sys.executable, "-m", "talker_rl.cli", "collect", "--env", "robosuite:Liftt", "--out", str(tmp_path / "o")]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [
        "talker-rl collect: error: Unknown env name 'robosuite:Liftt'; did you mean 'robosuite:Lift' or "
        "'robosuite:Stack'? (`talker-rl envs` lists every name)"
    ]
    debug = subprocess.run(argv + ["--debug"], capture_output=True, text=True, timeout=300)
    assert debug.returncode == 1
    assert "Traceback (most recent call last)" in debug.stderr and "ValueError: Unknown env name" in debug.stderr
    assert not (tmp_path / "o").exists()


def test_messages_of_library_errors(capsys):
    assert cli._message(KeyError("episodes")) == "KeyError: episodes (--debug shows the traceback)"
    error = ModuleNotFoundError("No module named 'transformers'", name="transformers")
    assert cli._message(error) == "No module named 'transformers' (install the extra: pip install 'talker_rl[hf]')"
    assert cli._message(ValueError("two\n  lines")) == "two lines"


def test_json_output_parses_from_stdout_alone(tmp_path, capsys):
    out = tmp_path / "demos"
    argv = ["collect", "--env", "testing:point", "--episodes", "2", "--out", str(out), "--image-size", "16",
            "--videos", "0", "--max-steps", "5", "--logger", "none"]
    status, stdout, _ = _run(argv + ["--json"], capsys)
    assert status == 0
    summary = json.loads(stdout)
    assert summary["episodes"] == 2 and 2 <= summary["steps"] <= 10 and summary["out"] == str(out)
    # the flags may come before the subcommand too
    status, stdout, _ = _run(["--json", *argv], capsys)
    assert status == 0 and json.loads(stdout)["new_episodes"] == 0
    # people get a table, not JSON
    status, stdout, _ = _run(argv, capsys)
    assert status == 0
    with pytest.raises(json.JSONDecodeError):
        json.loads(stdout)
    rows = dict(line.split(None, 1) for line in stdout.splitlines())
    assert rows["episodes"] == "2" and rows["videos"] == "-" and rows["out"] == str(out)
    status, stdout, _ = _run(["envs", "--json"], capsys)
    assert status == 0 and "testing:point" in json.loads(stdout)


def test_json_summary_of_a_subprocess_is_the_whole_stdout(tmp_path):
    argv = [sys.executable, "-m", "talker_rl.cli", "collect", "--env", "testing:point", "--episodes", "1",
            "--out", str(tmp_path / "d"), "--image-size", "16", "--videos", "0", "--max-steps", "3", "--json"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert 1 <= json.loads(done.stdout)["steps"] <= 3


def test_format_human_flattens_nested_summaries():
    text = cli.format_human({"a": 1, "b": {"c": 0.123456, "d": [1, 2]}, "e": None, "f": [{"g": True}]})
    assert text.splitlines() == ["a       1", "b.c     0.1235", "b.d     1, 2", "e       -", "f[0].g  True"]


def _robosuite_like_logger():
    """What robosuite's DefaultLogger sets up at import: its own console handler at INFO."""
    seen: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage())

    logger = logging.getLogger("robosuite_logs")
    handler = Collect(logging.INFO)
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    return logger, handler, seen


@pytest.mark.parametrize(("level", "shown"), [("WARNING", []), ("INFO", ["controller warning"]),
                                              ("DEBUG", ["controller warning", "loading config"])])
def test_robosuite_and_torchrl_chatter_goes_through_logging_at_the_chosen_level(level, shown, capsys):
    torchrl = logging.getLogger("torchrl")
    state = (torchrl.level, torchrl.propagate, list(torchrl.handlers), logging.getLogger().level)
    logger, handler, seen = _robosuite_like_logger()
    try:
        with cli._routed_logging(level):
            logger.warning("controller warning")
            logger.info("loading config")
            logging.getLogger("torchrl").info("torchrl info")
            logger.error("real error")
    finally:
        logger.removeHandler(handler)
    captured = capsys.readouterr()
    assert seen == []  # robosuite's own handler printed nothing
    assert captured.out == ""  # torchrl's stdout handler is out of the way
    lines = captured.err.splitlines()
    expected = [f"[robosuite {('INFO' if m == 'controller warning' else 'DEBUG')}] {m}" for m in shown]
    if level != "WARNING":
        expected.append("[torchrl INFO] torchrl info")
    expected.append("[robosuite ERROR] real error")
    assert sorted(lines) == sorted(expected)
    # everything restored afterwards
    assert (torchrl.level, torchrl.propagate, list(torchrl.handlers), logging.getLogger().level) == state
