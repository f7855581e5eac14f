"""Aggregation from hand-built done.json files: exact pooled rates, Wilson bounds, matched seeds, tables."""
import json

import pytest

from talker_rl.experiments import DONE_FILE, ExperimentConfig, aggregate, plan_cells

# Wilson 95 % bounds computed by hand: centre (p + z^2/2n) / (1 + z^2/n), half width
# z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n), z = 1.96
WILSON = {(8, 20): (0.2188, 0.6134), (15, 20): (0.5313, 0.8881), (6, 10): (0.3127, 0.8318)}


def _finish(cell, root, successes, episodes, **extra):
    directory = cell.directory(root)
    directory.mkdir(parents=True, exist_ok=True)
    result = {"successes": successes, "episodes": episodes, "success_rate": successes / episodes,
              "decision_ms": 10.0, "mean_decisions_with_evidence": 2.0, "mean_tool_calls": 4.0, **extra}
    (directory / DONE_FILE).write_text(json.dumps({"id": cell.id, "stage": "eval", "result": result}))


def _evals(config, root):
    return {(c.labels["task"], c.labels["method"], c.labels["seed"], c.labels["demos"]): c
            for c in plan_cells(config, root=root) if c.stage == "eval"}


def test_main_table_pools_seeds_and_compares_methods_on_the_seeds_all_finished(tmp_path):
    root = tmp_path / "cells"
    config = ExperimentConfig(name="main_table", layout="main_table", tasks=["testing:point", "robosuite:Lift"],
                              methods=["bc", "in_context"], demos=[3], seeds=[0, 1], root=str(root),
                              source="experiments/main_table.toml")
    cells = _evals(config, root)
    counts = {("testing:point", "bc", 0): 3, ("testing:point", "bc", 1): 5,
              ("testing:point", "in_context", 0): 6, ("testing:point", "in_context", 1): 9,
              ("robosuite:Lift", "bc", 0): 2, ("robosuite:Lift", "bc", 1): 4,
              ("robosuite:Lift", "in_context", 0): 6}  # Lift in_context seed 1 did not finish
    for (task, method, seed), successes in counts.items():
        _finish(cells[(task, method, seed, 3)], root, successes, 10)
    # a half-written cell: outputs but no done.json -> never counted
    half = cells[("robosuite:Lift", "in_context", 1, 3)].directory(root)
    (half / "out").mkdir(parents=True)
    (half / "out" / "results.json").write_text(json.dumps({"tasks": {"robosuite:Lift": {"successes": 10}}}))
    # a corrupt marker counts as not finished either
    (half / DONE_FILE).write_text('{"id": "eval-')

    written = aggregate(config, root=root, out=tmp_path / "results", command="talker-rl experiment aggregate X")
    table = json.loads((tmp_path / "results" / "main_table.json").read_text())
    assert table == written["layout"]
    assert table["testing:point"] == {"bc": 0.4, "in_context": 0.75, "episodes": 10, "seeds": 2}
    # Lift: only seed 0 is finished by both methods
    assert table["robosuite:Lift"] == {"bc": 0.2, "in_context": 0.6, "episodes": 10, "seeds": 1}
    assert table["_meta"]["command"] == "talker-rl experiment aggregate X"
    assert table["_meta"]["unfinished_eval_cells"] == 1 and table["_meta"]["incomplete"] == []

    per_seed = json.loads((tmp_path / "results" / "main_table_per_seed.json").read_text())
    groups = {(g["task"], g["method"]): g for g in per_seed["groups"]}
    bc = groups[("testing:point", "bc")]["pooled"]
    assert (bc["successes"], bc["episodes"], bc["success_rate"]) == (8, 20, 0.4)
    assert [round(x, 4) for x in bc["ci95"]] == list(WILSON[(8, 20)])
    assert bc["seed_mean"] == pytest.approx(0.4) and bc["seed_std"] == pytest.approx(0.1414, abs=1e-4)
    ours = groups[("testing:point", "in_context")]["pooled"]
    assert [round(x, 4) for x in ours["ci95"]] == list(WILSON[(15, 20)])
    lift = groups[("robosuite:Lift", "in_context")]
    assert lift["missing_seeds"] == [1] and lift["pooled"]["successes"] == 6  # the half-written 10 is not counted
    assert [round(x, 4) for x in lift["pooled"]["ci95"]] == list(WILSON[(6, 10)])

    markdown = (tmp_path / "results" / "main_table.md").read_text()
    assert "Regenerate: `talker-rl experiment aggregate X`" in markdown
    assert "| testing:point | 3 | 8/20 = 40 % [22, 61] (2 seeds) | 15/20 = 75 % [53, 89] (2 seeds) |" in markdown
    assert "| testing:point | 3 | bc | 3/10 = 30 % [11, 60] | 5/10 = 50 % [24, 76] | 40 ± 14 % |" in markdown
    assert "| robosuite:Lift | 3 | in_context | 6/10 = 60 % [31, 83] | - | 60 ± 0 % |" in markdown
    assert "- robosuite:Lift demos 3 in_context seed 1" in markdown
    assert (tmp_path / "results" / "main_table.png").stat().st_size > 1000


