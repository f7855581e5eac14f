"""eval: seeded reproducibility, the protocol's counters, BC / In-Context / Gen-CoT in one harness, bad input."""
import argparse
import json
import math
import shutil

import pytest

from talker_rl.modules import InContextVLA
from talker_rl.scripts._args import dataclass_from_namespace
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.evaluate import EvalConfig, add_arguments, evaluate, load_policy, run, wilson_interval
from talker_rl.scripts.quickstart import annotate_demos
from talker_rl.scripts.train_sft import TrainSFTConfig
from talker_rl.scripts.train_sft import run as train

TINY = {"hidden_size": 64, "num_layers": 2, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2,
        "logger": "none", "chunk_size": 4, "threads": 1, "steps": 4, "batch_size": 8, "warmup_steps": 1}
EVAL = {"env": "testing:point", "episodes": 3, "seed": 500, "max_steps": 10, "progress": False}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    demos = root / "demos"
    collect(CollectConfig(env="testing:point", episodes=3, out=str(demos), image_size=32, logger="none", videos=0),
            progress=False)
    annotate_demos(demos, root / "annotated", annotation={"period": 5, "seed": 0})
    runs = {}
    for name, data, scheme in (("bc", demos, "inject-action-only"), ("in-context", root / "annotated", "inject-action-only"),
                               ("gen-cot", root / "annotated", "generate")):
        runs[name] = train(TrainSFTConfig(demos=str(data), out=str(root / name), scheme=scheme, **TINY),
                           progress=False)["policy"]
    runs["root"] = root
    return runs


def _episodes(results):
    return [{k: v for k, v in row.items() if k != "timing"} for row in results["episodes"]]


def test_same_checkpoint_env_seeds_give_identical_episodes(checkpoints):
    first = evaluate(checkpoints["in-context"], replan_every=3, **EVAL)
    second = evaluate(checkpoints["in-context"], replan_every=3, **EVAL)
    assert first["kind"] == "in-context" and first["protocol"]["caption_mode"] == "pipeline"
    assert _episodes(first) == _episodes(second)
    rows = first["episodes"]
    assert [r["seed"] for r in rows] == [500, 501, 502]
    for row in rows:
        assert row["steps"] <= 10 and row["decisions"] == math.ceil(row["steps"] / 3)
        assert row["keyframes"][0] == 0  # the first frame is always a keyframe
        # depth runs once per keyframe, the oracle detector too; the VLM is only a fallback
        assert row["tool_calls"]["depth"] == len(row["keyframes"]) == row["tool_calls"]["detector"]
        gaps = [b - a for a, b in zip(row["keyframes"], row["keyframes"][1:])]
        assert gaps and max(gaps) <= 5  # period 5 of the annotation (gripper changes add keyframes)
    # each episode depends only on its seed, not on the episodes played before it
    alone = evaluate(checkpoints["in-context"], replan_every=3, **{**EVAL, "episodes": 1, "seed": 502})
    assert _episodes(alone)[0] == {**_episodes(first)[2], "episode": 0}
    task = first["tasks"]["testing:point"]
    successes = sum(r["success"] for r in rows)
    assert task["successes"] == successes and task["success_rate"] == successes / 3
    assert task["ci95"] == list(wilson_interval(successes, 3))


def test_bc_and_gen_cot_in_the_same_harness(checkpoints):
    bc = evaluate(checkpoints["bc"], **EVAL)
    assert bc["kind"] == "bc" and bc["protocol"]["caption_mode"] == "empty"
    for row in bc["episodes"]:
        assert row["keyframes"] == [] and sum(row["tool_calls"].values()) == 0
        assert row["decisions"] == math.ceil(row["steps"] / 4)  # whole chunks of 4
    assert _episodes(bc) == _episodes(evaluate(checkpoints["bc"], **EVAL))
    cot = evaluate(checkpoints["gen-cot"], **{**EVAL, "episodes": 1, "max_steps": 4})
    assert cot["kind"] == "gen-cot" and cot["protocol"]["caption_mode"] == "generate"
    assert cot["episodes"][0]["decisions"] == 1 and sum(cot["episodes"][0]["tool_calls"].values()) == 0


