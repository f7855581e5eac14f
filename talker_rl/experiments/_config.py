"""The experiment config: a grid of tasks x methods x demos x training seeds, read from TOML or JSON."""
from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from talker_rl.evaluation._evaluate import EVIDENCE_OVERRIDABLE

__all__ = ["ExperimentConfig", "MethodSpec", "METHODS", "LAYOUTS", "load_experiment", "EVAL_OVERRIDABLE",
           "MISSING_EVAL_OPTIONS"]


@dataclass(frozen=True)
class MethodSpec:
    """How one method is trained: the train-sft ``scheme`` and ``evidence``.

    ``reads_tools`` says whether its evaluation runs the evidence pipeline (In-Context
    policies); BC reads empty captions and Gen-CoT writes its own evidence, so test-time
    evidence settings do not change their episodes.
    """

    name: str
    scheme: str
    evidence: str

    @property
    def reads_tools(self) -> bool:
        return self.evidence == "demos" and self.scheme != "generate"

    @property
    def annotated(self) -> bool:
        return self.evidence == "demos"


#: The built-in methods (paper: BC, (c) In-Context, (b) inject + supervise text, (a) Gen-CoT).
METHODS: dict[str, MethodSpec] = {
    "bc": MethodSpec("bc", "inject-action-only", "none"),
    "in_context": MethodSpec("in_context", "inject-action-only", "demos"),
    "supervise_text": MethodSpec("supervise_text", "inject-supervise-text", "demos"),
    "gen_cot": MethodSpec("gen_cot", "generate", "demos"),
}

#: Aggregation layouts: ``generic`` (every group), ``main_table`` and ``data_efficiency`` (issue 14's shapes).
LAYOUTS = ("generic", "main_table", "data_efficiency")

#: The ``eval_sweep`` keys that every policy gets (the others change the tools, which tool-free policies do
#: not run): ``instructions`` (``"env"`` / ``"heldout"``, ``talker-rl eval --instructions``) and
#: ``occlude_target`` (``false`` / ``true``, ``talker-rl eval --occlude-target``) with its options
#: :data:`OCCLUSION_OPTIONS`.
EVAL_POLICY_KEYS = ("instructions", "occlude_target", "occlude_fill", "occlude_margin")

#: The ``eval_sweep`` keys that apply only where ``occlude_target`` is true (``--occlude-fill``,
#: ``--occlude-margin``): a variant without occlusion drops them, so it is planned once.
OCCLUSION_OPTIONS = ("occlude_fill", "occlude_margin")

#: The ``eval_sweep`` keys: evidence fields that an evaluation can change at test time
#: (``talker-rl eval --evidence-override KEY=VALUE``) and :data:`EVAL_POLICY_KEYS`.
EVAL_OVERRIDABLE = (*EVIDENCE_OVERRIDABLE, *EVAL_POLICY_KEYS)

#: Test-time settings of the paper's studies that the evaluation cannot apply yet, and why.
MISSING_EVAL_OPTIONS = {
    "objects": "no env option for unseen objects or look-alike distractors",
}

# Fields of each stage's config that the runner sets itself (per cell), so a config may not set them.
_RUNNER_OWNED = {
    "collect": ("env", "episodes", "out", "overwrite"),
    "annotate": ("demos", "write_to", "episodes", "out", "overwrite", "examples"),
    "train": ("demos", "evidence", "scheme", "out", "seed", "overwrite", "resume"),
    "eval": ("policy", "out", "env", "evidence", "evidence_override", *EVAL_POLICY_KEYS),
}
_TOP_KEYS = ("name", "description", "layout", "tasks", "methods", "demos", "seeds", "root", "results",
             "demos_per_seed", "collect", "annotate", "train", "eval", "train_sweep", "eval_sweep", "overrides",
             "cost", "source")
_COST_KEYS = ("collect_s_per_episode", "annotate_s_per_episode", "train_s_per_step", "eval_s_per_episode",
              "gen_cot_eval_factor", "text_train_factor", "startup_s")


