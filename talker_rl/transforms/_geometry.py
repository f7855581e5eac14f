"""Analytic gripper localisation: project the end effectors into the evidence image."""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.transforms._base import (
    _get,
    _KeyframeToolTransform,
    _numpy,
    _require,
    _rows,
    _spec_shape,
)

__all__ = ["GripperProjection", "project_to_pixels"]

_MIN_DEPTH = 1e-6


def project_to_pixels(
    points: torch.Tensor,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    *,
    height: int,
    width: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points to pixels, vectorised over any batch dims.

    ``uv = (K @ (E @ [p, 1])[:3])[:2] / z`` in float64, with ``u`` the column
    and ``v`` the row of the upright image (pixel centres at integers). Float
    CPU tensors are projected in numpy (the same operations; the matmul kernels
    may differ in the last float64 bit, at most one float32 ulp of ``uv``), with
    the singularity check of ``K`` skipped while ``K`` equals the last one found
    regular.

    Args:
        points: world points ``[*B, N, 3]``.
        intrinsics: ``K`` ``[*B, 3, 3]`` (OpenCV).
        extrinsics: world -> camera ``[*B, 4, 4]`` (OpenCV axes).

    Keyword Args:
        height, width: image size in pixels.

    Returns:
        ``(uv, visible)``: float32 ``[*B, N, 2]`` and bool ``[*B, N]``. A point
        is visible when it lies in front of the camera (``z > 1e-6``) and its
        pixel inside the image (``-0.5 <= u < W - 0.5``, same for ``v``). ``uv``
        is NaN wherever the point is not visible, so a point behind the camera
        can never show up as a (wrapped-around) pixel.

    Raises:
        ValueError: when a ``K`` is singular (zero focal length).

    Examples:
        >>> import torch
        >>> K = torch.tensor([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]])
        >>> uv, visible = project_to_pixels(
        ...     torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, -1.0]]),
        ...     K, torch.eye(4), height=64, width=64)
        >>> print(uv.tolist(), visible.tolist())
        [[31.5, 31.5], [41.5, 31.5], [nan, nan]] [True, True, False]
    """
    if all(_plain_cpu(t) for t in (points, intrinsics, extrinsics)):
        return _project_np(points, intrinsics, extrinsics, height=height, width=width)
    intrinsics = intrinsics.to(torch.float64)
    _check_intrinsics(intrinsics)
    extrinsics = extrinsics.to(torch.float64)
    points = points.to(torch.float64)
    rotation = extrinsics[..., :3, :3]
    translation = extrinsics[..., :3, 3]
    camera = points @ rotation.transpose(-1, -2) + translation.unsqueeze(-2)
    z = camera[..., 2]
    pixels = camera @ intrinsics.transpose(-1, -2)
    in_front = z > _MIN_DEPTH
    uv = pixels[..., :2] / torch.where(in_front, z, torch.ones_like(z)).unsqueeze(-1)
    u, v = uv[..., 0], uv[..., 1]
    visible = (
        in_front
        & (u >= -0.5)
        & (u < width - 0.5)
        & (v >= -0.5)
        & (v < height - 0.5)
        & torch.isfinite(uv).all(-1)
    )
    uv = torch.where(visible.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
    return uv.to(torch.float32), visible


def _plain_cpu(tensor) -> bool:
    return type(tensor) is torch.Tensor and tensor.is_cpu and not tensor.requires_grad and tensor.dtype in _NP_FLOATS


_NP_FLOATS = (torch.float32, torch.float64)
# the intrinsics last found regular (float64 bytes): an env's camera rarely changes, and the
# determinant check cost more than the projection
_REGULAR_K: list = [None]


def _check_intrinsics(intrinsics: torch.Tensor) -> None:
    """A ValueError when a float64 ``K`` ``[*B, 3, 3]`` is singular (``|det| <= 1e-12``)."""
    det = torch.linalg.det(intrinsics)
    if not bool((det.abs() > 1e-12).all()):
        bad = intrinsics.reshape(-1, 3, 3)[(det.reshape(-1).abs() <= 1e-12)][0]
        raise ValueError(
            f"GripperProjection: the camera intrinsics K are singular (det = 0): "
            f"{bad.tolist()}. K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0."
        )


def _project_np(points, intrinsics, extrinsics, *, height: int, width: int):
    """:func:`project_to_pixels` for CPU tensors, in numpy: the same float64 operations in
    the same order (torch's per-op dispatch cost about ten times the work on a few points).
    numpy's and torch's matmul kernels may round the float64 products differently in the
    last bit, which the float32 ``uv`` hides in all but rare cases (then one ulp)."""
    K = _numpy(intrinsics).astype(np.float64)
    key = K.tobytes()
    if _REGULAR_K[0] != key:
        _check_intrinsics(torch.from_numpy(K))
        _REGULAR_K[0] = key
    E = _numpy(extrinsics).astype(np.float64, copy=False)
    p = _numpy(points).astype(np.float64, copy=False)
    with np.errstate(all="ignore"):  # torch is silent on inf / NaN points: so is this
        camera = p @ np.swapaxes(E[..., :3, :3], -1, -2) + E[..., None, :3, 3]
        z = camera[..., 2]
        pixels = camera @ np.swapaxes(K, -1, -2)
        if z.size <= _FEW_POINTS:
            return _pixels_py(pixels, z, height=height, width=width)
        in_front = z > _MIN_DEPTH
        uv = pixels[..., :2] / np.where(in_front, z, 1.0)[..., None]
        u, v = uv[..., 0], uv[..., 1]
        visible = in_front & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        visible &= np.isfinite(uv).all(-1)
        uv = np.where(visible[..., None], uv, np.nan).astype(np.float32)
    return torch.from_numpy(uv), torch.from_numpy(visible)


# up to this many points, the division and the visibility test run on Python floats
_FEW_POINTS = 16


def _pixels_py(pixels: np.ndarray, z: np.ndarray, *, height: int, width: int):
    """The end of :func:`_project_np` (from the float64 camera-frame products) on Python
    floats, for a few points: the same float64 quotients and comparisons, and the same
    rounding to float32, without numpy's per-call cost on a handful of numbers."""
    nan = math.nan
    isfinite = math.isfinite
    uv, visible = [], []
    right, bottom = width - 0.5, height - 0.5
    for (px, py, _), depth in zip(pixels.reshape(-1, 3).tolist(), z.reshape(-1).tolist()):
        in_front = depth > _MIN_DEPTH
        scale = depth if in_front else 1.0
        u, v = px / scale, py / scale
        seen = in_front and -0.5 <= u < right and -0.5 <= v < bottom and isfinite(u) and isfinite(v)
        uv.append((u, v) if seen else (nan, nan))
        visible.append(seen)
    shape = z.shape
    out_uv = np.array(uv, dtype=np.float32).reshape(*shape, 2)
    return torch.from_numpy(out_uv), torch.from_numpy(np.array(visible, dtype=bool).reshape(shape))


class GripperProjection(_KeyframeToolTransform):
    """Projects the end-effector world positions into the evidence image.

    Reads ``("robot", "eef_pos")`` ``[*B, A, 3]``, the camera ``K`` ``[*B, 3, 3]``
    and world -> camera extrinsics ``[*B, 4, 4]`` (OpenCV axes, as every
    talker_rl env writes them, already for the upright image) and writes::

        ("evidence", "gripper", "uv")       float32 [*B, A, 2]  (u = column, v = row)
        ("evidence", "gripper", "visible")  bool    [*B, A]

    The projection is sub-pixel and vectorised over the batch and the arms (see
    :func:`project_to_pixels`). Where an arm is behind the camera or outside the
    image, ``visible`` is False and ``uv`` is NaN. The image size comes from
    ``image_size`` when given (the image is then not looked up), else from
    the image entry (``image_key``).

    Like every tool transform it runs on keyframes only (``keyframe_key``,
    written by :class:`KeyframeGate`; every step without a gate) and, on the
    other steps, copies the previous step's pixel from the step's input
    TensorDict, so that the evidence tuple is consistent in time.

    Keyword Args:
        eef_pos_key, intrinsics_key, extrinsics_key (NestedKey): inputs.
            Defaults from :mod:`talker_rl.schema`.
        image_key (NestedKey): the image whose size bounds visibility. Default
            ``schema.IMAGE_KEY``.
        image_size (int | tuple[int, int] | None): ``(height, width)``; when
            given, ``image_key`` is not read. Default None (the image's size).
        uv_key, visible_key (NestedKey): outputs. Defaults
            ``schema.GRIPPER_UV_KEY``, ``schema.GRIPPER_VISIBLE_KEY``.
        keyframe_key (NestedKey): keyframe flag to obey. Default ``schema.KEYFRAME_KEY``.
        time_dim (int | None), traj_key (NestedKey | None): ``forward``'s time
            mode: by default each row of stored data is computed alone; with a
            time dim or trajectory ids non-keyframe rows carry the last
            keyframe of their episode (see :mod:`talker_rl.transforms._base`).

    Raises:
        KeyError: when an input is missing (naming the transform and the key).
        ValueError: when ``K`` is singular.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.transforms import GripperProjection
        >>> env = TransformedEnv(PointTabletopEnv(image_size=64), GripperProjection())
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> print(td["evidence", "gripper", "uv"], td["evidence", "gripper", "visible"])
        tensor([[35.2764, 21.3659]]) tensor([True])
    """

    def __init__(
        self,
        *,
        eef_pos_key: NestedKey = schema.EEF_POS_KEY,
        intrinsics_key: NestedKey = schema.INTRINSICS_KEY,
        extrinsics_key: NestedKey = schema.EXTRINSICS_KEY,
        image_key: NestedKey = schema.IMAGE_KEY,
        image_size: int | Sequence[int] | None = None,
        uv_key: NestedKey = schema.GRIPPER_UV_KEY,
        visible_key: NestedKey = schema.GRIPPER_VISIBLE_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        super().__init__(
            in_keys=[eef_pos_key, intrinsics_key, extrinsics_key],
            out_keys=[uv_key, visible_key],
            keyframe_key=keyframe_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.eef_pos_key = eef_pos_key
        self.intrinsics_key = intrinsics_key
        self.extrinsics_key = extrinsics_key
        self.image_key = image_key
        self.uv_key = uv_key
        self.visible_key = visible_key

    def _size(self, td: TensorDictBase) -> tuple[int, int]:
        if self.image_size is not None:
            # the size is given: no lookup (a plain-tensor "observation" cannot hold the image key)
            return self.image_size
        image = _get(td, self.image_key)
        if image is not None:
            return int(image.shape[-2]), int(image.shape[-1])
        if self.image_size is None:
            _require(self, td, self.image_key, "image_key")
        return self.image_size

    def _out(self, num_arms: int):
        nan = float("nan")
        return {
            self.uv_key: ((num_arms, 2), torch.float32, nan),
            self.visible_key: ((num_arms,), torch.bool, False),
        }

    def _fields(self, td: TensorDictBase):
        eef = _require(self, td, self.eef_pos_key, "eef_pos_key")
        _require(self, td, self.intrinsics_key, "intrinsics_key")
        _require(self, td, self.extrinsics_key, "extrinsics_key")
        return self._out(int(eef.shape[-2]))

    def _spec_fields(self, observation_spec: Composite):
        shape = _spec_shape(self, observation_spec, self.eef_pos_key, "eef_pos_key")
        return self._out(int(shape[0]))

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        height, width = self._size(td)
        uv, visible = project_to_pixels(
            _rows(td, self.eef_pos_key, rows),
            _rows(td, self.intrinsics_key, rows),
            _rows(td, self.extrinsics_key, rows),
            height=height,
            width=width,
        )
        return {self.uv_key: uv, self.visible_key: visible}, {}, None, None
