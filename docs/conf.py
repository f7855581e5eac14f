"""Sphinx configuration of the talker_rl docs.

Build: ``.venv/bin/python -m sphinx -W -b html docs docs/_build/html`` (``pip install -e '.[docs]'``).
Tutorials are rendered by sphinx-gallery *without* running them (``plot_gallery = False``): CI already
executes each one in smoke mode (tests/test_tutorials.py), and a run outside smoke mode takes minutes.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS / "_ext"))
# importing talker_rl for autodoc must not open a display (MuJoCo is imported by some modules)
os.environ.setdefault("MUJOCO_GL", "egl")

import talker_rl  # noqa: E402


def _resolve_lazy_exports() -> None:
    """Bind the lazily imported names of the public packages (their ``_LAZY`` tables, resolved by a
    module ``__getattr__``) as real attributes: autodoc lists a module's members from ``dir()``, which
    does not show them, so RobosuiteEnv, the transformers backends, ... would be left out of the API
    reference. Only the docs build does this; ``import talker_rl.envs`` stays lazy."""
    import importlib

    for package in ("envs", "transforms", "captions", "tools", "modules", "objectives", "data", "rl",
                    "evaluation", "viz", "testing", "collectors", "experiments"):
        module = importlib.import_module(f"talker_rl.{package}")
        for name in getattr(module, "__all__", ()):
            if name not in vars(module):
                setattr(module, name, getattr(module, name))


_resolve_lazy_exports()

project = "talker_rl"
author = "the talker_rl authors"
copyright = "2026, the talker_rl authors"
release = version = talker_rl.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "schema_table",
    "cli_help",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = [
    "_build",
    "**/_build",
    # sphinx-gallery's by-products and files that are not pages
    "tutorials/*.ipynb",
    "tutorials/*.py",
    "tutorials/*.codeobj.json",
    "tutorials/*.zip",
    "tutorials/sg_execution_times.rst",
    "recipe-search.patch",
    "figures/*.py",
]
templates_path: list[str] = []
# A code block that pygments cannot lex in its declared language (a schematic TOML snippet with
# "..." placeholders, as in docs/experiments.md) is still shown, unhighlighted: not a broken page.
suppress_warnings = ["misc.highlighting_failure"]

# -- autodoc / napoleon ------------------------------------------------------------------------
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
# signatures stay readable: type hints go into the parameter descriptions
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented"
autodoc_class_signature = "separated"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = True

# -- sphinx-gallery ----------------------------------------------------------------------------
sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "tutorials"),
    "gallery_dirs": "tutorials",
    # every public tutorial script (the helpers in tutorials/_common.py start with "_")
    "filename_pattern": r"/[^_][^/]*\.py$",
    "ignore_pattern": r"(^|/)_[^/]*\.py$",
    "plot_gallery": "False",
    "download_all_examples": False,
    "within_subsection_order": "tutorial_order.TutorialOrder",
    "show_signature": False,
    "min_reported_time": 10**9,
    "write_computation_times": False,
}

# -- myst --------------------------------------------------------------------------------------
myst_heading_anchors = 3

# -- html --------------------------------------------------------------------------------------
html_theme = "alabaster"
html_static_path: list[str] = []
html_theme_options = {"description": "grounded spatial evidence for VLA policies, on TorchRL"}
