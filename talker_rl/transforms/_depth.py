"""Relative depth: a depth map from a backend, and its samples at the evidence pixels."""
from __future__ import annotations

import math
import time

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.tools._types import DepthBackend
from talker_rl.transforms._base import (
    _check_image,
    _context_row,
    _DerivedEvidenceTransform,
    _get_many,
    _image_row,
    _KeyframeToolTransform,
    _leaf_spec,
    _numpy,
    _require,
    _set_many,
    _set_spec,
    _spec_shape,
)
from talker_rl.schema import DEPTH_MAP_KEY, TOOL_NAMES

__all__ = ["DepthEstimation", "DepthSampling"]

_DEPTH_SLOT = TOOL_NAMES.index("depth")


def _context_keys(depth_key, segmentation_key, intrinsics_key, extrinsics_key) -> dict:
    return {
        "depth": depth_key,
        "segmentation": segmentation_key,
        "intrinsics": intrinsics_key,
        "extrinsics": extrinsics_key,
    }


class DepthEstimation(_KeyframeToolTransform):
    """Runs a depth backend on the image and writes a normalised relative depth map.

    Writes ``("evidence", "depth_map")`` float32 ``[*B, 1, H, W]`` in ``[0, 1]``,
    1 = near, 0 = far (NaN only where a backend leaves invalid pixels). The
    backend is any :class:`~talker_rl.tools.DepthBackend`:
    :class:`~talker_rl.tools.SimDepth` (from the simulator's metric depth) or
    :class:`~talker_rl.tools.TransformersDepth` (a monocular model). It is
    called once per keyframe row, on the upright ``uint8 [H, W, 3]`` image, with
    the simulator context (metric depth, segmentation, ``K``, extrinsics) where
    the data has it; the map of the last keyframe is carried forward on other
    steps. Calls and wall time count in ``("evidence", "tool_calls")`` /
    ``("evidence", "tool_time")`` under ``"depth"``.

    Args:
        backend (DepthBackend): ``backend(image, context) -> [H, W]``.

    Keyword Args:
        image_key (NestedKey): uint8 image ``[*B, 3, H, W]``. Default ``schema.IMAGE_KEY``.
        depth_key, segmentation_key, intrinsics_key, extrinsics_key (NestedKey):
            context for oracle backends (read when present).
        out_key (NestedKey): the map. Default ``("evidence", "depth_map")``.
        keyframe_key (NestedKey): keyframe flag to obey. Default ``schema.KEYFRAME_KEY``.
        tool_calls_key (NestedKey): the per-tool call counters.
        time_dim (int | None), traj_key (NestedKey | None): ``forward``'s time
            mode (see :class:`~talker_rl.transforms.GripperProjection`).

    Raises:
        TypeError: when the image is not uint8, or the backend is not callable.
        ValueError: when the image is not ``[*B, 3, H, W]``, or the backend
            returns a map of another shape or with values outside ``[0, 1]``.
        KeyError: when the image is missing.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.tools import SimDepth
        >>> from talker_rl.transforms import DepthEstimation
        >>> env = TransformedEnv(PointTabletopEnv(image_size=32), DepthEstimation(SimDepth()))
        >>> _ = env.set_seed(0)
        >>> depth = env.reset()["evidence", "depth_map"]
        >>> print(tuple(depth.shape), round(float(depth.min()), 2), round(float(depth.max()), 2))
        (1, 32, 32) 0.0 1.0
    """

    tool_slots = (_DEPTH_SLOT,)

    def __init__(
        self,
        backend: DepthBackend,
        *,
        image_key: NestedKey = schema.IMAGE_KEY,
        depth_key: NestedKey = schema.DEPTH_KEY,
        segmentation_key: NestedKey = schema.SEGMENTATION_KEY,
        intrinsics_key: NestedKey = schema.INTRINSICS_KEY,
        extrinsics_key: NestedKey = schema.EXTRINSICS_KEY,
        out_key: NestedKey = DEPTH_MAP_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        tool_calls_key: NestedKey = schema.TOOL_CALLS_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if not callable(backend):
            raise TypeError(
                f"DepthEstimation: backend must be callable as backend(image, context), "
                f"got {type(backend).__name__}."
            )
        super().__init__(
            in_keys=[image_key],
            out_keys=[out_key],
            keyframe_key=keyframe_key,
            tool_calls_key=tool_calls_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.backend = backend
        self.image_key = image_key
        self.out_key = out_key
        self._context_keys = _context_keys(depth_key, segmentation_key, intrinsics_key, extrinsics_key)

    def _fields(self, td: TensorDictBase):
        image = _require(self, td, self.image_key, "image_key")
        _check_image(self, image, td.batch_dims, "image_key")
        height, width = image.shape[-2:]
        return {self.out_key: ((1, int(height), int(width)), torch.float32, float("nan"))}

    def _spec_fields(self, observation_spec: Composite):
        shape = _spec_shape(self, observation_spec, self.image_key, "image_key")
        return {self.out_key: ((1, *shape[-2:]), torch.float32, float("nan"))}

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        batch_shape = td.batch_size
        maps, seconds = [], []
        for row in rows.tolist():
            image = _image_row(td, self.image_key, row, batch_shape)
            context = _context_row(td, self._context_keys, row, batch_shape)
            start = time.perf_counter()
            depth = self.backend(image, context)
            seconds.append(time.perf_counter() - start)
            depth = np.asarray(depth, dtype=np.float32)
            if depth.shape != image.shape[:2]:
                raise ValueError(
                    f"DepthEstimation: the backend {type(self.backend).__name__} returned a "
                    f"map of shape {depth.shape} for an image of {image.shape[:2]}; it must "
                    f"return [H, W]."
                )
            # np.minimum / np.maximum reductions: what min / max compute, without their wrappers
            low, high = (np.minimum.reduce(depth, None), np.maximum.reduce(depth, None)) if depth.size else (0.0, 0.0)
            if math.isfinite(low) and math.isfinite(high):
                finite = depth  # no NaN / inf (they would show in min or max): no masked copy
            else:
                finite = depth[np.isfinite(depth)]
                low, high = (finite.min(), finite.max()) if finite.size else (0.0, 0.0)
            if finite.size and (low < -1e-6 or high > 1 + 1e-6):
                raise ValueError(
                    f"DepthEstimation: the backend {type(self.backend).__name__} returned "
                    f"values in [{low:.3g}, {high:.3g}]; a relative depth "
                    f"map must lie in [0, 1] (1 = near)."
                )
            maps.append(np.clip(depth, 0.0, 1.0)[None])
        # one keyframe row (a single env): its fresh map as [1, 1, H, W], not a stacked copy
        stacked = torch.from_numpy(maps[0][None] if len(maps) == 1 else np.stack(maps))
        calls = torch.from_numpy(np.ones((len(maps), 1), dtype=np.int64))
        return (
            {self.out_key: stacked},
            {},
            calls,
            torch.from_numpy(np.array(seconds, dtype=np.float32)[:, None]),
        )


def sample_patches(
    depth_map: torch.Tensor, uv: torch.Tensor, *, radius: int, statistic: str = "median"
) -> torch.Tensor:
    """Robust depth samples of a map at pixels, vectorised over the batch.

    Args:
        depth_map: ``[*B, 1, H, W]``.
        uv: pixels ``[*B, N, 2]`` (u = column, v = row), NaN allowed.

    Keyword Args:
        radius (int): the patch is ``(2 r + 1)^2`` pixels around ``round(uv)``;
            its pixels outside the image or NaN are ignored.
        statistic (str): ``"median"`` (lower median of the valid pixels) or ``"mean"``.

    Returns:
        float32 ``[*B, N]``: NaN where ``uv`` is NaN, outside the image or the
        patch has no valid pixel.
    """
    batch = depth_map.shape[:-3]
    height, width = depth_map.shape[-2:]
    flat = depth_map.reshape(-1, height * width)
    points = uv.reshape(flat.shape[0], -1, 2)
    offsets = torch.arange(-radius, radius + 1, device=uv.device)
    dv, du = torch.meshgrid(offsets, offsets, indexing="ij")
    finite = torch.isfinite(points).all(-1)
    centre = torch.where(finite[..., None], points, torch.zeros_like(points)).round().long()
    inside_centre = (
        finite
        & (centre[..., 0] >= 0)
        & (centre[..., 0] < width)
        & (centre[..., 1] >= 0)
        & (centre[..., 1] < height)
    )
    cols = centre[..., 0, None] + du.reshape(-1)
    rows = centre[..., 1, None] + dv.reshape(-1)
    valid = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & inside_centre[..., None]
    index = (rows.clamp(0, height - 1) * width + cols.clamp(0, width - 1)).reshape(flat.shape[0], -1)
    values = torch.gather(flat, 1, index).reshape(valid.shape)
    values = torch.where(valid, values, torch.full_like(values, float("nan")))
    if statistic == "mean":
        out = values.nanmean(-1)
    else:
        out = values.nanmedian(-1).values
    return out.reshape(*batch, -1).to(torch.float32)


def _sample_patches_median_np(depth_map: np.ndarray, uv: np.ndarray, *, radius: int) -> np.ndarray:
    """:func:`sample_patches` with ``statistic="median"`` in numpy, element for element
    the same values (the lower median of the valid pixels is a selection: no arithmetic
    to round differently). The env steps' keyframes run it on a few points, where
    torch's per-op dispatch cost about ten times the work."""
    batch = depth_map.shape[:-3]
    height, width = depth_map.shape[-2:]
    flat = depth_map.reshape(-1, height * width)
    points = uv.reshape(flat.shape[0], -1, 2)
    offsets = np.arange(-radius, radius + 1)
    dv, du = np.meshgrid(offsets, offsets, indexing="ij")
    finite = np.isfinite(points).all(-1)
    centre = np.where(finite[..., None], points, np.zeros_like(points)).round().astype(np.int64)
    u, v = centre[..., 0], centre[..., 1]
    inside_centre = finite & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    cols = u[..., None] + du.reshape(-1)
    rows = v[..., None] + dv.reshape(-1)
    valid = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height) & inside_centre[..., None]
    index = (rows.clip(0, height - 1) * width + cols.clip(0, width - 1)).reshape(flat.shape[0], -1)
    values = np.take_along_axis(flat, index, 1).reshape(valid.shape)
    values = np.where(valid, values, np.float32("nan")).astype(np.float32, copy=False)
    count = (~np.isnan(values)).sum(-1)
    ordered = np.sort(values, axis=-1)  # NaN last, as torch.nanmedian ignores them
    lower = np.take_along_axis(ordered, (np.maximum(count, 1) - 1)[..., None] // 2, -1)[..., 0]
    out = np.where(count > 0, lower, np.float32("nan"))
    return out.reshape(*batch, -1).astype(np.float32, copy=False)


def _sample_patches_median_py(
    depth_map: np.ndarray, uv: np.ndarray, *, radius: int, mask: np.ndarray | None = None
) -> np.ndarray:
    """:func:`_sample_patches_median_np` on Python floats, for a few points (a keyframe of
    a single env): each patch is read as one small slice, its valid (non-NaN) pixels
    sorted and the lower median picked, the same selection, value for value. ``mask``
    (the shape of ``uv`` without its last dim): NaN where it is false, as ``np.where``."""
    batch = depth_map.shape[:-3]
    height, width = depth_map.shape[-2:]
    maps = depth_map.reshape(-1, height, width)
    points = uv.reshape(maps.shape[0], -1, 2).tolist()
    used = None if mask is None else iter(mask.reshape(-1).tolist())
    out = []
    for image, row in zip(maps, points):
        for u, v in row:
            if used is not None and not next(used):
                out.append(math.nan)
                continue
            if not (math.isfinite(u) and math.isfinite(v)):
                out.append(math.nan)
                continue
            # round half to even, as numpy's / torch's round
            cu, cv = round(u), round(v)
            if not (0 <= cu < width and 0 <= cv < height):
                out.append(math.nan)
                continue
            patch = image[max(cv - radius, 0) : cv + radius + 1, max(cu - radius, 0) : cu + radius + 1]
            values = sorted(x for x in patch.ravel().tolist() if x == x)  # x == x: not NaN
            out.append(values[(len(values) - 1) // 2] if values else math.nan)
    return np.array(out, dtype=np.float32).reshape(*batch, -1)


# up to this many points, depth patches are sampled on Python floats
_FEW_POINTS = 16


class DepthSampling(_DerivedEvidenceTransform):
    """Samples the relative depth map at the gripper and object pixels.

    Reads ``("evidence", "depth_map")`` ``[*B, 1, H, W]``, the gripper pixels
    ``[*B, A, 2]`` with their visibility and the object pixels ``[*B, K, 2]``
    with their slot mask, and writes::

        ("evidence", "gripper", "depth")  float32 [*B, A]
        ("evidence", "objects", "depth")  float32 [*B, K]

    Each value is a robust statistic (median by default) of the valid pixels
    of a ``(2 radius + 1)^2`` patch around the pixel, so that a centroid on an
    object's edge or a thin gripper does not read the background. It is NaN
    for an invisible gripper, an unused or abstained slot (NaN pixel), a pixel
    outside the image, or a patch without valid depth. Pure vectorised tensor
    work; on env steps where no row is a keyframe its inputs are carried
    forward unchanged, so the last samples are written again
    (``skip_non_keyframes=False`` recomputes every step, for pipelines whose
    evidence changes between keyframes).

    Either of the two point sets can be switched off by passing its uv key as
    ``None``. Row-wise: on stored data every row is computed from its own
    evidence, so every forward mode (rows alone, along time) gives the same
    values; in an env a step without keyframe copies the previous outputs from
    the step's input.

    Keyword Args:
        radius (int): patch radius in pixels. Default 1 (3 x 3: a small gripper
            seen against the background still reads its own depth).
        statistic (str): ``"median"`` or ``"mean"``. Default ``"median"``.
        depth_map_key, gripper_uv_key, gripper_visible_key, objects_uv_key,
        objects_mask_key, gripper_depth_key, objects_depth_key (NestedKey):
            inputs and outputs, defaults from :mod:`talker_rl.schema`.

    Raises:
        ValueError: for a negative radius or an unknown statistic.
        KeyError: when an input is missing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from talker_rl.transforms import DepthSampling
        >>> depth = torch.linspace(0, 1, 8).expand(1, 8, 8).clone()  # columns: far -> near
        >>> td = TensorDict({"evidence": {
        ...     "depth_map": depth,
        ...     "gripper": {"uv": torch.tensor([[7.0, 3.0]]), "visible": torch.tensor([True])},
        ...     "objects": {"uv": torch.tensor([[0.0, 3.0], [float("nan"), float("nan")]]),
        ...                 "mask": torch.tensor([True, False])}}})
        >>> td = DepthSampling(radius=1)(td)
        >>> print(td["evidence", "gripper", "depth"].tolist(), td["evidence", "objects", "depth"].tolist())
        [0.8571428656578064] [0.0, nan]
    """

    def __init__(
        self,
        *,
        radius: int = 1,
        statistic: str = "median",
        depth_map_key: NestedKey = DEPTH_MAP_KEY,
        gripper_uv_key: NestedKey | None = schema.GRIPPER_UV_KEY,
        gripper_visible_key: NestedKey = schema.GRIPPER_VISIBLE_KEY,
        objects_uv_key: NestedKey | None = schema.OBJECTS_UV_KEY,
        objects_mask_key: NestedKey = schema.OBJECTS_MASK_KEY,
        gripper_depth_key: NestedKey = schema.GRIPPER_DEPTH_KEY,
        objects_depth_key: NestedKey = schema.OBJECTS_DEPTH_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        skip_non_keyframes: bool = True,
    ) -> None:
        if int(radius) < 0:
            raise ValueError(f"radius must be >= 0, got {radius}.")
        if statistic not in ("median", "mean"):
            raise ValueError(f"statistic must be 'median' or 'mean', got {statistic!r}.")
        pairs = []
        if gripper_uv_key is not None:
            pairs.append((gripper_uv_key, gripper_visible_key, gripper_depth_key, "gripper_uv_key"))
        if objects_uv_key is not None:
            pairs.append((objects_uv_key, objects_mask_key, objects_depth_key, "objects_uv_key"))
        super().__init__(
            in_keys=[depth_map_key, *(p[0] for p in pairs)],
            out_keys=[p[2] for p in pairs],
            keyframe_key=keyframe_key,
            skip_non_keyframes=skip_non_keyframes,
        )
        self.radius = int(radius)
        self.statistic = statistic
        self.depth_map_key = depth_map_key
        self._pairs = pairs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        _spec_shape(self, observation_spec, self.depth_map_key, "depth_map_key")
        for uv_key, _, out_key, arg in self._pairs:
            shape = _spec_shape(self, observation_spec, uv_key, arg)
            _set_spec(observation_spec, out_key, _leaf_spec(observation_spec, shape[:-1], torch.float32))
        return observation_spec

    def _compute_all(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        td = next_tensordict
        keys = [self.depth_map_key]
        for uv_key, mask_key, _, _ in self._pairs:
            keys += (uv_key, mask_key)
        found = _get_many(td, keys)  # one look-up per node
        depth_map = found[0]
        if depth_map is None:
            depth_map = _require(self, td, self.depth_map_key, "depth_map_key")  # its KeyError
        # float32 medians in numpy (see _sample_patches_median_np: the same values)
        depth = _numpy(depth_map) if self.statistic == "median" and depth_map.dtype is torch.float32 else None
        device = td.device
        items = []
        for i, (uv_key, mask_key, out_key, arg) in enumerate(self._pairs):
            uv, mask = found[1 + 2 * i], found[2 + 2 * i]
            if uv is None:
                uv = _require(self, td, uv_key, arg)
            if depth is not None and uv.dtype is torch.float32:
                uv_np = _numpy(uv)
                mask_np = None if mask is None else _numpy(mask)
                if uv_np.size <= 2 * _FEW_POINTS and (mask_np is None or mask_np.shape == uv_np.shape[:-1]):
                    # the mask applied point by point (what np.where does for a mask of that shape)
                    values = _sample_patches_median_py(depth, uv_np, radius=self.radius, mask=mask_np)
                else:
                    values = _sample_patches_median_np(depth, uv_np, radius=self.radius)
                    if mask_np is not None:
                        values = np.where(mask_np.astype(bool), values, np.float32("nan"))
                value = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32))
                # a fresh float32 [*B, N] (the inputs' batch dims) on td's device, as td.set stores it
                items.append((out_key, value if device is None else value.to(device)))
                continue
            values = sample_patches(depth_map, uv, radius=self.radius, statistic=self.statistic)
            if mask is not None:
                values = torch.where(mask.bool(), values, torch.full_like(values, float("nan")))
            td.set(out_key, values)
        return _set_many(td, items, validated=True)
