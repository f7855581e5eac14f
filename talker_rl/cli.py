"""The ``talker-rl`` command line.

Subcommands::

    collect       scripted demonstrations on disk (resumable), with an MP4 of a demo
    data-engine   annotate saved demos with evidence and captions (--write-to OUT: the captioned
                  demos + annotation.json); print the data-engine table
    train-sft     supervised fine-tuning of the in-context policy on annotated demos (--evidence none: BC)
    train-grpo    trajectory-level RL (GRPO) from a train-sft checkpoint (--init CKPT), curves and checkpoints
    eval          success rates of a checkpoint over seeded episodes (--num-envs N workers), overlay
                  videos; prints the summary table
    quickstart    collect -> annotate -> train BC and In-Context -> eval -> report.md
    experiment    a grid of experiments/*.toml: run (resumable, one folder per cell), aggregate
                  (docs/results/ JSON, tables, plots), plan (cost), status
    envs          list the env names every command accepts

Options of every subcommand (before or after its name)::

    --json        print the summary as one JSON document on stdout, and nothing else there
                  (default: a table for people)
    --log-level   DEBUG, INFO, WARNING (default) or ERROR: robosuite's and torchrl's messages go
                  through Python's logging to stderr at this level (robosuite's warnings count as
                  INFO, its INFO as DEBUG); progress bars stay intact
    --debug       show the traceback of an error instead of its one line

Errors: an expected error (a bad argument, an unknown env name, a missing
folder, a file where a folder is expected, an unwritable output, ...) is one
line on stderr, ``talker-rl <command>: error: <message>``, and exit status 2.
Paths and env names are checked before any work starts, so such an error
leaves nothing on disk. Argument errors raise ``SystemExit(2)`` (as argparse
does); errors found once the command runs make :func:`main` return 2.

A missing optional dependency (e.g. transformers for train-sft) surfaces only
when that subcommand runs.

Each subcommand module under :mod:`talker_rl.scripts` exposes one config
dataclass, ``add_arguments(parser)`` and ``run(config) -> dict``; the summary
dict is printed by this module (its ``"table"`` entry, text for people, comes
first and is left out of the JSON).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import math
import re
import sys
import tempfile
from pathlib import Path

__all__ = [
    "main", "build_parser", "format_human", "plain_text", "COMMANDS", "REQUIRED", "EXPECTED_ERRORS", "LOG_LEVELS",
]

#: subcommand -> (module, config class, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "collect": ("talker_rl.scripts.collect", "CollectConfig", "collect scripted demonstrations"),
    "data-engine": (
        "talker_rl.scripts.data_engine",
        "DataEngineConfig",
        "annotate demos with evidence and captions (--write-to OUT), print the data-engine table",
    ),
    "train-sft": ("talker_rl.scripts.train_sft", "TrainSFTConfig", "supervised fine-tuning on demos"),
    "train-grpo": ("talker_rl.scripts.train_grpo", "TrainGRPOConfig", "GRPO from a train-sft checkpoint"),
    "eval": (
        "talker_rl.scripts.evaluate",
        "EvalConfig",
        "success rate of a checkpoint over seeded episodes, overlay videos",
    ),
    "quickstart": (
        "talker_rl.scripts.quickstart",
        "QuickstartConfig",
        "collect -> annotate -> train-sft -> eval, writes runs/quickstart/report.md",
    ),
    "experiment": (
        "talker_rl.experiments._command",
        "ExperimentCommandConfig",
        "a resumable experiment grid (experiments/*.toml): run, aggregate, plan, status",
    ),
}

#: subcommand -> the fields its config rejects when empty ("<field> must be set" or "is required"): argparse marks
#: their flags required, so ``--help`` shows them as such and a missing one fails at parse time (exit status 2).
REQUIRED: dict[str, tuple[str, ...]] = {
    "data-engine": ("demos",),
    "train-sft": ("demos",),
    "train-grpo": ("init",),
    "eval": ("policy",),
    "experiment": ("config",),
}

#: The exceptions the library documents for bad input: one line and exit status 2 (``--debug``: traceback).
#: ``OSError`` covers ``FileNotFoundError``, ``NotADirectoryError``, ``IsADirectoryError``,
#: ``FileExistsError`` and ``PermissionError``; ``ImportError`` a missing optional dependency.
EXPECTED_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, TypeError, OSError, ImportError)

#: Accepted ``--log-level`` values.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

# Paths checked before a command runs: field -> "in" (an existing folder), "dir" (a folder to
# create or fill) or "file" (a file to write).
_PATHS: dict[str, dict[str, str]] = {
    "collect": {"out": "dir"},
    "data-engine": {"demos": "in", "write_to": "dir", "out": "file"},
    "train-sft": {"demos": "in", "out": "dir"},
    "train-grpo": {"init": "in", "out": "dir"},
    "eval": {"policy": "in", "out": "dir"},
    "quickstart": {"out": "dir"},
}
# Fields holding env names (eval: comma-separated, empty for the demos' env).
_ENV_FIELDS = {"collect": "env", "eval": "env", "quickstart": "env", "train-grpo": "env"}
# Optional dependency -> the extra that installs it.
_EXTRAS = {"transformers": "hf", "tokenizers": "hf", "tensorboard": "tensorboard", "wandb": "wandb"}


# -- help for a terminal ------------------------------------------------------------------------
# :role:`target`, :role:`~a.b.C`, :role:`text <target>` (Sphinx cross-references of the docstrings)
_ROLE = re.compile(r":(?:[a-z]+:)?[a-z]+:`(~?)([^`<]*?)\s*(?:<[^`>]*>)?`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_DEFAULT = re.compile(r"\s*\(default: [^()]*\)$")


def _role_text(match: re.Match) -> str:
    tilde, text = match.group(1), match.group(2).strip()
    return text.rsplit(".", 1)[-1] if tilde else text


def plain_text(text: str) -> str:
    """Docstring text (reStructuredText) as plain terminal text: what ``--help`` prints.

    Sphinx roles become their text (``:func:`~a.b.f``` -> ``f``, ``:class:`a.B``` -> ``a.B``,
    ``:doc:`the guide <guide>``` -> ``the guide``), double backticks are dropped, and a line
    ending in ``::`` (a literal block follows) ends in ``:``.

    Args:
        text (str): reStructuredText, e.g. a module docstring.

    Returns:
        str: the same text without markup.

    Examples:
        >>> plain_text("The ``talker-rl`` command: see :func:`~talker_rl.rl.collect_groups` and :mod:`logging`::")
        'The talker-rl command: see collect_groups and logging:'
    """
    text = _ROLE.sub(_role_text, text)
    text = _LITERAL.sub(r"\1", text)
    return re.sub(r"(?m)(\S)::$", r"\1:", re.sub(r"(?m)\s+::$", "", text))


def _reflow(text: str, width: int) -> str:
    """Refill the paragraphs at column 0 to ``width`` (removing markup leaves ragged lines); indented
    blocks (tables, commands, literal blocks) keep their lines."""
    import textwrap

    blocks = re.split(r"\n\s*\n", textwrap.dedent(text).strip("\n"))
    out = []
    for block in blocks:
        lines = block.splitlines()
        if all(line and not line[0].isspace() for line in lines) and not lines[0].lstrip().startswith(("-", "*")):
            out.append(textwrap.fill(" ".join(line.strip() for line in lines), width, break_on_hyphens=False,
                                     break_long_words=False))
        else:
            out.append(block)
    return "\n\n".join(out)


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions (the scripts' docstrings, line breaks kept) and argument help as plain text;
    required options end in ``(required)`` instead of an empty default."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(_reflow(plain_text(text), max(self._width - self._current_indent, 20)))

    def _get_help_string(self, action: argparse.Action) -> str:
        text = re.sub(r"\s*\(default: \)$", "", plain_text(action.help or ""))  # an empty default says nothing
        if action.required and action.option_strings:
            text = _DEFAULT.sub("", text).replace("(required)", "").replace("; required)", ")").rstrip(" ;,")
            text = f"{text} (required)" if text else "(required)"
        return text


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line: ``<prog>: error: <message>``."""

    def error(self, message: str):  # noqa: D401 - argparse's signature
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def _one_line(message: object) -> str:
    return " ".join(str(message).split())


