"""Experiment configs: validation errors, the planned cells and their sharing, the shipped grids."""
import shlex
from pathlib import Path

import pytest

from talker_rl.experiments import (
    METHODS,
    ExperimentConfig,
    estimate_cost,
    load_experiment,
    plan_cells,
)

REPO = Path(__file__).resolve().parents[2]


def _config(**changes):
    return ExperimentConfig(**{"name": "t", "tasks": ["testing:point"], "methods": ["bc", "in_context"],
                               "demos": [3], "root": "r", **changes})


@pytest.mark.parametrize("changes, match", [
    ({"tasks": ["robosuite:Lfit"]}, r"Unknown task 'robosuite:Lfit' in tasks\. Valid tasks: \[.*'robosuite:Lift'"),
    ({"tasks": []}, r"tasks must be a non-empty list"),
    ({"methods": ["cot"]}, r"Unknown method 'cot' in methods\. Valid methods: \['bc', 'in_context', "
                           r"'supervise_text', 'gen_cot'\]"),
    ({"methods": [{"name": "mine", "scheme": "inject-everything"}]},
     r"Unknown scheme 'inject-everything' of method 'mine'\. Valid schemes: \['inject-action-only', "
     r"'inject-supervise-text', 'generate'\]"),
    ({"methods": [{"name": "mine", "scheme": "generate", "evidence": "tools"}]}, r"Unknown evidence 'tools'"),
    ({"methods": ["bc", "bc"]}, r"methods lists a method twice"),
    ({"train": {"stpes": 10}}, r"Unknown key\(s\) \['stpes'\] in \[train\]\. Valid keys: \[.*'steps'"),
    ({"train": {"scheme": "generate"}}, r"Unknown key\(s\) \['scheme'\] in \[train\]"),  # set by the method
    ({"eval": {"policy": "x"}}, r"Unknown key\(s\) \['policy'\] in \[eval\]"),
    ({"collect": {"expert_yaw": "none"}}, r"collect settings .*drive the robosuite expert only"),
    ({"train": {"steps": 0}}, r"train settings .*steps must be >= 1, got 0"),
    ({"demos": [5, 0]}, r"demos must hold integers >= 1, got 0"),
    ({"seeds": [1, 1]}, r"seeds lists a value twice"),
    ({"layout": "wide"}, r"Unknown layout 'wide'\. Valid layouts: \['generic', 'main_table', 'data_efficiency'\]"),
    ({"layout": "main_table", "demos": [5, 10]}, r"layout 'main_table' needs one demos count"),
    ({"eval_sweep": {"objects": ["unseen"]}},
     r"eval_sweep\.objects is not supported yet: no env option for unseen objects"),
    ({"eval_sweep": {"seed": [1, 2]}}, r"Unknown key 'seed' in eval_sweep\. Valid keys: \[.*'centroid_noise_px'"),
    ({"eval_sweep": {"centroid_noise_px": [-1.0]}}, r"centroid_noise_px must be a number of pixels >= 0"),
    ({"eval_sweep": {"instructions": ["env", "paraphrased"]}}, r"Unknown instructions 'paraphrased'\. Available"),
    ({"eval": {"instructions": "heldout"}}, r"Unknown key\(s\) \['instructions'\] in \[eval\]"),
    ({"eval_sweep": {"occlude_target": [False, "yes"]}}, r"eval_sweep\.occlude_target must hold true / false, got 'yes'"),
    ({"eval": {"occlude_target": True}}, r"Unknown key\(s\) \['occlude_target'\] in \[eval\]"),
    ({"eval": {"occlude_fill": "interpolate"}}, r"Unknown key\(s\) \['occlude_fill'\] in \[eval\]"),
    ({"eval_sweep": {"occlude_target": [True], "occlude_fill": ["blur"]}},
     r"eval_sweep\.occlude_fill must hold 'median' / 'interpolate', got 'blur'"),
    ({"eval_sweep": {"occlude_target": [True], "occlude_margin": [-1]}}, r"occlude_margin must hold integers >= 0, got -1"),
    ({"eval_sweep": {"occlude_fill": ["interpolate"]}}, r"no variant occludes the target: add occlude_target = \[true\]"),
    ({"eval": {"evidence_override": ["cascade=vlm"]}}, r"Unknown key\(s\) \['evidence_override'\] in \[eval\]"),
    ({"eval_sweep": {"detector_drop": [0.3]}}, r"Unknown key 'detector_drop' in eval_sweep\. Valid keys: \[.*"
                                               r"'detector_dropout'"),
    ({"eval_sweep": {"detector_dropout": 0.3}}, r"eval_sweep\.detector_dropout must be a non-empty list"),
    ({"eval_sweep": {"detector_dropout": [1.5]}}, r"detector_dropout must be in \[0, 1\], got 1\.5"),
    ({"train_sweep": {"periods": [0, 1]}}, r"Unknown key 'periods' in train_sweep\. Valid keys: \[.*'period'"),
    ({"overrides": {"robosuite:Lift": {"collect": {}}}}, r"Unknown task 'robosuite:Lift' in overrides"),
    ({"overrides": {"testing:point": {"evaluate": {}}}}, r"Unknown key\(s\) \['evaluate'\] in overrides"),
    ({"cost": {"train_s": 1.0}}, r"Unknown key\(s\) \['train_s'\] in \[cost\]"),
    ({"name": "a b"}, r"name must be a non-empty string of letters"),
])
def test_bad_configs_name_the_value_and_the_choices(changes, match):
    with pytest.raises(ValueError, match=match):
        _config(**changes)


