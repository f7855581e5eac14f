"""Experiment grids of the paper's studies: config, resumable runner, aggregation (``talker-rl experiment``).

* :class:`ExperimentConfig` / :func:`load_experiment`: a grid of tasks x methods x demos x
  training seeds (x training-time and test-time evidence sweeps) from ``experiments/*.toml``.
* :func:`plan_cells`: its cells (collect -> annotate -> train -> eval), each with the
  exact ``talker-rl`` command; equal work has the same cell id in every experiment.
* :func:`run_experiment`: runs the unfinished cells, one folder per cell with a
  ``done.json`` written last; killed at any moment and started again, it redoes only the
  unfinished cells; :func:`run_when_ready` starts each cell as soon as the cells it
  needs are done (``jobs`` at a time).
* :func:`aggregate`: JSON, markdown tables and PNG plots of the finished eval cells.
* :func:`estimate_cost`: the plan's wall time from measured unit costs.
"""
from talker_rl.experiments._aggregate import (
    POOLING,
    aggregate,
    collect_groups,
    compare_experiments,
    format_rate,
    paired_comparisons,
)
from talker_rl.experiments._config import (
    EVAL_OVERRIDABLE,
    LAYOUTS,
    METHODS,
    MISSING_EVAL_OPTIONS,
    ExperimentConfig,
    MethodSpec,
    load_experiment,
)
from talker_rl.experiments._plan import DEFAULT_COSTS, STAGES, Cell, cell_command, estimate_cost, plan_cells
from talker_rl.experiments._runner import (
    CELL_FILE,
    DONE_FILE,
    cell_state,
    experiment_status,
    read_done,
    run_cell,
    run_experiment,
    run_when_ready,
)

__all__ = [
    "ExperimentConfig", "MethodSpec", "METHODS", "LAYOUTS", "EVAL_OVERRIDABLE", "MISSING_EVAL_OPTIONS",
    "load_experiment", "Cell", "plan_cells", "cell_command", "estimate_cost", "DEFAULT_COSTS", "STAGES",
    "run_experiment", "run_when_ready", "run_cell", "read_done", "cell_state", "experiment_status", "DONE_FILE",
    "CELL_FILE",
    "aggregate", "collect_groups", "compare_experiments", "format_rate", "paired_comparisons", "POOLING",
]
