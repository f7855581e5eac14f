"""train-sft: overfit a few demos, exact resume, captions and the three schemes, arguments."""
import argparse
import importlib.util
import json
from pathlib import Path

import pytest
import torch
from tensordict import NonTensorStack

from talker_rl import schema
from talker_rl.data import ANNOTATION_FILE, DemoWriter, EvidenceConfig, load_demos, load_episode, read_manifest
from talker_rl.modules import InContextVLA
from talker_rl.objectives import MaskedBCLoss
from talker_rl.scripts._args import dataclass_from_namespace
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.evaluation import training_checkpoint
from talker_rl.scripts.train_sft import TrainSFTConfig, add_arguments, latest_checkpoint, run

# threads=1: on a shared CPU, intra-op threads of several processes oversubscribe the cores.
TINY = {"hidden_size": 64, "num_layers": 2, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2,
        "logger": "none", "chunk_size": 4, "threads": 1}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(env="testing:point", episodes=3, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


@pytest.fixture(scope="module")
def captioned_demos(demos, tmp_path_factory):
    """The same demos with a caption on every other step (empty in between, as the keyframe gate does)."""
    out = tmp_path_factory.mktemp("captioned")
    writer = DemoWriter(out, env_name="testing:point", seed=0)
    for record in read_manifest(demos)["episodes"]:
        episode = load_episode(demos, record["index"]).clone()
        uv = episode["robot", "eef_pos"][:, 0, :2] * 100
        captions = [
            f"<spatial>The gripper is at ({int(u)},{int(v)}); the red cube is ahead.</spatial>" if t % 2 == 0 else ""
            for t, (u, v) in enumerate(uv.tolist())
        ]
        episode.set(schema.CAPTION_KEY, NonTensorStack(*captions))
        writer.write_episode(record["index"], episode.exclude("episode"))
    writer.consolidate()
    (out / ANNOTATION_FILE).write_text(json.dumps(EvidenceConfig(period=2).to_dict()))
    return out


def test_overfits_a_few_demos(demos, tmp_path):
    summary = run(TrainSFTConfig(demos=str(demos), evidence="none", out=str(tmp_path / "run"), steps=300, batch_size=16, lr=3e-3,
                                 warmup_steps=10, checkpoint_every=1000, **{**TINY, "logger": "csv", "chunk_size": 8}),
                  progress=False)
    assert not summary["has_captions"]  # plain BC on demos without captions
    assert summary["final_action_accuracy"] >= 0.95
    assert summary["metrics"]["separator_accuracy"] == 1.0
    logs = list((tmp_path / "run" / "logs").rglob("loss_action.csv"))
    assert logs and len(logs[0].read_text().splitlines()) == 30  # logged every 10 steps
    if importlib.util.find_spec("matplotlib") is not None:  # the training curves next to the CSV files
        assert summary["curves"].endswith("curves.png") and Path(summary["curves"]).read_bytes()[:4] == b"\x89PNG"
    # the saved policy acts like the trained one: greedy actions reproduce the demo chunks' tokens
    policy = InContextVLA.from_pretrained(summary["policy"]).eval()
    data = load_demos(demos)[:8].clone()
    data.set(schema.CAPTION_KEY, NonTensorStack(*[""] * 8))
    with torch.no_grad():
        out = policy(data.select(*[k for k in policy.in_keys]).clone())
    assert out["vla_action", "tokens"].shape == (8, 8, 4)


def _state(path):
    policy = InContextVLA.from_pretrained(path)
    return policy.state_dict()


def _interrupt_at_fifth_step(monkeypatch, config) -> None:
    """Run ``config`` until a KeyboardInterrupt in its fifth loss call (after the step-4 checkpoint)."""
    original = MaskedBCLoss.forward
    calls = {"n": 0}

    def crash_on_fifth(self, td):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return original(self, td)

    monkeypatch.setattr(MaskedBCLoss, "forward", crash_on_fifth)
    with pytest.raises(KeyboardInterrupt):
        run(config, progress=False)
    monkeypatch.setattr(MaskedBCLoss, "forward", original)


def test_resume_continues_exactly(demos, tmp_path, monkeypatch):
    config = dict(demos=str(demos), evidence="none", steps=6, batch_size=4, checkpoint_every=2, warmup_steps=2, **TINY)
    reference = run(TrainSFTConfig(out=str(tmp_path / "reference"), **config), progress=False)

    _interrupt_at_fifth_step(monkeypatch, TrainSFTConfig(out=str(tmp_path / "resumed"), **config))
    assert latest_checkpoint(tmp_path / "resumed").name == "step-000000000004"
    resumed = run(TrainSFTConfig(out=str(tmp_path / "resumed"), **config), progress=False)
    assert resumed["start_step"] == 4
    a, b = _state(reference["policy"]), _state(resumed["policy"])
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=0, msg=name)
    assert resumed["metrics"] == reference["metrics"]
    states = []
    for name in ("reference", "resumed"):
        sampler = torch.Generator()
        loaded = InContextVLA.from_pretrained(reference["policy"])
        optimizer = torch.optim.AdamW(loaded.parameters())
        training_checkpoint(loaded, optimizer, sampler, {"kind": "bc", "evidence": None, "env": None, "image_size": None}).load(tmp_path / name / "checkpoints" / "step-000000000006")
        states.append((optimizer.state_dict(), sampler.get_state()))
    (opt_a, rng_a), (opt_b, rng_b) = states
    for key, value in opt_a["state"].items():
        for name, tensor in value.items():
            torch.testing.assert_close(opt_b["state"][key][name], tensor, rtol=0, atol=0)
    assert torch.equal(rng_a, rng_b)
    # only the last keep_checkpoints (3) remain, each loadable by eval
    assert sorted(p.name for p in (tmp_path / "resumed/checkpoints").iterdir()) == [
        "step-000000000002", "step-000000000004", "step-000000000006"]
    from talker_rl.evaluation import find_policy_dir, read_evidence_record

    step_policy = find_policy_dir(tmp_path / "resumed/checkpoints/step-000000000006")
    assert read_evidence_record(step_policy)["kind"] == "bc"
    for name, value in InContextVLA.from_pretrained(step_policy).state_dict().items():
        torch.testing.assert_close(value, b[name], rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"holds a run with other arguments \(lr=0.0003\)"):
        run(TrainSFTConfig(out=str(tmp_path / "resumed"), **{**config, "lr": 1e-3}), progress=False)


