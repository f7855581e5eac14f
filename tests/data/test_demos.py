"""Demo collection: resume without duplicates or losses, one-call loading, CLI."""
import json
from pathlib import Path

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
    assert main(["--json", "collect", "--env", "testing:point", "--episodes", "2", "--out", str(tmp_path),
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


# -- storage layout: every value once, every read the values written -------------------------------------------


def _rollouts(steps=(5, 3, 4)):
    """Rollouts of the point env with depth, segmentation and per-step captions; the last one is cut
    before its end (no done), so episode boundaries come from the episode index, not from done."""
    from tensordict import NonTensorStack

    from talker_rl.testing import PointTabletopEnv

    env = PointTabletopEnv(image_size=16)
    env.set_seed(0)
    rollouts = []
    for i, n in enumerate(steps):
        rollout = env.rollout(n, break_when_any_done=False)
        rollout.set(schema.CAPTION_KEY, NonTensorStack(*[f"<spatial>{i}.{t}</spatial>" if t % 2 else "" for t in range(n)]))
        rollouts.append(rollout)
    env.close()
    return rollouts


def _assert_same(written, loaded):
    """Every entry of ``written`` is in ``loaded`` with the same value and dtype (strings as strings)."""
    from tensordict.utils import is_non_tensor

    keys = [k for k in written.keys(include_nested=True, leaves_only=True)]
    assert keys, "nothing to compare"
    for key in keys:
        value, other = written.get(key), loaded.get(key)
        if is_non_tensor(value):
            assert other.tolist() == value.tolist(), key
        else:
            assert other.dtype == value.dtype, key
            torch.testing.assert_close(torch.as_tensor(other), value, rtol=0, atol=0, msg=str(key))


def test_round_trip_values_written_are_values_loaded(tmp_path):
    rollouts = _rollouts()
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    for i, rollout in enumerate(rollouts):
        writer.write_episode(i, rollout)
        _assert_same(rollout, load_episode(tmp_path, i))  # read back before consolidation
    assert writer.consolidate() == 12
    # the episodes' own copies are gone: only their records remain beside the one storage
    assert sorted(p.name for p in (tmp_path / "episodes" / "ep_000000").iterdir()) == ["episode.json"]
    from talker_rl.data import iter_episodes

    for i, (rollout, episode) in enumerate(zip(rollouts, iter_episodes(tmp_path))):
        _assert_same(rollout, episode)
        _assert_same(rollout, load_episode(tmp_path, i))
        assert episode["episode"].tolist() == [i] * rollout.shape[0]
    everything = torch.cat([r.clone().set("episode", torch.full((r.shape[0],), i)) for i, r in enumerate(rollouts)])
    rb = load_demos(tmp_path, batch_size=6)
    _assert_same(everything, rb[:])
    _assert_same(everything[torch.tensor([4, 5, 11, 0])], rb[torch.tensor([4, 5, 11, 0])])
    _assert_same(everything[7], rb[7])
    sample = rb.sample()
    _assert_same(everything[sample["index"]], sample)
    # ("next", obs) at an episode's last step is its own final observation, not the next episode's first
    torch.testing.assert_close(rb[4]["next", "observation", "state"], rollouts[0]["next", "observation", "state"][-1])
    assert not torch.equal(rb[4]["next", "observation", "state"], rb[5]["observation", "state"])


def test_storage_keeps_each_value_once(tmp_path):
    from tensordict import TensorDict

    rollouts = _rollouts()
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    for i, rollout in enumerate(rollouts):
        writer.write_episode(i, rollout)
    writer.consolidate()
    block = json.loads((tmp_path / "storage" / "block.json").read_text())
    rows = TensorDict.load_memmap(tmp_path / "storage" / "rows")
    final = TensorDict.load_memmap(tmp_path / "storage" / "final")
    rebuilt = {tuple(key) for key, _ in block["next_keys"]}
    for key in (schema.IMAGE_KEY, schema.DEPTH_KEY, schema.SEGMENTATION_KEY, schema.STATE_KEY):
        assert ("next", *key) in rebuilt
        assert ("next", *key) not in rows.keys(include_nested=True)
    # reward and done are not observations of the following step: stored as they are
    assert ("next", "reward") in rows.keys(include_nested=True) and ("next", "reward") not in rebuilt
    assert final.shape == (3,)
    # segmentation (-1 background, small body ids) in int8, restored to the contract's int64
    assert rows.get(schema.SEGMENTATION_KEY).dtype == torch.int8
    assert block["dtypes"]["observation/segmentation"] == "int64"
    assert load_demos(tmp_path)[:].get(schema.SEGMENTATION_KEY).dtype == torch.int64
    # scalars such as the episode index are left alone
    assert rows.get("episode").dtype == torch.int64


def test_entries_that_are_not_the_next_row_stay_whole(tmp_path):
    (rollout,) = _rollouts(steps=(4,))
    # a transform that edits ("next", state) makes it differ from the following row's state
    rollout["next", "observation", "state"][1] += 1.0
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    writer.write_episode(0, rollout)
    writer.consolidate()
    block = json.loads((tmp_path / "storage" / "block.json").read_text())
    assert ["next", "observation", "state"] not in [key for key, _ in block["next_keys"]]
    _assert_same(rollout, load_episode(tmp_path, 0))


def test_interrupted_consolidation_is_finished_by_the_next_run(tmp_path, monkeypatch):
    rollouts = _rollouts()
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    writer.write_episode(0, rollouts[0])
    writer.consolidate()
    writer.write_episode(1, rollouts[1])
    # a kill between moving the old storage aside and moving the new one in
    import talker_rl.data._demos as demos

    original = Path.rename

    def crash(self, target):
        if self.name == "storage.new":
            raise KeyboardInterrupt
        return original(self, target)

    monkeypatch.setattr(demos.Path, "rename", crash)
    with pytest.raises(KeyboardInterrupt):
        writer.consolidate()
    monkeypatch.setattr(demos.Path, "rename", original)
    assert not (tmp_path / "storage").exists() and (tmp_path / "storage.old").exists()
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)  # restores the old storage
    _assert_same(rollouts[0], load_episode(tmp_path, 0))
    assert writer.consolidate() == 8
    for i in (0, 1):
        _assert_same(rollouts[i], load_episode(tmp_path, i))
    assert not (tmp_path / "storage.old").exists() and not (tmp_path / "storage.new").exists()


def test_demo_storage_errors(tmp_path):
    from tensordict import TensorDict

    from talker_rl.data import DemoStorage

    rows = TensorDict({"obs": torch.arange(4), "episode": torch.tensor([0, 0, 1, 1])}, batch_size=[4])
    with pytest.raises(ValueError, match=r"final must hold one row per episode: the rows hold 2 episodes, "
                                         r"final has batch_size=\(3,\)"):
        DemoStorage(rows, TensorDict({"obs": torch.arange(3)}, batch_size=[3]))
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    with pytest.raises(ValueError, match=r"trajectory must have one batch dim \[T\], got batch_size=\(2, 3\)"):
        writer.write_episode(0, TensorDict({"a": torch.zeros(2, 3)}, batch_size=[2, 3]))
    with pytest.raises(ValueError, match="holds no complete episode to consolidate"):
        writer.consolidate()
    with pytest.raises(FileNotFoundError, match="episode 7 is not stored under"):
        load_episode(tmp_path, 7)


def test_collect_reports_bytes_per_step(tmp_path):
    summary = collect(_config(tmp_path, 2, videos=0), progress=False)
    on_disk = sum(p.stat().st_size for p in tmp_path.rglob("*") if p.is_file() and "logs" not in p.parts)
    assert summary["bytes"] == on_disk
    assert summary["bytes_per_step"] == pytest.approx(on_disk / summary["steps"])


def test_a_consolidation_killed_while_dropping_steps_leaves_readable_demos(tmp_path):
    collect(CollectConfig(env="testing:point", episodes=2, out=str(tmp_path), image_size=16, videos=0, logger="none",
                          max_steps=4), progress=False)
    before = load_demos(tmp_path)[:].exclude("_string_codes").to_tensordict()
    episode = tmp_path / "episodes" / "ep_000001"
    # what a SIGKILL in the middle of dropping an episode's steps leaves: the markers are gone first, files remain
    (episode / "final").mkdir(exist_ok=True)
    (episode / "final" / "leftover.memmap").write_bytes(b"\0" * 8)
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    assert sorted(p.name for p in episode.iterdir()) == ["episode.json"]  # only the record: leftovers swept at start
    assert writer.completed() == [0, 1]
    after = load_demos(tmp_path)[:].exclude("_string_codes").to_tensordict()
    assert (after == before).all()


# -- consolidation streams: one episode in memory at a time, the same block as their concatenation ------------


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(Path(root).rglob("*")) if p.is_file()}


