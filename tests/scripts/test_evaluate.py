"""eval: seeded reproducibility for any --num-envs, the protocol's counters, BC / In-Context / Gen-CoT, bad input."""
import argparse
import json
import math
import shutil

import pytest
import torch
from tensordict.nn import TensorDictModule

from talker_rl.data import annotate_demos, build_evidence
from talker_rl.envs import make_env
from talker_rl.evaluation import EvalPolicy, make_eval_env, run_episodes
from talker_rl.modules import InContextVLA
from talker_rl.scripts._args import dataclass_from_namespace
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.evaluate import EvalConfig, add_arguments, evaluate, load_policy, run, wilson_interval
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
    annotate_demos(demos, root / "annotated", {"period": 5, "seed": 0})
    runs = {}
    for name, data, scheme, evidence in (("bc", demos, "inject-action-only", "none"),
                                         ("in-context", root / "annotated", "inject-action-only", "demos"),
                                         ("gen-cot", root / "annotated", "generate", "demos")):
        runs[name] = train(TrainSFTConfig(demos=str(data), out=str(root / name), scheme=scheme, evidence=evidence,
                                          **TINY), progress=False)["policy"]
    runs["root"] = root
    return runs


def _episodes(results):
    return [{k: v for k, v in row.items() if k != "timing"} for row in results["episodes"]]


def test_same_episodes_for_any_number_of_envs(checkpoints):
    first = evaluate(checkpoints["in-context"], replan_every=3, **EVAL)
    three = evaluate(checkpoints["in-context"], replan_every=3, num_envs=3, **EVAL)
    two = evaluate(checkpoints["in-context"], replan_every=3, num_envs=2, **EVAL)  # a partial second wave
    assert first["kind"] == "in-context" and first["protocol"]["caption_mode"] == "pipeline"
    assert _episodes(first) == _episodes(three) == _episodes(two)
    rows = first["episodes"]
    assert [r["seed"] for r in rows] == [500, 501, 502]
    for row in rows:
        assert row["steps"] <= 10 and row["decisions"] == math.ceil(row["steps"] / 3)
        assert 1 <= row["decisions_with_evidence"] <= row["decisions"]  # the first frame is always a keyframe
        # depth runs once per keyframe, the oracle detector too; the VLM is only a fallback
        assert row["tool_calls"]["depth"] == row["tool_calls"]["detector"] >= math.ceil(row["steps"] / 5)
        assert row["timing"]["decision_ms"] > 0
    # each episode depends only on its seed, not on the episodes played before it
    alone = evaluate(checkpoints["in-context"], replan_every=3, **{**EVAL, "episodes": 1, "seed": 502})
    assert _episodes(alone)[0] == {**_episodes(first)[2], "episode": 0}
    task = first["tasks"]["testing:point"]
    successes = sum(r["success"] for r in rows)
    assert task["successes"] == successes and task["success_rate"] == successes / 3
    assert task["ci95"] == list(wilson_interval(successes, 3))
    assert "| testing:point | " in first["table"]


def test_parallel_env_backend_gives_the_same_episodes(checkpoints):
    """evaluate(num_envs=3, backend="parallel"): a torchrl ParallelEnv, the same episodes as one serial worker."""
    serial = evaluate(checkpoints["in-context"], replan_every=3, **EVAL)
    parallel = evaluate(checkpoints["in-context"], replan_every=3, num_envs=3, backend="parallel", **EVAL)
    assert parallel["protocol"]["env_backend"] == "parallel" and serial["protocol"]["env_backend"] == "serial"
    assert _episodes(parallel) == _episodes(serial)
    assert [r["seed"] for r in parallel["episodes"]] == [500, 501, 502]
    assert all(r["decisions_with_evidence"] >= 1 for r in parallel["episodes"])  # the pipeline ran in the workers
    with pytest.raises(ValueError, match=r"Unknown backend 'ray'. Available: \['serial', 'parallel'\]"):
        evaluate(checkpoints["in-context"], backend="ray", **EVAL)
    with pytest.raises(ValueError, match="videos=1 needs backend='serial'"):
        evaluate(checkpoints["in-context"], backend="parallel", videos=1, out="unused", **EVAL)