def test_data_efficiency_layout(tmp_path):
    root = tmp_path / "cells"
    config = ExperimentConfig(name="data_efficiency", layout="data_efficiency", tasks=["testing:point"],
                              methods=["bc", "in_context"], demos=[5, 10], seeds=[0], root=str(root))
    cells = _evals(config, root)
    for (task, method, seed, count), cell in cells.items():
        _finish(cell, root, {"bc": 1, "in_context": 3}[method] * count // 5, 20)
    aggregate(config, root=root, out=tmp_path / "results")
    table = json.loads((tmp_path / "results" / "data_efficiency.json").read_text())
    assert {k: v for k, v in table.items() if k != "_meta"} == {
        "testing:point": {"5": {"bc": 0.05, "in_context": 0.15}, "10": {"bc": 0.1, "in_context": 0.3}}}
    assert table["_meta"]["command"] == "talker-rl experiment aggregate --config CONFIG"


def test_sweeps_reuse_tool_free_evaluations_in_every_variant(tmp_path):
    root = tmp_path / "cells"
    config = ExperimentConfig(name="robust", tasks=["testing:point"], methods=["bc", "in_context"], demos=[3],
                              eval_sweep={"detector_dropout": [0.0, 0.6]}, root=str(root))
    evals = [c for c in plan_cells(config, root=root) if c.stage == "eval"]
    # dropout 0.0 is the training annotation's: the plain evaluation serves it, no second cell
    assert sorted((c.labels["method"], str(c.labels["eval_variant"])) for c in evals) == [
        ("bc", "None"), ("in_context", "base"), ("in_context", "detector_dropout=0.6")]
    for cell in evals:
        if cell.stage == "eval":
            drop = cell.labels["eval_variant"]
            _finish(cell, root, {None: 4, "base": 7, "detector_dropout=0.6": 2}[drop], 10)
    groups = aggregate(config, root=root, out=tmp_path / "results")["groups"]
    rates = {(g["eval_variant"], g["method"]): g["pooled"]["success_rate"] for g in groups}
    assert rates == {("detector_dropout=0.0", "bc"): 0.4, ("detector_dropout=0.0", "in_context"): 0.7,
                     ("detector_dropout=0.6", "bc"): 0.4, ("detector_dropout=0.6", "in_context"): 0.2}
    table = (tmp_path / "results" / "robust.md").read_text()
    assert "| testing:point | 3 | base | detector_dropout=0.6 | 4/10 = 40 % [17, 69] (1 seeds) | " \
           "2/10 = 20 % [6, 51] (1 seeds) |" in table


def _finish_with_episodes(cell, root, outcomes: dict[int, bool]):
    _finish(cell, root, sum(outcomes.values()), len(outcomes))
    out = cell.directory(root) / "out"
    out.mkdir(parents=True, exist_ok=True)
    rows = [{"seed": seed, "success": success, "steps": 5} for seed, success in outcomes.items()]
    (out / "results.json").write_text(json.dumps({"episodes": rows}))


def test_paired_counts_match_episodes_by_training_seed_and_episode_seed(tmp_path):
    from talker_rl.evaluation import mcnemar_exact

    root = tmp_path / "cells"
    config = ExperimentConfig(name="paired", layout="main_table", tasks=["testing:point"],
                              methods=["bc", "in_context"], demos=[3], seeds=[0, 1, 2], root=str(root))
    cells = _evals(config, root)
    # seed 0: episodes 100-105; in_context listed in another order (matching is by episode seed, not position)
    bc0 = {100: True, 101: True, 102: False, 103: False, 104: True, 105: False}
    ic0 = {105: True, 104: True, 103: False, 102: True, 101: False, 100: True}
    # seed 1: in_context played one episode fewer (only the shared episode seeds count)
    bc1 = {100: True, 101: True, 102: True}
    ic1 = {100: False, 101: True}
    for (method, seed), outcomes in {("bc", 0): bc0, ("in_context", 0): ic0, ("bc", 1): bc1,
                                     ("in_context", 1): ic1}.items():
        _finish_with_episodes(cells[("testing:point", method, seed, 3)], root, outcomes)
    # seed 2: finished, but the results file is gone: left out, and said so
    _finish(cells[("testing:point", "bc", 2, 3)], root, 1, 2)
    _finish(cells[("testing:point", "in_context", 2, 3)], root, 1, 2)

    written = aggregate(config, root=root, out=tmp_path / "results")
    [pair] = written["paired"]
    # by hand: seed 0 both {100, 104}, bc only {101}, ic only {102, 105}, neither {103};
    # seed 1 both {101}, bc only {100}
    assert (pair["a"], pair["b"]) == ("bc", "in_context")
    assert pair["seeds"] == {0: {"both": 2, "only_a": 1, "only_b": 2, "neither": 1},
                             1: {"both": 1, "only_a": 1, "only_b": 0, "neither": 0}}
    assert pair["pooled"] == {"both": 3, "only_a": 2, "only_b": 2, "neither": 1}
    assert pair["mcnemar_p"] == 1.0 and pair["seeds_without_results"] == [2]
    per_seed = json.loads((tmp_path / "results" / "paired_per_seed.json").read_text())
    assert per_seed["paired"][0]["pooled"] == pair["pooled"]
    markdown = (tmp_path / "results" / "paired.md").read_text()
    assert "| testing:point | 3 | bc | in_context | 3 | 2 | 2 | 1 | 1.000 | seed 0: 2/1/2/1; seed 1: 1/1/0/0 |" in markdown
    # the exact test, by hand: 15 vs 5 discordant gives 2 * sum_{i<=5} C(20, i) / 2^20
    assert mcnemar_exact(15, 5) == pytest.approx(2 * 21700 / 2**20)
    assert mcnemar_exact(5, 15) == mcnemar_exact(15, 5)
    with pytest.raises(ValueError, match="need discordant counts >= 0, got only_a=-1, only_b=2"):
        mcnemar_exact(-1, 2)


def test_compare_pairs_two_experiments_cells_of_the_same_group(tmp_path, capsys):
    from talker_rl.cli import main

    root = tmp_path / "cells"
    common = dict(layout="main_table", tasks=["testing:point"], methods=["bc"], demos=[3], seeds=[0, 1])
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps({"name": "changed", "train": {"steps": 7}, "root": str(root), **common}))
    reference = tmp_path / "reference.json"
    reference.write_text(json.dumps({"name": "reference", "root": str(root), **common}))
    from talker_rl.experiments import load_experiment

    a, b = _evals(load_experiment(str(changed)), root), _evals(load_experiment(str(reference)), root)
    assert {c.id for c in a.values()}.isdisjoint(c.id for c in b.values())  # another train-sft setting: other cells
    _finish_with_episodes(a[("testing:point", "bc", 0, 3)], root, {10: True, 11: True, 12: False, 13: True})
    _finish_with_episodes(b[("testing:point", "bc", 0, 3)], root, {10: False, 11: True, 12: True, 13: False})
    _finish_with_episodes(a[("testing:point", "bc", 1, 3)], root, {10: True, 11: False})
    # B's seed 1 is not finished: only seed 0 is paired

    assert main(["--json", "experiment", "compare", "--config", str(changed), "--against", str(reference),
                 "--results", str(tmp_path / "results")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["files"][0].endswith("changed_vs_reference.json")
    written = json.loads((tmp_path / "results" / "changed_vs_reference.json").read_text())
    [pair] = written["pairs"]
    assert pair["method"] == "bc" and list(pair["seeds"]) == ["0"]  # JSON keys
    assert pair["pooled"] == {"both": 1, "only_a": 2, "only_b": 1, "neither": 0}
    assert pair["a"] == {"successes": 3, "episodes": 4} and pair["b"] == {"successes": 2, "episodes": 4}
    assert pair["mcnemar_p"] == 1.0
    assert written["_meta"]["command"].startswith("talker-rl experiment compare --config ")
    assert "| testing:point | 3 | bc | 3/4 = 75 % [30, 95] | 2/4 = 50 % [15, 85] | 1 | 2 | 1 | 0 | 1.000 | seed 0: 1/2/1/0 |" \
        in (tmp_path / "results" / "changed_vs_reference.md").read_text()
    with pytest.raises(SystemExit):
        main(["experiment", "compare", "--config", str(changed)])
    assert "compare needs --against experiments/REFERENCE.toml" in capsys.readouterr().err


def test_compare_pairs_grids_of_one_demo_count_each_across_counts(tmp_path):
    from talker_rl.experiments import compare_experiments

    root = tmp_path / "cells"
    common = dict(layout="main_table", tasks=["testing:point"], methods=["bc"], seeds=[0], root=str(root))
    more, fewer = ExperimentConfig(name="more", demos=[5], **common), ExperimentConfig(name="fewer", demos=[3], **common)
    _finish_with_episodes(_evals(more, root)[("testing:point", "bc", 0, 5)], root, {1: True, 2: True})
    _finish_with_episodes(_evals(fewer, root)[("testing:point", "bc", 0, 3)], root, {1: False, 2: True})
    written = compare_experiments(more, fewer, root=root, out=tmp_path / "results")
    [pair] = written["pairs"]
    assert (pair["demos"], pair["demos_b"]) == (5, 3) and pair["pooled"] == {"both": 1, "only_a": 1, "only_b": 0,
                                                                           "neither": 0}
    assert "| testing:point | 5 / 3 | bc | 2/2 = 100 % [34, 100] | 1/2 = 50 % [9, 91] | 1 | 1 | 0 | 0 | 1.000 |" \
        in written["table"]
    # two counts on one side: the counts are matched (5 has no counterpart among 3 and 7)
    several = ExperimentConfig(name="several", demos=[3, 7], **{**common, "layout": "generic"})
    assert compare_experiments(more, several, root=root, out=tmp_path / "results")["pairs"] == []


def test_first_grasps_are_pooled_and_tabled_when_every_seed_counted_them(tmp_path):
    root = tmp_path / "cells"
    config = ExperimentConfig(name="grasp", tasks=["testing:point"], methods=["bc", "in_context"], demos=[3],
                              seeds=[0, 1], root=str(root))
    cells = _evals(config, root)
    _finish(cells[("testing:point", "bc", 0, 3)], root, 2, 10, first_grasp_target=3, first_grasps=9)
    _finish(cells[("testing:point", "bc", 1, 3)], root, 1, 10, first_grasp_target=5, first_grasps=10)
    # an In-Context seed evaluated before the counts existed: no pooled count for In-Context
    _finish(cells[("testing:point", "in_context", 0, 3)], root, 4, 10, first_grasp_target=8, first_grasps=10)
    _finish(cells[("testing:point", "in_context", 1, 3)], root, 4, 10)
    aggregate(config, root=root, out=tmp_path / "results", command="x")
    groups = {g["method"]: g for g in json.loads((tmp_path / "results" / "grasp_per_seed.json").read_text())["groups"]}
    assert (groups["bc"]["pooled"]["first_grasp_target"], groups["bc"]["pooled"]["first_grasps"]) == (8, 19)
    assert groups["in_context"]["pooled"]["first_grasp_target"] is None
    assert groups["in_context"]["seeds"]["0"]["first_grasp_target"] == 8
    markdown = (tmp_path / "results" / "grasp.md").read_text()
    assert "## First grasp on the named object" in markdown
    assert "| testing:point | 3 | bc | 8/20 = 40 % [22, 61] | 19/20 |" in markdown
    assert "| testing:point | 3 | in_context |" not in markdown.split("## First grasp")[1]
