"""The CPU kernels a cell ran on are recorded in its cell.json and done.json; resuming on other kernels warns."""
import json
import logging

from talker_rl._kernels import PORTABLE_KERNELS, cpu_kernels
from talker_rl.experiments import DONE_FILE, load_experiment, plan_cells, run_cell, run_experiment


def test_cpu_kernels_reads_the_pins_of_this_process(monkeypatch):
    for name in PORTABLE_KERNELS:
        monkeypatch.delenv(name, raising=False)
    assert cpu_kernels()["pins"] == {}
    monkeypatch.setenv("MKL_CBWR", "AVX2")
    record = cpu_kernels()
    assert record["pins"] == {"MKL_CBWR": "AVX2"}
    import torch

    assert record["aten_capability"] == torch.backends.cpu.get_cpu_capability()
    assert record["torch"] == torch.__version__


def test_cells_record_their_kernels(tiny_config):
    config = load_experiment(tiny_config())
    run_experiment(config, until="collect", progress=False)
    collect = next(c for c in plan_cells(config) if c.stage == "collect")
    cell = json.loads((collect.directory(config.root) / "cell.json").read_text())
    done = json.loads((collect.directory(config.root) / DONE_FILE).read_text())
    assert cell["kernels"] == done["kernels"] == cpu_kernels()


def test_resuming_a_train_cell_on_other_kernels_warns(tiny_config, caplog):
    config = load_experiment(tiny_config())
    run_experiment(config, until="annotate", progress=False)
    train = next(c for c in plan_cells(config) if c.stage == "train")
    directory = train.directory(config.root)
    directory.mkdir(parents=True)
    other = {**cpu_kernels(), "aten_capability": "AVX512", "pins": {}}
    # a cell.json left by a run on another machine (same config: train-sft resumes it)
    (directory / "cell.json").write_text(json.dumps({"config": train.config, "kernels": other}))
    with caplog.at_level(logging.WARNING, logger="talker_rl.experiments"):
        run_cell(train, config.root)
    assert any("started on other CPU kernels" in r.getMessage() and "'AVX512'" in r.getMessage()
               for r in caplog.records)
    assert json.loads((directory / DONE_FILE).read_text())["kernels"] == cpu_kernels()
