"""Meta-World's own scripted policies as talker_rl experts."""
from __future__ import annotations

import warnings

import numpy as np
import torch
from tensordict import TensorDictBase

from talker_rl import schema
from talker_rl.envs.experts._base import ScriptedExpert

__all__ = ["MetaWorldExpert"]


def _policy_class(task: str):
    # metaworld.policies.ENV_POLICY_MAP: "pick-place-v3" -> SawyerPickPlaceV3Policy, ...
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise ValueError(
            f"No metaworld scripted policy for task {task!r}. "
            f"Available: {sorted(ENV_POLICY_MAP)}."
        )
    return ENV_POLICY_MAP[task]


class MetaWorldExpert(ScriptedExpert):
    """The scripted policy metaworld ships for the env's task
    (``metaworld.policies.ENV_POLICY_MAP[env.task]``, e.g.
    ``SawyerPickPlaceV3Policy``), fed with the env's current raw 39-dim
    observation (``env.raw_observation``, goal included).

    The policies are stateless (each action is a function of the current
    observation), so :meth:`reset` has nothing to restart. Their actions are
    clipped to the action spec ([-1, 1]); metaworld's "Constant(s) may be too
    high" warnings about that clipping are silenced.

    Measured success with ``MetaWorldEnv(render=False)``, 500-step episodes,
    ``set_seed(s)`` for episode ``s``: pick-place-v3, reach-v3, drawer-open-v3
    50/50 each; over all 50 tasks at 20 episodes each, 47 tasks reach >= 90 %
    (40 of them 100 %), box-close-v3, peg-insert-side-v3 and soccer-v3 17/20.

    Args:
        env (MetaWorldEnv): the env to drive.

    Keyword Args:
        action_key (NestedKey): where to write the action. Default ``"action"``.

    Raises:
        TypeError: when ``env`` is not a :class:`~talker_rl.envs.MetaWorldEnv`.

    Examples:
        >>> from talker_rl.envs import MetaWorldEnv
        >>> from talker_rl.envs.experts import MetaWorldExpert
        >>> env = MetaWorldEnv("reach-v3", render=False)
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(500, policy=MetaWorldExpert(env), break_when_any_done=True)
        >>> bool(rollout["next", "success"][-1])
        True
        >>> env.close()
    """

    def __init__(self, env, *, action_key=schema.ACTION_KEY) -> None:
        from talker_rl.envs._metaworld import MetaWorldEnv

        if not isinstance(env, MetaWorldEnv):
            raise TypeError(
                f"MetaWorldExpert needs a MetaWorldEnv, got {type(env).__name__}. "
                "Use talker_rl.envs.experts.make_expert(env) to pick the right expert."
            )
        super().__init__(env, action_key=action_key)
        self.policy = _policy_class(env.task)()

    def reset(self) -> None:
        """Nothing to restart: metaworld's policies are stateless."""

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            action = self.policy.get_action(self.env.raw_observation)
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return torch.as_tensor(action, dtype=torch.float32)
