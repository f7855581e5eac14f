"""Ensembles in talker-rl eval: load_policy of several checkpoints, both evaluation backends and the CLI flag."""
from __future__ import annotations

import json

import pytest
import torch

from talker_rl import schema
from talker_rl.evaluation import evaluate, evaluate_on_collector, load_policy, save_policy
from talker_rl.modules import PolicyEnsemble

EVAL = {"env": "testing:point", "episodes": 2, "seed": 500, "max_steps": 6, "replan_every": 3, "progress": False,
        "evidence": "none"}


def _save(root, name, seed, *, kind="bc", evidence=None, **overrides):
    from talker_rl.modules import InContextVLA

    torch.manual_seed(seed)
    options = dict(action_dim=4, chunk_size=4, num_bins=16, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                   image_patch_size=8, image_grid_size=2)
    options.update(overrides)
    return save_policy(InContextVLA(**options), root / name,
                       {"kind": kind, "evidence": evidence, "env": "testing:point", "image_size": [16, 16]})


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("ensemble")
    return [_save(root, f"seed{s}", s) for s in range(2)]


def _actions(results):
    rollouts = results["rollouts"]["testing:point"]
    return [rollouts[seed].get(schema.ACTION_CHUNK_KEY) for seed in sorted(rollouts)]


def _outcomes(results):
    return [{k: v for k, v in row.items() if k != "timing"} for row in results["episodes"]]


def test_load_policy_of_a_list_is_an_ensemble(checkpoints):
    loaded = load_policy([str(p) for p in checkpoints])
    assert isinstance(loaded["policy"], PolicyEnsemble) and not loaded["policy"].training
    assert loaded["members"] == [str(p) for p in checkpoints]
    assert (loaded["path"], loaded["kind"], loaded["env"]) == (str(checkpoints[0]), "bc", "testing:point")


def _collect(checkpoint):
    return evaluate_on_collector(checkpoint, backend="local", keep_rollouts=True, frames_per_worker=2, **EVAL)


def test_an_ensemble_of_one_checkpoint_twice_plays_its_episodes(checkpoints):
    alone, twice = _collect(checkpoints[0]), _collect([checkpoints[0], checkpoints[0]])
    assert _outcomes(twice) == _outcomes(alone)
    for mine, theirs in zip(_actions(twice), _actions(alone)):
        assert torch.equal(mine, theirs)
    assert twice["protocol"]["ensemble"] == [str(checkpoints[0])] * 2 and alone["protocol"]["ensemble"] is None


def test_both_backends_play_the_same_ensemble_episodes(checkpoints):
    reference = evaluate(checkpoints, **EVAL)
    collected = _collect(checkpoints)
    assert _outcomes(collected) == _outcomes(reference)
    assert reference["protocol"]["ensemble"] == [str(c) for c in checkpoints]
    # the ensemble acts otherwise than its first member
    first = _collect(checkpoints[0])
    assert any(not torch.equal(a, b) for a, b in zip(_actions(collected), _actions(first)))


def test_cli_ensemble_flag(checkpoints, tmp_path):
    from talker_rl.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--policy", str(checkpoints[0]), "--ensemble", str(checkpoints[1]), "--env", "testing:point",
                 "--episodes", "2", "--seed", "500", "--max-steps", "6", "--replan-every", "3", "--evidence", "none",
                 "--device", "cpu", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["protocol"]["ensemble"] == [str(c) for c in checkpoints]
    assert _outcomes(results) == _outcomes(evaluate(checkpoints, **EVAL))


def test_disagreeing_checkpoints(checkpoints, tmp_path):
    from talker_rl.data import EvidenceConfig

    other_kind = _save(tmp_path, "in_context", 3, kind="in-context", evidence=EvidenceConfig(period=2).to_dict())
    with pytest.raises(ValueError, match=r"has kind='in-context' but .* has kind='bc'; an ensemble is evaluated"):
        load_policy([checkpoints[0], other_kind])
    other_chunk = _save(tmp_path, "chunk8", 4, chunk_size=8)
    with pytest.raises(ValueError, match=r"cannot act as one ensemble: members\[1\] has chunk_size=8"):
        load_policy([checkpoints[0], other_chunk])
    with pytest.raises(ValueError, match=r"checkpoint is an empty list"):
        load_policy([])
