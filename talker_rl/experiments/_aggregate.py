"""Aggregation of the finished eval cells into JSON, markdown tables and PNG plots.

Pooling: a method's rate over seeds is the **pooled** rate, total successes / total
episodes over its finished seeds, with the 95 % Wilson interval of those pooled counts
(the episodes are treated as independent trials: the interval leaves out the
seed-to-seed spread, which the per-seed table and the ``seed_mean`` / ``seed_std``
entries show). In the ``main_table`` and ``data_efficiency`` layouts the methods of a
task (and demo count) are compared on the seeds that every one of them finished, so
each rate there pools the same seeds. Only cells with ``done.json`` count.

Paired comparison: every two methods of a row are also compared episode by episode
(the same training seed and the same evaluation episode seed): how many episodes both
solve, only one of them, or neither, per training seed and pooled, with the exact
McNemar p-value of the pooled discordant counts. The episode outcomes are read from
each eval cell's ``out/results.json``.
"""
from __future__ import annotations

import importlib.util
import json
import math
import shlex
from pathlib import Path

from talker_rl.experiments._plan import _eval_variants, _product, plan_grid, variant_label
from talker_rl.experiments._runner import read_done

__all__ = ["aggregate", "collect_groups", "compare_experiments", "paired_comparisons", "format_rate", "POOLING"]

#: How rates over seeds are pooled (copied into every output file).
POOLING = ("pooled rate = total successes / total episodes over the finished seeds; 95 % Wilson score interval "
           "of the pooled counts; main_table / data_efficiency compare the methods on the seeds all of them finished")


def format_rate(successes: int, episodes: int) -> str:
    """``successes/episodes = rate % [low, high]`` with the 95 % Wilson interval, in percent.

    Examples:
        >>> format_rate(5, 10)
        '5/10 = 50 % [24, 76]'
    """
    from talker_rl.evaluation._stats import wilson_interval

    low, high = wilson_interval(successes, episodes)
    return f"{successes}/{episodes} = {100 * successes / episodes:.0f} % [{100 * low:.0f}, {100 * high:.0f}]"


def _pool(seeds: dict[int, dict]) -> dict:
    from talker_rl.evaluation._stats import wilson_interval

    successes = sum(s["successes"] for s in seeds.values())
    episodes = sum(s["episodes"] for s in seeds.values())
    rates = [s["success_rate"] for s in seeds.values()]
    mean = sum(rates) / len(rates)
    std = math.sqrt(sum((r - mean) ** 2 for r in rates) / (len(rates) - 1)) if len(rates) > 1 else 0.0
    low, high = wilson_interval(successes, episodes)

    def average(key):
        values = [s[key] for s in seeds.values() if s.get(key) is not None]
        return sum(values) / len(values) if values else None

    # the first grasps (evaluate's first_grasp_target / first_grasps), when every seed's evaluation counted them
    grasped = [s.get("first_grasp_target") for s in seeds.values()]
    return {"successes": successes, "episodes": episodes, "success_rate": successes / episodes, "ci95": [low, high],
            "seeds": sorted(seeds), "seed_mean": mean, "seed_std": std, "decision_ms": average("decision_ms"),
            "decisions_with_evidence": average("mean_decisions_with_evidence"),
            "tool_calls": average("mean_tool_calls"),
            "first_grasp_target": None if None in grasped else sum(grasped),
            "first_grasps": None if None in grasped else sum(s["first_grasps"] for s in seeds.values())}


