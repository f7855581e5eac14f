"""quickstart: the whole path (collect -> annotate -> train-sft -> eval -> report) on the point env, tiny settings."""
import json

import pytest
import torch

from talker_rl import schema
from talker_rl.data import load_demos, load_episode, read_manifest
from talker_rl.data import annotate_demos
from talker_rl.scripts.quickstart import QuickstartConfig, run


def test_tiny_quickstart_writes_the_report(tmp_path):
    config = QuickstartConfig(env="testing:point", out=str(tmp_path / "qs"), demos=3, image_size=32, steps=10,
                              batch_size=8, chunk_size=4, eval_episodes=2, max_steps=8, tiny=True, threads=1,
                              parallel_train=False, parallel_eval=False, parallel_collect=False)
    summary = run(config, progress=False)
    report = (tmp_path / "qs" / "report.md").read_text()
    rows = [line for line in report.splitlines() if line.startswith("| BC |") or line.startswith("| In-Context |")]
    assert len(rows) == 2
    for label, tasks in summary["results"].items():
        task = tasks["testing:point"]
        assert task["episodes"] == 2
        assert f"| {task['successes']}/2 |" in next(r for r in rows if r.startswith(f"| {label} |"))
    assert summary["results"]["BC"]["testing:point"]["mean_tool_calls"] == 0
    assert summary["results"]["In-Context"]["testing:point"]["mean_tool_calls"] > 0
    assert "Detector success rate (%)" in report and "## Overlay video" in report
    probe = summary["probe"]
    assert probe["pairs"] == 3 and probe["expert_shift"] > 0 and "counterfactual probe" in report
    assert f"**{probe['follow']:.2f}**" in report
    assert json.loads((tmp_path / "qs" / "probe.json").read_text()) == probe
    assert summary["video"].endswith(".mp4") and (tmp_path / "qs" / summary["video"].split("qs/", 1)[1]).is_file()
    gif = (tmp_path / "qs" / summary["video"].split("qs/", 1)[1]).with_suffix(".gif")
    assert gif.is_file() and f"]({gif.relative_to(tmp_path / 'qs').as_posix()})" in report
    assert summary["demo_success_rate"] == 1.0  # the point expert always succeeds
    # the In-Context policy's eval used the annotation it was trained on
    results = json.loads((tmp_path / "qs" / "eval-in-context" / "results.json").read_text())
    annotation = json.loads((tmp_path / "qs" / "demos-annotated" / "annotation.json").read_text())
    assert results["protocol"]["annotation"] == annotation
    # the quickstart's captions: the cube's offset from the gripper only (docs/recipe.md round 9)
    assert (annotation["caption_modality"], annotation["caption_frame"], annotation["caption_max_verbosity"]) == (
        "relative", "egocentric", 1)


@pytest.mark.parametrize("fields, match", [
    ({"caption_modality": "offset"}, r"Unknown caption_modality 'offset'. Available: \['any', 'absolute'"),
    ({"caption_max_verbosity": 5}, r"caption_max_verbosity must be an integer in 1..4 .* got 5"),
    ({"image_grid_size": 0}, r"image_grid_size must be >= 1 image tokens per side, got 0"),
])
def test_bad_options(fields, match):
    with pytest.raises(ValueError, match=match):
        QuickstartConfig(**fields)


def test_annotate_demos_keeps_the_episodes_and_adds_captions(tmp_path):
    from talker_rl.scripts.collect import CollectConfig, collect

    collect(CollectConfig(env="testing:point", episodes=2, out=str(tmp_path / "d"), image_size=32, logger="none",
                          videos=0), progress=False)
    stats = annotate_demos(tmp_path / "d", tmp_path / "a", {"period": 4})
    plain, annotated = load_demos(tmp_path / "d")[:], load_demos(tmp_path / "a")[:]
    assert read_manifest(tmp_path / "a")["episodes"] == read_manifest(tmp_path / "d")["episodes"]
    assert torch.equal(plain[schema.ACTION_KEY], annotated[schema.ACTION_KEY])
    captions = [c for i in (0, 1) for c in load_episode(tmp_path / "a", i)[schema.CAPTION_KEY]]
    assert captions[0].startswith("<spatial>")  # the first frame is a keyframe
    assert "" in captions  # non-keyframes: nothing injected
    steps = read_manifest(tmp_path / "a")["episodes"][0]["steps"]
    assert sum(bool(c) for c in captions[:steps]) >= len(range(0, steps, 4))
    assert stats["episodes"] == 2 and stats["annotated_keyframes"] == sum(bool(c) for c in captions)
    with pytest.raises(FileNotFoundError, match="is not a demo directory"):
        annotate_demos(tmp_path / "nothing", tmp_path / "b", {})


