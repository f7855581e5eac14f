"""train-sft at scale, in one process: gradient accumulation, --device, --precision, exact token weights."""
import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from talker_rl.distributed import DistributedContext, init_distributed, token_counts, token_weights
from talker_rl.evaluation import training_checkpoint
from talker_rl.modules import InContextVLA, PromptTransform
from talker_rl.objectives import MaskedBCLoss
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, run

TINY = {"hidden_size": 32, "num_layers": 1, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2,
        "chunk_size": 4, "threads": 1, "evidence": "none", "warmup_steps": 2, "lr": 3e-3, "logger": "none",
        "device": "cpu"}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(env="testing:point", episodes=3, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def _weights(summary) -> dict:
    return InContextVLA.from_pretrained(summary["policy"]).state_dict()


def test_two_micro_batches_equal_one_batch(demos, tmp_path):
    # batch 8 in 2 micro-batches of 4 == batch 8 at once: the same rows, token-weighted sums of the gradients
    config = dict(demos=str(demos), steps=3, batch_size=8, **TINY)
    whole = run(TrainSFTConfig(out=str(tmp_path / "whole"), **config), progress=False)
    accumulated = run(TrainSFTConfig(out=str(tmp_path / "accum"), grad_accum_steps=2, **config), progress=False)
    a, b = _weights(whole), _weights(accumulated)
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=1e-5, msg=name)
    assert accumulated["metrics"]["loss_action"] == pytest.approx(whole["metrics"]["loss_action"], abs=1e-6)
    assert accumulated["world_size"] == 1 and accumulated["device"] == "cpu"


def test_bf16_autocast_trains_on_cpu(demos, tmp_path):
    summary = run(TrainSFTConfig(demos=str(demos), out=str(tmp_path / "bf16"), steps=2, batch_size=4,
                                 precision="bf16", **TINY), progress=False)
    fp32 = run(TrainSFTConfig(demos=str(demos), out=str(tmp_path / "fp32"), steps=2, batch_size=4, **TINY),
               progress=False)
    loss = summary["metrics"]["loss_action"]
    assert torch.isfinite(torch.tensor(loss)) and loss != fp32["metrics"]["loss_action"]  # bf16 really ran
    assert loss == pytest.approx(fp32["metrics"]["loss_action"], rel=0.05)


def test_bad_device_precision_and_batch_arguments(demos, tmp_path):
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"--device='cuda' but this machine has no CUDA device: pass --device=cpu"):
            TrainSFTConfig(demos=str(demos), device="cuda")
        with pytest.raises(ValueError, match=r"--precision fp16 on --device cpu: .*needs a CUDA device.*pass bf16 or fp32"):
            TrainSFTConfig(demos=str(demos), device="cpu", precision="fp16")
    with pytest.raises(ValueError, match=r"--device='tpu' is not a device"):
        TrainSFTConfig(demos=str(demos), device="tpu")
    with pytest.raises(ValueError, match=r"batch_size=6 is not a multiple of grad_accum_steps=4"):
        TrainSFTConfig(demos=str(demos), batch_size=6, grad_accum_steps=4)
    with pytest.raises(ValueError, match=r"grad_accum_steps must be >= 1, got 0"):
        TrainSFTConfig(demos=str(demos), grad_accum_steps=0)


def test_torchrun_variables_are_checked():
    with pytest.raises(ValueError, match=r"RANK is set but WORLD_SIZE, LOCAL_RANK are not"):
        init_distributed("cpu", environ={"RANK": "0"})
    with pytest.raises(ValueError, match=r"inconsistent torchrun variables RANK=2, WORLD_SIZE=2"):
        init_distributed("cpu", environ={"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"})
    with pytest.raises(ValueError, match=r"WORLD_SIZE='two' is not an integer"):
        init_distributed("cpu", environ={"RANK": "0", "WORLD_SIZE": "two", "LOCAL_RANK": "0"})
    single = init_distributed("cpu", environ={"RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0"})
    assert (single.enabled, single.is_main, single.backend) == (False, True, None)  # torchrun with 1 process


