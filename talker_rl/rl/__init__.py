"""The GRPO stage's data path and update: group rollouts on torchrl envs, a decision replay buffer, the update.

:func:`collect_groups` plays ``M`` sampled episodes from each seeded initial
state (chunk execution, optional evidence transforms, the sparse reward of
Eq. 5) and returns one row per decision (on batched envs in this process;
:func:`collect_groups_on_collector` plays them on torchrl's collectors, in
worker processes or Ray actors); :func:`grpo_update` computes the
group-relative advantages (Eq. 7) and runs :class:`~talker_rl.objectives.GRPOLoss`
(Eq. 8) over a torchrl replay buffer of those rows. ``talker-rl train-grpo``
(:mod:`talker_rl.scripts.train_grpo`) is the loop around them.
"""
from talker_rl.rl._groups import (
    EPISODE_KEYS,
    TemperatureSampling,
    collect_groups,
    collect_groups_on_collector,
    make_group_env,
)
from talker_rl.rl._update import UPDATE_METRICS, decision_buffer, grpo_update

__all__ = [
    "TemperatureSampling",
    "make_group_env",
    "collect_groups",
    "collect_groups_on_collector",
    "EPISODE_KEYS",
    "decision_buffer",
    "grpo_update",
    "UPDATE_METRICS",
]
