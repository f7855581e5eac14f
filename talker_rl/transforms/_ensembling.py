"""TemporalEnsembling: ACT's temporal ensemble of overlapping action chunks, as an env transform."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from talker_rl import schema
from talker_rl.transforms._base import _check_batch, _reset_rows, _set_spec

__all__ = ["TemporalEnsembling", "ensemble_weights"]


def ensemble_weights(valid: torch.Tensor, coeff: float) -> torch.Tensor:
    """Normalised weights over the ages of the predictions for the current step.

    ACT (Zhao et al., 2023) weighs the predictions made for one step
    ``w_i = exp(-coeff * i)``, ``i = 0`` for the oldest; normalised over the
    valid ones, that is ``exp(coeff * age)`` with ``age`` the number of
    decisions since the prediction was made (older predictions weigh more for
    ``coeff > 0``; ``coeff = 0`` is the plain mean).

    Args:
        valid (torch.Tensor): bool ``[..., H]`` over ages ``0..H-1``; at least one True per row.
        coeff (float): the ensemble coefficient ``m``.

    Returns:
        torch.Tensor: float ``[..., H]``, zero where not valid, summing to 1.

    Examples:
        >>> w = ensemble_weights(torch.tensor([True, True, False]), math.log(2.0))
        >>> [round(x, 4) for x in w.tolist()]  # age 1 weighs twice age 0
        [0.3333, 0.6667, 0.0]
    """
    ages = torch.arange(valid.shape[-1], dtype=torch.float64)
    logits = (coeff * ages).expand(valid.shape).masked_fill(~valid, -math.inf)
    return torch.softmax(logits, dim=-1).to(torch.float32)


class TemporalEnsembling(Transform):
    """Replan every env step and execute the weighted mean of every chunk that predicted this step.

    ACT's temporal ensemble as a torchrl transform: append it *after*
    :class:`~talker_rl.transforms.ChunkExecution` (its inverse then runs
    first) and let the policy write a full chunk ``[*B, H, A]`` at every
    step. The transform keeps the chunks of the last ``H`` decisions in the
    TensorDict (``predictions_key`` ``[*B, H, H, A]`` aligned to the current
    step, ``valid_key`` ``[*B, H, H]``), declared in the observation spec so
    that ``step_mdp`` carries them: nothing per-episode lives on the instance,
    so batched envs, ``ParallelEnv`` workers and branching from one state
    work. At each step, the new chunk becomes age 0, older ones shift by one
    step, and the executed action is ``sum_age w(age) * predictions[age, 0]``
    with :func:`ensemble_weights` over the valid ages. A reset clears the
    rows it resets (``"_reset"`` honoured).

    Args:
        chunk_size (int): ``H``, the length of the policy's chunks.

    Keyword Args:
        coeff (float): ACT's ``m``: the weight of a prediction grows as
            ``exp(coeff * age)``. Default 0.01 (ACT's default); 0 is the plain mean.
        chunk_key (NestedKey): the policy's chunk. Defaults to ``("vla_action", "chunk")``.
        predictions_key (NestedKey): defaults to ``("temporal_ensemble", "predictions")``.
        valid_key (NestedKey): defaults to ``("temporal_ensemble", "valid")``.

    Raises:
        ValueError: for ``chunk_size < 1`` or a negative or non-finite ``coeff``;
            at step time, for a chunk whose length is not ``chunk_size``.
        KeyError: at step time, when the policy wrote no chunk.
        RuntimeError: when no parent env gives the action size (specs).

    Examples:
        >>> import torch
        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import ChunkExecution
        >>> env = TransformedEnv(PointTabletopEnv(image_size=16), StepCounter())
        >>> _ = env.append_transform(ChunkExecution())
        >>> _ = env.append_transform(TemporalEnsembling(2, coeff=0.0))
        >>> td = env.reset()
        >>> td["vla_action", "chunk"] = torch.tensor([[1.0, 0, 0, 0], [0.0, 0, 0, 0]])
        >>> td = env.step(td)["next"]  # executes chunk[0]: the only prediction for this step
        >>> td["vla_action", "chunk"] = torch.tensor([[0.0, 0, 0, 0], [0.0, 0, 0, 0]])
        >>> out = env.step(td)  # executes the mean of the old chunk[1] and the new chunk[0]
        >>> int(out["next", "step_count"]), out["next", "temporal_ensemble", "valid"][:, 0].tolist()
        (2, [True, True])
    """

    def __init__(
        self,
        chunk_size: int,
        *,
        coeff: float = 0.01,
        chunk_key: NestedKey = schema.ACTION_CHUNK_KEY,
        predictions_key: NestedKey = schema.ENSEMBLE_PREDICTIONS_KEY,
        valid_key: NestedKey = schema.ENSEMBLE_VALID_KEY,
    ) -> None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be an int >= 1 (the policy's chunk length), got {chunk_size!r}.")
        coeff = float(coeff)
        if not math.isfinite(coeff) or coeff < 0:
            raise ValueError(f"coeff must be a finite number >= 0 (ACT's m; 0 is the plain mean), got {coeff!r}.")
        super().__init__(in_keys=[], out_keys=[predictions_key, valid_key])
        self.chunk_size = chunk_size
        self.coeff = coeff
        self.chunk_key = chunk_key
        self.predictions_key = predictions_key
        self.valid_key = valid_key

    def _action_dim(self) -> int:
        parent = self.parent
        if parent is None:
            raise RuntimeError(
                "TemporalEnsembling needs its env to know the action size: append it to a TransformedEnv "
                "(after ChunkExecution)."
            )
        return int(parent.full_action_spec[parent.action_keys[0]].shape[-1])

    # -- specs ------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        h, a = self.chunk_size, self._action_dim()
        batch = observation_spec.shape
        device = observation_spec.device
        _set_spec(observation_spec, self.predictions_key,
                  Unbounded(shape=(*batch, h, h, a), dtype=torch.float32, device=device))
        _set_spec(observation_spec, self.valid_key,
                  Bounded(low=0, high=1, shape=(*batch, h, h), dtype=torch.bool, device=device))
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        # the policy writes a whole chunk [*B, H, A] at every step (ChunkExecution declares [*B, -1, A])
        key = ("full_action_spec", *((self.chunk_key,) if isinstance(self.chunk_key, str) else self.chunk_key))
        spec = input_spec.get(key, None)
        if spec is None:
            return input_spec
        shape = (*spec.shape[:-2], self.chunk_size, spec.shape[-1])
        if isinstance(spec, Bounded):
            low, high = spec.space.low, spec.space.high
            new = Bounded(low=low.expand(shape).clone(), high=high.expand(shape).clone(), shape=shape,
                          dtype=spec.dtype, device=spec.device)
        else:
            new = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        input_spec[key] = new
        return input_spec

    # -- the ensemble --------------------------------------------------------------
    def _empty(self, batch: torch.Size, device, action_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
        h, a = self.chunk_size, action_dim
        return (torch.zeros(*batch, h, h, a, dtype=torch.float32, device=device),
                torch.zeros(*batch, h, h, dtype=torch.bool, device=device))

    def _advance(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The new (predictions, valid) after this step's chunk, and the action to execute."""
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(
                f"TemporalEnsembling: the policy wrote no action chunk at {self.chunk_key!r} ([*B, H, A]); "
                "pass chunk_key=<the key your policy writes>."
            )
        h = self.chunk_size
        if chunk.ndim < 2 or chunk.shape[-2] != h:
            raise ValueError(
                f"TemporalEnsembling: the chunk at {self.chunk_key!r} has shape {tuple(chunk.shape)} but "
                f"chunk_size={h}; the policy must write its whole chunk [*B, {h}, A] at every step "
                f"(evaluate with replanning every step and no truncation)."
            )
        batch = chunk.shape[:-2]
        old = tensordict.get(self.predictions_key, None)
        old_valid = tensordict.get(self.valid_key, None)
        if old is None or old_valid is None:
            old, old_valid = self._empty(batch, chunk.device, int(chunk.shape[-1]))
        # one env step later: the prediction of age j for step now+t+1 becomes age j+1 for now+t
        predictions = torch.zeros_like(old)
        valid = torch.zeros_like(old_valid)
        predictions[..., 1:, : h - 1, :] = old[..., : h - 1, 1:, :]
        valid[..., 1:, : h - 1] = old_valid[..., : h - 1, 1:]
        predictions[..., 0, :, :] = chunk.to(predictions.dtype)
        valid[..., 0, :] = True
        weights = ensemble_weights(valid[..., :, 0], self.coeff).to(predictions.device)
        action = (weights[..., None] * predictions[..., :, 0, :]).sum(-2)
        return predictions, valid, action.to(chunk.dtype)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        predictions, valid, action = self._advance(tensordict)
        # the step's input (a clone made by ``inv``) carries the new state to ``_step``
        tensordict.set(self.predictions_key, predictions)
        tensordict.set(self.valid_key, valid)
        tensordict.set(self.chunk_key, action.unsqueeze(-2))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, next_tensordict)
        next_tensordict.set(self.predictions_key, tensordict.get(self.predictions_key))
        return next_tensordict.set(self.valid_key, tensordict.get(self.valid_key))

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, tensordict_reset)
        batch = tensordict_reset.batch_size
        predictions, valid = self._empty(batch, tensordict_reset.device, self._action_dim())
        reset = _reset_rows(tensordict, batch)
        if tensordict is not None and not bool(reset.all()):
            old = tensordict.get(self.predictions_key, None)
            old_valid = tensordict.get(self.valid_key, None)
            if old is not None and old_valid is not None:
                keep = ~reset.reshape(batch).to(predictions.device)
                predictions[keep] = old[keep].to(predictions.dtype)
                valid[keep] = old_valid[keep]
        tensordict_reset.set(self.predictions_key, predictions)
        return tensordict_reset.set(self.valid_key, valid)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """On data (no env): the ensembled action of one step from a stored state and chunk."""
        predictions, valid, action = self._advance(tensordict)
        tensordict.set(self.predictions_key, predictions)
        tensordict.set(self.valid_key, valid)
        return tensordict.set(schema.ACTION_KEY, action)