def test_bc_and_gen_cot_in_the_same_harness(checkpoints):
    bc = evaluate(checkpoints["bc"], **EVAL)
    assert bc["kind"] == "bc" and bc["protocol"]["caption_mode"] == "empty"
    for row in bc["episodes"]:
        assert row["decisions_with_evidence"] == 0 and sum(row["tool_calls"].values()) == 0
        assert row["decisions"] == math.ceil(row["steps"] / 4)  # whole chunks of 4
    assert _episodes(bc) == _episodes(evaluate(checkpoints["bc"], num_envs=3, **EVAL))
    cot = evaluate(checkpoints["gen-cot"], **{**EVAL, "episodes": 1, "max_steps": 4})
    assert cot["kind"] == "gen-cot" and cot["protocol"]["caption_mode"] == "generate"
    assert cot["episodes"][0]["decisions"] == 1 and sum(cot["episodes"][0]["tool_calls"].values()) == 0


def test_wait_steps_are_not_policy_steps(checkpoints):
    plain = evaluate(checkpoints["in-context"], **{**EVAL, "episodes": 1, "max_steps": 5})["episodes"][0]
    results = evaluate(checkpoints["in-context"], wait_steps=3, **{**EVAL, "episodes": 1, "max_steps": 5})
    row = results["episodes"][0]
    assert row["steps"] <= 5 and results["protocol"]["wait_steps"] == 3
    assert row["decisions"] == math.ceil(row["steps"] / 4)
    # the tools ran during the wait (the reset frame is a keyframe)
    assert row["tool_calls"]["depth"] >= 1 and plain["tool_calls"]["depth"] >= 1


def test_results_json_and_video(checkpoints, tmp_path):
    results = evaluate(checkpoints["in-context"], videos=1, out=tmp_path / "ev", **{**EVAL, "episodes": 2})
    stored = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert _episodes(stored) == _episodes(results)
    assert {"decisions", "decisions_with_evidence", "tool_calls"} <= set(stored["episodes"][0])
    assert len(results["videos"]) == 1 and results["videos"][0].endswith("testing-point_ep000_seed500.mp4")
    from talker_rl.viz import read_video

    frames = read_video(results["videos"][0])
    assert frames.shape[0] == results["episodes"][0]["steps"] + 1 + 10  # steps, final frame, 10 held
    assert frames.shape[2] == 32 * 3  # default video_scale 3


def test_any_tensordict_module_can_be_evaluated():
    """A policy that is not an InContextVLA: a constant chunk upwards (away from the cube), evidence on."""
    actor = TensorDictModule(
        lambda state: torch.tensor([0.0, 0.0, 1.0, -1.0]).expand(*state.shape[:-1], 2, 4).clone(),
        in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")],
    )

    def base():
        env = make_env("testing:point", image_size=32)
        env.max_episode_steps = 6
        return env

    results = {}
    for n in (1, 3):
        env, workers = make_eval_env(base, num_envs=n, evidence=lambda: build_evidence({"period": 2}))
        try:
            results[n] = run_episodes(env, workers, EvalPolicy(actor, caption_mode="pipeline"), seeds=[7, 8, 9],
                                      max_steps=6)
        finally:
            env.close()
    strip = [[{k: v for k, v in r.items() if k != "timing"} for r in rows] for rows in results.values()]
    assert strip[0] == strip[1]
    for row in results[1]:
        assert row["steps"] == 6 and row["decisions"] == 3  # chunks of 2
        assert row["decisions_with_evidence"] == 3  # period 2 with chunks of 2: every decision reads evidence
        assert row["tool_calls"]["depth"] == 4  # observations 0, 2, 4 and the final one (6)
    # a policy whose action size differs from the env's
    wrong = TensorDictModule(lambda state: torch.zeros(*state.shape[:-1], 2, 3), in_keys=[("observation", "state")],
                             out_keys=[("vla_action", "chunk")])
    env, workers = make_eval_env(base)
    try:
        with pytest.raises(ValueError, match="the policy's actions have 3 dimensions but the env takes 4"):
            run_episodes(env, workers, EvalPolicy(wrong, caption_mode="empty"), seeds=[0], max_steps=2)
    finally:
        env.close()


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


