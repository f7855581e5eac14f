"""annotate_demos / data-engine --write-to: captioned demos + the complete evidence config, trainable as is."""
import json

import pytest

from talker_rl import schema
from talker_rl.cli import main
from talker_rl.data import (ANNOTATION_FILE, EvidenceConfig, annotate_demos, build_evidence, load_episode,
                            read_annotation, read_manifest)
from talker_rl.scripts.collect import CollectConfig, collect


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(env="testing:point", episodes=2, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def test_write_to_records_every_evidence_field(demos, tmp_path, capsys):
    target = tmp_path / "captioned"
    assert main(["data-engine", "--demos", str(demos), "--write-to", str(target), "--period", "3"]) == 0
    printed = capsys.readouterr().out
    assert "Annotated keyframes" in printed  # the table before the JSON summary
    stored = json.loads((target / ANNOTATION_FILE).read_text())
    assert stored == EvidenceConfig(period=3).to_dict()  # complete: every field, not only the overrides
    assert read_annotation(target) == EvidenceConfig(period=3)
    assert read_manifest(target)["episodes"] == read_manifest(demos)["episodes"]
    captions = list(load_episode(target, 0)[schema.CAPTION_KEY])
    assert captions[0].startswith("<spatial>") and "" in captions
    assert read_annotation(demos) is None  # the source is untouched


def test_write_to_output_trains_in_context_with_no_other_step(demos, tmp_path):
    from talker_rl.evaluation import find_policy_dir, read_evidence_record

    target = tmp_path / "captioned"
    main(["data-engine", "--demos", str(demos), "--write-to", str(target), "--period", "4"])
    out = tmp_path / "run"
    assert main(["train-sft", "--demos", str(target), "--out", str(out), "--steps", "2", "--batch-size", "4",
                 "--chunk-size", "2", "--hidden-size", "32", "--num-layers", "1", "--num-heads", "2",
                 "--image-patch-size", "4", "--image-grid-size", "2", "--logger", "none", "--threads", "1"]) == 0
    record = read_evidence_record(out / "policy")
    assert record["kind"] == "in-context" and record["evidence"] == EvidenceConfig(period=4).to_dict()
    assert read_evidence_record(find_policy_dir(out / "checkpoints" / "step-000000000002")) == record


def test_statistics_only_and_bad_input(demos, tmp_path):
    summary = annotate_demos(demos, None, {"period": 2}, episodes=1)
    assert summary["episodes"] == 1 and summary["target"] is None and summary["evidence"]["period"] == 2
    with pytest.raises(ValueError, match=r"unknown evidence config fields \['periods'\]"):
        annotate_demos(demos, tmp_path / "x", {"periods": 2})
    with pytest.raises(ValueError, match="period must be >= 0"):
        EvidenceConfig(period=-1)
    with pytest.raises(ValueError, match=r"Unknown backend 'gpu'. Available: \['oracle', 'hf'\]"):
        EvidenceConfig(backend="gpu")
    with pytest.raises(ValueError, match="target must differ from source"):
        annotate_demos(demos, demos, {})
    with pytest.raises(FileNotFoundError, match="is not a demo directory"):
        annotate_demos(tmp_path / "nothing", tmp_path / "y", {})
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / ANNOTATION_FILE).write_text("{ broken")
    with pytest.raises(ValueError, match="is corrupt"):
        read_annotation(tmp_path / "bad")


def test_keyframes_fall_on_decision_steps(demos, tmp_path):
    annotate_demos(demos, tmp_path / "h2", {"decision_every": 2, "period": 1})
    for record in read_manifest(tmp_path / "h2")["episodes"]:
        captions = list(load_episode(tmp_path / "h2", record["index"])[schema.CAPTION_KEY])
        assert all(not c for c in captions[1::2])  # odd steps are inside a chunk: nothing injected
        assert all(c.startswith("<spatial>") for c in captions[0::2])  # period 1: every decision
    with pytest.raises(ValueError, match="decision_every must be >= 1"):
        EvidenceConfig(decision_every=0)


