"""train-grpo --tool-calls: the policy's call head runs the tools, its calls are counted and enter the update."""
import pytest
import torch

from talker_rl.data import EvidenceConfig
from talker_rl.evaluation import load_policy, save_policy
from talker_rl.modules import InContextVLA
from talker_rl.scripts.train_grpo import TrainGRPOConfig, run

FAST = {"env": "testing:point", "groups_per_iteration": 2, "group_size": 4, "max_steps": 4, "batch_size": 8,
        "lr": 1e-2, "threads": 1, "logger": "none"}


def _init(tmp_path, tool_calls=True):
    torch.manual_seed(0)
    policy = InContextVLA(action_dim=4, chunk_size=2, num_bins=16, state_dim=4, hidden_size=32, num_layers=1,
                          num_heads=2, image_patch_size=8, image_grid_size=2, tool_calls=tool_calls)
    if tool_calls:
        with torch.no_grad():
            policy.call_head.weight.zero_()
            policy.call_head.bias.zero_()  # p(call) = 1/2 at every decision
    path = tmp_path / "sft" / "policy"
    save_policy(policy, path, {"kind": "in-context", "evidence": EvidenceConfig(seed=0).to_dict(),
                               "env": "testing:point", "image_size": [16, 16]})
    return path


def test_tool_calls_run_end_to_end(tmp_path, reach_right):
    init = _init(tmp_path)
    summary = run(TrainGRPOConfig(init=str(init), out=str(tmp_path / "run"), iterations=2, tool_calls=True,
                                  eval_episodes=2, **FAST), progress=False)
    history = summary["history"]
    assert len(history) == 2
    # 4 steps in chunks of 2: 2 decisions per episode, each calls with p = 1/2 (sampled): between 0 and 2 calls
    assert all(0.0 < h["tool_calls_per_episode"] < 2.0 for h in history), history
    assert all(abs(h["mean_reward"] - (h["success_rate"] + 0.1)) < 1e-6 for h in history)  # a call token parses
    assert any(h["zero_variance_fraction"] < 1.0 for h in history)  # some group carried a learning signal
    # the call head was trained: the call token is in the ratio (the reference is the --init head)
    before = load_policy(init)["policy"].call_head.bias
    after = load_policy(tmp_path / "run" / "policy")["policy"]
    assert after.tool_calls and not torch.equal(after.call_head.bias, before)
    held_out = summary["eval"]
    assert held_out["episodes"] == 2 and set(held_out["tool_calls_per_episode"]) == {"sft", "sft_grpo"}
    # greedy with p(call) = 1/2 exactly: argmax picks index 0 (act), so the --init policy never calls
    assert held_out["tool_calls_per_episode"]["sft"] == 0.0
    per_episode = held_out["per_episode"]
    assert per_episode["seed"] == [10000, 10001] and per_episode["sft"]["tool_calls"] == [0, 0]
    assert sum(per_episode["sft_grpo"]["tool_calls"]) / 2 == held_out["tool_calls_per_episode"]["sft_grpo"]
    assert sum(per_episode["sft_grpo"]["success"]) / 2 == held_out["sft_grpo"]


def test_tool_calls_need_a_call_head(tmp_path):
    init = _init(tmp_path, tool_calls=False)
    with pytest.raises(ValueError, match="--tool-calls needs an In-Context policy with a tool-call head"):
        run(TrainGRPOConfig(init=str(init), out=str(tmp_path / "run"), iterations=1, tool_calls=True, **FAST),
            progress=False)
    with pytest.raises(ValueError, match="--evidence none"):
        TrainGRPOConfig(init=str(init), tool_calls=True, evidence="none")


@pytest.mark.slow  # ~100 s on 2 shared cores: two runs on MultiSyncCollector workers
def test_tool_calls_on_the_collector_are_the_same_for_any_worker_count(tmp_path, reach_right):
    # --env-backend multi: each worker runs the ToolCallingPolicy (call head, then the tools on the calling rows)
    init = _init(tmp_path)
    config = dict(init=str(init), iterations=2, tool_calls=True, env_backend="multi", **FAST)
    one = run(TrainGRPOConfig(out=str(tmp_path / "one"), num_envs=1, **config), progress=False)
    two = run(TrainGRPOConfig(out=str(tmp_path / "two"), num_envs=2, **config), progress=False)
    calls = [h["tool_calls_per_episode"] for h in one["history"]]
    assert calls == [h["tool_calls_per_episode"] for h in two["history"]]
    assert all(0.0 < c < 2.0 for c in calls), calls  # sampled calls with p = 1/2 at each of 2 decisions
    assert all(abs(h["mean_reward"] - (h["success_rate"] + 0.1)) < 1e-6 for h in one["history"])
    first = load_policy(tmp_path / "one" / "policy")["policy"].state_dict()
    second = load_policy(tmp_path / "two" / "policy")["policy"].state_dict()
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert not torch.equal(first["call_head.bias"], load_policy(init)["policy"].call_head.bias)  # the calls trained