def test_checkpoint_without_evidence_config(checkpoints, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(checkpoints["in-context"], bare)
    (bare / "evidence.json").unlink()
    with pytest.raises(ValueError, match=r"has no evidence config \(evidence.json.*pass --evidence none"):
        evaluate(bare, **EVAL)
    results = evaluate(bare, evidence="none", **{**EVAL, "episodes": 1})
    assert results["protocol"]["caption_mode"] == "empty"
    record = json.loads((checkpoints["root"] / "in-context" / "policy" / "evidence.json").read_text())
    assert record["kind"] == "in-context" and record["evidence"]["period"] == 5 and record["image_size"] == [32, 32]


def test_policy_env_mismatch(checkpoints, tmp_path):
    other = InContextVLA(action_dim=3, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                         image_patch_size=4, image_grid_size=2)
    other.save_pretrained(tmp_path / "three")
    with pytest.raises(ValueError, match=r"action_dim=3 does not match env 'testing:point' \(action dim 4\)"):
        evaluate(tmp_path / "three", evidence="none", **EVAL)
    with pytest.raises(ValueError, match=r"trained on 32x32 images but env 'testing:point' renders 48x48"):
        evaluate(checkpoints["in-context"], image_size=48, **EVAL)
    with pytest.raises(ValueError, match=r"Unknown env name 'testing:nothing'. Available: \["):
        evaluate(checkpoints["in-context"], **{**EVAL, "env": "testing:nothing"})
    with pytest.raises(ValueError, match="replan_every=5 exceeds the policy's chunk_size=4"):
        evaluate(checkpoints["in-context"], replan_every=5, **EVAL)
    with pytest.raises(ValueError, match="trained without evidence"):
        evaluate(checkpoints["bc"], evidence="pipeline", **EVAL)
    for name in ("wait_steps", "max_steps", "replan_every"):  # checked before the checkpoint is read
        with pytest.raises(ValueError, match=f"{name} must be >= 0, got -1"):
            evaluate(checkpoints["in-context"], **{**EVAL, name: -1})


def test_cli_arguments_and_run(checkpoints):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert "no-op steps at the start" in parser.format_help() and "--num-envs" in parser.format_help()
    args = parser.parse_args(["--policy", checkpoints["bc"], "--env", "testing:point", "--episodes", "1",
                              "--max-steps", "3", "--replan-every", "2", "--num-envs", "2"])
    config = dataclass_from_namespace(EvalConfig, args)
    summary = run(config)
    assert summary["results"].endswith("bc/eval-testing-point-seed10000/results.json")
    assert summary["table"].startswith("| task | successes")
    stored = json.loads(open(summary["results"]).read())
    assert stored["protocol"]["replan_every"] == 2 and stored["episodes"][0]["seed"] == 10000
    with pytest.raises(ValueError, match="policy must be set"):
        EvalConfig()
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        EvalConfig(policy="x", episodes=0)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        EvalConfig(policy="x", num_envs=0)
    with pytest.raises(ValueError, match=r"Unknown env_backend 'ray'. Available: \['serial', 'parallel'\]"):
        EvalConfig(policy="x", env_backend="ray")
    with pytest.raises(ValueError, match="videos=2 needs --env-backend serial"):
        EvalConfig(policy="x", env_backend="parallel", videos=2)
    args = parser.parse_args(["--policy", "x", "--env-backend", "parallel"])
    assert dataclass_from_namespace(EvalConfig, args).env_backend == "parallel"


def test_cli_prints_the_summary_table_first(checkpoints, tmp_path, capsys):
    from talker_rl.cli import main

    assert main(["eval", "--policy", checkpoints["bc"], "--env", "testing:point", "--episodes", "2", "--max-steps",
                 "3", "--out", str(tmp_path / "ev")]) == 0
    text = capsys.readouterr().out
    table, _, rest = text.partition("\n\n")
    lines = table.splitlines()
    assert lines[0].startswith("| task | successes | success rate [95 % CI]") and lines[1].startswith("|---|")
    stored = json.loads((tmp_path / "ev" / "results.json").read_text())
    successes = sum(r["success"] for r in stored["episodes"])
    assert lines[2].startswith(f"| testing:point | {successes}/2 | ")
    # the summary of run() follows the table (its layout is the CLI's), without the table
    assert str(tmp_path / "ev" / "results.json") in rest and "| testing:point |" not in rest


def test_temporal_ensemble_decides_every_step_and_is_seeded(checkpoints):
    ensembled = evaluate(checkpoints["bc"], temporal_ensemble=0.01, **EVAL)
    assert ensembled["protocol"]["temporal_ensemble"] == 0.01 and ensembled["protocol"]["replan_every"] == 1
    for row in ensembled["episodes"]:
        assert row["decisions"] == row["steps"]  # one decision per env step
        assert row["success"] or row["steps"] == EVAL["max_steps"]  # the rollout runs max_steps env steps
    replan = evaluate(checkpoints["bc"], replan_every=1, **EVAL)  # the same decisions, the newest chunk's first action
    assert [r["steps"] for r in replan["episodes"]] == [r["decisions"] for r in replan["episodes"]]
    again = evaluate(checkpoints["bc"], temporal_ensemble=0.01, num_envs=2, **EVAL)  # seeded: any number of envs
    assert _episodes(again) == _episodes(ensembled)
    with pytest.raises(ValueError, match=r"temporal_ensemble decides every env step, but replan_every=2"):
        evaluate(checkpoints["bc"], temporal_ensemble=0.01, replan_every=2, **EVAL)
    with pytest.raises(ValueError, match=r"temporal_ensemble starts deciding at the reset, but wait_steps=2"):
        evaluate(checkpoints["bc"], temporal_ensemble=0.01, wait_steps=2, **EVAL)
    with pytest.raises(ValueError, match=r"temporal_ensemble must be >= 0"):
        evaluate(checkpoints["bc"], temporal_ensemble=-0.5, **EVAL)
    with pytest.raises(ValueError, match=r"--temporal-ensemble decides every env step, but --replan-every 4"):
        EvalConfig(policy="x", temporal_ensemble=0.01, replan_every=4)


def _prompts(monkeypatch):
    """Record (instruction, caption, object names) of every decision's row (the serial backend: in-process)."""
    from talker_rl import schema
    from talker_rl.evaluation._rollout import EvalPolicy

    seen, act = [], EvalPolicy._act

    def recording(self, row):
        text = lambda key: getattr(row.get(key, ""), "data", row.get(key, ""))  # noqa: E731
        seen.append((text(schema.INSTRUCTION_KEY), text(schema.CAPTION_KEY), text(schema.OBJECT_NAMES_KEY)))
        return act(self, row)

    monkeypatch.setattr(EvalPolicy, "_act", recording)
    return seen


def _target_claims(caption, names):
    from talker_rl.captions import EntityTable, parse_spatial_caption

    names = [names] if isinstance(names, str) else list(names)
    parsed = parse_spatial_caption(caption, names=names)
    assert parsed.ok, (caption, parsed.errors)
    target = EntityTable.object_id(names[0], 0, names)
    return {c.kind for c in parsed.claims if c.subject == target}


def test_evidence_overrides_change_the_evaluation_pipeline_only(checkpoints, monkeypatch, tmp_path):
    seen = _prompts(monkeypatch)
    default = evaluate(checkpoints["in-context"], **EVAL)
    located = list(seen)
    seen.clear()
    overrides = {"detector_dropout": 1.0, "cascade": "detector"}
    dropped = evaluate(checkpoints["in-context"], evidence_overrides=overrides, out=tmp_path, **EVAL)
    abstained = list(seen)
    assert [r["seed"] for r in dropped["episodes"]] == [r["seed"] for r in default["episodes"]] == [500, 501, 502]
    # the same scenes (seeded), other evidence
    assert [(i, n) for i, _, n in abstained[:1]] == [(i, n) for i, _, n in located[:1]]
    keyframes = [(c, n) for _, c, n in located if c]
    # located: the target gets claims (positions, relations), never "not located"
    assert keyframes and all(_target_claims(c, n) and "unlocated" not in _target_claims(c, n) for c, n in keyframes)
    keyframes = [(c, n) for _, c, n in abstained if c]
    assert keyframes and all(_target_claims(c, n) == {"unlocated"} for c, n in keyframes)
    # the detector never reports (dropout 1) and no VLM fallback runs (detector only)
    assert all(r["tool_calls"]["vlm"] == 0 for r in dropped["episodes"])
    protocol = json.loads((tmp_path / "results.json").read_text())["protocol"]
    assert protocol["evidence_overrides"] == overrides
    assert protocol["evidence"]["detector_dropout"] == 1.0 and protocol["evidence"]["cascade"] == "detector"
    assert protocol["annotation"]["detector_dropout"] == 0.0  # the training record is unchanged
    assert default["protocol"]["evidence_overrides"] == {} and default["protocol"]["evidence"]["cascade"] == "cascade"


def test_bad_evidence_overrides(checkpoints):
    with pytest.raises(ValueError, match=r"evidence_overrides cannot change \['decision_every', 'seed'\]: .*"
                                         r"\['detector_dropout', 'centroid_noise_px'"):
        evaluate(checkpoints["in-context"], evidence_overrides={"seed": 1, "decision_every": 2}, **EVAL)
    with pytest.raises(ValueError, match=r"evidence_overrides \{'detector_dropout': 2.0\}: detector_dropout must be"):
        evaluate(checkpoints["in-context"], evidence_overrides={"detector_dropout": 2.0}, **EVAL)
    with pytest.raises(TypeError, match="evidence_overrides must be a mapping"):
        evaluate(checkpoints["in-context"], evidence_overrides=[("detector_dropout", 1.0)], **EVAL)
    for kind in ("bc", "gen-cot"):
        message = rf"change the evidence pipeline, but the {kind} policy .* \(no pipeline runs\)"
        with pytest.raises(ValueError, match=message):
            evaluate(checkpoints[kind], evidence_overrides={"detector_dropout": 1.0}, **EVAL)


def test_cli_evidence_override(checkpoints, tmp_path):
    from talker_rl.scripts.evaluate import parse_evidence_overrides

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--policy", str(checkpoints["in-context"]), "--evidence-override", "detector_dropout=1",
                              "--evidence-override", "cascade=detector", "--env", "testing:point", "--episodes", "1",
                              "--max-steps", "4", "--out", str(tmp_path / "e"), "--device", "cpu"])
    config = dataclass_from_namespace(EvalConfig, args)
    assert config.evidence_override == ["detector_dropout=1", "cascade=detector"]
    summary = run(config)
    assert summary["protocol"]["evidence_overrides"] == {"detector_dropout": 1, "cascade": "detector"}
    assert parse_evidence_overrides(["schedule=null", "single_template=true", "period=3"]) == {
        "schedule": None, "single_template": True, "period": 3}
    with pytest.raises(ValueError, match=r"--evidence-override 'period' is not KEY=VALUE"):
        parse_evidence_overrides(["period"])
    with pytest.raises(ValueError, match=r"--evidence-override sets 'period' twice"):
        parse_evidence_overrides(["period=1", "period=2"])
    with pytest.raises(ValueError, match=r"evidence_overrides cannot change \['backend'\]"):
        EvalConfig(policy="x", evidence_override=["backend=hf"])


