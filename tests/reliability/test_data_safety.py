"""Data safety: nothing overwritten without --overwrite, sizes checked on read, resume past a corrupt checkpoint,
relocatable runs, failed commands leave nothing that blocks their corrected form."""
import json
import logging
import shutil

import pytest
import torch

from talker_rl.data import load_demos, read_manifest
from talker_rl.modules import InContextVLA
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.data_engine import DataEngineConfig, run as data_engine
from talker_rl.scripts.train_sft import TrainSFTConfig, latest_checkpoint, run as train

TINY = {"evidence": "none", "steps": 4, "batch_size": 4, "checkpoint_every": 2, "warmup_steps": 1, "hidden_size": 32,
        "num_layers": 1, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2, "chunk_size": 2,
        "logger": "csv", "log_every": 1, "threads": 1}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "d"
    collect(CollectConfig(env="testing:point", episodes=2, out=str(out), image_size=16, logger="none", videos=0,
                          max_steps=5), progress=False)
    return out


def _snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_data_engine_refuses_outputs_inside_the_demos(demos, tmp_path):
    before = _snapshot(demos)
    for kwargs, flag in (({"out": str(demos / "manifest.json")}, "--out"), ({"write_to": str(demos / "a")}, "--write-to"),
                         ({"write_to": str(demos)}, "--write-to")):
        with pytest.raises(ValueError, match=f"{flag} .* lies inside --demos"):
            data_engine(DataEngineConfig(demos=str(demos), **kwargs))
    with pytest.raises(ValueError, match="--demos .* lies inside --write-to"):
        data_engine(DataEngineConfig(demos=str(demos), write_to=str(demos.parent)))
    assert _snapshot(demos) == before


def test_data_engine_outputs_need_overwrite_and_are_moved_aside(demos, tmp_path):
    target, summary = tmp_path / "annotated", tmp_path / "summary.json"
    data_engine(DataEngineConfig(demos=str(demos), write_to=str(target), out=str(summary), period=2))
    first = _snapshot(target)
    with pytest.raises(ValueError, match="--write-to .* already exists; pass --overwrite"):
        data_engine(DataEngineConfig(demos=str(demos), write_to=str(target), period=3))
    with pytest.raises(ValueError, match="--out .* already exists; pass --overwrite"):
        data_engine(DataEngineConfig(demos=str(demos), out=str(summary)))
    assert _snapshot(target) == first
    result = data_engine(DataEngineConfig(demos=str(demos), write_to=str(target), out=str(summary), period=3,
                                          overwrite=True))
    assert len(result["moved_aside"]) == 2
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("annotated.old-")]
    assert len(moved) == 1 and _snapshot(moved[0]) == first
    assert json.loads((target / "annotation.json").read_text())["period"] == 3
    assert not (tmp_path / "annotated.partial").exists()


def test_truncated_store_is_an_error_naming_the_file(demos, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(demos, broken)
    image = broken / "storage" / "rows" / "observation" / "image.memmap"
    with image.open("r+b") as f:
        f.truncate(image.stat().st_size // 2)
    with pytest.raises(ValueError, match=rf"{image} holds \d+ bytes but its metadata .* needs \d+: the file is truncated"):
        load_demos(broken)
    (broken / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json is corrupt"):
        read_manifest(broken)


def test_no_resume_needs_overwrite_which_moves_the_run_aside(demos, tmp_path):
    out = tmp_path / "run"
    train(TrainSFTConfig(demos=str(demos), out=str(out), **TINY), progress=False)
    before = _snapshot(out)
    with pytest.raises(ValueError, match="holds a run .* --no-resume would discard it; pass --overwrite"):
        train(TrainSFTConfig(demos=str(demos), out=str(out), resume=False, **TINY), progress=False)
    assert _snapshot(out) == before
    summary = train(TrainSFTConfig(demos=str(demos), out=str(out), overwrite=True, **{**TINY, "lr": 1e-3}),
                    progress=False)
    assert summary["start_step"] == 0 and _snapshot(__import__("pathlib").Path(summary["moved_aside"])) == before
    rows = next((out / "logs").rglob("loss_action.csv")).read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3, 4]  # a fresh CSV, nothing appended


def test_resume_falls_back_past_a_corrupt_checkpoint_and_says_so(demos, tmp_path, caplog):
    config = dict(demos=str(demos), **{**TINY, "steps": 6, "keep_checkpoints": 0})
    reference = train(TrainSFTConfig(out=str(tmp_path / "reference"), **config), progress=False)
    out = tmp_path / "run"
    train(TrainSFTConfig(out=str(out), **{**config, "steps": 4}), progress=False)
    weights = next((out / "checkpoints" / "step-000000000004").rglob("model.safetensors"))
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one garbled byte, same size
    weights.write_bytes(bytes(data))
    assert latest_checkpoint(out).name == "step-000000000002"
    with caplog.at_level(logging.WARNING, logger="talker_rl"):
        resumed = train(TrainSFTConfig(out=str(out), **config), progress=False)
    assert resumed["start_step"] == 2
    assert any("step-000000000004 is corrupt" in m and "SHA-256" in m for m in caplog.messages)
    assert any("resuming from" in m and "step-000000000002" in m for m in caplog.messages)
    assert (out / "checkpoints" / "corrupt-step-000000000004").is_dir()  # kept, out of the rotation
    a = InContextVLA.from_pretrained(reference["policy"]).state_dict()
    b = InContextVLA.from_pretrained(resumed["policy"]).state_dict()
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=0, msg=name)


def test_a_moved_run_folder_resumes(demos, tmp_path, monkeypatch):
    train(TrainSFTConfig(demos=str(demos), out=str(tmp_path / "a"), **TINY), progress=False)
    shutil.move(tmp_path / "a", tmp_path / "b")
    monkeypatch.chdir(demos.parent)  # and a relative --demos, from elsewhere
    summary = train(TrainSFTConfig(demos=demos.name, out=str(tmp_path / "b"), **{**TINY, "steps": 6}), progress=False)
    assert summary["start_step"] == 4


def test_failed_commands_leave_nothing_that_blocks_the_fixed_one(demos, tmp_path):
    out = tmp_path / "collected"
    with pytest.raises(ValueError, match="Unknown env name 'testing:pointt'"):
        collect(CollectConfig(env="testing:pointt", episodes=1, out=str(out), image_size=16, logger="none", videos=0))
    assert not (out / "manifest.json").exists()
    # a manifest without episodes (a run that died before its first one) blocks no other env
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"env": "robosuite:Lift", "seed": 0, "episodes": []}))
    summary = collect(CollectConfig(env="testing:point", episodes=1, out=str(out), image_size=16, logger="none",
                                    videos=0, max_steps=3), progress=False)
    assert summary["episodes"] == 1 and read_manifest(out)["env"] == "testing:point"
    run_dir = tmp_path / "run"
    with pytest.raises(ValueError, match="caption"):  # plain demos under --evidence demos: refused after setup
        train(TrainSFTConfig(demos=str(demos), out=str(run_dir), **{**TINY, "evidence": "demos"}), progress=False)
    assert not (run_dir / "train_config.json").exists()
    assert train(TrainSFTConfig(demos=str(demos), out=str(run_dir), **TINY), progress=False)["start_step"] == 0


def test_collect_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="non-empty folder that is not a demo directory .*notes.txt"):
        collect(CollectConfig(env="testing:point", episodes=1, out=str(tmp_path), image_size=16, logger="none",
                              videos=0), progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
