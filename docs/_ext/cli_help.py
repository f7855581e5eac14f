"""``.. cli-help::``: the ``--help`` text of ``talker-rl`` and of each subcommand, as a terminal shows it.

Generated from :func:`talker_rl.cli.build_parser` when the docs are built (at a fixed width of 90
columns), so the page always matches the installed command.
"""
from __future__ import annotations

import os

from docutils import nodes
from sphinx.util.docutils import SphinxDirective

_WIDTH = "90"


def _help_texts() -> list[tuple[str, str]]:
    import argparse

    from talker_rl import cli

    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = _WIDTH  # argparse's formatter reads the width from $COLUMNS
    try:
        parser = cli.build_parser()
        texts = [("talker-rl", parser.format_help())]
        subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        texts += [(f"talker-rl {name}", sub.format_help()) for name, sub in subparsers.choices.items()]
    finally:
        if saved is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = saved
    return texts


class CliHelp(SphinxDirective):
    """One section per command: its ``--help`` as a literal block."""

    def run(self):
        import talker_rl.cli

        self.env.note_dependency(talker_rl.cli.__file__)
        out = []
        for title, text in _help_texts():
            section = nodes.section(ids=[nodes.make_id(title)])
            section += nodes.title(text=title)
            section += nodes.literal_block(text, text, language="text")
            out.append(section)
        return out


def setup(app):
    app.add_directive("cli-help", CliHelp)
    return {"parallel_read_safe": True, "parallel_write_safe": True, "version": "1"}