def collect_groups(config, *, root: str | Path | None = None) -> list[dict]:
    """The grid's groups (task, demos, train variant, eval variant, method) with their finished seeds.

    BC (and every policy that runs no tools) appears in every eval variant with the same
    cells; BC appears in every train variant too.

    Returns:
        One dict per group: ``task``, ``demos``, ``train_variant``, ``eval_variant``,
        ``method``, ``seeds`` (``{seed: {"successes", "episodes", "success_rate", "ci95",
        "decision_ms", "mean_decisions_with_evidence", "mean_tool_calls", "first_grasp_target",
        "first_grasps", "cell"}}``; the first-grasp counts are ``None`` for evaluations made
        before they existed),
        ``missing_seeds`` and ``pooled`` (:data:`POOLING`; ``None`` without any seed).
    """
    from talker_rl.evaluation._stats import wilson_interval

    root = Path(config.root if root is None else root)
    planned, grid = plan_grid(config, root=root)
    cells = {c.id: c for c in planned}
    train_labels = [variant_label(v) for v in _product(config.train_sweep)]
    eval_labels = [variant_label(v) for v in _eval_variants(config.eval_sweep)]
    groups = []
    for task in config.tasks:
        for count in config.demos:
            for train_variant in train_labels:
                for eval_variant in eval_labels:
                    for spec in config.method_specs():
                        seeds, missing = {}, []
                        for seed in config.seeds:
                            cell = cells[grid[(task, count, train_variant, eval_variant, spec.name, seed)]]
                            done = read_done(cell.directory(root), cell.id)
                            if done is None:
                                missing.append(seed)
                                continue
                            result = done["result"]
                            successes, episodes = int(result["successes"]), int(result["episodes"])
                            seeds[seed] = {
                                "successes": successes, "episodes": episodes, "success_rate": successes / episodes,
                                "ci95": list(wilson_interval(successes, episodes)),
                                "decision_ms": result.get("decision_ms"),
                                "mean_decisions_with_evidence": result.get("mean_decisions_with_evidence"),
                                "mean_tool_calls": result.get("mean_tool_calls"),
                                "first_grasp_target": result.get("first_grasp_target"),
                                "first_grasps": result.get("first_grasps"), "cell": cell.id,
                            }
                        groups.append({"task": task, "demos": count, "train_variant": train_variant,
                                       "eval_variant": eval_variant, "method": spec.name, "seeds": seeds,
                                       "missing_seeds": missing, "pooled": _pool(seeds) if seeds else None})
    return groups


def _episode_outcomes(root: Path, cell_id: str) -> dict[int, bool] | None:
    """``{episode seed: success}`` of a finished eval cell (``None`` when its results are gone)."""
    try:
        rows = json.loads((root / cell_id / "out" / "results.json").read_text())["episodes"]
        return {int(row["seed"]): bool(row["success"]) for row in rows}
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        return None


def _paired_counts(root: Path, cells_a: dict[int, str], cells_b: dict[int, str]) -> dict | None:
    """Episode-by-episode counts of two groups' eval cells (``{training seed: cell id}`` each), or ``None``.

    Returns ``{"seeds": {seed: {"both", "only_a", "only_b", "neither"}}, "pooled", "mcnemar_p",
    "seeds_without_results"}`` on the training seeds both finished, the episodes matched by seed.
    """
    from talker_rl.evaluation._stats import mcnemar_exact

    seeds, without = {}, []
    for seed in sorted(set(cells_a) & set(cells_b)):
        first, second = _episode_outcomes(root, cells_a[seed]), _episode_outcomes(root, cells_b[seed])
        if first is None or second is None:
            without.append(seed)
            continue
        common = sorted(set(first) & set(second))
        seeds[seed] = {
            "both": sum(first[e] and second[e] for e in common),
            "only_a": sum(first[e] and not second[e] for e in common),
            "only_b": sum(second[e] and not first[e] for e in common),
            "neither": sum(not first[e] and not second[e] for e in common),
        }
    if not seeds:
        return None
    pooled = {k: sum(s[k] for s in seeds.values()) for k in ("both", "only_a", "only_b", "neither")}
    return {"seeds": seeds, "pooled": pooled, "mcnemar_p": mcnemar_exact(pooled["only_a"], pooled["only_b"]),
            "seeds_without_results": without}


def _cells(group: dict) -> dict[int, str]:
    return {seed: row["cell"] for seed, row in group["seeds"].items()}


