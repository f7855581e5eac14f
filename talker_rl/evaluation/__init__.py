"""Evaluation: checkpoints (discovery, the evidence record, the torchrl training checkpoint), statistics,
training curves, seeded rollouts through torchrl envs (``SerialEnv`` / ``ParallelEnv``), and seeded evaluation during
training on ``torchrl.collectors.Evaluator``, evaluation on torchrl's collectors across worker processes or Ray
(:func:`evaluate_on_collector`), and the counterfactual-evidence probe."""
from talker_rl.evaluation._checkpoint import (
    CHECKPOINT_PREFIX,
    CHECKPOINTS_DIR,
    EVIDENCE_FILE,
    POLICY_DIR,
    checkpoint_rotation,
    find_policy_dir,
    latest_checkpoint,
    load_policy,
    read_evidence_record,
    save_policy,
    training_checkpoint,
    write_evidence_record,
)
from talker_rl.evaluation._collected import evaluate_on_collector
from talker_rl.evaluation._curves import save_curves
from talker_rl.evaluation._evaluate import EVIDENCE_OVERRIDABLE, caption_mode, evaluate, override_evidence
from talker_rl.evaluation._probe import counterfactual_pairs, counterfactual_probe, episode_steps
from talker_rl.evaluation._rollout import (
    EVIDENCE_READ_KEY,
    EvalPolicy,
    StepRecorder,
    grasp_fields,
    make_eval_env,
    run_episodes,
)
from talker_rl.evaluation._training import SeedSchedule, TrainingEvaluator, episode_metrics
from talker_rl.evaluation._stats import (
    first_grasp,
    format_summary_table,
    mcnemar_exact,
    summarize_task,
    wilson_interval,
)

__all__ = [
    "evaluate",
    "evaluate_on_collector",
    "override_evidence",
    "EVIDENCE_OVERRIDABLE",
    "caption_mode",
    "counterfactual_probe",
    "counterfactual_pairs",
    "episode_steps",
    "EvalPolicy",
    "StepRecorder",
    "EVIDENCE_READ_KEY",
    "make_eval_env",
    "run_episodes",
    "TrainingEvaluator",
    "SeedSchedule",
    "episode_metrics",
    "CHECKPOINT_PREFIX",
    "CHECKPOINTS_DIR",
    "EVIDENCE_FILE",
    "POLICY_DIR",
    "find_policy_dir",
    "latest_checkpoint",
    "load_policy",
    "read_evidence_record",
    "write_evidence_record",
    "save_policy",
    "training_checkpoint",
    "checkpoint_rotation",
    "save_curves",
    "format_summary_table",
    "summarize_task",
    "first_grasp",
    "grasp_fields",
    "wilson_interval",
    "mcnemar_exact",
]