def test_token_counts_match_the_loss_and_weights_give_the_global_mean():
    torch.manual_seed(0)
    policy = InContextVLA(action_dim=2, chunk_size=2, hidden_size=32, num_layers=1, num_heads=2,
                          image_patch_size=4, image_grid_size=2)
    td = TensorDict({
        "observation": {"image": torch.randint(0, 255, (4, 3, 16, 16), dtype=torch.uint8)},
        "language_instruction": NonTensorStack(*["lift the cube"] * 4),
        "caption": NonTensorStack("<spatial>cube at (3,4)</spatial>", "", "<spatial>cube left</spatial>", ""),
        "vla_action": {"tokens": torch.randint(256, (4, 2, 2))},
        "action_is_pad": torch.tensor([[False, False], [False, True], [True, True], [False, False]]),
    }, batch_size=[4])
    td = PromptTransform(policy.prompt_builder, scheme="inject-supervise-text")(td)
    loss = MaskedBCLoss(policy, scheme="inject-supervise-text")
    out = loss(td)
    counts = token_counts(loss, td)
    assert int(counts["loss_action"]) == int(out["num_action_tokens"]) == 4 + 2 + 0 + 4 + 4  # + 4 separators
    assert int(counts["loss_text"]) == int(out["num_text_tokens"]) > 0
    # the weighted halves add up to the whole batch's token means (what DDP / accumulation then sum)
    halves = [td[:2], td[2:]]
    weights = token_weights([token_counts(loss, h) for h in halves], DistributedContext())
    for term in ("loss_action", "loss_text"):
        combined = sum(w[term] * loss(h)[term] for w, h in zip(weights, halves))
        torch.testing.assert_close(combined, out[term], rtol=1e-6, atol=1e-6)
    assert abs(weights[0]["loss_action"] - (6 + 2) / 14) < 1e-12  # rows 0-1: 4 + 2 action tokens, 2 separators


def test_checkpoints_load_on_another_device(tmp_path):
    # a checkpoint written on a GPU holds CUDA RNG states and CUDA tensors; on a CPU machine both are mapped
    from talker_rl.evaluation import checkpoint_rotation
    from talker_rl.evaluation._checkpoint import load_latest_intact

    policy = InContextVLA(action_dim=2, chunk_size=1, hidden_size=32, num_layers=1, num_heads=2)
    record = {"kind": "bc", "evidence": None, "env": None, "image_size": None}
    saver = training_checkpoint(policy, torch.optim.AdamW(policy.parameters()), torch.Generator(), record)
    checkpoint_rotation(tmp_path, 1).save(saver, step=1, metadata={"step": 1})
    assert load_latest_intact(saver, tmp_path, map_location=torch.device("cpu")).name == "step-000000000001"
    rng = saver.components["rng"]
    rng = getattr(rng, "component", rng)  # torchrl keeps the registered object in a record
    torch.manual_seed(123)
    expected = torch.rand(1)
    torch.manual_seed(123)
    state = {**rng.state_dict(), "torch_cuda": [torch.zeros(16, dtype=torch.uint8)]}  # as saved on a GPU machine
    torch.manual_seed(0)
    rng.load_state_dict(state)  # restores the CPU state; no "CUDA is unavailable" error on a CPU machine
    if not torch.cuda.is_available():
        assert torch.equal(torch.rand(1), expected)


def test_torchrun_only_arguments_are_refused_before_any_collective(demos, tmp_path):
    from talker_rl.scripts.train_sft import _run

    two_ranks = DistributedContext(rank=0, world_size=2)  # checks that run before the process group is used
    config = TrainSFTConfig(demos=str(demos), out=str(tmp_path / "run"), batch_size=6, grad_accum_steps=2, **TINY)
    with pytest.raises(ValueError, match=r"--batch-size 6 is the global batch.*multiple of world size 2 x "
                                         r"--grad-accum-steps 2 = 4; pass e.g. --batch-size 8"):
        _run(config, two_ranks, progress=False, progress_position=0)
    config = TrainSFTConfig(demos=str(demos), out=str(tmp_path / "run"), batch_size=8, prefetch=1, **TINY)
    with pytest.raises(ValueError, match=r"--prefetch 1 under torchrun \(world size 2\).*pass --prefetch 0"):
        _run(config, two_ranks, progress=False, progress_position=0)
    assert not (tmp_path / "run").exists()  # nothing written