def test_load_experiment_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_experiment(tmp_path / "nothing.toml")
    (tmp_path / "a.yaml").write_text("name: a")
    with pytest.raises(ValueError, match=r"expected a \.toml or \.json file, got '\.yaml'"):
        load_experiment(tmp_path / "a.yaml")
    (tmp_path / "b.toml").write_text("name = \n")
    with pytest.raises(ValueError, match="is not valid TOML"):
        load_experiment(tmp_path / "b.toml")
    (tmp_path / "c.toml").write_text('name = "c"\ntasks = ["testing:point"]\nepisodes = 5\n')
    with pytest.raises(ValueError, match=r"Unknown key\(s\) \['episodes'\] in .*c\.toml.*Valid keys: \[.*'eval'"):
        load_experiment(tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text('tasks = ["testing:point"]\n')
    with pytest.raises(ValueError, match="needs a name"):
        load_experiment(tmp_path / "d.toml")


def test_the_plan_shares_demos_annotation_and_tool_free_evaluations():
    config = _config(methods=["bc", "in_context", "gen_cot"], seeds=[0, 1], train_sweep={"period": [0, 1]},
                     eval_sweep={"detector_dropout": [0.0, 0.3, 0.6]}, train={"steps": 7})
    cells = plan_cells(config)
    by_stage = {s: [c for c in cells if c.stage == s] for s in ("collect", "annotate", "train", "eval")}
    # one demo set (shared by the seeds), one annotation per train variant
    assert len(by_stage["collect"]) == 1 and len(by_stage["annotate"]) == 2
    # bc: 2 seeds; in_context and gen_cot: 2 seeds x 2 train variants
    assert len(by_stage["train"]) == 2 + 4 + 4
    # in_context: 4 policies x 3 test-time variants; bc and gen_cot run no tools: one evaluation each
    assert len(by_stage["eval"]) == 12 + 2 + 4
    ids = [c.id for c in cells]
    assert len(set(ids)) == len(ids)
    # inputs come from earlier stages
    position = {c.id: i for i, c in enumerate(cells)}
    assert all(position[n] < position[c.id] for c in cells for n in c.needs)
    train = next(c for c in by_stage["train"] if c.labels["method"] == "gen_cot")
    assert train.config["scheme"] == "generate" and train.config["evidence"] == "demos"
    assert train.config["steps"] == 7 and train.config["out"] == f"r/{train.id}/out"
    annotate = next(c for c in cells if c.id == train.needs[0])
    assert annotate.config["decision_every"] == 8  # train-sft's chunk_size: keyframes on decisions
    assert f"period={annotate.config['period']}" == train.labels["train_variant"]
    bc = next(c for c in by_stage["train"] if c.labels["method"] == "bc")
    assert bc.config["evidence"] == "none" and bc.needs == (by_stage["collect"][0].id,)
    changed = next(c for c in by_stage["eval"] if c.labels["eval_variant"] == "detector_dropout=0.3")
    assert changed.evidence_overrides == {"detector_dropout": 0.3}
    assert changed.config["evidence_override"] == ["detector_dropout=0.3"]
    trained = next(c for c in cells if c.id == changed.needs[0])
    assert changed.config["policy"] == f"r/{trained.id}/out"  # the trained policy itself, no copy or view
    # the training annotation's value needs no override
    same = next(c for c in by_stage["eval"]
                if c.labels["eval_variant"] == "base" and c.labels["method"] == "in_context")
    assert same.evidence_overrides == {} and same.config["evidence_override"] == []
    # the recorded command is the exact CLI call
    words = shlex.split(changed.command)
    assert words[:2] == ["talker-rl", "eval"] and words[words.index("--policy") + 1] == changed.config["policy"]
    assert words[words.index("--env") + 1] == "testing:point"
    assert words[words.index("--evidence-override") + 1] == "detector_dropout=0.3"
    from talker_rl.cli import build_parser

    parsed = build_parser().parse_args(words[1:])  # the command parses back to the cell's config
    assert parsed.evidence_override == ["detector_dropout=0.3"] and parsed.policy == changed.config["policy"]


def test_cell_ids_do_not_depend_on_the_root_and_change_with_the_settings():
    ids = [c.id for c in plan_cells(_config())]
    assert ids == [c.id for c in plan_cells(_config(root="elsewhere/cells"))]
    changed = [c.id for c in plan_cells(_config(train={"steps": 11}))]
    assert changed[:2] == ids[:2]  # collect and annotate are reused
    assert not set(changed[2:]) & set(ids[2:])  # train and eval are new
    per_seed = plan_cells(_config(seeds=[0, 1], demos_per_seed=True))
    assert sorted(c.config["seed"] for c in per_seed if c.stage == "collect") == [0, 100000]


def test_cost_estimate_from_unit_costs():
    config = _config(methods=["bc", "gen_cot"], demos=[10], train={"steps": 100}, eval={"episodes": 20},
                     cost={"startup_s": 1.0, "gen_cot_eval_factor": 2.0, "text_train_factor": 1.5})
    estimate = estimate_cost(config)
    # point env: collect 0.3 s/episode, annotate 0.3, train 0.05 s/step, eval 0.5 s/episode
    assert estimate["stages"]["collect"] == {"cells": 1, "seconds": 10 * 0.3 + 1}
    assert estimate["stages"]["annotate"] == {"cells": 1, "seconds": 10 * 0.3 + 1}
    assert estimate["stages"]["train"] == {"cells": 2, "seconds": pytest.approx(100 * 0.05 * (1 + 1.5) + 2)}
    assert estimate["stages"]["eval"] == {"cells": 2, "seconds": pytest.approx(20 * 0.5 * (1 + 2) + 2)}
    assert estimate["total_s"] == pytest.approx(4 + 4 + 14.5 + 32)


@pytest.mark.parametrize("name", ["main_table", "data_efficiency", "supervision", "gating", "robustness",
                                  "robustness_noise", "diversity", "pick_place_named_occlude_eval",
                                  "pick_place_named_redirect_eval"])
def test_shipped_configs_load(name):
    config = load_experiment(REPO / "experiments" / f"{name}.toml")
    assert config.name == name and config.results == "docs/results"
    cells = plan_cells(config)
    assert cells and estimate_cost(config, cells)["total_h"] > 0
    if name == "main_table":
        assert len(config.tasks) >= 4 and set(config.methods) == set(METHODS) and config.seeds == [0, 1, 2]
        assert config.eval["episodes"] == 50 and config.layout == "main_table"
    if name == "data_efficiency":
        assert len(config.tasks) == 2 and config.demos == [5, 10, 25, 50] and config.layout == "data_efficiency"
    if name == "gating":  # the paper's four rows, one annotation each per task
        annotate = [c for c in cells if c.stage == "annotate"]
        assert sorted(c.config["schedule"] for c in annotate) == sorted(
            ["initial", "gripper_change", "periodic", "every_decision"] * 2)
    if name == "diversity":  # every policy (BC included: it reads the instructions) x original / held-out
        evals = [c for c in cells if c.stage == "eval" and c.labels["task"] == "robosuite:Lift"]
        assert sorted(c.config["instructions"] for c in evals) == ["env"] * 3 + ["heldout"] * 3
        assert {c.labels["eval_variant"] for c in evals if c.labels["method"] == "bc"} == {None, "instructions=heldout"}
        assert all(("--instructions" in c.command) == (c.config["instructions"] == "heldout") for c in evals)
    if name == "pick_place_named_occlude_eval":  # every policy as rendered (pick_place_named_target's cells) and occluded
        plain = {c.id for c in plan_cells(load_experiment(REPO / "experiments" / "pick_place_named_target.toml"))}
        evals = [c for c in cells if c.stage == "eval"]
        occluded = [c for c in evals if c.config["occlude_target"]]
        # plain, median fill, interpolated fill: the fill is swept where the object is hidden only
        assert {c.labels["method"] for c in occluded} == {"bc", "in_context"} and len(evals) == 6
        assert len(occluded) == 4 and {c.id for c in cells} - plain == {c.id for c in occluded}
        assert all(("--occlude-target" in c.command) == c.config["occlude_target"] for c in evals)
        assert sorted(c.labels["eval_variant"] for c in occluded) == (
            ["occlude_target=true"] * 2 + ["occlude_target=true,occlude_fill=interpolate"] * 2)
        assert all(("--occlude-fill interpolate" in c.command) == ("fill" in c.labels["eval_variant"]) for c in occluded)
    if name == "pick_place_named_redirect_eval":  # the plain In-Context cell reused, one redirected evaluation
        plain = {c.id for c in plan_cells(load_experiment(REPO / "experiments" / "pick_place_named_target.toml"))}
        evals = [c for c in cells if c.stage == "eval"]
        assert len(evals) == 2 and {c.labels["method"] for c in evals} == {"in_context"}
        (redirected,) = [c for c in evals if c.id not in plain]
        assert redirected.evidence_overrides == {"redirect_target": 2}
        assert redirected.command.endswith("--evidence-override redirect_target=2")
    if name == "robustness_noise":  # 3 cascades x 4 noise levels per In-Context policy, one BC evaluation
        evals = [c for c in cells if c.stage == "eval" and c.labels["task"] == "robosuite:Lift"]
        noise = sorted({c.evidence_overrides.get("centroid_noise_px", 0.0) for c in evals})
        assert len(evals) == 12 + 1 and noise == [0.0, 10.0, 20.0, 30.0]
        assert all(c.evidence_overrides.get("noise_score_decay_px") == 10.0 for c in evals if c.evidence_overrides)
