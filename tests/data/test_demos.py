"""Demo collection: resume without duplicates or losses, one-call loading, CLI."""
import json

import pytest
import torch

from talker_rl import schema
from talker_rl.cli import main
from talker_rl.data import DemoWriter, load_demos, load_episode, read_manifest
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.viz import read_video


def _config(out, episodes, **kw):
    return CollectConfig(env="testing:point", episodes=episodes, out=str(out), image_size=16, logger="none", **kw)


def test_collect_then_load(tmp_path):
    summary = collect(_config(tmp_path, 3), progress=False)
    assert summary["episodes"] == 3 and summary["new_episodes"] == 3
    assert summary["success_rate"] == 1.0
    rb = load_demos(tmp_path, batch_size=5)
    assert len(rb) == summary["steps"]
    data = rb[:]
    assert data["episode"].unique().tolist() == [0, 1, 2]
    assert data.get(schema.IMAGE_KEY).shape[1:] == (3, 16, 16)
    assert set(data[schema.INSTRUCTION_KEY]) == {"pick up the red cube"}
    sample = rb.sample()
    assert sample.batch_size == (5,)
    # the one call equals the stored episodes, step for step
    first = load_episode(tmp_path, 0)
    torch.testing.assert_close(data["action"][: first.shape[0]], torch.as_tensor(first["action"]))
    frames = read_video(tmp_path / "videos" / "ep_000000.mp4")
    assert frames.shape == (first.shape[0] + 1, 32, 32, 3)


def test_resume_equals_uninterrupted_run(tmp_path, monkeypatch):
    reference = tmp_path / "reference"
    collect(_config(reference, 4), progress=False)

    resumed = tmp_path / "resumed"
    original = DemoWriter.write_episode
    calls = {"n": 0}

    def crash_on_third(self, index, trajectory):
        calls["n"] += 1
        if calls["n"] == 3:
            # leave a half-written episode behind, as a kill would
            (self.root / "episodes" / f"ep_{index:06d}.partial").mkdir()
            raise KeyboardInterrupt
        return original(self, index, trajectory)

    monkeypatch.setattr(DemoWriter, "write_episode", crash_on_third)
    with pytest.raises(KeyboardInterrupt):
        collect(_config(resumed, 4), progress=False)
    monkeypatch.setattr(DemoWriter, "write_episode", original)
    assert [e["index"] for e in read_manifest(resumed)["episodes"]] == [0, 1]
    with pytest.raises(RuntimeError, match="Rerun the same `talker-rl collect`"):
        load_demos(resumed)

    summary = collect(_config(resumed, 4), progress=False)
    assert summary["new_episodes"] == 2 and summary["episodes"] == 4
    assert not list((resumed / "episodes").glob("*.partial"))
    a, b = load_demos(reference)[:], load_demos(resumed)[:]
    assert a.shape == b.shape
    for key in ("action", ("observation", "state"), schema.IMAGE_KEY, "episode", ("next", "success")):
        torch.testing.assert_close(torch.as_tensor(a[key]), torch.as_tensor(b[key]), rtol=0, atol=0)
    # growing the dataset later adds only the new episodes
    assert collect(_config(resumed, 5), progress=False)["new_episodes"] == 1


def test_resume_refuses_another_env_or_seed(tmp_path):
    collect(_config(tmp_path, 1), progress=False)
    with pytest.raises(ValueError, match="holds demos of env='testing:point' seed=0, not .* seed=1"):
        collect(_config(tmp_path, 1, seed=1), progress=False)


def test_load_demos_missing_dir(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a demo directory"):
        load_demos(tmp_path / "nothing")


def test_load_demos_slices_stay_within_episodes(tmp_path):
    collect(_config(tmp_path, 3), progress=False)
    rb = load_demos(tmp_path, batch_size=4, slice_len=2)
    episodes = rb.sample()["episode"].view(2, 2)
    assert (episodes[:, 0] == episodes[:, 1]).all()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"episodes": 0}, "episodes must be >= 1, got 0"),
        ({"image_size": 8}, "image_size must be >= 16 pixels, got 8"),
        ({"max_steps": -1}, "max_steps must be >= 0"),
        ({"videos": -2}, "videos must be >= 0, got -2"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CollectConfig(**kwargs)


def test_cli_collect_and_envs(tmp_path, capsys):
    assert main(["collect", "--env", "testing:point", "--episodes", "2", "--out", str(tmp_path),
                 "--image-size", "16", "--videos", "0"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["videos"] == []
    assert (tmp_path / "logs" / "collect" / "scalars" / "success.csv").exists()
    assert main(["envs"]) == 0
    names = capsys.readouterr().out.split()
    assert "robosuite:Lift" in names and "testing:point" in names


def test_cli_rejects_bad_values(capsys):
    with pytest.raises(SystemExit):
        main(["collect", "--episodes", "0"])
    assert "episodes must be >= 1" in capsys.readouterr().err


def test_per_step_strings_survive_the_storage(tmp_path):
    # torchrl 0.14.1's LazyMemmapStorage alone would return the first string at every step
    from tensordict import NonTensorStack

    from talker_rl.testing import PointTabletopEnv

    env = PointTabletopEnv(image_size=16, render=False)
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    env.set_seed(0)
    rollout = env.rollout(4)
    captions = ["<spatial>a</spatial>", "", "<spatial>b</spatial>", ""]
    rollout.set(schema.CAPTION_KEY, NonTensorStack(*captions))
    writer.write_episode(0, rollout)
    writer.consolidate()
    rb = load_demos(tmp_path, batch_size=2)
    data = rb[:]
    assert list(data[schema.CAPTION_KEY]) == captions
    assert data.get(schema.OBJECT_NAMES_KEY).tolist() == [["red cube"]] * 4
    assert set(data[schema.INSTRUCTION_KEY]) == {"pick up the red cube"}
    assert set(rb.sample()[schema.CAPTION_KEY]) <= set(captions)
    env.close()