def test_wait_steps_are_not_policy_steps(checkpoints):
    results = evaluate(checkpoints["in-context"], wait_steps=3, **{**EVAL, "episodes": 1, "max_steps": 5})
    row = results["episodes"][0]
    assert row["steps"] <= 5 and results["protocol"]["wait_steps"] == 3
    # the tools ran at reset (during the wait), so the first policy step is no keyframe unless periodic / gripper
    assert row["tool_calls"]["depth"] >= len(row["keyframes"]) + 1


def test_results_json_and_video(checkpoints, tmp_path):
    results = evaluate(checkpoints["in-context"], videos=1, out=tmp_path / "ev", **{**EVAL, "episodes": 2})
    stored = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert _episodes(stored) == _episodes(results)
    assert len(results["videos"]) == 1 and results["videos"][0].endswith("testing-point_ep000_seed500.mp4")
    from talker_rl.viz import read_video

    frames = read_video(results["videos"][0])
    assert frames.shape[0] == results["episodes"][0]["steps"] + 1 + 10  # steps, final frame, 10 held
    assert frames.shape[2] == 32 * 3  # default video_scale 3


def test_wilson_interval():
    low, high = wilson_interval(5, 10)
    assert (round(low, 4), round(high, 4)) == (0.2366, 0.7634)
    z2 = 1.959963984540054 ** 2
    assert wilson_interval(0, 10) == (0.0, pytest.approx(z2 / (10 + z2)))
    assert wilson_interval(10, 10) == (pytest.approx(10 / (10 + z2)), 1.0)
    with pytest.raises(ValueError, match="0 <= successes <= trials"):
        wilson_interval(3, 2)


def test_missing_and_corrupt_checkpoints(checkpoints, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate(tmp_path / "nothing", **EVAL)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="is not a policy checkpoint"):
        evaluate(tmp_path / "empty", **EVAL)
    broken = tmp_path / "broken"
    shutil.copytree(checkpoints["in-context"], broken)
    (broken / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="is corrupt or incomplete"):
        evaluate(broken, **EVAL)
    shutil.copy(checkpoints["in-context"] + "/model.safetensors", broken / "model.safetensors")
    (broken / "config.json").write_text("{ truncated")
    with pytest.raises(ValueError, match="is corrupt or incomplete"):
        load_policy(broken)


def test_policy_env_mismatch(checkpoints, tmp_path):
    other = InContextVLA(action_dim=3, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                         image_patch_size=4, image_grid_size=2)
    other.save_pretrained(tmp_path / "three")
    with pytest.raises(ValueError, match=r"action_dim=3 does not match env 'testing:point' \(action dim 4\)"):
        evaluate(tmp_path / "three", **EVAL)
    with pytest.raises(ValueError, match=r"trained on 32x32 images but env 'testing:point' renders 48x48"):
        evaluate(checkpoints["in-context"], image_size=48, **EVAL)
    with pytest.raises(ValueError, match=r"Unknown env name 'testing:nothing'. Available: \["):
        evaluate(checkpoints["in-context"], **{**EVAL, "env": "testing:nothing"})
    with pytest.raises(ValueError, match="replan_every=5 exceeds the policy's chunk_size=4"):
        evaluate(checkpoints["in-context"], replan_every=5, **EVAL)
    with pytest.raises(ValueError, match="needs the annotation of the training demos"):
        evaluate(checkpoints["bc"], evidence="pipeline", **EVAL)


def test_cli_arguments_and_run(checkpoints):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert "no-op steps at the start" in parser.format_help()
    args = parser.parse_args(["--policy", checkpoints["bc"], "--env", "testing:point", "--episodes", "1",
                              "--max-steps", "3", "--replan-every", "2"])
    config = dataclass_from_namespace(EvalConfig, args)
    summary = run(config)
    assert summary["results"].endswith("bc/eval-testing-point-seed10000/results.json")
    stored = json.loads(open(summary["results"]).read())
    assert stored["protocol"]["replan_every"] == 2 and stored["episodes"][0]["seed"] == 10000
    with pytest.raises(ValueError, match="policy must be set"):
        EvalConfig()
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        EvalConfig(policy="x", episodes=0)