def _with_episode(rollouts):
    return [r.clone().set("episode", torch.full((r.shape[0],), i)) for i, r in enumerate(rollouts)]


def test_chunked_block_equals_the_block_of_the_concatenation_byte_for_byte(tmp_path):
    from talker_rl.data._demos import _write_block, _write_chunks

    rollouts = _with_episode(_rollouts(steps=(5, 3, 4, 2)))
    # a ("next", ...) column that repeats its twin in every episode but the third: kept whole, as in one piece
    for r in rollouts:
        r.set("level", torch.arange(r.shape[0]).float().unsqueeze(-1))
        r.set(("next", "level"), torch.arange(1, r.shape[0] + 1).float().unsqueeze(-1))
    rollouts[2]["next", "level"][0] += 0.5
    # the segmentation's final entry of the last episode alone needs int16: the range covers the final entries
    rollouts[3]["next", *schema.SEGMENTATION_KEY][-1, 0, 0, 0] = 300
    _write_block(tmp_path / "whole", torch.cat(rollouts))
    assert _write_chunks(tmp_path / "chunks", lambda: iter(rollouts)) == 14
    whole, chunks = _files(tmp_path / "whole"), _files(tmp_path / "chunks")
    assert len(whole) > 20 and whole.keys() == chunks.keys()
    assert [name for name in whole if whole[name] != chunks[name]] == []
    layout = json.loads(whole[Path("block.json")])
    assert ["next", "level"] not in [key for key, _ in layout["next_keys"]]
    assert ["next", "observation", "state"] in [key for key, _ in layout["next_keys"]]
    assert layout["dtypes"]["observation/segmentation"] == "int64"
    from tensordict import TensorDict

    assert TensorDict.load_memmap(tmp_path / "chunks" / "rows").get(schema.SEGMENTATION_KEY).dtype == torch.int16
    # every caption of every episode is in the one vocabulary, which the ("next", caption)-less column owns
    assert set(layout["strings"]["caption"]) == {str(c) for r in rollouts for c in r[schema.CAPTION_KEY]}