def _common_options(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """``--json``, ``--log-level``, ``--debug``; on subcommands their defaults are SUPPRESS, so the
    value given before the subcommand's name is not overwritten."""
    default = (lambda value: value) if top else (lambda value: argparse.SUPPRESS)
    group = parser.add_argument_group("output")
    group.add_argument("--json", action="store_true", default=default(False),
                       help="print the summary as JSON on stdout (and nothing else there)")
    group.add_argument("--log-level", choices=LOG_LEVELS, type=str.upper, default=default("WARNING"),
                       help="level of the messages on stderr, robosuite's and torchrl's included (default: WARNING)")
    group.add_argument("--debug", action="store_true", default=default(False),
                       help="show the traceback of an error instead of its one-line message")


def build_parser() -> argparse.ArgumentParser:
    """The ``talker-rl`` parser, one subparser per command of :data:`COMMANDS` plus ``envs``."""
    parser = _Parser(
        prog="talker-rl", description=__doc__.split("\n")[0], formatter_class=_HelpFormatter,
        epilog="Run 'talker-rl COMMAND --help' for the options of a command.",
    )
    _common_options(parser, top=True)
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (module_name, _, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        sub = commands.add_parser(
            name, help=plain_text(help_text), description=module.__doc__, formatter_class=_HelpFormatter,
        )
        module.add_arguments(sub)
        for action in sub._actions:
            if action.dest in REQUIRED.get(name, ()) and action.option_strings:
                action.required = True
        _common_options(sub, top=False)
    envs = commands.add_parser("envs", help="list the available env names", formatter_class=_HelpFormatter)
    _common_options(envs, top=False)
    return parser


# -- logging -----------------------------------------------------------------------------------
class _TqdmHandler(logging.Handler):
    """Writes records to stderr through ``tqdm.write``, so progress bars are not broken."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = self.format(record)
            try:
                from tqdm import tqdm

                tqdm.write(message, file=sys.stderr)
            except ImportError:
                sys.stderr.write(message + "\n")
        except Exception:  # logging must never raise
            self.handleError(record)


class _RouteRobosuite(logging.Filter):
    """On robosuite's logger (``robosuite_logs``, which prints on its own handler): hands each
    record to the ``robosuite`` logger one level lower (WARNING -> INFO, INFO -> DEBUG; ERROR kept),
    so that it reaches our handler at the user's level, and stops robosuite's own printing."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.ERROR:
            record.levelno = logging.INFO if record.levelno >= logging.WARNING else logging.DEBUG
            record.levelname = logging.getLevelName(record.levelno)
        record.name = "robosuite"
        target = logging.getLogger("robosuite")
        if target.isEnabledFor(record.levelno):
            target.handle(record)
        return False


@contextlib.contextmanager
def _routed_logging(level: str = "WARNING"):
    """Route robosuite's, torchrl's and Python's warnings through :mod:`logging` at ``level``.

    Yields a function that changes the level (it is known only once the arguments are parsed).
    Everything is restored on exit, so that :func:`main` can be called in-process.
    """
    root = logging.getLogger()
    handler = _TqdmHandler()
    handler.setFormatter(logging.Formatter("[%(name)s %(levelname)s] %(message)s"))
    robosuite = logging.getLogger("robosuite_logs")  # the same object robosuite gets when imported later
    router = _RouteRobosuite()
    torchrl = logging.getLogger("torchrl")
    saved = (root.level, torchrl.level, torchrl.propagate, list(torchrl.handlers))

    def set_level(name: str) -> None:
        number = logging.getLevelName(name)
        handler.setLevel(number)
        root.setLevel(number)

    root.addHandler(handler)
    robosuite.addFilter(router)
    # torchrl prints on its own stdout handler (set up at import): send its records to ours
    for old in list(torchrl.handlers):
        torchrl.removeHandler(old)
    torchrl.setLevel(logging.NOTSET)
    torchrl.propagate = True
    logging.captureWarnings(True)
    set_level(level)
    try:
        yield set_level
    finally:
        logging.captureWarnings(False)
        robosuite.removeFilter(router)
        root.removeHandler(handler)
        root.setLevel(saved[0])
        torchrl.setLevel(saved[1])
        torchrl.propagate = saved[2]
        for old in saved[3]:
            torchrl.addHandler(old)


# -- checks before any work --------------------------------------------------------------------
def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _check_writable(flag: str, path: Path, folder: Path) -> None:
    """``folder`` (the nearest existing ancestor of ``path``) must be a folder we can write in."""
    if not folder.is_dir():
        raise NotADirectoryError(f"{flag} {path}: {folder} is a file, not a folder.")
    try:
        # O_TMPFILE where available: no name ever appears in the folder
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise PermissionError(f"{flag} {path}: cannot write in {folder} ({error.strerror or error}).") from None


def _check_paths(command: str, config) -> None:
    """Inputs exist and are folders, outputs can be written, before anything is done."""
    for field, kind in _PATHS.get(command, {}).items():
        value = getattr(config, field, "")
        if not value:
            continue
        flag, path = _flag(field), Path(value)
        if kind == "in":
            if not path.exists():
                raise FileNotFoundError(f"{flag} {path}: no such folder.")
            if not path.is_dir():
                raise NotADirectoryError(f"{flag} {path}: is a file, expected a folder.")
        elif kind == "dir":
            if path.exists() and not path.is_dir():
                raise NotADirectoryError(f"{flag} {path}: is a file, expected a folder.")
            _check_writable(flag, path, _nearest_existing(path))
        else:
            if path.is_dir():
                raise IsADirectoryError(f"{flag} {path}: is a folder, expected a file name.")
            _check_writable(flag, path, _nearest_existing(path.parent))


def _check_config(command: str, config) -> None:
    """Env names and the cheap cross-field checks the command would only make after some work."""
    from talker_rl.envs._registry import check_env_name

    field = _ENV_FIELDS.get(command)
    names = str(getattr(config, field, "") or "") if field else ""
    for name in (n.strip() for n in names.split(",")):
        if name:
            check_env_name(name)
    if command == "train-sft" and not config.backbone and config.hidden_size % config.num_heads:
        # train-sft would write <out>/train_config.json before its policy raises this
        raise ValueError(
            f"hidden_size ({config.hidden_size}) must be divisible by num_heads ({config.num_heads})."
        )
    _check_paths(command, config)


# -- output ------------------------------------------------------------------------------------
def _flatten(value, prefix: str = "") -> list[tuple[str, str]]:
    if isinstance(value, dict):
        rows = []
        for key, item in value.items():
            rows += _flatten(item, f"{prefix}.{key}" if prefix else str(key))
        return rows or [(prefix, "{}")]
    if isinstance(value, (list, tuple)):
        if all(not isinstance(v, (dict, list, tuple)) for v in value):
            return [(prefix, ", ".join(_scalar(v) for v in value) if value else "-")]
        rows = []
        for index, item in enumerate(value):
            rows += _flatten(item, f"{prefix}[{index}]")
        return rows
    return [(prefix, _scalar(value))]


def _scalar(value) -> str:
    if isinstance(value, float):
        if math.isfinite(value) and value != int(value):
            return f"{value:.4g}"
        return str(value)
    return "-" if value is None else str(value)


def format_human(summary: dict) -> str:
    """A summary dict as aligned ``key  value`` lines (nested keys dotted), for people."""
    rows = _flatten(summary)
    width = max((len(key) for key, _ in rows), default=0)
    return "\n".join(f"{key.ljust(width)}  {value}" for key, value in rows)


def _write_summary(summary: dict, *, as_json: bool, stream) -> None:
    table = summary.pop("table", None)
    if as_json:
        stream.write(json.dumps(summary, indent=1, default=str) + "\n")
        return
    if table is not None:
        # a report meant for people (the data-engine or evaluation table) comes first
        stream.write(str(table).rstrip() + "\n\n")
    stream.write(format_human(summary) + "\n")


def _message(error: BaseException) -> str:
    if isinstance(error, KeyError) and len(error.args) == 1:
        text = str(error.args[0])  # str(KeyError) is the repr of its key
    else:
        text = str(error) or type(error).__name__
    if isinstance(error, ModuleNotFoundError) and (error.name or "").split(".")[0] in _EXTRAS:
        text += f" (install the extra: pip install 'talker_rl[{_EXTRAS[error.name.split('.')[0]]}]')"
    elif isinstance(error, (KeyError, TypeError)):
        text = f"{type(error).__name__}: {text} (--debug shows the traceback)"
    return _one_line(text)


# -- main --------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    """Run ``talker-rl`` with ``argv`` (default: ``sys.argv[1:]``).

    Returns:
        0 on success, 2 for an expected error found while the command runs
        (one line on stderr), 130 when interrupted.

    Raises:
        SystemExit: with status 2 for a bad argument (one line on stderr), as argparse does.
    """
    stdout = sys.stdout
    with _routed_logging() as set_level:
        parser = build_parser()
        args = parser.parse_args(argv)
        set_level(args.log_level)
        prog = f"talker-rl {args.command}"
        if args.command == "envs":
            from talker_rl.envs import available_envs

            names = available_envs()
            stdout.write((json.dumps(names) if args.json else "\n".join(names)) + "\n")
            return 0
        from talker_rl.scripts._args import dataclass_from_namespace

        module_name, config_name, _ = COMMANDS[args.command]
        module = importlib.import_module(module_name)
        try:
            config = dataclass_from_namespace(getattr(module, config_name), args)
        except (ValueError, TypeError) as error:
            if args.debug:
                raise
            _Parser(prog=prog).error(str(error))
        try:
            _check_config(args.command, config)
            # anything printed while the command runs goes to stderr: stdout holds the summary only
            with contextlib.redirect_stdout(sys.stderr):
                summary = module.run(config)
        except KeyboardInterrupt:
            if args.debug:
                raise
            sys.stderr.write(f"{prog}: interrupted\n")
            return 130
        except EXPECTED_ERRORS as error:
            if args.debug:
                raise
            sys.stderr.write(f"{prog}: error: {_message(error)}\n")
            return 2
        if dict(summary).get("rank", 0) == 0:  # under torchrun, rank 0 alone prints the summary
            _write_summary(dict(summary), as_json=args.json, stream=stdout)
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
