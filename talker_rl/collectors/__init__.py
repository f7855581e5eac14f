"""Seeded episodes across worker processes and machines on torchrl's collectors (``MultiSyncCollector``, ``RayCollector``).

See :mod:`talker_rl.collectors._seeded` for how the episodes stay the same whatever the number of workers.
"""
from talker_rl.collectors._seeded import (
    BACKENDS,
    EXPERT_ACTION_KEY,
    SEED_TAG_KEY,
    STEP_TAG_KEY,
    ExpertAction,
    ExpertPolicy,
    ScheduledSeeds,
    SeededCollector,
    SeededWorkerEnv,
    WorkerDiedError,
    check_ray,
    worker_seeds,
)

__all__ = [
    "BACKENDS",
    "EXPERT_ACTION_KEY",
    "SEED_TAG_KEY",
    "STEP_TAG_KEY",
    "ExpertAction",
    "ExpertPolicy",
    "ScheduledSeeds",
    "SeededCollector",
    "SeededWorkerEnv",
    "WorkerDiedError",
    "check_ray",
    "worker_seeds",
]
