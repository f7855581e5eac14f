"""Every tutorial runs in smoke mode (``TALKER_RL_SMOKE=1``) and writes its artefact."""
from __future__ import annotations

import json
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
    "grpo.py": ["grpo/history.json"],
}


def _check_grpo(out: Path) -> None:
    """Two smoke iterations of 2 groups x 4 episodes; advantages are group-relative (mean 0 per group)."""
    history = json.loads((out / "grpo/history.json").read_text())
    assert [row["iteration"] for row in history] == [0, 1]
    for row in history:
        assert len(row["rewards"]) == 2 and all(len(group) == 4 for group in row["rewards"])
        assert 0.0 <= row["success_rate"] <= 1.0
        successes = sum(r >= 1.0 for group in row["rewards"] for r in group)  # success pays 1.0 (+ 0.1 format)
        assert row["success_rate"] == successes / 8
        for rewards, advantages in zip(row["rewards"], row["advantages"]):
            assert abs(sum(advantages)) < 1e-3
            if len(set(rewards)) == 1:  # a zero-variance group carries no signal
                assert advantages == [0.0] * 4
        assert 0.0 <= row["zero_variance_fraction"] <= 1.0
        # policy-driven calls: at most one tool invocation per decision (3 decisions of 4 steps per episode)
        assert 0.0 <= row["tool_calls_per_episode"] <= 3.0


def _check_sft_trainer(out: Path) -> None:
    report = json.loads((out / "sft_trainer/report.json").read_text())
    evaluation = report["evaluation"]
    assert evaluation["episodes"] == len(evaluation["rows"]) == 4
    assert [row["seed"] for row in evaluation["rows"]] == [10_000, 10_001, 10_002, 10_003]
    # the first decision is a keyframe, so every episode read at least one caption, and no more than its decisions
    assert all(1 <= row["decisions_with_evidence"] <= row["decisions"] for row in evaluation["rows"])
    assert evaluation["success_rate"] == sum(row["success"] for row in evaluation["rows"]) / 4


CHECKS = {"grpo.py": _check_grpo, "sft_trainer.py": _check_sft_trainer}


@pytest.mark.parametrize("name", sorted(n for n in ARTEFACTS if (TUTORIALS / n).exists()))
def test_tutorial_runs_in_smoke_mode(name, tmp_path):
    env = dict(os.environ, TALKER_RL_SMOKE="1", OMP_NUM_THREADS="1", TALKER_RL_TUTORIAL_OUT=str(tmp_path))
    result = subprocess.run(
        [sys.executable, str(TUTORIALS / name)], env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for artefact in ARTEFACTS[name]:
        assert (tmp_path / artefact).is_file(), f"{name} did not write {artefact}"
    if name in CHECKS:
        CHECKS[name](tmp_path)


def test_every_tutorial_is_tested():
    scripts = {p.name for p in TUTORIALS.glob("*.py") if not p.name.startswith("_")}
    assert scripts <= set(ARTEFACTS), scripts - set(ARTEFACTS)
