"""The ``talker-rl`` command line.

Subcommands:
    collect       scripted demonstrations on disk (resumable), with an MP4 of a demo
    data-engine   annotate saved demos with evidence and captions (--write-to OUT: the captioned
                  demos + annotation.json); print the data-engine table
    train-sft     supervised fine-tuning of the in-context policy on annotated demos (--evidence none: BC)
    eval          success rates of a checkpoint over seeded episodes (--num-envs N workers), overlay
                  videos; prints the summary table, then the JSON summary
    quickstart    collect -> annotate -> train BC and In-Context -> eval -> report.md
    envs          list the env names every command accepts

A missing optional dependency (e.g. transformers for train-sft) surfaces only
when that subcommand runs.

Each subcommand module under :mod:`talker_rl.scripts` exposes one config
dataclass, ``add_arguments(parser)`` and ``run(config) -> dict``; the summary
dict is printed as JSON.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

__all__ = ["main", "build_parser", "COMMANDS"]

#: subcommand -> (module, config class, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "collect": ("talker_rl.scripts.collect", "CollectConfig", "collect scripted demonstrations"),
    "data-engine": (
        "talker_rl.scripts.data_engine",
        "DataEngineConfig",
        "annotate demos with evidence and captions (--write-to OUT), print the data-engine table",
    ),
    "train-sft": ("talker_rl.scripts.train_sft", "TrainSFTConfig", "supervised fine-tuning on demos"),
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
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="talker-rl", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, _, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        sub = commands.add_parser(
            name,
            help=help_text,
            description=module.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(sub)
    commands.add_parser("envs", help="list the available env names")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "envs":
        from talker_rl.envs import available_envs

        sys.stdout.write("\n".join(available_envs()) + "\n")
        return 0
    from talker_rl.scripts._args import dataclass_from_namespace

    module_name, config_name, _ = COMMANDS[args.command]
    module = importlib.import_module(module_name)
    try:
        config = dataclass_from_namespace(getattr(module, config_name), args)
    except ValueError as error:
        parser.error(str(error))
    summary = module.run(config)
    table = summary.pop("table", None)
    if table is not None:
        # a report meant for people (the data-engine or evaluation table) comes first, as text
        sys.stdout.write(str(table).rstrip() + "\n\n")
    sys.stdout.write(json.dumps(summary, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
