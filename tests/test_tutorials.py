"""Every tutorial runs in smoke mode (``TALKER_RL_SMOKE=1``) and writes its artefact."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TUTORIALS = Path(__file__).resolve().parents[1] / "tutorials"
ARTEFACTS = {
    "evidence_pipeline.py": ["evidence_pipeline/lift_overlay.png", "evidence_pipeline/g1_overlay.png"],
    "foreign_env.py": ["foreign_env/reacher_overlay.png"],
    "custom_detector.py": ["custom_detector/results.json"],
    "robustness.py": ["robustness/robustness.json"],
    "sft_trainer.py": ["sft_trainer/report.json"],
}


@pytest.mark.parametrize("name", sorted(n for n in ARTEFACTS if (TUTORIALS / n).exists()))
def test_tutorial_runs_in_smoke_mode(name, tmp_path):
    env = dict(os.environ, TALKER_RL_SMOKE="1", OMP_NUM_THREADS="1", TALKER_RL_TUTORIAL_OUT=str(tmp_path))
    result = subprocess.run(
        [sys.executable, str(TUTORIALS / name)], env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for artefact in ARTEFACTS[name]:
        assert (tmp_path / artefact).is_file(), f"{name} did not write {artefact}"


def test_every_tutorial_is_tested():
    scripts = {p.name for p in TUTORIALS.glob("*.py") if not p.name.startswith("_")}
    assert scripts <= set(ARTEFACTS), scripts - set(ARTEFACTS)