def _stage_class(stage: str):
    if stage == "collect":
        from talker_rl.scripts.collect import CollectConfig

        return CollectConfig
    if stage == "annotate":
        from talker_rl.scripts.data_engine import DataEngineConfig

        return DataEngineConfig
    if stage == "train":
        from talker_rl.scripts.train_sft import TrainSFTConfig

        return TrainSFTConfig
    from talker_rl.scripts.evaluate import EvalConfig

    return EvalConfig


def stage_fields(stage: str) -> list[str]:
    """The keys a config's ``[collect]``/``[annotate]``/``[train]``/``[eval]`` table may hold."""
    return [f.name for f in fields(_stage_class(stage)) if f.name not in _RUNNER_OWNED[stage]]


def _evidence_fields() -> list[str]:
    from talker_rl.data._annotate import EvidenceConfig

    return [f.name for f in fields(EvidenceConfig)]


def _check_table(where: str, table: Any, allowed: list[str] | tuple[str, ...]) -> dict:
    if not isinstance(table, dict):
        raise TypeError(f"{where} must be a table (dict), got {type(table).__name__}: {table!r}.")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(f"Unknown key(s) {unknown} in {where}. Valid keys: {sorted(allowed)}.")
    return dict(table)


def _check_sweep(where: str, sweep: Any, allowed: list[str] | tuple[str, ...], missing: dict[str, str]) -> dict:
    if not isinstance(sweep, dict):
        raise TypeError(f"{where} must be a table of lists, got {type(sweep).__name__}: {sweep!r}.")
    for key, values in sweep.items():
        if key in missing and key not in allowed:
            raise ValueError(f"{where}.{key} is not supported yet: {missing[key]}. Valid keys: {sorted(allowed)}.")
        if key not in allowed:
            raise ValueError(f"Unknown key {key!r} in {where}. Valid keys: {sorted(allowed)}.")
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}.{key} must be a non-empty list of values, got {values!r}.")
        if len({json.dumps(v) for v in values}) != len(values):
            raise ValueError(f"{where}.{key} lists a value twice: {values!r}.")
    return dict(sweep)


def _int_list(where: str, values: Any, low: int) -> list[int]:
    if not isinstance(values, list) or not values:
        raise ValueError(f"{where} must be a non-empty list of integers, got {values!r}.")
    for value in values:
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{where} must hold integers >= {low}, got {value!r} in {values!r}.")
    if len(set(values)) != len(values):
        raise ValueError(f"{where} lists a value twice: {values!r}.")
    return list(values)