def test_heldout_instructions_reach_the_prompts_and_keep_the_evidence(checkpoints, monkeypatch, tmp_path):
    from talker_rl.captions import heldout_instruction

    paraphrases = {heldout_instruction("pick up the red cube", k) for k in range(10)}
    seen = _prompts(monkeypatch)
    original = evaluate(checkpoints["in-context"], **EVAL)
    env_prompts = list(seen)
    seen.clear()
    heldout = evaluate(checkpoints["in-context"], instructions="heldout", out=tmp_path, **EVAL)
    heldout_prompts = list(seen)
    assert {i for i, _, _ in env_prompts} == {"pick up the red cube"}
    assert {i for i, _, _ in heldout_prompts} <= paraphrases and len({i for i, _, _ in heldout_prompts}) >= 2
    # the parser found the same target: the first decision (episode 0's reset, the same seeded scene) reads the
    # same caption under both instructions
    assert heldout_prompts[0][1] == env_prompts[0][1] and env_prompts[0][1].startswith("<spatial>")
    caption, names = heldout_prompts[0][1], heldout_prompts[0][2]
    assert _target_claims(caption, names) and "unlocated" not in _target_claims(caption, names)
    assert heldout["protocol"]["instructions"] == "heldout" and original["protocol"]["instructions"] == "env"
    assert json.loads((tmp_path / "results.json").read_text())["protocol"]["instructions"] == "heldout"
    # a policy without tools reads the paraphrases too
    seen.clear()
    evaluate(checkpoints["bc"], instructions="heldout", **{**EVAL, "episodes": 1})
    assert {i for i, _, _ in seen} <= paraphrases and seen
    with pytest.raises(ValueError, match=r"Unknown instructions 'paraphrased'. Available: \['env', 'heldout'\]"):
        evaluate(checkpoints["bc"], instructions="paraphrased", **EVAL)
    with pytest.raises(ValueError, match=r"Unknown instructions 'x'"):
        EvalConfig(policy="p", instructions="x")


