"""resolve_device / autocast_dtype: the parsing and every documented refusal."""
import pytest
import torch

from talker_rl._device import autocast_dtype, resolve_device


def test_resolve_device_parses_specs():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device(None).type == expected


def test_resolve_device_refuses_bad_specs():
    with pytest.raises(ValueError, match=r"--device='tpu' is not a device: pass auto"):
        resolve_device("tpu", argument="--device")
    with pytest.raises(ValueError, match=r"device='gpu0' is not a device"):
        resolve_device("gpu0")
    with pytest.raises(TypeError, match=r"device must be a string or a torch.device, got int"):
        resolve_device(0)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_resolve_device_refuses_missing_cuda():
    with pytest.raises(ValueError, match=r"device='cuda:1' but this machine has no CUDA device: pass device=cpu"):
        resolve_device("cuda:1")


def test_autocast_dtype_choices():
    cpu = torch.device("cpu")
    assert autocast_dtype(cpu, "fp32") is None
    assert autocast_dtype(cpu, "auto") is None
    assert autocast_dtype(cpu, "bf16") is torch.bfloat16
    with pytest.raises(ValueError, match=r"precision='fp16' needs a CUDA device, got cpu: pass bf16 or fp32"):
        autocast_dtype(cpu, "fp16")
    with pytest.raises(ValueError, match=r"precision='half' is not one of auto, fp32, bf16, fp16"):
        autocast_dtype(cpu, "half")
