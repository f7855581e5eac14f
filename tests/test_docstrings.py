"""Every ``>>>`` example in the package runs and prints what it claims.

Modules are found by walking :mod:`talker_rl`, so a new module's examples are
tested without registering it here.
"""
from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import talker_rl

MODULES = sorted(
    info.name
    for info in pkgutil.walk_packages(talker_rl.__path__, prefix="talker_rl.")
    if info.name != "talker_rl.cli"
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(
        module, optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS, verbose=False
    )
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"


def test_the_package_has_examples():
    attempted = sum(
        doctest.testmod(importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS).attempted
        for name in ("talker_rl.transforms._geometry", "talker_rl.captions._realiser", "talker_rl.envs._camera")
    )
    assert attempted > 0
