"""The ``>>>`` examples of the evidence modules run and print what they claim."""
from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "talker_rl.transforms._gating",
    "talker_rl.transforms._geometry",
    "talker_rl.transforms._depth",
    "talker_rl.transforms._language",
    "talker_rl.transforms._detection",
    "talker_rl.transforms._relations",
    "talker_rl.transforms._robustness",
    "talker_rl.transforms._pipeline",
    "talker_rl.tools._instructions",
    "talker_rl.tools._oracle",
    "talker_rl.testing._mock_envs",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0