def _frames(monkeypatch):
    """Record (image, segmentation, target id, caption) of every decision's row (serial backend: in-process)."""
    from talker_rl import schema
    from talker_rl.evaluation._rollout import EvalPolicy

    seen, act = [], EvalPolicy._act

    def recording(self, row):
        caption = row.get(schema.CAPTION_KEY, "")
        seen.append((row[schema.IMAGE_KEY].clone(), row[schema.SEGMENTATION_KEY].clone(),
                     int(row[schema.OBJECT_IDS_KEY].reshape(-1)[0]), str(getattr(caption, "data", caption))))
        return act(self, row)

    monkeypatch.setattr(EvalPolicy, "_act", recording)
    return seen


@pytest.mark.parametrize("kind", ["in-context", "bc"])
def test_occluded_target_is_hidden_from_the_policy_not_from_the_tools(checkpoints, monkeypatch, tmp_path, kind):
    seen = _frames(monkeypatch)
    plain = evaluate(checkpoints[kind], **{**EVAL, "episodes": 1})
    rendered = list(seen)
    seen.clear()
    hidden = evaluate(checkpoints[kind], occlude_target=True, occlude_margin=1, out=tmp_path, **{**EVAL, "episodes": 1})
    occluded = list(seen)
    (image, seg, target, caption), (plain_image, plain_seg, _, plain_caption) = occluded[0], rendered[0]
    # the first decision sees the same seeded scene: the same segmentation and, with tools, the same caption
    assert torch.equal(seg, plain_seg)
    assert caption == plain_caption and (caption.startswith("<spatial>") if kind == "in-context" else caption == "")
    mask = seg[0] == target
    assert int(mask.sum()) > 0
    grown = torch.nn.functional.max_pool2d(mask[None, None].float(), 3, stride=1, padding=1)[0, 0] > 0
    # every pixel of the grown mask shows the frame's per-channel (lower) median colour, the others are untouched
    median = plain_image.reshape(3, -1).median(dim=1).values
    assert torch.equal(image[:, grown], median[:, None].expand(3, int(grown.sum())))
    assert torch.equal(image[:, ~grown], plain_image[:, ~grown])
    assert not torch.equal(image, plain_image)
    # at every later decision too
    for image, seg, target, _ in occluded[1:]:
        mask = seg[0] == target
        if bool(mask.any()):
            assert (image[:, mask] == image[:, mask][:, :1]).all()
    # the tools come first (they measure the frame as rendered), the occlusion last
    from talker_rl.data import OccludeTarget
    from talker_rl.evaluation._evaluate import _worker_transforms
    from talker_rl.transforms import CaptionRenderer, InstructionParser

    config = hidden["protocol"]["evidence"]
    parts = _worker_transforms(config, "env", {"margin": 1, "fill": "median"})
    assert isinstance(parts[-1], OccludeTarget) and (parts[-1].margin, parts[-1].prob) == (1, 1.0)
    if config is not None:
        assert any(isinstance(t, CaptionRenderer) for t in parts[:-1])
    else:  # no pipeline: a parser of its own, for the queries that name the object
        assert [type(t) for t in parts] == [InstructionParser, OccludeTarget]
    assert hidden["protocol"]["occlude_target"] == {"margin": 1, "fill": "median"}
    assert plain["protocol"]["occlude_target"] is None
    assert json.loads((tmp_path / "results.json").read_text())["protocol"]["occlude_target"]["margin"] == 1


