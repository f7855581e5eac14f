"""The cells of an experiment grid: collect -> annotate -> train -> eval, each with its exact command."""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import shlex
from dataclasses import asdict, dataclass, field
from pathlib import Path

__all__ = ["Cell", "plan_cells", "cell_command", "estimate_cost", "DEFAULT_COSTS", "STAGES", "task_slug", "plan_grid"]

#: The stages, in the order they run (a cell's inputs are cells of earlier stages).
STAGES = ("collect", "annotate", "train", "eval")

_SUBCOMMAND = {"collect": "collect", "annotate": "data-engine", "train": "train-sft", "eval": "eval"}

#: Unit costs of :func:`estimate_cost` (seconds) on the project's loaded 2-core CPU, one torch thread per run
#: (docs/experiments.md, "Cost"). robosuite (Lift): collect with depth and segmentation at 84 px, 22 s per
#: episode, and annotate, 3 s per episode (experiments/cost_probe.toml, load average 8-11); train-sft width 64,
#: 2 layers, batch 32: 0.77 s per step and eval 33 s per episode of <= 120 steps, replanning every 4
#: (docs/recipe.md round 2: 2000 steps in 25.7 min, 50 episodes in 1661 s, load 4-7). testing: the point env of
#: the tests. Families without a measurement use robosuite's figures.
DEFAULT_COSTS: dict = {
    "collect_s_per_episode": {"robosuite": 22.0, "testing": 0.3},
    "annotate_s_per_episode": {"robosuite": 3.0, "testing": 0.3},
    "train_s_per_step": {"robosuite": 0.77, "testing": 0.05},
    "eval_s_per_episode": {"robosuite": 33.0, "testing": 0.5},
    # schemes (a)/(b) supervise the caption tokens too: longer sequences (a guess, not measured)
    "text_train_factor": 1.3,
    # Gen-CoT writes its caption token by token at every decision (a guess, not measured)
    "gen_cot_eval_factor": 3.0,
    # imports and env construction of one cell
    "startup_s": 20.0,
}


def task_slug(task: str) -> str:
    """``robosuite:Lift`` -> ``robosuite-Lift`` (a folder-name part)."""
    return task.replace(":", "-").replace("/", "-")


def _value_slug(value) -> str:
    text = json.dumps(value) if not isinstance(value, str) else value
    return "".join(c if c.isalnum() or c in ".-" else "" for c in text.replace(".", "p")) or "x"


def variant_label(variant: dict) -> str:
    """A sweep variant as a label: ``{}`` -> ``base``, ``{"period": 0}`` -> ``period=0``."""
    if not variant:
        return "base"
    return ",".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in variant.items())


def _variant_slug(variant: dict) -> str:
    return "base" if not variant else "_".join(f"{k}{_value_slug(v)}" for k, v in variant.items())


def _digest(key: dict) -> str:
    return hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _product(sweep: dict) -> list[dict]:
    if not sweep:
        return [{}]
    keys = list(sweep)
    return [dict(zip(keys, values)) for values in itertools.product(*(sweep[k] for k in keys))]


def _eval_variants(sweep: dict) -> list[dict]:
    """``_product(sweep)`` where a variant that does not occlude the target drops the occlusion's
    options (they change nothing there): each evaluation is planned once."""
    from talker_rl.experiments._config import OCCLUSION_OPTIONS

    variants = {}
    for variant in _product(sweep):
        if not variant.get("occlude_target", False):
            variant = {k: v for k, v in variant.items() if k not in OCCLUSION_OPTIONS}
        variants.setdefault(json.dumps(variant, sort_keys=True), variant)
    return list(variants.values())


