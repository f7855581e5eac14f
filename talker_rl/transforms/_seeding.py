"""EpisodeSeed: the seed every random transform draws from, carried in the TensorDict."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.transforms._base import (
    _check_batch,
    _EvidenceTransform,
    _flat_tensor,
    _get_many,
    _key_str,
    _leaf_spec,
    _reset_rows,
    _same_layout,
    _set_many,
    _set_spec,
    _store,
    mix_seed,
)

__all__ = ["EpisodeSeed"]

_DEFAULT_SOURCES = (schema.STATE_KEY, schema.EEF_POS_KEY, schema.OBJECT_POS_KEY, schema.EXTRINSICS_KEY)


class EpisodeSeed(_EvidenceTransform):
    """Writes an episode seed at reset and the episode step, for the random transforms.

    torchrl 0.14.1's ``TransformedEnv.set_seed`` seeds the base env only and
    calls no transform hook, so the seed is taken from the data: at reset, a
    row's episode seed is a hash (:func:`~talker_rl.transforms.mix_seed`) of
    this transform's ``seed`` and of the reset observation (``source_keys``,
    drawn by the env from its seeded generator), or of the env's own
    ``seed_key`` entry when the env writes one at reset. So ``env.set_seed(s)``
    determines it bit for bit, each episode of a run gets another one, and the
    workers of a :class:`~torchrl.envs.ParallelEnv` (seeded ``s, s + 1, ...``)
    get distinct ones. Writes (``[*B, 1]``, int64)::

        ("evidence", "episode_seed")   constant over the episode
        ("evidence", "episode_step")   0 at the reset, +1 per step

    Both are state, read from the step's input and declared in the spec.
    :class:`CentroidNoise`, :class:`DetectorDropout` and :class:`VLMLocator`
    (for its backend's noise) draw from ``(episode seed, episode step, their
    own seed)``, so replayed, branched and replay-buffer rows draw what they
    drew online. A step whose input lacks the seed starts a new stream from
    the step's observation (step 0). An env whose reset draws nothing random
    gives the same seed to every episode: let it write ``seed_key`` at reset.

    ``forward``: rows that hold both entries keep them (data collected
    online); others get the hash of their own content and step 0 (row mode)
    or, in time mode (``time_dim`` / ``traj_key``), the hash of their
    episode's first row and their step within the episode, which is what the
    env path gives on the same raw rollout.

    Keyword Args:
        seed (int): mixed into every episode seed (two pipelines with other
            seeds draw other noise on the same env). Default 0.
        source_keys (Sequence[NestedKey]): what the seed is hashed from (those
            present). Default: state, end-effector and object positions,
            extrinsics.
        seed_key, step_key (NestedKey): outputs. Defaults
            ``schema.EPISODE_SEED_KEY``, ``schema.EPISODE_STEP_KEY``.
        time_dim (int | None), traj_key (NestedKey | None): forward's time mode.

    Raises:
        KeyError: when no ``source_keys`` entry is in the data (and no seed).
        ValueError: for input and output batch sizes that differ.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import EpisodeSeed
        >>> def rollout(seed):
        ...     env = TransformedEnv(PointTabletopEnv(image_size=16), EpisodeSeed())
        ...     _ = env.set_seed(seed)
        ...     return env.rollout(3)["evidence"]
        >>> a, b, c = rollout(0), rollout(0), rollout(1)
        >>> print(a["episode_step"].squeeze(-1).tolist(), bool((a["episode_seed"] == b["episode_seed"]).all()),
        ...       bool((a["episode_seed"] == c["episode_seed"]).any()))
        [0, 1, 2] True False
    """

    def __init__(
        self,
        *,
        seed: int = 0,
        source_keys: Sequence[NestedKey] = _DEFAULT_SOURCES,
        seed_key: NestedKey = schema.EPISODE_SEED_KEY,
        step_key: NestedKey = schema.EPISODE_STEP_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[seed_key, step_key], time_dim=time_dim, traj_key=traj_key)
        self.seed = int(seed)
        self.source_keys = tuple(source_keys)
        self.seed_key = seed_key
        self.step_key = step_key

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in (self.seed_key, self.step_key):
            _set_spec(observation_spec, key, _leaf_spec(observation_spec, (1,), torch.int64))
        return observation_spec

    def _derive(self, td: TensorDictBase, own: torch.Tensor | None = None) -> torch.Tensor:
        """Flat ``[n]`` seeds hashed from each row's content (or the env's seed entry)."""
        n = td.batch_size.numel()
        if own is not None:
            return torch.tensor([mix_seed(self.seed, "env", int(v)) for v in own[:, 0]], dtype=torch.int64)
        values = []
        for key in self.source_keys:
            value = td.get(key, None)
            if isinstance(value, torch.Tensor):
                values.append(value.reshape(n, -1).cpu())
        if not values:
            raise KeyError(
                f"EpisodeSeed: none of the source keys {[_key_str(k) for k in self.source_keys]} "
                f"is in the tensordict, so no episode seed can be derived. Pass source_keys=<keys "
                f"your env writes at reset>, or write {_key_str(self.seed_key)} in the env's reset."
            )
        return torch.tensor([mix_seed(self.seed, *(v[row] for v in values)) for row in range(n)], dtype=torch.int64)

    def _write(self, td: TensorDictBase, seed: torch.Tensor, step: torch.Tensor) -> TensorDictBase:
        shape = (*td.batch_size, 1)
        td.set(self.seed_key, seed.reshape(shape).to(td.device) if td.device is not None else seed.reshape(shape))
        td.set(self.step_key, step.reshape(shape).to(td.device) if td.device is not None else step.reshape(shape))
        return td

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, tensordict_reset)
        n = tensordict_reset.batch_size.numel()
        reset = _reset_rows(tensordict, tensordict_reset.batch_size)
        seed = self._derive(tensordict_reset, _flat_tensor(tensordict_reset, self.seed_key, (1,)))
        step = torch.zeros(n, dtype=torch.int64)
        old_seed = _flat_tensor(tensordict, self.seed_key, (1,))
        old_step = _flat_tensor(tensordict, self.step_key, (1,))
        if old_seed is not None and old_step is not None:
            seed = torch.where(reset, seed, old_seed[:, 0].long())
            step = torch.where(reset, step, old_step[:, 0].long())
        return self._write(tensordict_reset, seed, step)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        _check_batch(self, tensordict, next_tensordict)
        seed, step = _get_many(tensordict, (self.seed_key, self.step_key))
        shape = (*next_tensordict.batch_size, 1)
        if not isinstance(seed, torch.Tensor) or not isinstance(step, torch.Tensor) or seed.shape != shape or step.shape != shape:
            n = next_tensordict.batch_size.numel()
            return self._write(next_tensordict, self._derive(next_tensordict), torch.zeros(n, dtype=torch.int64))
        # the seed tensor is never modified: the next step holds the same object
        items = ((self.seed_key, seed), (self.step_key, step + 1))
        if _same_layout(tensordict, next_tensordict):
            return _store(next_tensordict, (self.seed_key, self.step_key), (seed, items[1][1]))
        return _set_many(next_tensordict, items)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self.forward(next_tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Seeds of stored data (rows alone, or along declared time)."""
        seed = _flat_tensor(tensordict, self.seed_key, (1,))
        step = _flat_tensor(tensordict, self.step_key, (1,))
        if seed is not None and step is not None:
            return tensordict
        n = tensordict.batch_size.numel()
        derived = self._derive(tensordict)
        timeline = self._timeline(tensordict)
        if timeline is None:
            return self._write(tensordict, derived, torch.zeros(n, dtype=torch.int64))
        start = timeline.episode_start_index()
        order = timeline.order
        first_rows = order.gather(1, start)
        seed = torch.empty(n, dtype=torch.int64)
        step = torch.empty(n, dtype=torch.int64)
        seed[order.reshape(-1)] = derived[first_rows.reshape(-1)]
        step[order.reshape(-1)] = (torch.arange(order.shape[1]).expand_as(order) - start).reshape(-1)
        return self._write(tensordict, seed, step)