def test_bad_occlusion_options(checkpoints):
    with pytest.raises(ValueError, match=r"occlude_margin must be an int >= 0 \(pixels around the mask\), got -1"):
        evaluate(checkpoints["bc"], occlude_target=True, occlude_margin=-1, **EVAL)
    with pytest.raises(ValueError, match=r"Unknown occlude_fill 'blur'. Available: \['median', 'interpolate'\]"):
        evaluate(checkpoints["bc"], occlude_target=True, occlude_fill="blur", **EVAL)
    with pytest.raises(TypeError, match=r"occlude_target must be a bool .*got float \(0.5\)"):
        evaluate(checkpoints["bc"], occlude_target=0.5, **EVAL)
    with pytest.raises(ValueError, match=r"occlude_margin must be >= 0, got -2"):
        EvalConfig(policy="p", occlude_margin=-2)
    with pytest.raises(ValueError, match=r"Unknown occlude_fill 'x'"):
        EvalConfig(policy="p", occlude_fill="x")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--policy", "p", "--occlude-target", "--occlude-margin", "3", "--occlude-fill",
                              "interpolate"])
    config = dataclass_from_namespace(EvalConfig, args)
    assert (config.occlude_target, config.occlude_margin, config.occlude_fill) == (True, 3, "interpolate")
