"""eval --device: the policy's forwards run on the device, the envs stay on the CPU; a device this machine lacks is refused."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from talker_rl.evaluation import EvalPolicy
from talker_rl.scripts.evaluate import EvalConfig, evaluate


class _Chunk(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(2.0))

    def forward(self, state):
        self.seen = state.device
        return (state * self.scale).unsqueeze(-2).expand(*state.shape[:-1], 3, state.shape[-1])


def test_eval_policy_runs_on_its_device_and_returns_cpu_chunks():
    module = _Chunk()
    actor = TensorDictModule(module, in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")])
    wrapped = EvalPolicy(actor, caption_mode="empty", execute=2, device="cpu")
    out = wrapped(TensorDict({("observation", "state"): torch.tensor([[1.0, -2.0], [0.5, 0.0]])}, batch_size=[2]))
    assert module.seen == torch.device("cpu") and wrapped.device == torch.device("cpu")
    assert out["vla_action", "chunk"].device == torch.device("cpu")
    assert out["vla_action", "chunk"].tolist() == [[[2.0, -4.0], [2.0, -4.0]], [[1.0, 0.0], [1.0, 0.0]]]


def test_bad_device_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="device='tpu' is not a device"):
        evaluate(tmp_path / "no-checkpoint", device="tpu")
    with pytest.raises(ValueError, match=r"--device='tpu' is not a device: pass auto"):
        EvalConfig(policy="x", device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device='cuda' but this machine has no CUDA device"):
            EvalConfig(policy="x", device="cuda")
    assert EvalConfig(policy="x", device="cpu").device == "cpu"