def test_chunks_with_other_keys_are_refused(tmp_path):
    from talker_rl.data._demos import _write_chunks

    first, second = _with_episode(_rollouts(steps=(3, 2)))
    second.set("extra", torch.zeros(2))
    with pytest.raises(ValueError, match=r"every episode of a block must hold the same keys: episode 1 has "
                                         r"\[\('extra',\)\] more and \[\] fewer than episode 0"):
        _write_chunks(tmp_path / "block", lambda: iter((first, second)))
    (whole,) = _with_episode(_rollouts(steps=(4,)))
    with pytest.raises(ValueError, match=r"episode 0 is split between two chunks; each chunk must end on an "
                                         r"episode's last step"):
        _write_chunks(tmp_path / "split", lambda: iter((whole[:2], whole[2:])))


def test_consolidation_holds_at_most_two_episodes_at_a_time(tmp_path, monkeypatch):
    import gc
    import weakref

    import talker_rl.data._demos as demos

    rollouts = _rollouts(steps=(4, 3, 5, 2, 3))
    writer = DemoWriter(tmp_path, env_name="testing:point", seed=0)
    for i, rollout in enumerate(rollouts):
        writer.write_episode(i, rollout)
    episodes, peak = [], [0]
    reader_call = demos._EpisodeReader.__call__

    def tracked(self, index):
        gc.collect()
        peak[0] = max(peak[0], sum(ref() is not None for ref in episodes))
        episode = reader_call(self, index)
        episodes.append(weakref.ref(episode))
        return episode

    monkeypatch.setattr(demos._EpisodeReader, "__call__", tracked)
    assert writer.consolidate() == 17
    # read three times (strings, ranges, writing), and when the next one is read only the one before it is alive
    assert len(episodes) == 15 and peak[0] == 1
    monkeypatch.undo()
    for i, rollout in enumerate(rollouts):
        _assert_same(rollout, load_episode(tmp_path, i))
