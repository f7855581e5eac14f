"""GRPO under torchrun (2 gloo ranks, forked or spawned): the sharded update equals one process; an end-to-end run.

Tolerance of the update comparison: every rank holds the same decisions and
minibatch order and computes the loss of its half of each minibatch weighted
by its share of the rows, so the all-reduced gradient is the whole
minibatch's up to the order of the floating-point sums: ``atol=1e-6`` on the
weights after the steps of one update.
"""
import json
import os
import socket
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from talker_rl.distributed import DistributedContext, LossForDDP, init_distributed
from talker_rl.evaluation import save_policy
from talker_rl.modules import InContextVLA
from talker_rl.objectives import GRPOLoss
from talker_rl.rl import grpo_update

pytestmark = pytest.mark.skipif(
    sys.platform == "win32" or not torch.distributed.is_available(), reason="needs fork and torch.distributed (gloo)"
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _environ(rank: int, world: int, port: int) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))


def _fork(fn, args, world: int = 2, start_method: str = "fork") -> None:
    torch.multiprocessing.start_processes(fn, args=(world, _free_port(), *args), nprocs=world,
                                          start_method=start_method)


def _actor():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Unflatten(-1, (2, 2)))  # 2 tokens of 2 choices
    return TensorDictModule(net, ["obs"], [("vla_action", "logits")])


def _decisions() -> TensorDict:
    torch.manual_seed(1)
    n = 6  # 3 groups of 2 one-decision trajectories
    return TensorDict({
        "obs": torch.randn(n, 3), "vla_action": {"tokens": torch.randint(2, (n, 2)), "log_probs": torch.full((n, 2), -0.7)},
        "group_id": torch.arange(n).div(2, rounding_mode="floor").unsqueeze(-1),
        "collector": {"traj_ids": torch.arange(n)}, "next": {"reward": torch.tensor([[1.], [0.], [0.], [1.], [1.], [0.]])},
    }, batch_size=[n])


def _update(ctx, ddp=None, actor=None):
    actor = actor or _actor()
    loss = GRPOLoss(actor, beta=0.05)
    if ctx.enabled:
        ddp = torch.nn.parallel.DistributedDataParallel(LossForDDP(loss), find_unused_parameters=True,
                                                        broadcast_buffers=False)
    optimizer = torch.optim.AdamW(actor.parameters(), lr=0.05)
    metrics = grpo_update(loss, optimizer, _decisions(), epochs=2, batch_size=4,
                          generator=torch.Generator().manual_seed(0), distributed=ctx, ddp_module=ddp)
    return actor, metrics


def _update_worker(rank, world, port, results):
    # a forked child must not enter the OpenMP pool its parent started (GOMP hangs after a fork: seen under
    # pytest-xdist, whose worker had run multi-threaded tests before)
    torch.set_num_threads(1)
    _environ(rank, world, port)
    ctx = init_distributed("cpu")
    try:
        actor, metrics = _update(ctx)
        torch.save({"state": actor.state_dict(), "metrics": metrics}, Path(results) / f"rank{rank}.pt")
    finally:
        ctx.close()


def test_two_ranks_update_like_one_process(tmp_path):
    single, metrics = _update(DistributedContext())
    assert metrics["optim_steps"] == 4  # 2 epochs of a 4-row and a 2-row minibatch
    _fork(_update_worker, (str(tmp_path),))
    for rank in (0, 1):
        got = torch.load(tmp_path / f"rank{rank}.pt")
        for name, value in single.state_dict().items():
            torch.testing.assert_close(got["state"][name], value, rtol=0, atol=1e-6, msg=name)
        assert got["metrics"]["optim_steps"] == 4
        assert got["metrics"]["grad_norm"] == pytest.approx(metrics["grad_norm"], abs=1e-6)
    with pytest.raises(ValueError, match="distributed has world size 2 but ddp_module is None"):
        grpo_update(GRPOLoss(_actor()), torch.optim.SGD(_actor().parameters(), lr=0.1), _decisions(),
                    distributed=DistributedContext(world_size=2))


# -- an end-to-end train-grpo run on 2 ranks ------------------------------------------------------------
FAST = {"env": "testing:point", "group_size": 2, "max_steps": 4, "batch_size": 4, "lr": 1e-3, "threads": 1,
        "device": "cpu"}


def _grpo_worker(rank, world, port, config, results):
    from talker_rl.scripts.train_grpo import TrainGRPOConfig, run

    torch.set_num_threads(1)  # forked: see _update_worker
    _environ(rank, world, port)
    summary = run(TrainGRPOConfig(**config), progress=False)
    Path(results, f"rank{rank}.json").write_text(json.dumps({k: summary[k] for k in (
        "rank", "world_size", "checkpoint", "history")}))


@pytest.mark.slow  # ~60 s on 2 shared cores (one process alone ~19 s): the only end-to-end proof of GRPO under torchrun
def test_train_grpo_on_two_ranks(tmp_path):
    # spawned, not forked: the ranks render, and an EGL context the test process made before a fork hangs the child
    torch.manual_seed(0)
    init = tmp_path / "sft"
    save_policy(InContextVLA(action_dim=4, chunk_size=2, num_bins=16, state_dim=4, hidden_size=32, num_layers=1,
                             num_heads=2, image_patch_size=8, image_grid_size=2),
                init, {"kind": "bc", "evidence": None, "env": "testing:point", "image_size": [16, 16]})
    config = dict(FAST, init=str(init), out=str(tmp_path / "run"), iterations=1, groups_per_iteration=2,
                  logger="csv")
    _fork(_grpo_worker, (config, str(tmp_path)), start_method="spawn")
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    # the update saw both ranks' groups: the same gathered metrics on every rank, 2 groups x 2 episodes
    assert ranks[0]["history"] == ranks[1]["history"] and len(ranks[0]["history"]) == 1
    assert ranks[0]["history"][0]["optim_steps"] >= 1
    assert ranks[0]["checkpoint"].endswith("step-000000000001") and ranks[1]["checkpoint"] is None
    csvs = list((tmp_path / "run" / "logs").rglob("success_rate.csv"))
    assert len(csvs) == 1 and len(csvs[0].read_text().splitlines()) == 1  # rank 0 alone logged, once per iteration
    # a group count the ranks cannot split is refused with the fix
    with pytest.raises(Exception, match=r"--groups-per-iteration 3 must be a multiple of the world size 2"):
        _fork(_grpo_worker, (dict(config, groups_per_iteration=3, out=str(tmp_path / "odd")), str(tmp_path)))
