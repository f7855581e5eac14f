"""Evaluation: checkpoints (discovery, the evidence record, the torchrl training checkpoint), statistics,
training curves, and seeded rollouts through torchrl envs."""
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
from talker_rl.evaluation._curves import save_curves
from talker_rl.evaluation._evaluate import caption_mode, evaluate
from talker_rl.evaluation._rollout import EVIDENCE_READ_KEY, EvalPolicy, StepRecorder, make_eval_env, run_episodes
from talker_rl.evaluation._stats import format_summary_table, summarize_task, wilson_interval

__all__ = [
    "evaluate",
    "caption_mode",
    "EvalPolicy",
    "StepRecorder",
    "EVIDENCE_READ_KEY",
    "make_eval_env",
    "run_episodes",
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
    "wilson_interval",
]