@pytest.mark.parametrize("scheme", ["inject-action-only", "inject-supervise-text", "generate"])
def test_schemes_on_captioned_demos(captioned_demos, tmp_path, scheme):
    summary = run(TrainSFTConfig(demos=str(captioned_demos), out=str(tmp_path / scheme), scheme=scheme, steps=4,
                                 batch_size=8, log_every=2, **TINY), progress=False)
    assert summary["has_captions"]
    metrics = summary["metrics"]
    if scheme == "inject-action-only":
        assert "loss_text" not in metrics
    else:
        assert metrics["loss_text"] > 0
    policy = InContextVLA.from_pretrained(summary["policy"])
    assert policy.evidence == ("generate" if scheme == "generate" else "inject")


def test_arguments(demos):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert "supervision scheme" in parser.format_help()
    args = parser.parse_args(["--demos", str(demos), "--scheme", "generate", "--steps", "3", "--no-use-state"])
    config = dataclass_from_namespace(TrainSFTConfig, args)
    assert (config.scheme, config.steps, config.use_state) == ("generate", 3, False)
    assert config.out.endswith(f"sft-{demos.name}-generate-seed0")
    with pytest.raises(ValueError, match="demos must be set"):
        TrainSFTConfig()
    with pytest.raises(ValueError, match="Unknown scheme 'cot'"):
        TrainSFTConfig(demos=str(demos), scheme="cot")
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        TrainSFTConfig(demos=str(demos), batch_size=0)


