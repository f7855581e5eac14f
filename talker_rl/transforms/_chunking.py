"""ChunkExecution: an env transform that executes a policy's action chunk, one env step per action."""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import MultiAction

from talker_rl import schema

__all__ = ["ChunkExecution"]


class ChunkExecution(MultiAction):
    """Execute the first ``execute`` actions of each chunk the policy writes, open loop.

    torchrl's :class:`~torchrl.envs.transforms.MultiAction` reading the VLA
    chunk key: one outer ``env.step`` is one policy decision; the actions
    ``chunk[..., :execute, :]`` are stepped one by one through the transforms
    placed *before* this one (the evidence pipeline runs on every env step),
    stopping early for the rows that are done. The transforms placed after it
    run once per decision. ``execute=None`` executes the whole chunk
    (receding-horizon replanning every ``execute`` steps otherwise).

    Reads ``chunk_key`` ``[*B, H, A]`` (``H >= execute``); writes
    ``action_key`` ``[*B, A]`` for each inner step. Rewards are not stacked:
    the outer step carries the last inner step's reward (add
    :class:`~torchrl.envs.transforms.RewardSum` before this transform for the
    episode total).

    Keyword Args:
        execute (int, optional): actions executed per decision (``None``: all of them).
        chunk_key (NestedKey): defaults to ``("vla_action", "chunk")``.
        action_key (NestedKey): the base env's action. Defaults to ``"action"``.

    Raises:
        ValueError: for ``execute < 1``; at step time, for a chunk shorter than
            ``execute`` or whose action size differs from the env's.

    Examples:
        >>> import torch
        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16), StepCounter())
        >>> _ = env.append_transform(ChunkExecution(execute=3))
        >>> td = env.reset()
        >>> td["vla_action", "chunk"] = torch.zeros(4, 4)
        >>> int(env.step(td)["next", "step_count"])  # one decision, three env steps
        3
    """

    def __init__(
        self,
        *,
        execute: int | None = None,
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        action_key: NestedKey = schema.ACTION_KEY,
    ) -> None:
        if execute is not None and int(execute) < 1:
            raise ValueError(f"execute must be >= 1 or None, got {execute}.")
        super().__init__(action_key=action_key, chunk_key=chunk_key, stack_rewards=False)
        self.execute = None if execute is None else int(execute)
        self.chunk_key = chunk_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(
                f"{type(self).__name__}: the policy wrote no action chunk at {self.chunk_key!r} "
                "([*B, H, A]); pass chunk_key=<the key your policy writes>."
            )
        try:
            action_dim = int(self.parent.action_spec.shape[-1])
        except (AttributeError, IndexError, KeyError):
            action_dim = None
        if action_dim is not None and chunk.shape[-1] != action_dim:
            raise ValueError(
                f"the policy's actions have {chunk.shape[-1]} dimensions but the env takes {action_dim}; "
                "evaluate a policy trained on this env's action space."
            )
        if self.execute is not None:
            if chunk.shape[-2] < self.execute:
                raise ValueError(
                    f"the chunk holds {chunk.shape[-2]} actions but execute={self.execute}; "
                    f"use execute <= the policy's chunk_size."
                )
            tensordict = tensordict.clone(False)
            tensordict.set(self.chunk_key, chunk[..., : self.execute, :])
        return super()._inv_call(tensordict)
