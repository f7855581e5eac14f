"""train-sft --call-coef: call labels from the demos' captions, and the call head learns them."""
import csv
import json

import pytest
import torch
from tensordict import NonTensorStack

from talker_rl import schema
from talker_rl.data import ANNOTATION_FILE, DemoWriter, EvidenceConfig, load_episode, make_sft_buffer, read_manifest
from talker_rl.modules import CallTargetFromCaption, InContextVLA, PromptTransform
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, run

TINY = {"hidden_size": 32, "num_layers": 1, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2,
        "chunk_size": 4, "threads": 1}


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    """Two point-env demos with a caption on every third step (empty in between, as the keyframe gate writes)."""
    plain = tmp_path_factory.mktemp("plain")
    collect(CollectConfig(env="testing:point", episodes=2, out=str(plain), image_size=16, logger="none", videos=0),
            progress=False)
    out = tmp_path_factory.mktemp("annotated")
    writer = DemoWriter(out, env_name="testing:point", seed=0)
    for record in read_manifest(plain)["episodes"]:
        episode = load_episode(plain, record["index"]).clone()
        captions = ["<spatial>the red cube is ahead.</spatial>" if t % 3 == 0 else "" for t in range(episode.shape[0])]
        episode.set(schema.CAPTION_KEY, NonTensorStack(*captions))
        writer.write_episode(record["index"], episode.exclude("episode"))
    writer.consolidate()
    (out / ANNOTATION_FILE).write_text(json.dumps(EvidenceConfig(period=3).to_dict()))
    return out


def test_the_call_label_is_caption_not_empty(annotated):
    policy = InContextVLA(action_dim=4, chunk_size=4, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                          image_patch_size=4, image_grid_size=2, tool_calls=True)
    dataset = make_sft_buffer(annotated, chunk_size=4, action_tokenizer=policy.action_tokenizer, batch_size=64,
                              transforms=[PromptTransform(policy.prompt_builder, scheme="inject-action-only"),
                                          CallTargetFromCaption()])
    batch = dataset.sample()
    captions = list(batch[schema.CAPTION_KEY])
    target = batch[schema.TOOL_CALL_TARGET_KEY]
    assert target.shape == (64, 1) and target.dtype == torch.bool
    assert target.squeeze(-1).tolist() == [c != "" for c in captions]
    assert 0 < int(target.sum()) < 64  # both labels are present
    with pytest.raises(KeyError, match="CallTargetFromCaption: no captions"):
        CallTargetFromCaption()(batch.exclude(schema.CAPTION_KEY))


def test_train_sft_call_coef_trains_the_call_head(annotated, tmp_path):
    summary = run(TrainSFTConfig(demos=str(annotated), out=str(tmp_path / "run"), steps=40, batch_size=16, lr=3e-3,
                                 warmup_steps=2, log_every=1, checkpoint_every=1000, call_coef=1.0, logger="csv",
                                 **TINY), progress=False)
    assert InContextVLA.from_pretrained(summary["policy"]).tool_calls  # the saved policy has the call head
    logs = list((tmp_path / "run" / "logs").rglob("loss_call.csv"))
    assert logs, "loss_call was not logged"
    values = [float(row[1]) for row in csv.reader(logs[0].read_text().splitlines()) if row and row[0] != "step"]
    first, last = sum(values[:5]) / 5, sum(values[-5:]) / 5
    # labels: one step in three calls, so a constant guess has cross-entropy H(1/3) = 0.64; the head reads the step
    assert last < first and last < 0.5, (first, last)
    assert summary["metrics"]["call_accuracy"] > 0.7


def test_call_coef_arguments(annotated, tmp_path):
    with pytest.raises(ValueError, match="call_coef must be >= 0"):
        TrainSFTConfig(demos=str(annotated), call_coef=-1.0)
    with pytest.raises(ValueError, match="needs --evidence demos"):
        TrainSFTConfig(demos=str(annotated), evidence="none", call_coef=1.0)
    with pytest.raises(ValueError, match="needs --evidence demos"):
        TrainSFTConfig(demos=str(annotated), scheme="generate", call_coef=1.0)
    carried = tmp_path / "carried"
    carried.mkdir()
    for path in annotated.iterdir():
        (carried / path.name).symlink_to(path)
    (carried / ANNOTATION_FILE).unlink()
    (carried / ANNOTATION_FILE).write_text(json.dumps(EvidenceConfig(period=3, non_keyframe="carry").to_dict()))
    with pytest.raises(ValueError, match="non_keyframe='carry'"):
        run(TrainSFTConfig(demos=str(carried), out=str(tmp_path / "run"), steps=1, call_coef=1.0, logger="none",
                           **TINY), progress=False)