@dataclass(frozen=True)
class Cell:
    """One unit of work with a folder ``<root>/<id>/``.

    ``config`` holds every field of the stage's command config (``talker-rl collect`` /
    ``data-engine`` / ``train-sft`` / ``eval``); ``options`` only those the experiment set
    (they, the stage and the input cells make the id's hash, so equal work gets the same
    folder in every experiment sharing the root); ``needs`` are the ids of its input cells;
    ``labels`` place it in the grid (task, method, demos, seed, train and eval variant).
    An eval cell with a test-time evidence change passes it as ``evidence_override``
    (``talker-rl eval --evidence-override KEY=VALUE``, see :attr:`evidence_overrides`).
    """

    id: str
    stage: str
    config: dict
    options: dict
    needs: tuple = ()
    labels: dict = field(default_factory=dict)

    def directory(self, root: str | Path) -> Path:
        return Path(root) / self.id

    @property
    def evidence_overrides(self) -> dict:
        """The test-time evidence changes of an eval cell (``{}`` for the others)."""
        from talker_rl.scripts.evaluate import parse_evidence_overrides

        return parse_evidence_overrides(self.options.get("evidence_override", []))

    @property
    def command(self) -> str:
        return cell_command(self.stage, self.options)


def cell_command(stage: str, options: dict) -> str:
    """The ``talker-rl`` command line of a stage with ``options`` (snake_case fields).

    Examples:
        >>> cell_command("collect", {"env": "testing:point", "episodes": 3, "out": "r/x/out", "depth": False})
        'talker-rl collect --env testing:point --episodes 3 --out r/x/out --no-depth'
    """
    words = ["talker-rl", _SUBCOMMAND[stage]]
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if isinstance(value, list):  # a repeatable flag
            for item in value:
                words += [flag, str(item)]
        elif isinstance(value, bool):
            words.append(flag if value else "--no-" + key.replace("_", "-"))
        else:
            words += [flag, str(value)]
    return shlex.join(words)


def _build(stage: str, options: dict) -> dict:
    from talker_rl.experiments._config import _stage_class

    cls = _stage_class(stage)
    try:
        return asdict(cls(**options))
    except (ValueError, TypeError) as error:
        raise type(error)(f"{stage} settings {options}: {error}") from error


# Fields holding the paths of input cells (the hash has the input cells' ids instead).
_INPUTS = ("demos", "policy")


def _override_text(key: str, value) -> str:
    """``KEY=VALUE`` for ``--evidence-override``: a string stays bare unless it would read as JSON."""
    if isinstance(value, str):
        try:
            json.loads(value)
        except json.JSONDecodeError:
            return f"{key}={value}"
    return f"{key}={json.dumps(value)}"


def _make_cell(root: Path, stage: str, name: str, options: dict, *, needs=(), labels=None, outputs=(),
               overrides=None) -> Cell:
    # the hash leaves out the paths (they derive from the ids) so that a moved root keeps its cells; the
    # test-time changes enter it under "view", as when they were policy views, so that cell ids stay the same
    settings = {k: v for k, v in options.items() if k not in outputs and k not in _INPUTS}
    key = {"stage": stage, "options": settings, "needs": list(needs), "view": overrides or None}
    cell_id = f"{stage}-{name}-{_digest(key)}"
    out = root / cell_id
    resolved = {k: (str(out / v) if k in outputs else v) for k, v in options.items()}
    if overrides:
        resolved["evidence_override"] = [_override_text(k, v) for k, v in overrides.items()]
    return Cell(cell_id, stage, _build(stage, resolved), resolved, tuple(needs), dict(labels or {}))


def plan_cells(config, *, root: str | Path | None = None) -> list[Cell]:
    """Every cell of an experiment, stage by stage (see the module docstring of the runner).

    Args:
        config (ExperimentConfig): the grid.

    Keyword Args:
        root (str | Path, optional): the cells' folder (default: ``config.root``).

    Returns:
        The cells, collect cells first, then annotate, train and eval; each once
        (BC trains once per grid point and reuses it in every train variant;
        policies that run no tools are evaluated once for every eval variant).

    Raises:
        ValueError, TypeError: for a value a stage's config refuses (e.g. a
            robosuite expert option on another env), naming the stage.

    Examples:
        >>> from talker_rl.experiments import ExperimentConfig
        >>> config = ExperimentConfig(name="d", tasks=["testing:point"], methods=["bc", "in_context"],
        ...                           demos=[3], seeds=[0, 1])
        >>> [c.stage for c in plan_cells(config)]
        ['collect', 'annotate', 'train', 'train', 'train', 'train', 'eval', 'eval', 'eval', 'eval']
    """
    return plan_grid(config, root=root)[0]