@dataclass
class ExperimentConfig:
    """An experiment grid: ``tasks x methods x demos x seeds`` (x optional sweeps), validated on creation.

    Stored as TOML (or JSON) under ``experiments/``; see docs/experiments.md for the format.
    ``collect`` / ``annotate`` / ``train`` / ``eval`` hold the fields of
    ``talker-rl collect`` / ``data-engine`` / ``train-sft`` / ``eval`` shared by every
    cell (snake_case names, not the fields the runner sets per cell). ``train_sweep``
    sweeps annotation (evidence) fields at training time (each value trains new
    In-Context policies, e.g. ``period`` for the gating study or ``single_template``
    for the renderer study); ``eval_sweep`` sweeps evidence fields at test time only
    (:data:`EVAL_OVERRIDABLE`); both sweeps are full products. ``overrides`` maps a task
    to per-stage tables that replace the shared ones for that task.

    Examples:
        >>> config = ExperimentConfig(name="demo", tasks=["testing:point"], methods=["bc", "in_context"])
        >>> [m.scheme for m in config.method_specs()]
        ['inject-action-only', 'inject-action-only']
        >>> ExperimentConfig(name="x", tasks=["testing:point"], methods=["cot"])  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ValueError: Unknown method 'cot' in methods. Valid methods: ['bc', 'in_context', 'supervise_text', 'gen_cot'] ...
    """

    name: str
    """output name of the aggregated files (<results>/<name>.json, .md, .png)"""
    tasks: list = field(default_factory=list)
    """env names (see `talker-rl envs`)"""
    methods: list = field(default_factory=lambda: ["bc", "in_context"])
    """built-in method names, or tables {name, scheme, evidence} for other train-sft schemes"""
    demos: list = field(default_factory=lambda: [50])
    """demonstration counts"""
    seeds: list = field(default_factory=lambda: [0])
    """training seeds (weights and batches)"""
    description: str = ""
    """what the experiment measures (copied into the results)"""
    layout: str = "generic"
    """aggregation layout: generic, main_table or data_efficiency"""
    root: str = "runs/experiments"
    """folder of the cell directories (shared by experiments: equal cells are reused)"""
    results: str = "docs/results"
    """folder of the aggregated JSON, markdown and PNG files"""
    demos_per_seed: bool = False
    """collect separate demos for every training seed (default: one demo set per task and count)"""
    collect: dict = field(default_factory=dict)
    annotate: dict = field(default_factory=dict)
    train: dict = field(default_factory=dict)
    eval: dict = field(default_factory=dict)
    train_sweep: dict = field(default_factory=dict)
    eval_sweep: dict = field(default_factory=dict)
    overrides: dict = field(default_factory=dict)
    cost: dict = field(default_factory=dict)
    """unit costs of the plan's estimate (see talker_rl.experiments.DEFAULT_COSTS)"""
    source: str = ""
    """the config file it was read from"""

    def __post_init__(self) -> None:
        from talker_rl.envs._registry import available_envs

        if not isinstance(self.name, str) or not self.name or not all(c.isalnum() or c in "-_" for c in self.name):
            raise ValueError(f"name must be a non-empty string of letters, digits, '-' and '_', got {self.name!r}.")
        if not isinstance(self.tasks, list) or not self.tasks:
            raise ValueError(f"tasks must be a non-empty list of env names (see `talker-rl envs`), got {self.tasks!r}.")
        known = available_envs()
        for task in self.tasks:
            if task not in known:
                raise ValueError(f"Unknown task {task!r} in tasks. Valid tasks: {known}.")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks lists a task twice: {self.tasks!r}.")
        if not isinstance(self.methods, list) or not self.methods:
            raise ValueError(f"methods must be a non-empty list, got {self.methods!r}. Valid methods: {list(METHODS)}.")
        specs = self.method_specs()
        if len({s.name for s in specs}) != len(specs):
            raise ValueError(f"methods lists a method twice: {[s.name for s in specs]}.")
        self.demos = _int_list("demos", self.demos, 1)
        self.seeds = _int_list("seeds", self.seeds, 0)
        if self.layout not in LAYOUTS:
            raise ValueError(f"Unknown layout {self.layout!r}. Valid layouts: {list(LAYOUTS)}.")
        for stage in ("collect", "annotate", "train", "eval"):
            table = _check_table(f"[{stage}]", getattr(self, stage), stage_fields(stage))
            setattr(self, stage, table)
        evidence = _evidence_fields()
        self.train_sweep = _check_sweep("train_sweep", self.train_sweep, evidence, {})
        self.eval_sweep = _check_sweep("eval_sweep", self.eval_sweep, EVAL_OVERRIDABLE, MISSING_EVAL_OPTIONS)
        for value in self.eval_sweep.get("occlude_target", []):
            if not isinstance(value, bool):
                raise ValueError(f"eval_sweep.occlude_target must hold true / false, got {value!r}.")
        for value in self.eval_sweep.get("occlude_fill", []):
            if value not in ("median", "interpolate"):
                raise ValueError(f"eval_sweep.occlude_fill must hold 'median' / 'interpolate', got {value!r}.")
        for value in self.eval_sweep.get("occlude_margin", []):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"eval_sweep.occlude_margin must hold integers >= 0, got {value!r}.")
        if any(key in self.eval_sweep for key in OCCLUSION_OPTIONS) and True not in self.eval_sweep.get(
            "occlude_target", []
        ):
            raise ValueError(
                f"eval_sweep sets {[k for k in OCCLUSION_OPTIONS if k in self.eval_sweep]} but no variant occludes "
                f"the target: add occlude_target = [true] (or [false, true]) to eval_sweep."
            )
        if not isinstance(self.overrides, dict):
            raise TypeError(f"overrides must be a table of task -> stage tables, got {self.overrides!r}.")
        for task, stages in self.overrides.items():
            if task not in self.tasks:
                raise ValueError(f"Unknown task {task!r} in overrides. Valid tasks: the config's tasks {self.tasks}.")
            stages = _check_table(f"overrides.{task!r}", stages, ("collect", "annotate", "train", "eval"))
            for stage, table in stages.items():
                _check_table(f"overrides.{task!r}.{stage}", table, stage_fields(stage))
        from talker_rl.experiments._plan import DEFAULT_COSTS

        _check_table("[cost]", self.cost, list(DEFAULT_COSTS))
        if self.layout == "main_table" and (len(self.demos) != 1 or self.train_sweep or self.eval_sweep):
            raise ValueError(
                f"layout 'main_table' needs one demos count and no sweeps, got demos={self.demos}, "
                f"train_sweep={self.train_sweep}, eval_sweep={self.eval_sweep}; use layout 'generic'."
            )
        if self.layout == "data_efficiency" and (self.train_sweep or self.eval_sweep):
            raise ValueError("layout 'data_efficiency' takes no sweeps; use layout 'generic'.")
        # every cell's stage config is built once, so that bad values fail here, before any work
        from talker_rl.experiments._plan import plan_cells

        plan_cells(self)

    def method_specs(self) -> list[MethodSpec]:
        """The methods as :class:`MethodSpec` (built-in names or tables)."""
        from talker_rl.modules import SCHEMES

        specs = []
        for method in self.methods:
            if isinstance(method, str):
                if method not in METHODS:
                    raise ValueError(f"Unknown method {method!r} in methods. Valid methods: {list(METHODS)} "
                                     "(or a table {name, scheme, evidence}).")
                specs.append(METHODS[method])
                continue
            table = _check_table(f"method {method!r}", method, ("name", "scheme", "evidence"))
            name, scheme, evidence = table.get("name"), table.get("scheme"), table.get("evidence", "demos")
            if not isinstance(name, str) or not name.isidentifier():
                raise ValueError(f"a method table needs a name (letters, digits, '_'), got {name!r}.")
            if scheme not in SCHEMES:
                raise ValueError(f"Unknown scheme {scheme!r} of method {name!r}. Valid schemes: {list(SCHEMES)}.")
            if evidence not in ("demos", "none"):
                raise ValueError(f"Unknown evidence {evidence!r} of method {name!r}. Valid: ['demos', 'none'].")
            specs.append(MethodSpec(name, scheme, evidence))
        return specs

    def stage_options(self, stage: str, task: str) -> dict:
        """The shared ``stage`` table with the task's override applied."""
        return {**getattr(self, stage), **self.overrides.get(task, {}).get(stage, {})}

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def load_experiment(path: str | Path, **changes) -> ExperimentConfig:
    """Read an experiment config from a ``.toml`` or ``.json`` file.

    Args:
        path: the config file.

    Keyword Args:
        changes: fields to replace (e.g. ``root=``), applied before validation.

    Raises:
        FileNotFoundError: for a missing file.
        ValueError: for another suffix, a parse error, or an invalid config.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "tiny.toml"
        >>> _ = path.write_text('name = "tiny"\\ntasks = ["testing:point"]\\nmethods = ["bc"]\\n')
        >>> load_experiment(path).methods
        ['bc']
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"experiment config {str(path)!r} does not exist (see experiments/*.toml).")
    text = path.read_text()
    if path.suffix == ".toml":
        import tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise ValueError(f"experiment config {str(path)!r} is not valid TOML: {error}.") from error
    elif path.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"experiment config {str(path)!r} is not valid JSON: {error}.") from error
    else:
        raise ValueError(f"experiment config {str(path)!r}: expected a .toml or .json file, got {path.suffix!r}.")
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"Unknown key(s) {unknown} in {str(path)!r}. Valid keys: {sorted(_TOP_KEYS)}.")
    if "name" not in data:
        raise ValueError(f"experiment config {str(path)!r} needs a name.")
    data.setdefault("source", str(path))
    data.update({k: v for k, v in changes.items() if v not in (None, "")})
    return ExperimentConfig(**data)
