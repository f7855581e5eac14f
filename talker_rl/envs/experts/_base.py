"""The scripted-expert interface shared by every env family."""
from __future__ import annotations

import abc

import torch
from tensordict import TensorDictBase

from talker_rl import schema

__all__ = ["ScriptedExpert"]


class ScriptedExpert(abc.ABC):
    """A scripted demonstrator bound to one env instance.

    An expert reads the env's privileged simulator state (it is handed the env,
    not only observations) and writes an action into the TensorDict, so it is a
    policy for ``env.rollout(policy=expert)`` and TorchRL collectors. It notices
    a new episode through ``env.episode_index`` and restarts its state machine.

    Subclasses implement :meth:`reset` and :meth:`act`.

    Args:
        env: the talker_rl env (a :class:`~talker_rl.envs.MujocoTaskEnv`) to drive.

    Keyword Args:
        action_key (NestedKey): where to write the action. Default ``"action"``.
    """

    def __init__(self, env, *, action_key=schema.ACTION_KEY) -> None:
        self.env = env
        self.action_key = action_key
        self._episode_seen: int | None = None

    @abc.abstractmethod
    def reset(self) -> None:
        """Restart the state machine for a new episode."""

    @abc.abstractmethod
    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Return the next action (shape ``env.action_spec.shape``)."""

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._episode_seen != self.env.episode_index:
            self._episode_seen = self.env.episode_index
            self.reset()
        action = torch.as_tensor(self.act(tensordict), dtype=torch.float32)
        tensordict.set(self.action_key, action.to(self.env.device))
        return tensordict
