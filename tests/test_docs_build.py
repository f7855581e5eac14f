"""The docs build with sphinx, warnings as errors (``pip install -e '.[docs]'``).

Sphinx-gallery renders the tutorials without running them (tests/test_tutorials.py runs them).
"""
from __future__ import annotations

import html
import importlib.util
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MISSING = [m for m in ("sphinx", "myst_parser", "sphinx_gallery") if importlib.util.find_spec(m) is None]


@pytest.mark.slow
@pytest.mark.skipif(bool(MISSING), reason=f"{MISSING} not installed: pip install -e '.[docs]'")
def test_docs_build_without_warnings(tmp_path):
    out = tmp_path / "html"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    result = subprocess.run(
        [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", "-d", str(tmp_path / "doctrees"),
         str(DOCS), str(out)],
        env=env, capture_output=True, text=True, timeout=600, cwd=ROOT,
    )
    # -W: any warning (a broken docstring, a missing page, an unknown directive) fails the build
    assert result.returncode == 0 and "WARNING" not in result.stderr, result.stdout[-4000:] + result.stderr[-6000:]

    # the key table is generated from talker_rl.schema: each constant with its value and #: comment
    contract = (out / "key_contract.html").read_text()
    row = re.search(r'<tr[^>]*>\s*<td><p><a [^>]*href="#talker_rl\.schema\.INTRINSICS_KEY".*?</tr>', contract,
                    re.DOTALL)
    assert row is not None, "no INTRINSICS_KEY row in the key table"
    cells = re.findall(r"<td>(.*?)</td>", row.group(0), re.DOTALL)
    text = [html.unescape(re.sub(r"<[^>]+>", "", cell)).strip() for cell in cells]
    assert text[0] == "INTRINSICS_KEY" and text[1] == "('camera', 'intrinsics')"
    assert text[2].startswith("Pinhole intrinsics K, float32 [3, 3], pixels, OpenCV convention")
    # the architecture page shows the committed diagram
    assert (out / "_images" / "dataflow.png").is_file()
    assert 'src="_images/dataflow.png"' in (out / "architecture.html").read_text()
    # every tutorial is rendered, none executed
    scripts = sorted(p.stem for p in (ROOT / "tutorials").glob("*.py") if not p.name.startswith("_"))
    assert scripts and all((out / "tutorials" / f"{name}.html").is_file() for name in scripts)
    gallery = (out / "tutorials" / "index.html").read_text()
    assert all(f"{name}.html" in gallery for name in scripts)
    # the API reference documents the public packages, lazily imported names included
    for page, anchor in [
        ("rl", "talker_rl.rl.collect_groups"),
        ("objectives", "talker_rl.objectives.GRPOLoss"),
        ("envs", "talker_rl.envs.RobosuiteEnv"),
        ("tools", "talker_rl.tools.GroundingDINODetector"),
        ("evaluation", "talker_rl.evaluation.run_episodes"),
    ]:
        assert f'id="{anchor}"' in (out / "api" / f"{page}.html").read_text(), anchor
    # the CLI page holds every command's --help, generated from the parser
    cli_page = html.unescape((out / "cli.html").read_text())
    assert "usage: talker-rl train-grpo [-h] --init INIT [--env ENV]" in cli_page
    assert ":func:" not in cli_page.split("The module")[0]
    # the results pages (markdown through myst-parser)
    assert (out / "results" / "quickstart_report.html").is_file() and (out / "recipe.html").is_file()


def test_dataflow_diagram_script_draws_the_committed_figure(tmp_path):
    pytest.importorskip("matplotlib")
    result = subprocess.run(
        [sys.executable, str(DOCS / "figures" / "make_dataflow.py"), str(tmp_path / "dataflow.png")],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr

    def size(path: Path) -> tuple[int, int]:
        header = path.read_bytes()[:24]
        assert header[:8] == b"\x89PNG\r\n\x1a\n"
        return struct.unpack(">II", header[16:24])

    assert size(tmp_path / "dataflow.png") == size(DOCS / "figures" / "dataflow.png") == (1760, 550)
