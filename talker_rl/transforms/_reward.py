"""SparseTaskReward: the GRPO stage's episode-end reward (paper Eq. 5).

``R = alpha_s * 1[success] + alpha_f * 1[every tool call of the episode parsed]``,
paid once, on the step that ends the episode; every other step gets 0. No
dense terms. Whether every call parsed so far is state, so it rides in the
TensorDict as torchrl's ``StepCounter`` keeps its count: read from the
step's input, written for the next step, reset to ``True`` on the rows that
``"_reset"`` marks.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.transforms._base import _require

__all__ = ["SparseTaskReward"]


def _flag(value: torch.Tensor | None, shape: torch.Size, default: bool) -> torch.Tensor:
    if value is None:
        return torch.full((*shape, 1), default, dtype=torch.bool)
    return value.reshape(*shape, -1).any(-1, keepdim=True).bool()


class SparseTaskReward(Transform):
    """Writes the sparse success + format reward at the end of each episode.

    On every step::

        format_ok' = format_ok AND call_parsed          (True after a reset)
        reward     = done * (success_weight * success + format_weight * format_ok')

    where ``call_parsed`` is the flag a tool-call gate writes for the step
    (``False`` when the policy emitted a call that does not parse; ``True``
    when it parsed or no call was made). Without that key every step counts
    as parsed, so the format term is the constant ``format_weight`` (which a
    group-relative advantage cancels). The env's own reward at
    ``reward_key`` is replaced.

    In an env the transform reads the previous ``format_ok`` from the step's
    input (declared in the observation spec, carried by ``step_mdp``); called
    on stored data (``forward``) each row is computed alone from its own
    ``("next", ...)`` entries, so replay-buffer samples need no time order.

    Keyword Args:
        success_weight (float): ``alpha_s``. Default 1.0.
        format_weight (float): ``alpha_f``. Default 0.1.
        success_key (NestedKey): sparse success, bool ``[*B, 1]``. Default ``schema.SUCCESS_KEY``.
        done_key (NestedKey): episode end. Default ``schema.DONE_KEY``.
        call_parsed_key (NestedKey): the step's tool-call parse flag (optional
            in the data). Default ``schema.TOOL_CALL_PARSED_KEY``.
        format_ok_key (NestedKey): the carried "every call parsed" flag.
            Default ``schema.FORMAT_OK_KEY``.
        reward_key (NestedKey): output. Default ``schema.REWARD_KEY``.

    Raises:
        ValueError: for a negative weight or both weights 0.
        KeyError: when the success or done flag is missing.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=4), SparseTaskReward(format_weight=0.5))
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(10, lambda td: td.set("action", torch.zeros(4)))
        >>> print(rollout["next", "reward"].squeeze(-1).tolist())  # no success; every (absent) call parsed
        [0.0, 0.0, 0.0, 0.5]
    """

    def __init__(
        self,
        *,
        success_weight: float = 1.0,
        format_weight: float = 0.1,
        success_key: NestedKey = schema.SUCCESS_KEY,
        done_key: NestedKey = schema.DONE_KEY,
        call_parsed_key: NestedKey = schema.TOOL_CALL_PARSED_KEY,
        format_ok_key: NestedKey = schema.FORMAT_OK_KEY,
        reward_key: NestedKey = schema.REWARD_KEY,
    ) -> None:
        if float(success_weight) < 0 or float(format_weight) < 0:
            raise ValueError(
                f"success_weight and format_weight must be >= 0, got {success_weight} and {format_weight}."
            )
        if float(success_weight) == 0 and float(format_weight) == 0:
            raise ValueError("success_weight and format_weight are both 0: the reward would be constant.")
        super().__init__(in_keys=[success_key, done_key], out_keys=[reward_key, format_ok_key])
        self.success_weight = float(success_weight)
        self.format_weight = float(format_weight)
        self.success_key = success_key
        self.done_key = done_key
        self.call_parsed_key = call_parsed_key
        self.format_ok_key = format_ok_key
        self.reward_key = reward_key

    def _reward(self, next_td: TensorDictBase, format_ok: torch.Tensor) -> torch.Tensor:
        shape = next_td.batch_size
        success = _flag(_require(self, next_td, self.success_key, "success_key"), shape, False)
        done = _flag(_require(self, next_td, self.done_key, "done_key"), shape, False)
        value = self.success_weight * success.float() + self.format_weight * format_ok.float()
        return torch.where(done, value, torch.zeros_like(value))

    def _write(self, next_td: TensorDictBase, format_ok: torch.Tensor) -> TensorDictBase:
        device = next_td.device
        next_td.set(self.format_ok_key, format_ok.to(device))
        next_td.set(self.reward_key, self._reward(next_td, format_ok).to(device))
        return next_td

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        shape = next_tensordict.batch_size
        previous = _flag(tensordict.get(self.format_ok_key, None), shape, True)
        parsed = _flag(next_tensordict.get(self.call_parsed_key, None), shape, True)
        return self._write(next_tensordict, previous.cpu() & parsed.cpu())

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = tensordict_reset.batch_size
        reset = None if tensordict is None else tensordict.get("_reset", None)
        ok = torch.ones((*shape, 1), dtype=torch.bool)
        if reset is not None and tensordict.get(self.format_ok_key, None) is not None:
            # partial reset: rows that keep running keep their flag
            kept = _flag(tensordict.get(self.format_ok_key), shape, True).cpu()
            ok = torch.where(_flag(reset, shape, True).cpu(), ok, kept)
        tensordict_reset.set(self.format_ok_key, ok.to(tensordict_reset.device))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reward of stored steps, each row alone: reads ``("next", ...)`` flags, writes ``("next", reward)``."""
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise KeyError(
                "SparseTaskReward: forward reads the step's outcome under 'next' (done, success); the "
                "tensordict has no 'next' entry. Pass stored transitions (env.rollout / collector output)."
            )
        shape = next_td.batch_size
        format_ok = next_td.get(self.format_ok_key, None)
        if format_ok is None:
            format_ok = _flag(next_td.get(self.call_parsed_key, None), shape, True)
        next_td.set(self.reward_key, self._reward(next_td, _flag(format_ok, shape, True)).to(next_td.device))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = Categorical(2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=observation_spec.device)
        observation_spec[self.format_ok_key] = spec
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        reward_spec[self.reward_key] = Unbounded(
            shape=(*reward_spec.shape, 1), dtype=torch.float32, device=reward_spec.device
        )
        return reward_spec
