"""Noise injection into a scripted expert's demonstrations (DART, Laskey et al. 2017)."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from talker_rl import schema
from talker_rl.envs.experts._base import ScriptedExpert

__all__ = ["PerturbedExpert", "relabel"]


class PerturbedExpert:
    """Play a scripted expert with correlated Gaussian noise added to its actions; keep its actions as labels.

    The env executes ``clip(a_t + n_t)`` where ``a_t`` is the expert's action
    and ``n_t`` an AR(1) noise ``n_t = rho * n_{t-1} + sqrt(1 - rho^2) * sigma * eps_t``
    (stationary standard deviation ``sigma``, ``eps_t ~ N(0, 1)``, ``n_{-1} = 0``)
    on the dimensions ``dims``. The closed-loop expert corrects the drift at
    the next steps, so the demonstrations visit the states a slightly wrong
    learner reaches and show the way back from them (DART). The expert's
    action is written at ``label_key``; :func:`relabel` makes it the stored
    ``"action"`` that behaviour cloning imitates.

    The noise is drawn from a generator of its own, re-seeded by
    :meth:`start_episode` (``talker-rl collect`` calls it with each episode's
    seed, so an episode is the same episode whatever was collected before it);
    without that call the stream continues from ``seed``.

    Args:
        expert (ScriptedExpert): the expert to perturb.

    Keyword Args:
        sigma (float): stationary noise standard deviation, in action units (the
            action box is [-1, 1] in every env here). Default 0.2.
        correlation (float): ``rho`` in [0, 1): 0 gives independent noise at
            each step, 0.9 a drift with a correlation time of about 10 steps. Default 0.
        dims (sequence of int, optional): the action dimensions that get noise.
            Default all but the last (the gripper command in every env here,
            left clean so that grasps stay intact).
        label_key (NestedKey): where the clean action goes. Default
            :data:`~talker_rl.schema.EXPERT_ACTION_KEY`.
        seed (int): the generator's seed until :meth:`start_episode`. Default 0.

    Raises:
        ValueError: for ``sigma < 0``, ``correlation`` outside [0, 1), or
            ``dims`` outside the action's dimensions.

    Examples:
        >>> from talker_rl.testing import PointTabletopEnv, PointTabletopExpert
        >>> env = PointTabletopEnv(image_size=16)
        >>> expert = PerturbedExpert(PointTabletopExpert(env), sigma=0.3, correlation=0.5)
        >>> _ = env.set_seed(3)
        >>> expert.start_episode(3)
        >>> td = env.rollout(5, policy=expert)
        >>> noise = td["action"] - td["expert_action"]
        >>> bool(noise.abs().sum() > 0), bool((noise[:, -1] == 0).all())  # the gripper stays clean
        (True, True)
        >>> relabel(td)["action"].equal(td["executed_action"])
        False
    """

    def __init__(
        self,
        expert: ScriptedExpert,
        *,
        sigma: float = 0.2,
        correlation: float = 0.0,
        dims: Sequence[int] | None = None,
        label_key: NestedKey = schema.EXPERT_ACTION_KEY,
        seed: int = 0,
    ) -> None:
        if not sigma >= 0:
            raise ValueError(f"sigma must be >= 0 (action units), got {sigma}.")
        if not 0 <= correlation < 1:
            raise ValueError(f"correlation must be in [0, 1), got {correlation}.")
        self.expert = expert
        self.env = expert.env
        self.action_key = expert.action_key
        self.label_key = label_key
        self.sigma = float(sigma)
        self.correlation = float(correlation)
        spec = self.env.full_action_spec[self.action_key]
        width = spec.shape[-1]
        dims = list(range(width - 1)) if dims is None else [int(d) for d in dims]
        if any(not 0 <= d < width for d in dims):
            raise ValueError(f"dims must index the {width} action dimensions, got {dims}.")
        self.dims = dims
        self._low = spec.space.low.to(torch.float32).cpu()
        self._high = spec.space.high.to(torch.float32).cpu()
        self._generator = torch.Generator().manual_seed(int(seed))
        self._noise = torch.zeros(len(dims))
        self._episode_seen: int | None = None

    def start_episode(self, seed: int) -> None:
        """Re-seed the noise for the episode played next (its noise starts at 0)."""
        self._generator.manual_seed(int(seed))
        self._noise.zero_()
        self._episode_seen = None

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._episode_seen != self.env.episode_index:
            self._episode_seen = self.env.episode_index
            self._noise.zero_()
        self.expert(tensordict)
        clean = tensordict.get(self.action_key)
        eps = torch.randn(len(self.dims), generator=self._generator)
        self._noise = self.correlation * self._noise + math.sqrt(1 - self.correlation**2) * self.sigma * eps
        executed = clean.detach().to("cpu", torch.float32).clone()
        executed[..., self.dims] += self._noise
        executed = torch.maximum(torch.minimum(executed, self._high), self._low)
        tensordict.set(self.label_key, clean.clone())
        tensordict.set(self.action_key, executed.to(clean.device, clean.dtype))
        return tensordict


def relabel(
    trajectory: TensorDictBase,
    *,
    action_key: NestedKey = schema.ACTION_KEY,
    label_key: NestedKey = schema.EXPERT_ACTION_KEY,
    executed_key: NestedKey = schema.EXECUTED_ACTION_KEY,
) -> TensorDictBase:
    """Make a :class:`PerturbedExpert` rollout's labels its actions, in place; return it.

    The executed (noisy) action moves to ``executed_key``, the expert's clean
    action from ``label_key`` to ``action_key``.

    Raises:
        KeyError: when ``trajectory`` has no ``label_key`` (not a
            :class:`PerturbedExpert` rollout).
    """
    if label_key not in trajectory.keys(include_nested=True):
        raise KeyError(
            f"relabel: the trajectory has no {label_key!r} entry; it was not played by a PerturbedExpert."
        )
    trajectory.set(executed_key, trajectory.get(action_key))
    trajectory.set(action_key, trajectory.pop(label_key))
    return trajectory
