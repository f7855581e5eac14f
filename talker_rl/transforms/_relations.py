"""Spatial relations between the gripper(s) and the objects, and among the objects."""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite

from talker_rl import schema
from talker_rl.transforms._base import (
    _DerivedEvidenceTransform,
    _get_many,
    _leaf_spec,
    _numpy,
    _require,
    _set_many,
    _set_spec,
    _spec_shape,
)
from talker_rl.schema import (
    GRIPPER_OBJECT_DEPTH_DIFF_KEY,
    GRIPPER_OBJECT_OFFSET_KEY,
    GRIPPER_OBJECT_RELATION_KEY,
    OBJECT_OBJECT_DEPTH_DIFF_KEY,
    OBJECT_OBJECT_OFFSET_KEY,
    OBJECT_OBJECT_RELATION_KEY,
)

__all__ = [
    "SpatialRelations",
    "RELATION_UNKNOWN",
    "RELATION_NEITHER",
    "RELATION_LEFT",
    "RELATION_RIGHT",
    "RELATION_ABOVE",
    "RELATION_BELOW",
    "RELATION_NEARER",
    "RELATION_FARTHER",
]

#: A relation code where either side lacks the evidence (NaN pixel or depth).
RELATION_UNKNOWN: int = -1
#: Within the dead zone: neither left nor right (above / below, nearer / farther).
RELATION_NEITHER: int = 0
#: Horizontal channel (0): the object is left (smaller u) / right of the reference.
RELATION_LEFT: int = 1
RELATION_RIGHT: int = 2
#: Vertical channel (1): the object is above (smaller v, higher in the image) / below.
RELATION_ABOVE: int = 1
RELATION_BELOW: int = 2
#: Depth channel (2): the object is nearer (larger relative depth) / farther.
RELATION_NEARER: int = 1
RELATION_FARTHER: int = 2


def _codes(delta: torch.Tensor, dead_zone: float, negative: int, positive: int) -> torch.Tensor:
    code = torch.full(delta.shape, RELATION_NEITHER, dtype=torch.int64, device=delta.device)
    code = torch.where(delta < -dead_zone, torch.full_like(code, negative), code)
    code = torch.where(delta > dead_zone, torch.full_like(code, positive), code)
    return torch.where(torch.isnan(delta), torch.full_like(code, RELATION_UNKNOWN), code)


def relation_codes(
    offset: torch.Tensor, depth_diff: torch.Tensor, *, pixel_dead_zone: float, depth_dead_zone: float
) -> torch.Tensor:
    """Int64 ``[..., 3]`` codes (horizontal, vertical, depth) of offsets ``[..., 2]`` and depth differences ``[...]``."""
    return torch.stack(
        [
            _codes(offset[..., 0], pixel_dead_zone, RELATION_LEFT, RELATION_RIGHT),
            _codes(offset[..., 1], pixel_dead_zone, RELATION_ABOVE, RELATION_BELOW),
            _codes(depth_diff, depth_dead_zone, RELATION_FARTHER, RELATION_NEARER),
        ],
        dim=-1,
    )


def _relation_codes_np(offset: np.ndarray, depth_diff: np.ndarray, *, pixel_dead_zone: float, depth_dead_zone: float):
    """:func:`relation_codes` in numpy: both pixel channels in one pass (the dead zone
    compared in float32, as torch does; the two sides of the zone are disjoint, so the
    sum of the masked codes is the code)."""
    pixel, depth = np.float32(pixel_dead_zone), np.float32(depth_dead_zone)
    # channels 0, 1: LEFT / ABOVE below -zone, RIGHT / BELOW above +zone (the same codes)
    uv = np.where(offset < -pixel, RELATION_LEFT, RELATION_NEITHER) + np.where(offset > pixel, RELATION_RIGHT, RELATION_NEITHER)
    z = np.where(depth_diff < -depth, RELATION_FARTHER, RELATION_NEITHER) + np.where(depth_diff > depth, RELATION_NEARER, RELATION_NEITHER)
    code = np.concatenate([uv, z[..., None]], axis=-1).astype(np.int64, copy=False)
    code[np.isnan(np.concatenate([offset, depth_diff[..., None]], axis=-1))] = RELATION_UNKNOWN
    return code