def paired_comparisons(config, groups: list[dict], *, root: str | Path | None = None) -> list[dict]:
    """Every two methods of each row (task, demos, variants), compared on the same episodes.

    Args:
        config (ExperimentConfig): the grid.
        groups (list of dict): :func:`collect_groups`'s groups.

    Keyword Args:
        root (str | Path, optional): the cells' folder (default: ``config.root``).

    Returns:
        One dict per row and method pair (``a`` before ``b`` in the config's order):
        ``task``, ``demos``, ``train_variant``, ``eval_variant``, ``a``, ``b``, ``seeds``
        (``{training seed: {"both", "only_a", "only_b", "neither"}}``, on the episode
        seeds both cells played), ``pooled`` (the sums) and ``mcnemar_p`` (exact,
        two-sided, on the pooled ``only_a`` / ``only_b``); ``seeds_without_results``
        lists training seeds whose ``results.json`` is missing (left out).
    """
    root = Path(config.root if root is None else root)
    methods = [s.name for s in config.method_specs()]
    rows: dict[tuple, dict[str, dict]] = {}
    for group in groups:
        rows.setdefault(_row_key(group), {})[group["method"]] = group
    out = []
    for key, by_method in rows.items():
        for i, a in enumerate(methods):
            for b in methods[i + 1 :]:
                counts = _paired_counts(root, _cells(by_method[a]), _cells(by_method[b]))
                if counts is not None:
                    out.append({"task": key[0], "demos": key[1], "train_variant": key[2], "eval_variant": key[3],
                                "a": a, "b": b, **counts})
    return out


