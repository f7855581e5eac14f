"""train-grpo: an end-to-end run on the point env, bit-exact resume, bad input, the CLI."""
import json
from pathlib import Path

import pytest
import torch

from talker_rl.evaluation import latest_checkpoint, load_policy, save_policy
from talker_rl.modules import InContextVLA
from talker_rl.scripts.train_grpo import TrainGRPOConfig, run, train_seeds

# a tiny policy and a tiny run: 2 groups of 2 episodes of 4 steps (2 decisions of 2 actions) per iteration
FAST = {"env": "testing:point", "groups_per_iteration": 2, "group_size": 2, "max_steps": 4, "batch_size": 4,
        "lr": 1e-3, "threads": 1, "logger": "none"}


@pytest.fixture(scope="module")
def init(tmp_path_factory):
    torch.manual_seed(0)
    policy = InContextVLA(action_dim=4, chunk_size=2, num_bins=16, state_dim=4, hidden_size=32, num_layers=1,
                          num_heads=2, image_patch_size=8, image_grid_size=2)
    path = tmp_path_factory.mktemp("sft") / "policy"
    save_policy(policy, path, {"kind": "bc", "evidence": None, "env": "testing:point", "image_size": [16, 16]})
    return path


def _weights(out) -> dict:
    return load_policy(Path(out) / "policy")["policy"].state_dict()


def test_end_to_end_writes_checkpoints_metrics_and_curves(init, tmp_path, reach_right):
    out = tmp_path / "run"
    summary = run(TrainGRPOConfig(init=str(init), out=str(out), iterations=3, checkpoint_every=2,
                                  **{**FAST, "logger": "csv"}), progress=False)
    assert summary["start_iteration"] == 0 and len(summary["history"]) == 3
    metrics = summary["metrics"]
    for name in ("success_rate", "mean_reward", "tool_calls_per_episode", "loss_objective", "loss_kl_to_ref",
                 "clip_fraction", "kl_to_ref", "ess", "group_reward_std", "zero_variance_fraction"):
        assert name in metrics and metrics[name] == metrics[name], name  # present and not NaN
    assert metrics["tool_calls_per_episode"] == 0.0  # no evidence transforms for a BC policy
    history = summary["history"]
    # R = 1[success] + 0.1 (every episode's format term): the mean reward follows the success rate exactly
    assert all(abs(h["mean_reward"] - (h["success_rate"] + 0.1)) < 1e-6 for h in history)
    assert 0.0 < sum(h["success_rate"] for h in history) / 3 < 1.0  # some groups carry a learning signal
    assert all(1.0 <= h["mean_decisions"] <= 2.0 for h in history)  # 4 steps in chunks of 2, or an early success
    assert 0.0 < metrics["ess"] <= 1.0 + 1e-6
    # checkpoints at iterations 2 and 3 (the last), the final policy, the CSV logs and the curves
    steps = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert steps == ["step-000000000002", "step-000000000003"]
    assert latest_checkpoint(out).name == "step-000000000003"
    assert (out / "policy" / "evidence.json").is_file()
    assert load_policy(out / "policy")["kind"] == "bc"
    logs = {p.stem: p for p in (out / "logs").rglob("*.csv")}
    assert {"success_rate", "kl_to_ref", "zero_variance_fraction", "tool_calls_per_episode"} <= set(logs)
    assert len(logs["kl_to_ref"].read_text().splitlines()) == 3
    if summary["curves"] is not None:
        assert Path(summary["curves"]).is_file()
    # the policy moved away from the reference
    before = load_policy(init)["policy"].state_dict()
    after = _weights(out)
    assert any(not torch.equal(before[k], after[k]) for k in before)


def test_resume_is_bit_exact(init, tmp_path, reach_right):
    config = {**FAST, "init": str(init), "checkpoint_every": 1}
    run(TrainGRPOConfig(out=str(tmp_path / "full"), iterations=3, **config), progress=False)
    run(TrainGRPOConfig(out=str(tmp_path / "part"), iterations=2, **config), progress=False)
    resumed = run(TrainGRPOConfig(out=str(tmp_path / "part"), iterations=3, **config), progress=False)
    assert resumed["start_iteration"] == 2 and len(resumed["history"]) == 1
    full, part = _weights(tmp_path / "full"), _weights(tmp_path / "part")
    assert full.keys() == part.keys()
    assert all(torch.equal(full[k], part[k]) for k in full)
    before = load_policy(init)["policy"].state_dict()
    assert any(not torch.equal(before[k], full[k]) for k in full)  # the runs did update the policy


def test_a_changed_argument_is_refused_on_resume(init, tmp_path):
    run(TrainGRPOConfig(init=str(init), out=str(tmp_path / "run"), iterations=1, **FAST), progress=False)
    with pytest.raises(ValueError, match="other arguments.*beta"):
        run(TrainGRPOConfig(init=str(init), out=str(tmp_path / "run"), iterations=2, beta=0.5, **FAST), progress=False)


