"""Action chunks relative to the state (delta actions), for absolute joint-position targets.

An env whose action is an absolute joint-position target and whose state
holds the joint positions on the same scale (the G1 tabletop: "feeding the
state back as the action holds the pose") asks a policy that tokenizes the
action to reproduce its own joint state in the output bins: over the G1
pick-named demos a target differs from the joint's position by 0.019 on
average, 2.5 of 256 bins over ``[-1, 1]``, while the targets spread over
about 20 bins. Encoding each dimension ``d`` of the chunk as
``(chunk[t, d] - state[d]) / scale``, the state at the chunk's first step,
turns "hold the pose" into the bin of 0 and spends the bins on the motion
(the delta actions of openpi's ``DeltaActions``, where the gripper stays
absolute in the same way). :class:`RelativeActionChunk` is that map and its
inverse.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = ["RelativeActionChunk", "parse_dims"]


def parse_dims(text: str) -> list[int]:
    """Dimension indices from a command-line list: ``"0-6,8-14"`` -> ``[0, ..., 6, 8, ..., 14]``.

    Raises:
        ValueError: for an entry that is not an integer or an ``a-b`` range with ``a <= b``.

    Examples:
        >>> parse_dims("0-2,5")
        [0, 1, 2, 5]
        >>> parse_dims("")
        []
    """
    dims: list[int] = []
    for part in str(text).replace(" ", "").split(","):
        if not part:
            continue
        first, sep, last = part.partition("-")
        try:
            low = int(first)
            high = int(last) if sep else low
        except ValueError:
            raise ValueError(
                f"could not read {part!r} of the dimension list {text!r}: give integers and ranges like '0-6,8-14'."
            ) from None
        if high < low or low < 0:
            raise ValueError(f"the range {part!r} of {text!r} must read 'a-b' with 0 <= a <= b.")
        dims.extend(range(low, high + 1))
    return dims


class RelativeActionChunk(Transform):
    """Write the action chunk relative to the state at its first step (a replay-buffer transform).

    On the dimensions ``dims``: ``relative[t, d] = clamp((chunk[t, d] - state[d]) / scale, low[d], high[d])``
    with ``state`` the row's own state (the step where the chunk starts);
    the other dimensions (grippers) are copied. Every row is computed from
    its own chunk and state, so random replay-buffer samples need no time
    dimension. :meth:`absolute` is the inverse a policy applies to the
    chunk it decodes (clamped to the action bounds); a relative value at the
    bound is a clipped step, so ``scale`` should cover the steps the chunk
    takes (the G1 expert's first four steps: 95 % within 0.22).

    The state's dimension ``d`` must be on the action's scale for every ``d``
    in ``dims`` (feeding it back as the action holds the pose).

    Args:
        dims (sequence of int): the relative action dimensions.

    Keyword Args:
        scale (float): state units per unit of the relative action. Default ``0.25``.
        low, high (float or tensor ``[A]``): the action bounds (the action
            tokenizer's); both ends of the clamp. Defaults ``-1.0`` and ``1.0``.
        in_key (NestedKey): the absolute chunk ``[*B, H, A]``. Default ``schema.ACTION_CHUNK_KEY``.
        state_key (NestedKey): the state ``[*B, S]``. Default ``schema.STATE_KEY``.
        out_key (NestedKey): the relative chunk. Default ``schema.RELATIVE_ACTION_CHUNK_KEY``.

    Raises:
        ValueError: for empty or repeated ``dims``, a negative dimension, a
            ``scale`` that is not a positive finite number, or ``high <= low``;
            at a call, a chunk or state too small for ``dims``.
        KeyError: at a call, when the chunk or the state is missing (named with the transform).

    Examples:
        >>> from tensordict import TensorDict
        >>> t = RelativeActionChunk([0], scale=0.5)
        >>> td = TensorDict({("vla_action", "chunk"): torch.tensor([[[0.3, 1.0], [0.6, -1.0]]]),
        ...                  ("observation", "state"): torch.tensor([[0.2, 0.0]])}, batch_size=[1])
        >>> rel = t(td)["relative_action", "chunk"]
        >>> [[round(v, 3) for v in row] for row in rel[0].tolist()]
        [[0.2, 1.0], [0.8, -1.0]]
        >>> [[round(v, 3) for v in row] for row in t.absolute(rel, td["observation", "state"])[0].tolist()]
        [[0.3, 1.0], [0.6, -1.0]]
    """

    def __init__(
        self,
        dims: Sequence[int],
        *,
        scale: float = 0.25,
        low: float | torch.Tensor = -1.0,
        high: float | torch.Tensor = 1.0,
        in_key: NestedKey = schema.ACTION_CHUNK_KEY,
        state_key: NestedKey = schema.STATE_KEY,
        out_key: NestedKey = schema.RELATIVE_ACTION_CHUNK_KEY,
    ) -> None:
        dims = [int(d) for d in dims]
        if not dims:
            raise ValueError("dims must name at least one action dimension (e.g. [0, 1, 2]); got none.")
        if len(set(dims)) != len(dims) or min(dims) < 0:
            raise ValueError(f"dims must be distinct non-negative indices, got {dims}.")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive finite number (state units per relative unit), got {scale!r}.")
        low_t = torch.as_tensor(low, dtype=torch.float32).flatten()
        high_t = torch.as_tensor(high, dtype=torch.float32).flatten()
        if bool((high_t <= low_t).any()):
            raise ValueError(f"high must be > low in every dimension, got low={low_t.tolist()} and high={high_t.tolist()}.")
        super().__init__(in_keys=[in_key, state_key], out_keys=[out_key])
        self.dims = sorted(dims)
        self.scale = float(scale)
        self.low, self.high = low_t, high_t
        self.in_key, self.state_key, self.out_key = in_key, state_key, out_key

    def _bounds(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The clamp bounds of the relative dimensions, shaped ``[len(dims)]`` on ``like``'s device."""
        index = torch.as_tensor(self.dims)
        low, high = self.low, self.high
        low = low[index] if low.numel() > 1 else low.expand(len(self.dims))
        high = high[index] if high.numel() > 1 else high.expand(len(self.dims))
        return low.to(like), high.to(like)

    def _check(self, chunk: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The state's relative dimensions broadcast against ``chunk`` ``[*B, (N,) H, A]``."""
        need = self.dims[-1] + 1
        if chunk.ndim < 2 or chunk.shape[-1] < need:
            raise ValueError(
                f"{type(self).__name__}: the chunk must be [*B, H, A] with A > {self.dims[-1]} (dims={self.dims}), "
                f"got {tuple(chunk.shape)}."
            )
        if state.shape[-1] < need:
            raise ValueError(
                f"{type(self).__name__}: the state has {state.shape[-1]} dimensions but dims={self.dims} needs "
                f"{need}; the relative dimensions must be state dimensions on the action's scale."
            )
        picked = state[..., self.dims].to(chunk)
        while picked.ndim < chunk.ndim:  # [*B, d] -> [*B, 1, d] (or [*B, 1, 1, d] over samples)
            picked = picked.unsqueeze(-2)
        return picked

    def relative(self, chunk: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``chunk`` ``[*B, H, A]`` relative to ``state`` ``[*B, S]`` (see the class docstring)."""
        picked = self._check(chunk, state)
        low, high = self._bounds(chunk)
        out = chunk.clone()
        delta = (chunk[..., self.dims] - picked) / self.scale
        out[..., self.dims] = torch.maximum(torch.minimum(delta, high), low)
        return out

    def absolute(self, relative: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The absolute chunk of a relative one: ``state + scale * relative`` on ``dims``, clamped to the bounds."""
        picked = self._check(relative, state)
        low, high = self._bounds(relative)
        out = relative.clone()
        value = picked + self.scale * relative[..., self.dims]
        out[..., self.dims] = torch.maximum(torch.minimum(value, high), low)
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.in_key, None)
        state = tensordict.get(self.state_key, None)
        for key, value in ((self.in_key, chunk), (self.state_key, state)):
            if value is None:
                raise KeyError(
                    f"{type(self).__name__}: {key!r} is missing; it reads the action chunk (GatherActionChunks "
                    "writes it) and the state of the row where the chunk starts."
                )
        tensordict.set(self.out_key, self.relative(chunk.float(), state.float()))
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def config_dict(self) -> dict:
        """``{"dims", "scale"}``: what a policy checkpoint records to rebuild the map."""
        return {"dims": list(self.dims), "scale": self.scale}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(dims={self.dims}, scale={self.scale})"
