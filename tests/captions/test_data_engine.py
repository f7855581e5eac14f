"""`talker-rl data-engine`: annotate stored demos and report the appendix-J statistics."""
from __future__ import annotations

import argparse
import json

import pytest
import torch

from talker_rl.data import DemoWriter
from talker_rl.scripts.data_engine import DataEngineConfig, add_arguments, main, run
from talker_rl.testing import PointTabletopEnv, PointTabletopExpert
from talker_rl.transforms import KeyframeGate


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    env = PointTabletopEnv(image_size=48, max_episode_steps=10)
    expert = PointTabletopExpert(env)
    writer = DemoWriter(root, env_name="point:reach", seed=0)
    lengths = []
    for index in range(3):
        env.set_seed(index)
        with torch.no_grad():
            trajectory = env.rollout(10, policy=expert, break_when_any_done=True)
        writer.write_episode(index, trajectory)
        lengths.append(trajectory)
    writer.consolidate()
    env.close()
    return root, lengths


def expected_keyframes(trajectories, period):
    gate = KeyframeGate(period=period, time_dim=-1)  # a demo [T] is read along time
    return sum(int(gate(t.clone())["evidence", "keyframe"].sum()) for t in trajectories)


def test_table_values(demos, tmp_path):
    root, trajectories = demos
    out = tmp_path / "stats.json"
    summary = run(DataEngineConfig(demos=str(root), period=3, out=str(out), examples=2))
    keyframes = expected_keyframes(trajectories, 3)
    assert summary["episodes"] == 3
    assert summary["annotated_keyframes"] == keyframes
    assert summary["avg_injections_per_episode"] == pytest.approx(keyframes / 3)
    assert summary["detector_success_pct"] == 100.0 and summary["vlm_fallback_pct"] == 0.0
    assert summary["avg_realizations_per_tuple"] == 24.0
    assert summary["roundtrip_rejection_pct"] < 5.0
    assert len(summary["examples"]) == 2 and all(e.startswith("<spatial>") for e in summary["examples"])
    lines = summary["table"].splitlines()
    assert lines[0].strip() == "point:reach"
    assert lines[1].split()[-1] == "3" and lines[2].split()[-1] == str(keyframes)
    assert json.loads(out.read_text())["annotated_keyframes"] == keyframes


def test_fallback_rate_and_single_template(demos):
    root, _ = demos
    summary = run(DataEngineConfig(demos=str(root), period=4, detector_dropout=1.0, episodes=2))
    assert summary["episodes"] == 2
    assert summary["detector_success_pct"] == 0.0 and summary["vlm_fallback_pct"] == 100.0
    naive = run(DataEngineConfig(demos=str(root), period=4, single_template=True, episodes=1))
    assert naive["avg_realizations_per_tuple"] == 1.0
    assert all(e.startswith("<spatial>gripper: (x=") for e in naive["examples"])


def test_cli_entry_and_config_errors(demos, capsys):
    root, _ = demos
    assert main(["--demos", str(root), "--episodes", "1", "--period", "5", "--examples", "1"]) == 0
    printed = capsys.readouterr().out
    assert "Detector success rate (%)" in printed and "<spatial>" in printed
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--demos", "x", "--no-single-template"]).single_template is False
    with pytest.raises(ValueError, match="demos is required: pass --demos DIR"):
        DataEngineConfig()
    with pytest.raises(ValueError, match="detector_dropout must be in \\[0, 1\\], got 2.0"):
        DataEngineConfig(demos="x", detector_dropout=2.0)
    with pytest.raises(FileNotFoundError, match="is not a demo directory"):
        run(DataEngineConfig(demos=str(root / "missing")))