def test_bad_arguments(init, tmp_path):
    with pytest.raises(ValueError, match="group_size must be >= 2"):
        TrainGRPOConfig(init=str(init), group_size=1)
    with pytest.raises(ValueError, match="multiple of group_size"):
        TrainGRPOConfig(init=str(init), group_size=4, num_envs=6)
    with pytest.raises(ValueError, match="overlap the training seeds"):
        TrainGRPOConfig(init=str(init), eval_episodes=10, eval_seed=train_seeds(0, 0, 1)[0])
    with pytest.raises(ValueError, match="init must be set"):
        TrainGRPOConfig()
    missing = tmp_path / "no-such-sft"
    with pytest.raises(FileNotFoundError, match="--init .*no-such-sft: no such checkpoint.*train-sft"):
        run(TrainGRPOConfig(init=str(missing), out=str(tmp_path / "run"), **FAST), progress=False)
    assert not (tmp_path / "run").exists()  # nothing written


def test_cli_runs_train_grpo(init, tmp_path, capsys):
    from talker_rl.cli import main

    out = tmp_path / "cli"
    code = main(["train-grpo", "--init", str(init), "--out", str(out), "--iterations", "1", "--env", "testing:point",
                 "--groups-per-iteration", "1", "--group-size", "2", "--max-steps", "2", "--logger", "none",
                 "--threads", "1", "--eval-episodes", "2", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["iterations"] == 1 and (out / "policy").is_dir()
    # the held-out comparison has the fields of docs/results/grpo.json
    held_out = summary["eval"]
    assert held_out["task"] == "testing:point" and held_out["episodes"] == 2
    assert 0.0 <= held_out["sft"] <= 1.0 and 0.0 <= held_out["sft_grpo"] <= 1.0
    assert held_out["tool_calls_per_episode"] == {"sft": 0.0, "sft_grpo": 0.0}
    per_episode = held_out["per_episode"]  # the rates are the means of the paired per-seed outcomes
    assert per_episode["seed"] == [10000, 10001]
    for name in ("sft", "sft_grpo"):
        assert sum(per_episode[name]["success"]) / 2 == held_out[name]
        assert per_episode[name]["tool_calls"] == [0, 0]
    assert main(["train-grpo", "--init", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "no such folder" in capsys.readouterr().err


# multi: the evidence runs in the collector workers and the stored log-probs come from the workers' policy copy
@pytest.mark.parametrize("env_backend", ["serial", "multi"])
def test_an_in_context_policy_runs_the_evidence_tools_and_the_ratio_starts_at_one(init, tmp_path, env_backend):
    import shutil

    from talker_rl.data import EvidenceConfig
    from talker_rl.evaluation import write_evidence_record

    path = Path(shutil.copytree(init, tmp_path / "sft"))  # the same weights, recorded as an In-Context policy
    write_evidence_record(path, kind="in-context", evidence=EvidenceConfig(period=1).to_dict(), env="testing:point",
                          image_size=[16, 16])
    summary = run(TrainGRPOConfig(init=str(path), out=str(tmp_path / "run"), iterations=1,
                                  env_backend=env_backend, **{**FAST, "batch_size": 64}), progress=False)
    metrics = summary["metrics"]
    assert metrics["tool_calls_per_episode"] > 0  # the oracle tools ran on the keyframes
    # one minibatch, before any step: the loss's recomputed log-probs (captions read back from the replay buffer)
    # equal the behaviour log-probs stored at sampling time
    assert metrics["optim_steps"] == 1
    assert metrics["clip_fraction"] == 0.0 and abs(metrics["ess"] - 1.0) < 1e-4 and metrics["kl_to_ref"] < 1e-6


def test_collector_rollouts_train_the_same_weights_for_any_worker_count(init, tmp_path, reach_right):
    # --env-backend multi: the groups on torchrl's MultiSyncCollector, each decision's draws seeded by its episode
    config = {**FAST, "init": str(init), "iterations": 2, "env_backend": "multi", "logger": "csv"}
    one = run(TrainGRPOConfig(out=str(tmp_path / "one"), num_envs=1, **config), progress=False)
    two = run(TrainGRPOConfig(out=str(tmp_path / "two"), num_envs=2, **config), progress=False)
    assert [h["mean_reward"] for h in one["history"]] == [h["mean_reward"] for h in two["history"]]
    assert all(abs(h["mean_reward"] - (h["success_rate"] + 0.1)) < 1e-6 for h in one["history"])
    first, second = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    assert all(torch.equal(first[k], second[k]) for k in first)
    before = load_policy(init)["policy"].state_dict()
    assert any(not torch.equal(before[k], first[k]) for k in first)
    with pytest.raises(ValueError, match="env_backend must be 'serial', 'parallel', 'multi' or 'ray'"):
        TrainGRPOConfig(init=str(init), env_backend="threads")
    with pytest.raises(ValueError, match="needs --env-backend ray"):
        TrainGRPOConfig(init=str(init), ray_address="auto")