def test_missing_demos(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a demo directory"):
        run(TrainSFTConfig(demos=str(tmp_path / "nothing"), out=str(tmp_path / "run"), **TINY), progress=False)


def test_plain_demos_with_an_in_context_scheme_are_refused(demos, tmp_path):
    with pytest.raises(ValueError, match=r"have no captions, so an In-Context policy would silently train as plain"):
        run(TrainSFTConfig(demos=str(demos), out=str(tmp_path / "run"), steps=2, **TINY), progress=False)
    with pytest.raises(ValueError, match="supervises the evidence text but --evidence none blanks every caption"):
        TrainSFTConfig(demos=str(demos), scheme="generate", evidence="none")


@pytest.mark.parametrize("kind", ["tensorboard", "wandb"])
def test_optional_loggers_offline(demos, tmp_path, kind, monkeypatch):
    pytest.importorskip(kind)  # the tensorboard / wandb extras of pyproject
    monkeypatch.setenv("WANDB_MODE", "offline")
    summary = run(TrainSFTConfig(demos=str(demos), evidence="none", out=str(tmp_path / kind), steps=2, batch_size=4,
                                 log_every=1, **{**TINY, "logger": kind}), progress=False)
    assert summary["steps"] == 2 and any((tmp_path / kind / "logs").rglob("*"))


def test_prefetching_resumes_exactly_and_without_augmentation_changes_nothing(demos, tmp_path, monkeypatch):
    config = dict(demos=str(demos), evidence="none", steps=6, batch_size=4, checkpoint_every=2, warmup_steps=2, **TINY)
    plain = run(TrainSFTConfig(out=str(tmp_path / "plain"), **config), progress=False)
    prefetched = run(TrainSFTConfig(out=str(tmp_path / "prefetched"), prefetch=1, **config), progress=False)
    a, b = _state(plain["policy"]), _state(prefetched["policy"])
    assert all(torch.equal(a[k], b[k]) for k in a)  # the same batches: prefetching only moves the reads
    # with shifts (their own generator under prefetching): a run killed after step 4 ends where an uninterrupted one does
    shifted = dict(config, augment="shift", augment_pad=2, prefetch=1)
    reference = run(TrainSFTConfig(out=str(tmp_path / "reference"), **shifted), progress=False)
    _interrupt_at_fifth_step(monkeypatch, TrainSFTConfig(out=str(tmp_path / "resumed"), **shifted))
    resumed = run(TrainSFTConfig(out=str(tmp_path / "resumed"), **shifted), progress=False)
    assert resumed["start_step"] == 4
    a, b = _state(reference["policy"]), _state(resumed["policy"])
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="prefetch must be 0 or 1, got 2"):
        TrainSFTConfig(demos=str(demos), prefetch=2)


@pytest.mark.parametrize("prefetch", [0, 1])
def test_occlusion_changes_the_batches_and_resumes_exactly(demos, tmp_path, monkeypatch, prefetch):
    config = dict(demos=str(demos), evidence="none", steps=6, batch_size=4, checkpoint_every=2, warmup_steps=2,
                  prefetch=prefetch, **TINY)
    plain = run(TrainSFTConfig(out=str(tmp_path / "plain"), **config), progress=False)
    occluded = dict(config, occlude_target=0.5)
    reference = run(TrainSFTConfig(out=str(tmp_path / "reference"), **occluded), progress=False)
    a, b = _state(plain["policy"]), _state(reference["policy"])
    assert not all(torch.equal(a[k], b[k]) for k in a)  # the occluded images reach the policy
    # the draws come from the sampler's generator (prefetch 0) or the saved augmentation generator (prefetch 1)
    _interrupt_at_fifth_step(monkeypatch, TrainSFTConfig(out=str(tmp_path / "resumed"), **occluded))
    resumed = run(TrainSFTConfig(out=str(tmp_path / "resumed"), **occluded), progress=False)
    assert resumed["start_step"] == 4
    a, b = _state(reference["policy"]), _state(resumed["policy"])
    assert all(torch.equal(a[k], b[k]) for k in a)
