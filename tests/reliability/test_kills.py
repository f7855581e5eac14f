"""`talker-rl collect` and `talker-rl train-sft` killed with SIGKILL and started again: nothing lost or duplicated, exact resume."""
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from talker_rl.data import load_demos, read_manifest
from talker_rl.modules import InContextVLA
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, run

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
COLLECT = ["collect", "--env", "testing:point", "--episodes", "6", "--image-size", "16", "--videos", "0",
           "--logger", "none", "--max-steps", "6"]
TRAIN = {"evidence": "none", "steps": 6, "batch_size": 4, "checkpoint_every": 2, "warmup_steps": 2, "hidden_size": 32,
         "num_layers": 1, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2, "chunk_size": 2,
         "logger": "csv", "log_every": 1, "threads": 1}


def _cli(argv):
    return [sys.executable, "-m", "talker_rl.cli", *argv]


def _kill_after(argv, seconds: float) -> int | None:
    """Start ``argv``, SIGKILL it after ``seconds`` (None: it finished first); return its status if it finished."""
    process = subprocess.Popen(argv, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        return process.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGKILL)
        process.wait()
        return None


def _storage_rows(root):
    data = load_demos(root)[:]
    return data.exclude("_string_codes").to_tensordict()


def test_collect_killed_at_random_points_loses_and_duplicates_nothing(tmp_path):
    reference = tmp_path / "reference"
    collect(CollectConfig(env="testing:point", episodes=6, out=str(reference), image_size=16, videos=0, logger="none",
                          max_steps=6), progress=False)
    out = tmp_path / "killed"
    rng = random.Random(0)
    kills = 0
    for _ in range(3):
        if _kill_after(_cli([*COLLECT, "--out", str(out)]), rng.uniform(3.0, 8.0)) is None:
            kills += 1
    done = subprocess.run(_cli([*COLLECT, "--out", str(out), "--json"]), env=ENV, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["episodes"] == 6
    manifest = read_manifest(out)
    assert [e["index"] for e in manifest["episodes"]] == list(range(6))  # each episode once
    assert manifest["storage_episodes"] == list(range(6))
    assert manifest["episodes"] == read_manifest(reference)["episodes"]
    assert (_storage_rows(out) == _storage_rows(reference)).all()
    assert not list(out.rglob("*.partial")) and not (out / "storage.new").exists()


def _weights(run_dir: Path) -> dict:
    return InContextVLA.from_pretrained(run_dir / "policy").state_dict()


_KILL_IN_CHECKPOINT = """
import os, signal, sys
from talker_rl.evaluation import _checkpoint
original, calls = _checkpoint.save_policy, [0]
def save_then_die(policy, directory, record):
    calls[0] += 1
    path = original(policy, directory, record)
    if calls[0] == 2:  # the second checkpoint: its policy is written, the rest of the checkpoint is not
        os.kill(os.getpid(), signal.SIGKILL)
    return path
_checkpoint.save_policy = save_then_die
from talker_rl.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_train_sft_killed_mid_checkpoint_and_at_random_resumes_exactly(tmp_path):
    demos = tmp_path / "demos"
    collect(CollectConfig(env="testing:point", episodes=2, out=str(demos), image_size=16, videos=0, logger="none",
                          max_steps=6), progress=False)
    reference = run(TrainSFTConfig(demos=str(demos), out=str(tmp_path / "reference"), **TRAIN), progress=False)
    out = tmp_path / "killed"
    argv = ["train-sft", "--demos", str(demos), "--out", str(out)]
    for name, value in TRAIN.items():
        argv += [f"--{name.replace('_', '-')}", str(value)]
    killed = subprocess.run([sys.executable, "-c", _KILL_IN_CHECKPOINT, *argv], env=ENV, capture_output=True,
                            timeout=300)
    assert killed.returncode == -signal.SIGKILL
    # the half-written second checkpoint (step 4) is not in place: the first one (step 2) is the latest
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if not p.name.startswith(".")) == [
        "step-000000000002"]
    _kill_after(_cli(argv), random.Random(1).uniform(4.0, 9.0))  # and once more at a random point
    done = subprocess.run(_cli([*argv, "--json"]), env=ENV, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    a, b = _weights(Path(reference["out"])), _weights(out)
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=0, msg=name)
    assert json.loads(done.stdout)["metrics"] == reference["metrics"]
    # the leftovers of the killed writes are gone, and every logged step is there once
    assert not [p for p in (out / "checkpoints").iterdir() if p.name.startswith(".")]
    rows = next((out / "logs").rglob("loss_action.csv")).read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 7))