def compare_experiments(config, against, *, root: str | Path | None = None, out: str | Path | None = None,
                        command: str | None = None) -> dict:
    """Pair two experiments' groups of the same task, demos, variants and method, episode by episode.

    For ablations that change a setting no sweep covers (the demos' expert, a train-sft
    flag, the demo count): ``config`` is the changed grid (A), ``against`` the reference
    (B), both with cells in ``root``. When each grid has a single demo count, the counts
    are not matched (they may be what A changes). Writes ``<out>/<A>_vs_<B>.json`` and ``.md``.

    Args:
        config (ExperimentConfig): grid A.
        against (ExperimentConfig): grid B.

    Keyword Args:
        root (str | Path, optional): the cells' folder of both (default: ``config.root``).
        out (str | Path, optional): the output folder (default: ``config.results``).
        command (str, optional): the command recorded in the files.

    Returns:
        ``{"files", "pairs", "table"}``; each pair: ``task``, ``demos`` (A's), ``demos_b``, ``train_variant``,
        ``eval_variant``, ``method``, ``a`` / ``b`` (``{"successes", "episodes"}`` on the
        paired seeds), the counts of :func:`paired_comparisons` (``only_a``: A's wins).
    """
    root = Path(config.root if root is None else root)
    out = Path(config.results if out is None else out)
    if command is None:
        command = shlex.join(["talker-rl", "experiment", "compare", "--config", config.source or "A",
                              "--against", against.source or "B"])
    # one demo count on each side: the count may be what the ablation changes, so it is not matched
    single = len(config.demos) == 1 and len(against.demos) == 1

    def match(group: dict) -> tuple:
        key = (*_row_key(group), group["method"])
        return key[:1] + key[2:] if single else key

    reference = {match(g): g for g in collect_groups(against, root=root)}
    pairs = []
    for group in collect_groups(config, root=root):
        other = reference.get(match(group))
        if other is None:
            continue
        counts = _paired_counts(root, _cells(group), _cells(other))
        if counts is None:
            continue
        rates = {}
        for name, g in (("a", group), ("b", other)):
            rows = [g["seeds"][s] for s in counts["seeds"]]
            rates[name] = {"successes": sum(r["successes"] for r in rows), "episodes": sum(r["episodes"] for r in rows)}
        pairs.append({"task": group["task"], "demos": group["demos"], "demos_b": other["demos"],
                      "train_variant": group["train_variant"],
                      "eval_variant": group["eval_variant"], "method": group["method"], **rates, **counts})
    name = f"{config.name}_vs_{against.name}"
    lines = [f"# {config.name} (A) vs {against.name} (B), paired by episode", "",
             f"Regenerate: `{command}`.", "",
             f"A: {(config.description or config.name).strip()}", "",
             f"B: {(against.description or against.name).strip()}", "",
             "Both on the training seeds both finished; episodes matched by episode seed; p: exact two-sided "
             "McNemar test on the pooled discordant episodes.", "",
             "| task | demos (A / B) | method | A | B | both | only A | only B | neither | McNemar p | per seed (both/A/B/neither) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for pair in pairs:
        per_seed = "; ".join(f"seed {seed}: {c['both']}/{c['only_a']}/{c['only_b']}/{c['neither']}"
                             for seed, c in pair["seeds"].items())
        demos = str(pair["demos"]) if pair["demos"] == pair["demos_b"] else f"{pair['demos']} / {pair['demos_b']}"
        lines.append("| " + " | ".join([pair["task"], demos, pair["method"],
                                        format_rate(pair["a"]["successes"], pair["a"]["episodes"]),
                                        format_rate(pair["b"]["successes"], pair["b"]["episodes"])]
                                       + [str(pair["pooled"][k]) for k in ("both", "only_a", "only_b", "neither")]
                                       + [f"{pair['mcnemar_p']:.3f}", per_seed]) + " |")
    if not pairs:
        lines.append("")
        lines.append("(no group of A has a finished counterpart in B yet)")
    table = "\n".join(lines) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.json", out / f"{name}.md"]
    meta = {"command": command, "a": config.source, "b": against.source, "pooling": POOLING}
    paths[0].write_text(json.dumps({"_meta": meta, "pairs": pairs}, indent=1) + "\n")
    paths[1].write_text(table)
    return {"files": [str(p) for p in paths], "pairs": pairs, "table": table}


def _matched(groups: list[dict], methods: list[str]) -> tuple[dict[str, float], list[int], int | None]:
    """Rates of ``methods`` pooled over the seeds all of them finished; those seeds; episodes per seed."""
    by_method = {g["method"]: g for g in groups}
    common = sorted(set.intersection(*(set(by_method[m]["seeds"]) for m in methods)))
    if not common:
        return {}, [], None
    rates, episodes = {}, set()
    for method in methods:
        seeds = by_method[method]["seeds"]
        rates[method] = sum(seeds[s]["successes"] for s in common) / sum(seeds[s]["episodes"] for s in common)
        episodes |= {seeds[s]["episodes"] for s in common}
    return rates, common, min(episodes)


def _row_key(group: dict) -> tuple:
    return group["task"], group["demos"], group["train_variant"], group["eval_variant"]


def _markdown(config, groups: list[dict], command: str, sweeps: bool, paired: list[dict] | None = None) -> str:
    methods = [s.name for s in config.method_specs()]
    head = ["task", "demos"] + (["train variant", "eval variant"] if sweeps else [])
    rows: dict[tuple, dict[str, dict]] = {}
    for group in groups:
        rows.setdefault(_row_key(group), {})[group["method"]] = group

    def lead(key):
        return [key[0], str(key[1])] + ([key[2], key[3]] if sweeps else [])

    lines = [f"# {config.name}", ""]
    if config.description:
        lines += [config.description.strip(), ""]
    lines += [f"Regenerate: `{command}` (cells: `talker-rl experiment run --config {config.source}`).", "",
              f"Pooling: {POOLING}. Only cells with `done.json` count.", "",
              "## Success rate, pooled over seeds [95 % Wilson interval]", "",
              "| " + " | ".join(head + methods) + " |", "|" + "---|" * (len(head) + len(methods))]
    for key, by_method in rows.items():
        cells = []
        for method in methods:
            pooled = by_method[method]["pooled"]
            cells.append("-" if pooled is None else
                         f"{format_rate(pooled['successes'], pooled['episodes'])} ({len(pooled['seeds'])} seeds)")
        lines.append("| " + " | ".join(lead(key) + cells) + " |")
    seeds = list(config.seeds)
    lines += ["", "## Per seed", "", "| " + " | ".join(head + ["method"] + [f"seed {s}" for s in seeds]
                                                       + ["mean ± std over seeds"]) + " |",
              "|" + "---|" * (len(head) + 2 + len(seeds))]
    for key, by_method in rows.items():
        for method in methods:
            group = by_method[method]
            per_seed = [format_rate(group["seeds"][s]["successes"], group["seeds"][s]["episodes"])
                        if s in group["seeds"] else "-" for s in seeds]
            pooled = group["pooled"]
            spread = "-" if pooled is None else f"{100 * pooled['seed_mean']:.0f} ± {100 * pooled['seed_std']:.0f} %"
            lines.append("| " + " | ".join(lead(key) + [method] + per_seed + [spread]) + " |")
    lines += ["", "## Decision cost (means over the finished seeds)", "",
              "| " + " | ".join(head + ["method", "decision latency (ms)", "decisions with evidence / episode",
                                        "tool calls / episode"]) + " |", "|" + "---|" * (len(head) + 4)]
    for key, by_method in rows.items():
        for method in methods:
            pooled = by_method[method]["pooled"]
            if pooled is None:
                continue
            values = [pooled["decision_ms"], pooled["decisions_with_evidence"], pooled["tool_calls"]]
            lines.append("| " + " | ".join(lead(key) + [method] + ["-" if v is None else f"{v:.1f}" for v in values])
                         + " |")
    grasped = [(key, method, by_method[method]["pooled"]) for key, by_method in rows.items() for method in methods
               if by_method[method]["pooled"] is not None
               and by_method[method]["pooled"].get("first_grasp_target") is not None]
    if grasped:
        lines += ["", "## First grasp on the named object", "",
                  "Episodes whose gripper first closed nearest to the instruction's object (slot 0 of the evidence; "
                  "`first_grasp_slot` in results.json) [95 % Wilson interval], and episodes whose gripper closed "
                  "at all.", "",
                  "| " + " | ".join(head + ["method", "first grasp on the named object", "gripper closed"]) + " |",
                  "|" + "---|" * (len(head) + 3)]
        for key, method, pooled in grasped:
            lines.append("| " + " | ".join(lead(key) + [method, format_rate(pooled["first_grasp_target"],
                                                                             pooled["episodes"]),
                                                        f"{pooled['first_grasps']}/{pooled['episodes']}"]) + " |")
    if paired:
        lines += ["", "## Paired by episode (same training seed, same evaluation episode)", "",
                  "Counts pooled over the training seeds (per seed in brackets: both / only A / only B / neither); "
                  "p: exact two-sided McNemar test on the pooled discordant episodes.", "",
                  "| " + " | ".join(head + ["A", "B", "both", "only A", "only B", "neither", "McNemar p", "per seed"])
                  + " |", "|" + "---|" * (len(head) + 8)]
        for pair in paired:
            key = (pair["task"], pair["demos"], pair["train_variant"], pair["eval_variant"])
            pooled = pair["pooled"]
            per_seed = "; ".join(f"seed {seed}: {c['both']}/{c['only_a']}/{c['only_b']}/{c['neither']}"
                                 for seed, c in pair["seeds"].items())
            lines.append("| " + " | ".join(lead(key) + [pair["a"], pair["b"]] + [str(pooled[k]) for k in (
                "both", "only_a", "only_b", "neither")] + [f"{pair['mcnemar_p']:.3f}", per_seed]) + " |")
    missing = [(g, s) for g in groups for s in g["missing_seeds"]]
    if missing:
        lines += ["", f"## Not finished ({len(missing)} eval cells)", ""]
        lines += [f"- {g['task']} demos {g['demos']} {g['method']} seed {s}"
                  + (f" ({g['train_variant']}, {g['eval_variant']})" if sweeps else "") for g, s in missing]
    return "\n".join(lines) + "\n"


def _plot(config, groups: list[dict], path: Path, command: str, sweeps: bool) -> bool:
    if importlib.util.find_spec("matplotlib") is None:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [s.name for s in config.method_specs()]
    rows: dict[tuple, dict[str, dict]] = {}
    for group in groups:
        rows.setdefault(_row_key(group), {})[group["method"]] = group
    width = 0.8 / len(methods)
    figure, axis = plt.subplots(figsize=(max(6.0, 1.2 * len(rows) * max(1, len(methods)) / 2), 4.2))
    for m, method in enumerate(methods):
        for r, by_method in enumerate(rows.values()):
            group = by_method[method]
            x = r + (m - (len(methods) - 1) / 2) * width
            pooled = group["pooled"]
            if pooled is None:
                continue
            rate, (low, high) = pooled["success_rate"], pooled["ci95"]
            axis.bar(x, rate, width * 0.9, color=f"C{m}", label=method if r == 0 else None,
                     yerr=[[rate - low], [high - rate]], capsize=3, alpha=0.75)
            rates = [s["success_rate"] for s in group["seeds"].values()]
            axis.plot([x] * len(rates), rates, "k.", markersize=5, label="per seed" if (r == 0 and m == 0) else None)
    labels = []
    for key in rows:
        label = key[0].split(":", 1)[-1] + (f"\n{key[1]} demos" if len(config.demos) > 1 else "")
        if sweeps:
            label += f"\n{key[2]}\n{key[3]}"
        labels.append(label)
    axis.set_xticks(range(len(rows)), labels, fontsize=7)
    axis.set_ylim(0, 1.05)
    axis.set_ylabel("success rate")
    axis.set_title(f"{config.name}: pooled over seeds, 95 % Wilson intervals; dots: seeds", fontsize=9)
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=7, loc="upper right")
    figure.text(0.01, 0.005, f"regenerate: {command}", fontsize=6, family="monospace")
    figure.tight_layout(rect=(0, 0.03, 1, 1))
    figure.savefig(path, dpi=120, metadata={"Description": f"regenerate: {command}"})
    plt.close(figure)
    return True


