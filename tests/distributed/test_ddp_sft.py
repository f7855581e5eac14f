"""train-sft under torchrun: 2 gloo processes vs 1, rank-0-only writes, resume with another world size.

The processes are forked (``torch.multiprocessing.start_processes``, start
method ``fork``) with the variables torchrun sets (RANK, WORLD_SIZE,
LOCAL_RANK, MASTER_ADDR, MASTER_PORT), so ``run`` joins a real gloo process
group exactly as under ``torchrun --nproc_per_node 2``; forking skips the
imports (seconds on a loaded CPU).

Tolerance: 2 ranks and 1 process train on the same global batches (every rank
draws the global batch, keeps its half) and the per-term token weights make
the averaged gradient that of the whole batch's token mean, so the only
difference is the order of the floating-point sums (each rank reduces its own
half, gloo adds the halves). After 3 AdamW steps the weights agree to
``atol=1e-5`` (measured: ~1e-7); Adam divides by sqrt(v), which can magnify a
1-ulp gradient difference in a near-zero coordinate, so bit equality is not expected.
"""
import json
import os
import socket
import sys
from pathlib import Path

import pytest
import torch

from talker_rl.modules import InContextVLA
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, _build_policy, _demo_facts, run

TINY = {"hidden_size": 32, "num_layers": 1, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2,
        "chunk_size": 4, "threads": 1, "evidence": "none", "warmup_steps": 2, "lr": 3e-3, "device": "cpu"}

pytestmark = pytest.mark.skipif(
    sys.platform == "win32" or not torch.distributed.is_available(), reason="needs fork and torch.distributed (gloo)"
)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(env="testing:point", episodes=3, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, config: dict, results: str) -> None:
    # a forked child must not enter the OpenMP pool its parent started (GOMP hangs after a fork: seen under
    # pytest-xdist, whose worker had run multi-threaded tests before)
    torch.set_num_threads(1)
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    summary = run(TrainSFTConfig(**config), progress=False)
    Path(results, f"rank{rank}.json").write_text(json.dumps({k: summary[k] for k in (
        "rank", "world_size", "checkpoint", "start_step", "metrics", "final_action_accuracy", "policy")}))


def _torchrun(config: dict, tmp_path: Path, world: int = 2) -> list[dict]:
    """``config`` trained by ``world`` forked ranks; the summaries of every rank."""
    results = tmp_path / f"results-{_free_port()}"
    results.mkdir()
    torch.multiprocessing.start_processes(_worker, args=(world, _free_port(), config, str(results)), nprocs=world,
                                          start_method="fork")
    return [json.loads((results / f"rank{r}.json").read_text()) for r in range(world)]


def _weights(policy_dir) -> dict:
    return InContextVLA.from_pretrained(policy_dir).state_dict()


def _close(a: dict, b: dict, atol: float = 1e-5) -> None:
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=0, atol=atol, msg=name)


@pytest.mark.slow  # ~20 s on 2 shared cores: the acceptance test of issue 16 (2 gloo ranks == 1 process)
def test_two_gloo_ranks_match_one_process_and_only_rank_0_writes(demos, tmp_path):
    config = dict(demos=str(demos), steps=3, batch_size=8, log_every=1, checkpoint_every=2, logger="csv", **TINY)
    single = run(TrainSFTConfig(out=str(tmp_path / "single"), **config), progress=False)
    ranks = _torchrun(dict(config, out=str(tmp_path / "ddp")), tmp_path)
    assert [r["rank"] for r in ranks] == [0, 1] and {r["world_size"] for r in ranks} == {2}
    torch.manual_seed(0)
    before = _build_policy(TrainSFTConfig(out=str(tmp_path / "x"), **config), _demo_facts(str(demos))).state_dict()
    after = _weights(ranks[0]["policy"])
    assert before.keys() == after.keys() and not all(torch.equal(before[k], after[k]) for k in after)  # it trained
    _close(_weights(single["policy"]), after)
    # the logged loss is the global batch's token mean: the same number as in one process
    assert ranks[0]["metrics"]["loss_action"] == pytest.approx(single["metrics"]["loss_action"], abs=1e-5)
    assert ranks[1]["metrics"]["loss_action"] == pytest.approx(ranks[0]["metrics"]["loss_action"], abs=1e-12)
    # rank 0 alone writes: rank 1 saved no checkpoint, evaluated nothing, and the logs hold each step once
    assert ranks[0]["checkpoint"].endswith("step-000000000003") and ranks[1]["checkpoint"] is None
    assert ranks[1]["final_action_accuracy"] is None and ranks[0]["final_action_accuracy"] is not None
    csvs = list((tmp_path / "ddp" / "logs").rglob("loss_action.csv"))
    assert len(csvs) == 1 and len(csvs[0].read_text().splitlines()) == 3
    checkpoints = sorted(p.name for p in (tmp_path / "ddp" / "checkpoints").iterdir())
    assert checkpoints == ["step-000000000002", "step-000000000003"]


def test_resume_with_another_world_size_continues_the_same_batches(demos, tmp_path):
    config = dict(demos=str(demos), batch_size=8, checkpoint_every=2, logger="none", **TINY)
    reference = run(TrainSFTConfig(out=str(tmp_path / "reference"), steps=4, **config), progress=False)
    first = run(TrainSFTConfig(out=str(tmp_path / "resumed"), steps=2, **config), progress=False)
    assert first["checkpoint"].endswith("step-000000000002")
    ranks = _torchrun(dict(config, out=str(tmp_path / "resumed"), steps=4), tmp_path)  # 1 process -> 2 ranks
    assert [r["start_step"] for r in ranks] == [2, 2]
    _close(_weights(reference["policy"]), _weights(ranks[0]["policy"]))