def plan_grid(config, *, root: str | Path | None = None) -> tuple[list[Cell], dict[tuple, str]]:
    """:func:`plan_cells` and the grid: ``(task, demos, train variant, eval variant, method, seed)`` -> eval cell id.

    Every grid point is listed, also those served by a shared cell (BC in every train
    variant, a tool-free policy in every eval variant, an eval variant equal to the
    training annotation by the plain evaluation).
    """
    root = Path(config.root if root is None else root)
    cells: dict[str, Cell] = {}
    grid: dict[tuple, str] = {}

    def add(cell: Cell) -> Cell:
        cells.setdefault(cell.id, cell)
        return cells[cell.id]

    from talker_rl.data._annotate import EvidenceConfig
    from talker_rl.experiments._config import EVAL_POLICY_KEYS
    from talker_rl.scripts.evaluate import EvalConfig

    # the `talker-rl eval` defaults of the eval_sweep keys every policy gets
    eval_defaults = {f.name: f.default for f in dataclasses.fields(EvalConfig) if f.name in EVAL_POLICY_KEYS}

    train_variants = _product(config.train_sweep)
    eval_variants = _eval_variants(config.eval_sweep)
    for variant in eval_variants:
        try:
            EvidenceConfig(**{k: v for k, v in variant.items() if k not in EVAL_POLICY_KEYS})
        except (ValueError, TypeError) as error:
            raise type(error)(f"eval_sweep variant {variant}: {error}") from error
    for task in config.tasks:
        slug = task_slug(task)
        collect_opts = config.stage_options("collect", task)
        annotate_opts = config.stage_options("annotate", task)
        train_opts = config.stage_options("train", task)
        eval_opts = config.stage_options("eval", task)
        chunk = int(train_opts.get("chunk_size", 8))
        for count, seed, spec in itertools.product(config.demos, config.seeds, config.method_specs()):
            base_seed = int(collect_opts.get("seed", 0))
            demo_seed = base_seed + 100000 * seed if config.demos_per_seed else base_seed
            demos = add(_make_cell(
                root, "collect", f"{slug}-n{count}-s{demo_seed}",
                {"env": task, "episodes": count, "out": "out", **collect_opts, "seed": demo_seed},
                labels={"task": task, "demos": count, "demo_seed": demo_seed}, outputs=("out",),
            ))
            for train_variant in train_variants:
                source, needs = demos, [demos.id]
                if spec.annotated:
                    # keyframes on the policy's decisions (every chunk_size steps), as the quickstart does
                    evidence = {"decision_every": chunk, **annotate_opts, **train_variant}
                    source = add(_make_cell(
                        root, "annotate", f"{slug}-n{count}-s{demo_seed}",
                        {"demos": str(demos.directory(root) / "out"), "write_to": "out", "out": "data_engine.json",
                         **evidence},
                        needs=[demos.id], outputs=("write_to", "out"),
                        labels={"task": task, "demos": count, "demo_seed": demo_seed,
                                "train_variant": variant_label(train_variant)},
                    ))
                    needs = [source.id]
                data = str(source.directory(root) / "out")
                labels = {"task": task, "method": spec.name, "demos": count, "seed": seed,
                          "train_variant": variant_label(train_variant) if spec.annotated else None}
                trained = add(_make_cell(
                    root, "train",
                    f"{slug}-n{count}-{spec.name}-seed{seed}",
                    {"demos": data, "evidence": spec.evidence, "scheme": spec.scheme, "out": "out",
                     **train_opts, "seed": seed},
                    needs=needs, outputs=("out",), labels=labels,
                ))
                policy = str(trained.directory(root) / "out")
                recorded = EvidenceConfig.from_dict(evidence).to_dict() if spec.annotated else {}
                for eval_variant in eval_variants:
                    # only what differs from the training annotation is overridden (tool-free policies: nothing);
                    # every policy reads the instructions
                    # (and the occlusion); at their defaults they are absent, so the cells planned before these
                    # options keep their ids
                    change = {k: v for k, v in eval_variant.items()
                              if k not in EVAL_POLICY_KEYS and recorded.get(k) != v} if spec.reads_tools else {}
                    given = {k: eval_variant[k] for k in EVAL_POLICY_KEYS
                             if k in eval_variant and eval_variant[k] != eval_defaults[k]}
                    shown = {**change, **given}
                    options = {"policy": policy, "env": task, "out": "out", **eval_opts, **given}
                    evaluated = add(_make_cell(
                        root, "eval",
                        f"{slug}-n{count}-{spec.name}-seed{seed}-{_variant_slug(shown)}",
                        options, needs=[trained.id], outputs=("out",), overrides=change,
                        labels={**labels, "eval_variant": variant_label(shown) if spec.reads_tools or shown else None},
                    ))
                    key = (task, count, variant_label(train_variant), variant_label(eval_variant), spec.name, seed)
                    grid[key] = evaluated.id
    return sorted(cells.values(), key=lambda c: STAGES.index(c.stage)), grid