def aggregate(config, *, root: str | Path | None = None, out: str | Path | None = None,
              command: str | None = None) -> dict:
    """Write ``<out>/<name>.json``, ``<name>_per_seed.json``, ``<name>.md`` and ``<name>.png``.

    ``<name>.json`` has the config's layout: ``main_table``: ``{task: {method: rate,
    "episodes": n, "seeds": k}}`` (``n`` evaluation episodes per seed, ``k`` seeds pooled,
    the same for every method of the task); ``data_efficiency``: ``{task: {"<demos>":
    {method: rate}}}``; ``generic``: the groups of :func:`collect_groups`. Each file also
    holds ``"_meta"`` (in the PNG: a footer and its metadata): the command that regenerates
    it, the pooling rule and the unfinished cells. Tasks (or counts) without a seed that
    every method finished are left out of the layouts and listed in ``_meta.incomplete``.

    Args:
        config (ExperimentConfig): the grid.

    Keyword Args:
        root (str | Path, optional): the cells' folder (default: ``config.root``).
        out (str | Path, optional): the output folder (default: ``config.results``).
        command (str, optional): the command recorded in the files (default:
            ``talker-rl experiment aggregate --config <config.source>``).

    Returns:
        ``{"files": [paths], "layout": the <name>.json content, "groups", "paired"
        (:func:`paired_comparisons`, also in ``<name>_per_seed.json``), "table" (markdown)}``.

    Examples:
        >>> import tempfile
        >>> from talker_rl.experiments import ExperimentConfig
        >>> config = ExperimentConfig(name="nothing_yet", tasks=["testing:point"], methods=["bc"],
        ...                           root=tempfile.mkdtemp(), source="experiments/x.toml")
        >>> aggregate(config, out=tempfile.mkdtemp())["layout"]["_meta"]["unfinished_eval_cells"]
        1
    """
    root = Path(config.root if root is None else root)
    out = Path(config.results if out is None else out)
    if command is None:
        command = shlex.join(["talker-rl", "experiment", "aggregate", "--config", config.source or "CONFIG"])
    groups = collect_groups(config, root=root)
    sweeps = bool(config.train_sweep or config.eval_sweep)
    methods = [s.name for s in config.method_specs()]
    unfinished = sum(len(g["missing_seeds"]) for g in groups)
    meta = {"command": command, "config": config.source, "pooling": POOLING, "unfinished_eval_cells": unfinished,
            "description": config.description}
    incomplete = []
    if config.layout in ("main_table", "data_efficiency"):
        layout: dict = {}
        for task in config.tasks:
            for count in config.demos:
                rates, common, episodes = _matched([g for g in groups if g["task"] == task and g["demos"] == count],
                                                   methods)
                if not common:
                    incomplete.append({"task": task, "demos": count})
                    continue
                if config.layout == "main_table":
                    layout[task] = {**rates, "episodes": episodes, "seeds": len(common)}
                else:
                    layout.setdefault(task, {})[str(count)] = rates
        meta["incomplete"] = incomplete
        layout["_meta"] = meta
    else:
        layout = {"_meta": meta, "groups": groups}
    out.mkdir(parents=True, exist_ok=True)
    paired = paired_comparisons(config, groups, root=root)
    table = _markdown(config, groups, command, sweeps, paired)
    paths = [out / f"{config.name}.json", out / f"{config.name}_per_seed.json", out / f"{config.name}.md"]
    paths[0].write_text(json.dumps(layout, indent=1) + "\n")
    paths[1].write_text(json.dumps({"_meta": meta, "groups": groups, "paired": paired}, indent=1) + "\n")
    paths[2].write_text(table)
    if _plot(config, groups, out / f"{config.name}.png", command, sweeps):
        paths.append(out / f"{config.name}.png")
    return {"files": [str(p) for p in paths], "layout": layout, "groups": groups, "paired": paired, "table": table}
