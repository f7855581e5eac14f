"""Command-line arguments from one documented dataclass (the CleanRL habit).

Each field of a config dataclass is followed by a one-line string literal; that
docstring is the field's ``--help``. Field names map to ``--kebab-case`` flags.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing

__all__ = ["field_docs", "add_dataclass_arguments", "dataclass_from_namespace"]


def field_docs(cls) -> dict[str, str]:
    """The attribute docstrings of a dataclass, read from its source."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for node, following in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _base_type(annotation):
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base_type(args[0]) if len(args) == 1 else str
    if origin is typing.Literal:
        return annotation
    return annotation


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls) -> None:
    """Add one ``--flag`` per field of ``cls`` (bools get ``--flag/--no-flag``, lists a repeatable flag)."""
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        flag = "--" + field.name.replace("_", "-")
        default = (
            field.default
            if field.default is not dataclasses.MISSING
            else field.default_factory()  # type: ignore[misc]
            if field.default_factory is not dataclasses.MISSING
            else None
        )
        kind = _base_type(hints[field.name])
        help_text = docs.get(field.name, "")
        if kind is bool:
            parser.add_argument(
                flag, dest=field.name, action=argparse.BooleanOptionalAction,
                default=default, help=help_text,
            )
        elif typing.get_origin(kind) is typing.Literal:
            choices = typing.get_args(kind)
            parser.add_argument(
                flag, dest=field.name, choices=choices, default=default,
                type=type(choices[0]), help=f"{help_text} (default: {default})",
            )
        elif typing.get_origin(kind) is list or kind is list:
            # a repeatable flag (argparse copies the default before appending)
            parser.add_argument(
                flag, dest=field.name, action="append", type=str, default=list(default or []),
                help=f"{help_text} (repeatable)",
            )
        else:
            parser.add_argument(
                flag, dest=field.name, type=kind if kind in (int, float, str) else str,
                default=default, help=f"{help_text} (default: {default})",
            )


def dataclass_from_namespace(cls, namespace: argparse.Namespace):
    """Build ``cls`` from the parsed flags (its ``__post_init__`` validates them)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in vars(namespace).items() if k in names})