def test_sharded_sampling_refuses_what_would_desynchronise_the_ranks(demos):
    from torchrl.data.vla import UniformActionTokenizer

    from talker_rl.data import RandomShift, make_sft_buffer

    tokenizer = UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4)
    generator = torch.Generator().manual_seed(0)
    kwargs = dict(chunk_size=2, captions="none", batch_size=4, action_tokenizer=tokenizer)
    with pytest.raises(ValueError, match="prefetch=1 cannot be sharded over 2 ranks"):
        make_sft_buffer(demos, prefetch=1, **kwargs).shard(0, 2)
    shared = make_sft_buffer(demos, generator=generator, augment=RandomShift(2, generator=generator), **kwargs)
    with pytest.raises(ValueError, match="drawing from the sampler's generator cannot be sharded"):
        shared.shard(1, 2)
    with pytest.raises(ValueError, match=r"batch_size=4 is not a multiple of 3"):
        make_sft_buffer(demos, **kwargs).shard(0, 3)
    # the two shards of a global batch are the halves of the one-process batch, image shifts aside
    whole = make_sft_buffer(demos, generator=torch.Generator().manual_seed(5), **kwargs).sample()
    halves = [make_sft_buffer(demos, generator=torch.Generator().manual_seed(5), **kwargs).shard(r, 2).sample()
              for r in (0, 1)]
    assert torch.equal(torch.cat([h["index"] for h in halves]), whole["index"])
    assert torch.equal(torch.cat([h["vla_action", "tokens"] for h in halves]), whole["vla_action", "tokens"])
    assert torch.equal(torch.cat([h["observation", "image"] for h in halves]), whole["observation", "image"])


def test_an_fp16_gradient_scaler_round_trips_in_the_checkpoint(tmp_path):
    from talker_rl.evaluation import checkpoint_rotation

    policy = InContextVLA(action_dim=2, chunk_size=1, hidden_size=32, num_layers=1, num_heads=2)
    record = {"kind": "bc", "evidence": None, "env": None, "image_size": None}
    scaler = torch.amp.GradScaler("cpu", init_scale=1024.0)
    scaler.scale(torch.ones(()))  # creates its scale tensor, as the first backward does
    scaler.update(512.0)
    saver = training_checkpoint(policy, torch.optim.AdamW(policy.parameters()), torch.Generator(), record)
    saver.register("grad_scaler", scaler)  # as train-sft --precision fp16 does
    path = checkpoint_rotation(tmp_path, 1).save(saver, step=1, metadata={"step": 1})
    again = torch.amp.GradScaler("cpu", init_scale=1.0)
    loader = training_checkpoint(policy, torch.optim.AdamW(policy.parameters()), torch.Generator(), record)
    loader.register("grad_scaler", again)
    loader.load(path)
    assert again.get_scale() == 512.0


def test_a_run_stored_before_the_scale_out_arguments_resumes(demos, tmp_path):
    import json

    config = dict(demos=str(demos), batch_size=4, checkpoint_every=2, **TINY)
    run(TrainSFTConfig(out=str(tmp_path / "run"), steps=2, **config), progress=False)
    path = tmp_path / "run" / "train_config.json"
    stored = json.loads(path.read_text())
    for name in ("device", "precision", "grad_accum_steps"):  # as written by train-sft before they existed
        del stored[name]
    path.write_text(json.dumps(stored))
    resumed = run(TrainSFTConfig(out=str(tmp_path / "run"), steps=3, grad_accum_steps=2, **config), progress=False)
    assert resumed["start_step"] == 2
    with pytest.raises(ValueError, match=r"holds a run with other arguments \(precision='auto'\)"):
        run(TrainSFTConfig(out=str(tmp_path / "run"), steps=4, **{**config, "precision": "bf16"}), progress=False)