# up to this many (reference, object) pairs in the batch, relations run on Python floats
_FEW_PAIRS = 256


def _relations_py(g_uv, o_uv, g_depth, o_depth, mask, pixel_dead_zone: float, depth_dead_zone: float) -> list:
    """:meth:`SpatialRelations._compute_all_np` on Python floats, for a few pairs (a
    single env's keyframe): from the float32 inputs ``[*B, A, 2]``, ``[*B, K, 2]``,
    ``[*B, A]``, ``[*B, K]`` and the bool mask ``[*B, K]`` (or None), the six outputs as
    numpy arrays. The differences are float32 differences (computed in float64 and
    rounded once, which is exact for a difference of two float32), and the codes are
    read from the rounded differences, as the numpy path compares them."""
    nan = math.nan
    batch = o_uv.shape[:-2]
    a, k = g_uv.shape[-2], o_uv.shape[-2]
    rows = math.prod(batch)
    g_uv_rows = g_uv.reshape(rows, a * 2).tolist()
    o_uv_rows = o_uv.reshape(rows, k * 2).tolist()
    g_d_rows = g_depth.reshape(rows, a).tolist()
    o_d_rows = o_depth.reshape(rows, k).tolist()
    mask_rows = None if mask is None else mask.reshape(rows, k).tolist()
    g_offset, g_diff, o_offset, o_diff = [], [], [], []
    for r in range(rows):
        ouv, od = o_uv_rows[r], o_d_rows[r]
        if mask_rows is not None:
            used = mask_rows[r]
            ouv = [x if used[j // 2] else nan for j, x in enumerate(ouv)]
            od = [x if used[j] else nan for j, x in enumerate(od)]
        guv, gd = g_uv_rows[r], g_d_rows[r]
        for i in range(a):
            gu, gv, depth = guv[2 * i], guv[2 * i + 1], gd[i]
            for j in range(k):
                g_offset += (ouv[2 * j] - gu, ouv[2 * j + 1] - gv)
                g_diff.append(od[j] - depth)
        for i in range(k):
            ou, ov, depth = ouv[2 * i], ouv[2 * i + 1], od[i]
            for j in range(k):
                if i == j:  # an object with itself: no relation
                    o_offset += (nan, nan)
                    o_diff.append(nan)
                else:
                    o_offset += (ou - ouv[2 * j], ov - ouv[2 * j + 1])
                    o_diff.append(depth - od[j])
    # rounded to float32 here, and the codes read from the rounded values
    g_offset = np.array(g_offset, dtype=np.float32).reshape(*batch, a, k, 2)
    g_diff = np.array(g_diff, dtype=np.float32).reshape(*batch, a, k)
    o_offset = np.array(o_offset, dtype=np.float32).reshape(*batch, k, k, 2)
    o_diff = np.array(o_diff, dtype=np.float32).reshape(*batch, k, k)
    pixel, depth = float(np.float32(pixel_dead_zone)), float(np.float32(depth_dead_zone))  # compared in float32
    unknown, neither = RELATION_UNKNOWN, RELATION_NEITHER
    left, right, above, below = RELATION_LEFT, RELATION_RIGHT, RELATION_ABOVE, RELATION_BELOW
    nearer, farther = RELATION_NEARER, RELATION_FARTHER
    out = []
    for offset, diff in ((g_offset, g_diff), (o_offset, o_diff)):
        codes = []
        for (du, dv), dd in zip(offset.reshape(-1, 2).tolist(), diff.reshape(-1).tolist()):
            # x != x: NaN, an unknown relation; the two sides of a dead zone are disjoint
            codes += (
                unknown if du != du else left if du < -pixel else right if du > pixel else neither,
                unknown if dv != dv else above if dv < -pixel else below if dv > pixel else neither,
                unknown if dd != dd else farther if dd < -depth else nearer if dd > depth else neither,
            )
        out.append(np.array(codes, dtype=np.int64).reshape(*diff.shape, 3))
    return [g_offset, g_diff, out[0], o_offset, o_diff, out[1]]


class SpatialRelations(_DerivedEvidenceTransform):
    """Offsets, depth differences and qualitative relations of the evidence tuple.

    Reads the gripper pixels ``[*B, A, 2]`` and depths ``[*B, A]``, the object
    pixels ``[*B, K, 2]``, depths ``[*B, K]`` and slot mask ``[*B, K]``, and writes::

        ("evidence", "relations", "gripper_object_offset")      float32 [*B, A, K, 2]
        ("evidence", "relations", "gripper_object_depth_diff")  float32 [*B, A, K]
        ("evidence", "relations", "gripper_object")             int64   [*B, A, K, 3]
        ("evidence", "relations", "object_object_offset")       float32 [*B, K, K, 2]
        ("evidence", "relations", "object_object_depth_diff")   float32 [*B, K, K]
        ("evidence", "relations", "object_object")              int64   [*B, K, K, 3]

    Offsets are ``object - gripper`` (``[i, j]``: ``object_i - object_j``) in
    pixels, ``(du, dv)`` with ``v`` growing downwards. Depth differences are
    ``object - reference`` in relative depth (1 = near), so a positive value
    means the object is nearer to the camera. The relation codes per channel
    (horizontal, vertical, depth) are :data:`RELATION_LEFT` / ``RIGHT``,
    ``ABOVE`` / ``BELOW`` (in the image), ``NEARER`` / ``FARTHER``; within the
    dead zones (``|du| <= pixel_dead_zone``, ``|dd| <= depth_dead_zone``) the
    code is :data:`RELATION_NEITHER` (0); where evidence is missing (NaN: an
    invisible gripper, an abstained or unused slot, a description without
    coordinates) it is :data:`RELATION_UNKNOWN` (-1), and so is every relation
    of an object with itself. Pure vectorised tensor work; on env steps where
    no row is a keyframe the last relations are written again (their inputs
    are carried forward unchanged; ``skip_non_keyframes=False`` recomputes).
    Row-wise on stored data: every forward mode gives the same values.

    Keyword Args:
        pixel_dead_zone (float): pixels. Default 5.
        depth_dead_zone (float): relative depth. Default 0.05.
        gripper_uv_key, gripper_depth_key, objects_uv_key, objects_depth_key,
        objects_mask_key (NestedKey): inputs; pass a depth key as ``None``
            when there is no depth (differences NaN, depth codes -1).
        gripper_object_offset_key, gripper_object_depth_diff_key,
        gripper_object_key, object_object_offset_key,
        object_object_depth_diff_key, object_object_key (NestedKey): outputs.
        keyframe_key (NestedKey): keyframe flag. Default ``schema.KEYFRAME_KEY``.
        skip_non_keyframes (bool): see above. Default True.

    Raises:
        ValueError: for negative dead zones.
        KeyError: when an input is missing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from talker_rl.transforms import SpatialRelations
        >>> td = TensorDict({"evidence": {
        ...     "gripper": {"uv": torch.tensor([[30.0, 20.0]]), "depth": torch.tensor([0.7])},
        ...     "objects": {"uv": torch.tensor([[50.0, 22.0], [10.0, 40.0]]),
        ...                 "depth": torch.tensor([0.6, 0.9]), "mask": torch.tensor([True, True])}}})
        >>> td = SpatialRelations()(td)
        >>> print(td["evidence", "relations", "gripper_object"].tolist())
        [[[2, 0, 2], [1, 2, 1]]]
    """

    def __init__(
        self,
        *,
        pixel_dead_zone: float = 5.0,
        depth_dead_zone: float = 0.05,
        gripper_uv_key: NestedKey = schema.GRIPPER_UV_KEY,
        gripper_depth_key: NestedKey | None = schema.GRIPPER_DEPTH_KEY,
        objects_uv_key: NestedKey = schema.OBJECTS_UV_KEY,
        objects_depth_key: NestedKey | None = schema.OBJECTS_DEPTH_KEY,
        objects_mask_key: NestedKey = schema.OBJECTS_MASK_KEY,
        gripper_object_offset_key: NestedKey = GRIPPER_OBJECT_OFFSET_KEY,
        gripper_object_depth_diff_key: NestedKey = GRIPPER_OBJECT_DEPTH_DIFF_KEY,
        gripper_object_key: NestedKey = GRIPPER_OBJECT_RELATION_KEY,
        object_object_offset_key: NestedKey = OBJECT_OBJECT_OFFSET_KEY,
        object_object_depth_diff_key: NestedKey = OBJECT_OBJECT_DEPTH_DIFF_KEY,
        object_object_key: NestedKey = OBJECT_OBJECT_RELATION_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        skip_non_keyframes: bool = True,
    ) -> None:
        if float(pixel_dead_zone) < 0 or float(depth_dead_zone) < 0:
            raise ValueError(
                f"dead zones must be >= 0, got pixel_dead_zone={pixel_dead_zone}, "
                f"depth_dead_zone={depth_dead_zone}."
            )
        in_keys = [gripper_uv_key, objects_uv_key]
        in_keys += [k for k in (gripper_depth_key, objects_depth_key) if k is not None]
        self._outputs = (
            gripper_object_offset_key,
            gripper_object_depth_diff_key,
            gripper_object_key,
            object_object_offset_key,
            object_object_depth_diff_key,
            object_object_key,
        )
        super().__init__(
            in_keys=in_keys,
            out_keys=list(self._outputs),
            keyframe_key=keyframe_key,
            skip_non_keyframes=skip_non_keyframes,
        )
        self.pixel_dead_zone = float(pixel_dead_zone)
        self.depth_dead_zone = float(depth_dead_zone)
        self.gripper_uv_key = gripper_uv_key
        self.gripper_depth_key = gripper_depth_key
        self.objects_uv_key = objects_uv_key
        self.objects_depth_key = objects_depth_key
        self.objects_mask_key = objects_mask_key

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        a = int(_spec_shape(self, observation_spec, self.gripper_uv_key, "gripper_uv_key")[0])
        k = int(_spec_shape(self, observation_spec, self.objects_uv_key, "objects_uv_key")[0])
        shapes = [(a, k, 2), (a, k), (a, k, 3), (k, k, 2), (k, k), (k, k, 3)]
        dtypes = [torch.float32, torch.float32, torch.int64] * 2
        for key, shape, dtype in zip(self._outputs, shapes, dtypes):
            _set_spec(observation_spec, key, _leaf_spec(observation_spec, shape, dtype))
        return observation_spec

    def _depth(self, td: TensorDictBase, key: NestedKey | None, arg: str, like: torch.Tensor):
        if key is None:
            return torch.full(like.shape[:-1], float("nan"), device=like.device)
        return _require(self, td, key, arg).float()

    def _compute_all(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if torch.get_default_dtype() is torch.float32:
            return self._compute_all_np(next_tensordict)
        td = next_tensordict
        g_uv = _require(self, td, self.gripper_uv_key, "gripper_uv_key").float()
        o_uv = _require(self, td, self.objects_uv_key, "objects_uv_key").float().clone()
        g_depth = self._depth(td, self.gripper_depth_key, "gripper_depth_key", g_uv)
        o_depth = self._depth(td, self.objects_depth_key, "objects_depth_key", o_uv).clone()
        mask = td.get(self.objects_mask_key, None)
        if mask is not None:
            mask = mask.bool()
            o_uv = torch.where(mask[..., None], o_uv, torch.full_like(o_uv, float("nan")))
            o_depth = torch.where(mask, o_depth, torch.full_like(o_depth, float("nan")))
        g_offset = o_uv.unsqueeze(-3) - g_uv.unsqueeze(-2)  # [*B, A, K, 2]
        g_diff = o_depth.unsqueeze(-2) - g_depth.unsqueeze(-1)  # [*B, A, K]
        o_offset = o_uv.unsqueeze(-2) - o_uv.unsqueeze(-3)  # [*B, K, K, 2]
        o_diff = o_depth.unsqueeze(-1) - o_depth.unsqueeze(-2)  # [*B, K, K]
        k = o_uv.shape[-2]
        eye = torch.eye(k, dtype=torch.bool, device=o_uv.device)
        o_offset = torch.where(eye[..., None], torch.full_like(o_offset, float("nan")), o_offset)
        o_diff = torch.where(eye, torch.full_like(o_diff, float("nan")), o_diff)
        values = [
            g_offset,
            g_diff,
            relation_codes(
                g_offset, g_diff, pixel_dead_zone=self.pixel_dead_zone, depth_dead_zone=self.depth_dead_zone
            ),
            o_offset,
            o_diff,
            relation_codes(
                o_offset, o_diff, pixel_dead_zone=self.pixel_dead_zone, depth_dead_zone=self.depth_dead_zone
            ),
        ]
        for key, value in zip(self._outputs, values):
            td.set(key, value)
        return td

    def _compute_all_np(self, td: TensorDictBase) -> TensorDictBase:
        """:meth:`_compute_all` in numpy: the same float32 differences and codes, element
        for element, without torch's per-op dispatch (which dominated these [*B, K, K] sizes)."""
        nan = np.float32("nan")
        inputs = (
            (self.gripper_uv_key, "gripper_uv_key"),
            (self.objects_uv_key, "objects_uv_key"),
            (self.gripper_depth_key, "gripper_depth_key"),
            (self.objects_depth_key, "objects_depth_key"),
        )
        present = [key for key, _ in inputs if key is not None]
        values = iter(_get_many(td, (*present, self.objects_mask_key)))  # one look-up per node
        arrays = []
        for key, arg in inputs:
            if key is None:  # no depth: NaN differences (like the pixels' leading shape)
                arrays.append(np.full(arrays[-2].shape[:-1], nan, dtype=np.float32))
                continue
            value = next(values)
            if value is None:
                value = _require(self, td, key, arg)  # its KeyError
            # no copy: nothing below writes into the inputs
            arrays.append(_numpy(value).astype(np.float32, copy=False))
        g_uv, o_uv, g_depth, o_depth = arrays
        mask = next(values)
        if mask is not None:
            mask = _numpy(mask).astype(bool)
        if (
            g_uv.ndim >= 2
            and g_uv.shape[:-1] == g_depth.shape
            and o_uv.shape[:-1] == o_depth.shape
            and g_uv.shape[:-2] == o_uv.shape[:-2]
            and g_uv.shape[-1] == o_uv.shape[-1] == 2
            and (mask is None or mask.shape == o_depth.shape)
            and o_uv.size // 2 * (g_uv.shape[-2] + o_uv.shape[-2]) <= _FEW_PAIRS
        ):
            # a few pairs of the layout the evidence transforms write: Python floats
            values = _relations_py(g_uv, o_uv, g_depth, o_depth, mask, self.pixel_dead_zone, self.depth_dead_zone)
            return self._write_np(td, values)
        if mask is not None:
            o_uv = np.where(mask[..., None], o_uv, nan)
            o_depth = np.where(mask, o_depth, nan)
        g_offset = o_uv[..., None, :, :] - g_uv[..., :, None, :]  # [*B, A, K, 2]
        g_diff = o_depth[..., None, :] - g_depth[..., :, None]  # [*B, A, K]
        o_offset = o_uv[..., :, None, :] - o_uv[..., None, :, :]  # [*B, K, K, 2]
        o_diff = o_depth[..., :, None] - o_depth[..., None, :]  # [*B, K, K]
        eye = np.eye(o_uv.shape[-2], dtype=bool)
        o_offset = np.where(eye[..., None], nan, o_offset)
        o_diff = np.where(eye, nan, o_diff)
        zones = {"pixel_dead_zone": self.pixel_dead_zone, "depth_dead_zone": self.depth_dead_zone}
        values = [
            g_offset, g_diff, _relation_codes_np(g_offset, g_diff, **zones),
            o_offset, o_diff, _relation_codes_np(o_offset, o_diff, **zones),
        ]
        return self._write_np(td, values)

    def _write_np(self, td: TensorDictBase, values: list) -> TensorDictBase:
        device = td.device
        items = []
        for key, value in zip(self._outputs, values):
            value = torch.from_numpy(np.ascontiguousarray(value))
            # fresh [*B, ...] tensors (the inputs' batch dims) on td's device, as td.set stores them
            items.append((key, value if device is None else value.to(device)))
        return _set_many(td, items, validated=True)
