"""Seeded perception degradations for the robustness studies (paper appendices D and H)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.transforms._base import (
    _generator,
    _KeyframeToolTransform,
    _require,
    _row_seeds,
    _rows,
    _spec_shape,
)

__all__ = ["CentroidNoise", "DetectorDropout"]

_NAN = float("nan")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(
            f"seed must be an int (the draws are functions of it and of the episode seed), "
            f"got {seed!r}."
        )
    return seed


class CentroidNoise(_KeyframeToolTransform):
    """Adds seeded zero-mean Gaussian pixel noise to the reported object centroids.

    On each keyframe row, every slot whose source is in ``sources`` (by
    default the detector's, as in the paper's noise study) gets
    ``uv += N(0, sigma_px^2 I)``, clamped to the image when the image is
    present. With ``score_decay_px`` the slot's score is multiplied by
    ``exp(-|noise| / score_decay_px)``: the confidence drop "simulated jointly
    with the noise" that lets the cascade's VLM fallback trigger (place it
    before the :class:`~talker_rl.transforms.VLMLocator` for that). The noisy
    values are carried forward on non-keyframes (noise is drawn once per
    keyframe, never accumulated).

    Seeding: a row's noise is drawn from ``(seed, episode seed, episode
    step)`` (:class:`~talker_rl.transforms.EpisodeSeed`, so ``env.set_seed``
    decides it and a replay-buffer row draws what it drew online), or from
    ``(seed, the row's own uv / score / source)`` when the data has no
    episode seed. Never from a generator on the instance: the same
    TensorDict gives the same noise, in any batch and any order.

    Args:
        sigma_px (float): standard deviation in pixels.

    Keyword Args:
        seed (int): mixed into every draw. Default 0.
        sources (Sequence[int]): source codes to perturb. Default ``(SOURCE_DETECTOR,)``.
        score_decay_px (float | None): see above. Default None (scores unchanged).
        uv_key, score_key, source_key, image_key, keyframe_key (NestedKey): keys.
        episode_seed_key, episode_step_key (NestedKey): the seed entries.
        time_dim (int | None), traj_key (NestedKey | None): forward's time mode
            (see :mod:`talker_rl.transforms._base`).

    Raises:
        ValueError: for a negative ``sigma_px`` or a non-positive ``score_decay_px``.
        TypeError: for a ``seed`` that is not an int.
        KeyError: when the object keys are missing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from talker_rl.transforms import CentroidNoise
        >>> td = TensorDict({"evidence": {"objects": {
        ...     "uv": torch.tensor([[10.0, 10.0], [20.0, 20.0]]),
        ...     "score": torch.tensor([0.9, 0.9]), "source": torch.tensor([1, 2])}}})
        >>> a, b = CentroidNoise(2.0, seed=0)(td.clone()), CentroidNoise(2.0, seed=0)(td.clone())
        >>> print(bool((a["evidence", "objects", "uv"] == b["evidence", "objects", "uv"]).all()),
        ...       a["evidence", "objects", "uv"][1].tolist())
        True [20.0, 20.0]
    """

    def __init__(
        self,
        sigma_px: float,
        *,
        seed: int = 0,
        sources: Sequence[int] = (schema.SOURCE_DETECTOR,),
        score_decay_px: float | None = None,
        uv_key: NestedKey = schema.OBJECTS_UV_KEY,
        score_key: NestedKey = schema.OBJECTS_SCORE_KEY,
        source_key: NestedKey = schema.OBJECTS_SOURCE_KEY,
        image_key: NestedKey = schema.IMAGE_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        episode_seed_key: NestedKey = schema.EPISODE_SEED_KEY,
        episode_step_key: NestedKey = schema.EPISODE_STEP_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if float(sigma_px) < 0:
            raise ValueError(f"sigma_px must be >= 0, got {sigma_px}.")
        if score_decay_px is not None and float(score_decay_px) <= 0:
            raise ValueError(f"score_decay_px must be > 0 or None, got {score_decay_px}.")
        super().__init__(
            in_keys=[uv_key, score_key, source_key],
            out_keys=[uv_key, score_key],
            keyframe_key=keyframe_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.sigma_px = float(sigma_px)
        self.seed = _check_seed(seed)
        self.sources = tuple(int(s) for s in sources)
        self.score_decay_px = None if score_decay_px is None else float(score_decay_px)
        self.uv_key, self.score_key, self.source_key = uv_key, score_key, source_key
        self.image_key = image_key
        self.episode_seed_key, self.episode_step_key = episode_seed_key, episode_step_key

    def _out(self, k: int) -> dict:
        return {
            self.uv_key: ((k, 2), torch.float32, _NAN),
            self.score_key: ((k,), torch.float32, 0.0),
        }

    def _fields(self, td: TensorDictBase):
        uv = _require(self, td, self.uv_key, "uv_key")
        _require(self, td, self.score_key, "score_key")
        _require(self, td, self.source_key, "source_key")
        return self._out(int(uv.shape[-2]))

    def _spec_fields(self, observation_spec: Composite):
        return self._out(int(_spec_shape(self, observation_spec, self.uv_key, "uv_key")[0]))

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        uv = _rows(td, self.uv_key, rows).float().cpu().clone()
        score = _rows(td, self.score_key, rows).float().cpu().clone()
        source = _rows(td, self.source_key, rows).cpu()
        seeds = _row_seeds(
            td, rows, salt=("CentroidNoise", self.seed), seed_key=self.episode_seed_key,
            step_key=self.episode_step_key, content_keys=(self.uv_key, self.score_key, self.source_key),
        )
        noise = torch.stack([torch.randn(uv.shape[1:], generator=_generator(s)) for s in seeds]) * self.sigma_px
        selected = torch.zeros_like(source, dtype=torch.bool)
        for code in self.sources:
            selected |= source == code
        selected &= torch.isfinite(uv).all(-1)
        noisy = uv + noise
        image = td.get(self.image_key, None)
        if image is not None:
            height, width = image.shape[-2:]
            noisy[..., 0] = noisy[..., 0].clamp(0, width - 1)
            noisy[..., 1] = noisy[..., 1].clamp(0, height - 1)
        uv = torch.where(selected[..., None], noisy, uv)
        if self.score_decay_px is not None:
            decay = torch.exp(-noise.norm(dim=-1) / self.score_decay_px)
            score = torch.where(selected, score * decay, score)
        return {self.uv_key: uv, self.score_key: score}, {}, None, None


class DetectorDropout(_KeyframeToolTransform):
    """Drops the detector's output on a seeded fraction of keyframes (simulated failure).

    Place it between :class:`~talker_rl.transforms.ObjectDetection` and the
    VLM fallback (``ToolCascade(..., detector_dropout=p)`` does). On each
    keyframe row, with probability ``p`` (``per="keyframe"``: the whole frame,
    as in the paper's drop-rate study; ``per="slot"``: each slot
    independently), every detector-sourced slot becomes an abstention: ``uv``
    NaN, score 0, source 0, no matches. The cascade's VLM then covers exactly
    those slots. Slots from other sources are left alone. Carried forward on
    non-keyframes; reproducible for a seed and call sequence.

    Args:
        p (float): drop probability in ``[0, 1]``.

    Keyword Args:
        seed (int): mixed into every draw. Default 0.
        per (Literal["keyframe", "slot"]): the unit dropped. Default ``"keyframe"``.
        uv_key, score_key, source_key, matches_uv_key, matches_score_key,
        matches_mask_key, keyframe_key (NestedKey): keys (match keys are
            cleared when present).
        episode_seed_key, episode_step_key (NestedKey): the seed entries.
        time_dim (int | None), traj_key (NestedKey | None): forward's time mode.

    Raises:
        ValueError: for ``p`` outside ``[0, 1]`` or an unknown ``per``.
        TypeError: for a ``seed`` that is not an int.
        KeyError: when the object keys are missing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from talker_rl.transforms import DetectorDropout
        >>> td = TensorDict({"evidence": {"objects": {
        ...     "uv": torch.tensor([[10.0, 10.0]]).expand(4, 1, 2).clone(),
        ...     "score": torch.ones(4, 1), "source": torch.ones(4, 1, dtype=torch.long)}}},
        ...     batch_size=[4])
        >>> td["evidence", "objects", "uv"][:, 0, 0] = torch.arange(4.0)  # four different detections
        >>> print(DetectorDropout(1.0)(td.clone())["evidence", "objects", "source"].squeeze(-1).tolist(),
        ...       DetectorDropout(0.0)(td.clone())["evidence", "objects", "source"].squeeze(-1).tolist())
        [0, 0, 0, 0] [1, 1, 1, 1]
    """

    def __init__(
        self,
        p: float,
        *,
        seed: int = 0,
        per: Literal["keyframe", "slot"] = "keyframe",
        uv_key: NestedKey = schema.OBJECTS_UV_KEY,
        score_key: NestedKey = schema.OBJECTS_SCORE_KEY,
        source_key: NestedKey = schema.OBJECTS_SOURCE_KEY,
        matches_uv_key: NestedKey = schema.OBJECTS_MATCHES_UV_KEY,
        matches_score_key: NestedKey = schema.OBJECTS_MATCHES_SCORE_KEY,
        matches_mask_key: NestedKey = schema.OBJECTS_MATCHES_MASK_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        episode_seed_key: NestedKey = schema.EPISODE_SEED_KEY,
        episode_step_key: NestedKey = schema.EPISODE_STEP_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"p must be in [0, 1], got {p}.")
        if per not in ("keyframe", "slot"):
            raise ValueError(f"per must be 'keyframe' or 'slot', got {per!r}.")
        super().__init__(
            in_keys=[uv_key, score_key, source_key],
            out_keys=[uv_key, score_key, source_key],
            keyframe_key=keyframe_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.p = float(p)
        self.seed = _check_seed(seed)
        self.per = per
        self.uv_key, self.score_key, self.source_key = uv_key, score_key, source_key
        self.matches_keys = (matches_uv_key, matches_score_key, matches_mask_key)
        self.episode_seed_key, self.episode_step_key = episode_seed_key, episode_step_key

    def _out(self, k: int, m: int | None) -> dict:
        out = {
            self.uv_key: ((k, 2), torch.float32, _NAN),
            self.score_key: ((k,), torch.float32, 0.0),
            self.source_key: ((k,), torch.int64, schema.SOURCE_NONE),
        }
        if m is not None:
            uv_key, score_key, mask_key = self.matches_keys
            out[uv_key] = ((k, m, 2), torch.float32, _NAN)
            out[score_key] = ((k, m), torch.float32, 0.0)
            out[mask_key] = ((k, m), torch.bool, False)
        return out

    def _fields(self, td: TensorDictBase):
        uv = _require(self, td, self.uv_key, "uv_key")
        _require(self, td, self.score_key, "score_key")
        _require(self, td, self.source_key, "source_key")
        matches = td.get(self.matches_keys[1], None)
        m = None if matches is None else int(matches.shape[-1])
        return self._out(int(uv.shape[-2]), m)

    def _spec_fields(self, observation_spec: Composite):
        k = int(_spec_shape(self, observation_spec, self.uv_key, "uv_key")[0])
        try:
            m = int(observation_spec[self.matches_keys[1]].shape[-1])
        except KeyError:
            m = None
        return self._out(k, m)

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        fields = self._fields(td)
        out = {key: _rows(td, key, rows).to(dtype).cpu().clone() for key, (_, dtype, _) in fields.items()}
        source = out[self.source_key]
        n, k = source.shape
        seeds = _row_seeds(
            td, rows, salt=("DetectorDropout", self.seed), seed_key=self.episode_seed_key,
            step_key=self.episode_step_key, content_keys=(self.uv_key, self.score_key, self.source_key),
        )
        width = 1 if self.per == "keyframe" else k
        draws = torch.stack([torch.rand(width, generator=_generator(s)) for s in seeds])
        drop = (draws < self.p).expand(n, k)
        drop = drop & (source == schema.SOURCE_DETECTOR)
        for key, (_, dtype, fill) in fields.items():
            value = out[key]
            mask = drop.reshape(n, k, *([1] * (value.ndim - 2)))
            out[key] = torch.where(mask, torch.full_like(value, fill), value)
        return out, {}, None, None