def test_load_demos_keeps_per_step_captions(tmp_path):
    from talker_rl.scripts.collect import CollectConfig, collect

    collect(CollectConfig(env="testing:point", episodes=1, out=str(tmp_path / "d"), image_size=32, logger="none",
                          videos=0), progress=False)
    annotate_demos(tmp_path / "d", tmp_path / "a", {"period": 4})
    expected = list(load_episode(tmp_path / "a", 0)[schema.CAPTION_KEY])
    assert list(load_demos(tmp_path / "a")[:][schema.CAPTION_KEY]) == expected


def test_parallel_training_equals_sequential_training(tmp_path):
    from safetensors.torch import load_file

    from talker_rl.scripts.collect import CollectConfig, collect
    from talker_rl.scripts.quickstart import _train_all
    from talker_rl.scripts.train_sft import TrainSFTConfig

    demos = tmp_path / "demos"
    collect(CollectConfig(env="testing:point", episodes=2, out=str(demos), image_size=16, logger="none", videos=0),
            progress=False)

    def jobs(root):
        return {seed: TrainSFTConfig(demos=str(demos), evidence="none", out=str(root / f"s{seed}"), steps=3,
                                     batch_size=4, chunk_size=2, seed=seed, logger="none", hidden_size=32,
                                     num_layers=1, num_heads=2, image_patch_size=4, image_grid_size=2, threads=1)
                for seed in (0, 1)}

    sequential = _train_all(jobs(tmp_path / "seq"), parallel=False, progress=False)
    parallel = _train_all(jobs(tmp_path / "par"), parallel=True, progress=False)
    for seed in (0, 1):
        a = load_file(f"{sequential[seed]['policy']}/model.safetensors")
        b = load_file(f"{parallel[seed]['policy']}/model.safetensors")
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    weights = [load_file(f"{sequential[s]['policy']}/model.safetensors") for s in (0, 1)]
    assert not all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])  # two different runs


def test_parallel_evaluation_plays_the_same_episodes_as_sequential(tmp_path):
    from talker_rl.scripts.collect import CollectConfig, collect
    from talker_rl.scripts.quickstart import _eval_all, _train_all
    from talker_rl.scripts.train_sft import TrainSFTConfig

    demos = tmp_path / "demos"
    collect(CollectConfig(env="testing:point", episodes=2, out=str(demos), image_size=16, logger="none", videos=0),
            progress=False)
    trained = _train_all({seed: TrainSFTConfig(demos=str(demos), evidence="none", out=str(tmp_path / f"s{seed}"),
                                               steps=3, batch_size=4, chunk_size=2, seed=seed, logger="none",
                                               hidden_size=32, num_layers=1, num_heads=2, image_patch_size=4,
                                               image_grid_size=2, threads=1)
                          for seed in (0, 1)}, parallel=False, progress=False)

    def jobs(root):
        return {seed: (trained[seed]["policy"], {"env": "testing:point", "episodes": 3, "seed": 100, "max_steps": 6,
                                                 "out": root / f"e{seed}", "progress": False})
                for seed in (0, 1)}

    sequential = _eval_all(jobs(tmp_path / "seq"), parallel=False, threads=1)
    parallel = _eval_all(jobs(tmp_path / "par"), parallel=True, threads=1)
    for seed in (0, 1):
        assert sequential[seed]["checkpoint"] == parallel[seed]["checkpoint"] == str(trained[seed]["policy"])
        keys = ("seed", "success", "steps")
        a = [{k: e[k] for k in keys} for e in sequential[seed]["episodes"]]
        b = [{k: e[k] for k in keys} for e in parallel[seed]["episodes"]]
        assert a == b and [e["seed"] for e in a] == [100, 101, 102]
        assert (tmp_path / "par" / f"e{seed}" / "results.json").is_file()
