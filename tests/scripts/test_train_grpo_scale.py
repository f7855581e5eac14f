"""train-grpo: --device validation and the torchrun variables (2-rank runs: tests/distributed)."""
import pytest
import torch

from talker_rl.scripts.train_grpo import TrainGRPOConfig, run


def test_a_device_this_machine_lacks_is_refused(tmp_path):
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"--device='cuda' but this machine has no CUDA device: pass --device=cpu"):
            TrainGRPOConfig(init=str(tmp_path), device="cuda")
    with pytest.raises(ValueError, match=r"--device='gpu0' is not a device"):
        TrainGRPOConfig(init=str(tmp_path), device="gpu0")
    assert TrainGRPOConfig(init=str(tmp_path), device="cpu").device == "cpu"


def test_incomplete_torchrun_variables_are_refused_before_anything_is_written(tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("RANK", raising=False)
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    with pytest.raises(ValueError, match=r"torchrun variables incomplete: WORLD_SIZE is set but RANK, LOCAL_RANK are not"):
        run(TrainGRPOConfig(init=str(tmp_path / "missing"), out=str(tmp_path / "out"), device="cpu"), progress=False)
    assert not (tmp_path / "out").exists()