def _family_cost(costs: dict, key: str, task: str) -> float:
    value = costs[key]
    if not isinstance(value, dict):
        return float(value)
    family = task.split(":", 1)[0]
    return float(value.get(family, value.get("robosuite", 0.0)))


def estimate_cost(config, cells: list[Cell] | None = None) -> dict:
    """The estimated wall time of every cell from unit costs (:data:`DEFAULT_COSTS`, updated by ``config.cost``).

    Returns:
        ``{"cells": {id: seconds}, "stages": {stage: {"cells", "seconds"}}, "total_s", "total_h"}``.

    Examples:
        >>> from talker_rl.experiments import ExperimentConfig
        >>> config = ExperimentConfig(name="d", tasks=["testing:point"], methods=["bc"], demos=[10],
        ...                           train={"steps": 100}, eval={"episodes": 20},
        ...                           cost={"startup_s": 0.0})
        >>> estimate_cost(config)["stages"]["train"]
        {'cells': 1, 'seconds': 5.0}
    """
    costs = {**DEFAULT_COSTS, **config.cost}
    cells = plan_cells(config) if cells is None else cells
    per_cell: dict[str, float] = {}
    stages = {stage: {"cells": 0, "seconds": 0.0} for stage in STAGES}
    for cell in cells:
        task = cell.labels["task"]
        c = cell.config
        if cell.stage == "collect":
            seconds = c["episodes"] * _family_cost(costs, "collect_s_per_episode", task)
        elif cell.stage == "annotate":
            seconds = cell.labels["demos"] * _family_cost(costs, "annotate_s_per_episode", task)
        elif cell.stage == "train":
            factor = costs["text_train_factor"] if c["scheme"] != "inject-action-only" else 1.0
            seconds = c["steps"] * _family_cost(costs, "train_s_per_step", task) * factor
        else:
            factor = costs["gen_cot_eval_factor"] if cell.labels.get("method") == "gen_cot" else 1.0
            seconds = c["episodes"] * _family_cost(costs, "eval_s_per_episode", task) * factor
        seconds += float(costs["startup_s"])
        per_cell[cell.id] = seconds
        stages[cell.stage]["cells"] += 1
        stages[cell.stage]["seconds"] += seconds
    total = sum(per_cell.values())
    return {"cells": per_cell, "stages": stages, "total_s": total, "total_h": total / 3600}
