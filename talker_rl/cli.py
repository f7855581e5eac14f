"""The ``talker-rl`` command line.

Subcommands:
    collect   scripted demonstrations on disk (resumable), with an MP4 of a demo
    envs      list the env names every command accepts
"""
from __future__ import annotations

import argparse
import json
import sys

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    from talker_rl.scripts import collect as collect_script

    parser = argparse.ArgumentParser(prog="talker-rl", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    collect_parser = commands.add_parser(
        "collect", help="collect scripted demonstrations", description=collect_script.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    collect_script.add_arguments(collect_parser)
    commands.add_parser("envs", help="list the available env names")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "collect":
        from talker_rl.scripts._args import dataclass_from_namespace
        from talker_rl.scripts.collect import CollectConfig, collect

        try:
            config = dataclass_from_namespace(CollectConfig, args)
        except ValueError as error:
            parser.error(str(error))
        summary = collect(config)
        sys.stdout.write(json.dumps(summary, indent=1) + "\n")
        return 0
    if args.command == "envs":
        from talker_rl.envs import available_envs

        sys.stdout.write("\n".join(available_envs()) + "\n")
        return 0
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
