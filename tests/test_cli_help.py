"""``talker-rl --help`` and every subcommand's ``--help`` read as terminal text: no Sphinx markup,
required flags marked required (and enforced by argparse)."""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
import io
import re

import pytest

from talker_rl import cli

MARKUP = (":func:", ":class:", ":meth:", ":mod:", ":data:", ":attr:", "``")
COMMANDS = [*cli.COMMANDS, "envs"]


@functools.cache
def _parser():
    return cli.build_parser()  # imports every script module: build it once


def _help(*argv: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_info:
        _parser().parse_args([*argv, "--help"])
    assert exit_info.value.code == 0
    return out.getvalue()


def test_top_level_help_is_plain_text():
    text = _help()
    assert not [m for m in MARKUP if m in text], text
    assert text.splitlines()[-1] == "Run 'talker-rl COMMAND --help' for the options of a command."
    assert "\nThe talker-rl command line.\n" in text
    for name in COMMANDS:
        assert name in text


@pytest.mark.parametrize("command", COMMANDS)
def test_subcommand_help_has_no_sphinx_markup(command):
    text = _help(command)
    found = [m for m in MARKUP if m in text]
    assert not found, f"talker-rl {command} --help shows {found}"
    # the reflowed prose stays within argparse's width (COLUMNS unset: 80 - 2), literal blocks excepted
    module = importlib.import_module(cli.COMMANDS[command][0]) if command in cli.COMMANDS else None
    if module is not None and "::" not in (module.__doc__ or ""):
        assert max(len(line) for line in text.splitlines()) <= 100


@pytest.mark.parametrize("command", sorted(cli.REQUIRED))
def test_required_flags_are_shown_and_enforced(command, capsys):
    text = _help(command)
    usage = text.split("\n\n")[0]
    for field in cli.REQUIRED[command]:
        flag = "--" + field.replace("_", "-")
        metavar = field.upper()
        # in the usage line without brackets, in the option list with "(required)"
        assert f" {flag} {metavar}" in usage and f"[{flag} {metavar}]" not in usage, usage
        # in the option list (a wrapped usage line may also start with the flag)
        line = text.split("\noptions:\n", 1)[1].split(f"  {flag} {metavar}", 1)[1].split("\n  --", 1)[0]
        assert "(required)" in line and "(default:" not in line, line
    with pytest.raises(SystemExit) as exit_info:
        _parser().parse_args([command])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    flags = ", ".join("--" + f.replace("_", "-") for f in cli.REQUIRED[command])
    assert f"talker-rl {command}: error: the following arguments are required: {flags}" in err


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_required_table_matches_the_configs(command):
    """REQUIRED lists exactly the fields a config rejects when empty ("must be set" or "is required")."""
    module_name, config_name, _ = cli.COMMANDS[command]
    config_cls = getattr(importlib.import_module(module_name), config_name)
    required = cli.REQUIRED.get(command, ())
    fields = {f.name for f in dataclasses.fields(config_cls)}
    assert set(required) <= fields
    given = {name: "x" for name in required}
    for name in required:
        with pytest.raises(ValueError, match=f"^{name} (must be set|is required)"):
            config_cls(**{k: v for k, v in given.items() if k != name})
    try:
        config_cls(**given)
    except ValueError as error:  # another check may fail on the placeholder "x", but not a missing field
        missing = re.search("must be set|is required", str(error))
        assert not missing, f"{command}: a required field is missing from cli.REQUIRED: {error}"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("see :func:`~talker_rl.rl.collect_groups`", "see collect_groups"),
        ("a :class:`talker_rl.modules.InContextVLA`", "a talker_rl.modules.InContextVLA"),
        ("the :doc:`key table <key_contract>` and :py:meth:`~A.b`", "the key table and b"),
        ("run ``talker-rl eval`` then ``x``", "run talker-rl eval then x"),
        ("Example::\n\n    talker-rl envs", "Example:\n\n    talker-rl envs"),
        ("Example ::\n\n    x", "Example\n\n    x"),
    ],
)
def test_plain_text(text, expected):
    assert cli.plain_text(text) == expected


def test_plain_text_docstring_example_runs():
    # tests/test_docstrings.py leaves talker_rl.cli out, so its one example runs here
    import doctest

    tests = doctest.DocTestFinder().find(cli.plain_text, "plain_text", globs={"plain_text": cli.plain_text})
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    for test in tests:
        runner.run(test)
    assert runner.tries == 1 and runner.failures == 0
