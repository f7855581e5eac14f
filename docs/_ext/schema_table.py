"""``.. schema-table::``: the key table of :mod:`talker_rl.schema`, generated from the module itself.

Each public constant becomes a row (name, value, meaning); the meaning is its ``#:`` comment in
schema.py, the sections are the module's ``# -- Title ---`` comment lines, and the constants
re-exported from torchrl's VLA schema come first. Nothing is copied by hand, so the table
cannot drift from the code.
"""
from __future__ import annotations

import importlib
import inspect
import re

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.pycode import ModuleAnalyzer
from sphinx.util.docutils import SphinxDirective

_SECTION = re.compile(r"^# -- (.+?) -+\s*$")
_ASSIGN = re.compile(r"^([A-Z][A-Z0-9_]*)\s*[:=]")


def _rows(module_name: str) -> list[tuple[str, list[tuple[str, str, str]]]]:
    module = importlib.import_module(module_name)
    docs = ModuleAnalyzer.for_module(module_name).find_attr_docs()
    section_of: dict[str, str] = {}
    order: list[str] = []
    section = None
    for line in inspect.getsource(module).splitlines():
        match = _SECTION.match(line)
        if match:
            section = match.group(1).strip()
            order.append(section)
            continue
        match = _ASSIGN.match(line)
        if match and section is not None:
            section_of.setdefault(match.group(1), section)
    torchrl = "Re-exported from torchrl.data.vla.schema"
    groups: dict[str, list[tuple[str, str, str]]] = {torchrl: []}
    groups.update({name: [] for name in order})
    values = {name: getattr(module, name) for name in module.__all__ if not callable(getattr(module, name))}
    roots = {value[0] for value in values.values() if isinstance(value, tuple) and value}
    for name, value in values.items():
        meaning = " ".join(line.strip() for line in docs.get(("", name), []) if line.strip())
        group = section_of.get(name, torchrl)
        if not meaning:
            meaning = "the sub-TensorDict holding the keys below" if value in roots else (
                "(torchrl)" if group == torchrl else "")
        groups[group].append((name, repr(value), meaning))
    return [(title, rows) for title, rows in groups.items() if rows]


class SchemaTable(SphinxDirective):
    """One table per section of the module given as the argument (default ``talker_rl.schema``)."""

    optional_arguments = 1

    def run(self):
        module_name = self.arguments[0] if self.arguments else "talker_rl.schema"
        self.env.note_dependency(inspect.getsourcefile(importlib.import_module(module_name)))
        lines: list[str] = []
        for title, rows in _rows(module_name):
            lines += [f".. list-table:: {title}", "   :header-rows: 1", "   :widths: 25 30 45", ""]
            lines += ["   * - constant", "     - key / value", "     - meaning"]
            for name, value, meaning in rows:
                lines += [
                    f"   * - :data:`~{module_name}.{name}`",
                    f"     - ``{value}``",
                    f"     - {meaning}",
                ]
            lines.append("")
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source="schema-table"), self.content_offset, container)
        return container.children


def setup(app):
    app.add_directive("schema-table", SchemaTable)
    return {"parallel_read_safe": True, "parallel_write_safe": True, "version": "1"}