def test_schedule_and_centroid_noise_reach_the_pipeline(demos, tmp_path):
    target = tmp_path / "initial"
    assert main(["data-engine", "--demos", str(demos), "--write-to", str(target), "--schedule", "initial",
                 "--centroid-noise-px", "10", "--period", "1"]) == 0
    stored = json.loads((target / ANNOTATION_FILE).read_text())
    assert stored["schedule"] == "initial" and stored["centroid_noise_px"] == 10.0
    assert stored["noise_score_decay_px"] is None
    for record in read_manifest(target)["episodes"]:
        captions = list(load_episode(target, record["index"])[schema.CAPTION_KEY])
        # "initial" overrides period=1: the first decision is the only keyframe
        assert captions[0].startswith("<spatial>") and all(not c for c in captions[1:])
    every = annotate_demos(demos, tmp_path / "every", {"schedule": "every_decision", "period": 0})
    captions = list(load_episode(tmp_path / "every", 0)[schema.CAPTION_KEY])
    assert all(c.startswith("<spatial>") for c in captions) and every["evidence"]["schedule"] == "every_decision"
    noise = [t for t in build_evidence(EvidenceConfig(centroid_noise_px=10.0, noise_score_decay_px=4.0))
             if type(t).__name__ == "CentroidNoise"]
    assert len(noise) == 1 and noise[0].sigma_px == 10.0 and noise[0].score_decay_px == 4.0
    assert not [t for t in build_evidence(EvidenceConfig()) if type(t).__name__ == "CentroidNoise"]


def test_records_without_the_new_fields_load_with_their_defaults(tmp_path):
    old = {k: v for k, v in EvidenceConfig(period=4).to_dict().items()
           if k not in ("schedule", "centroid_noise_px", "noise_score_decay_px", "caption_modality", "caption_frame",
                        "caption_max_verbosity", "redirect_target")}
    (tmp_path / ANNOTATION_FILE).write_text(json.dumps(old))
    loaded = read_annotation(tmp_path)
    assert loaded == EvidenceConfig(period=4)
    assert (loaded.schedule, loaded.centroid_noise_px, loaded.noise_score_decay_px) == (None, 0.0, None)
    assert (loaded.caption_modality, loaded.caption_frame, loaded.caption_max_verbosity) == ("any", "any", 4)
    assert loaded.redirect_target == 0


def _lift_like_tuple():
    from talker_rl.captions import EvidenceTuple, GripperEvidence, ObjectEvidence

    # gripper at (40, 30), cube at (46, 52): the cube is 6 px right of and 22 px below the gripper
    return EvidenceTuple.build(grippers=[GripperEvidence((40.0, 30.0), depth=0.6, open=True)],
                               objects=[ObjectEvidence("cube", (46.0, 52.0), depth=0.75)], image_size=84)


def test_caption_axes_restricted_to_offsets_from_the_gripper():
    import re

    engine = build_evidence(EvidenceConfig(caption_modality="relative", caption_frame="egocentric",
                                           caption_max_verbosity=1))[-1].engine
    pool = engine.pool(_lift_like_tuple())
    assert len(pool) >= 8
    for caption in pool:
        numbers = {int(float(n)) for n in re.findall(r"\d+(?:\.\d+)?", caption)}
        # every realisation states both offsets, never the absolute coordinates or a second object
        assert {6, 22} <= numbers and not numbers & {40, 30, 46, 52}, caption
    default = build_evidence(EvidenceConfig())[-1].engine.pool(_lift_like_tuple())
    # the unrestricted renderer also states absolute coordinates and purely qualitative captions
    assert any("40" in c for c in default)
    assert any(not re.search(r"\d", c) for c in default)


@pytest.mark.parametrize("fields, message", [
    ({"caption_modality": "offset"}, r"Unknown caption_modality 'offset'. Available: \['any', 'absolute', "
                                     r"'relative', 'qualitative'\]"),
    ({"caption_frame": "gripper"}, r"Unknown caption_frame 'gripper'. Available: \['any', 'egocentric'"),
    ({"caption_max_verbosity": 0}, r"caption_max_verbosity must be an integer in 1..4 .* got 0"),
    ({"caption_max_verbosity": 2.5}, r"caption_max_verbosity must be an integer in 1..4 .* got 2.5"),
])
def test_bad_caption_axes(fields, message):
    with pytest.raises(ValueError, match=message):
        EvidenceConfig(**fields)


@pytest.mark.parametrize("fields, message", [
    ({"schedule": "sometimes"}, r"Unknown schedule 'sometimes'. Available: \['initial', 'gripper_change', "
                                r"'periodic', 'every_decision'\]"),
    ({"schedule": "periodic", "period": 0}, r"schedule 'periodic' needs period >= 1 .* got period=0; pass --period"),
    ({"centroid_noise_px": -2.0}, r"centroid_noise_px must be a number of pixels >= 0 .* got -2.0"),
    ({"noise_score_decay_px": 0.0}, r"noise_score_decay_px must be a number of pixels > 0, or None .* got 0.0"),
])
def test_bad_schedule_and_noise(fields, message):
    with pytest.raises(ValueError, match=message):
        EvidenceConfig(**fields)
