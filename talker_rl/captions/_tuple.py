"""The evidence tuple: what one keyframe's tools measured, in plain Python.

:class:`EvidenceTuple` is built from one step's TensorDict (the evidence keys
of :mod:`talker_rl.schema`, see ``DESIGN.md``) by
:meth:`EvidenceTuple.from_tensordict`, or by hand for tests. It is the only
input of the realiser and the ground truth of the round-trip filter.

Conventions (those of the evidence transforms):

* pixels ``(u, v)``: u = column (grows to the right), v = row (grows
  downwards) of the upright image, pixel centres at integers;
* depth: normalised relative depth in ``[0, 1]``, **1 = near** the camera;
  depth differences are ``subject - reference`` (> 0: the subject is nearer);
* relations have dead zones: an image offset ``|du| <= pixel_dead_zone`` is
  "aligned" (neither left nor right), ``|dd| <= depth_dead_zone`` is "the same
  depth". Defaults :data:`PIXEL_DEAD_ZONE` (5 px) and :data:`DEPTH_DEAD_ZONE`
  (0.05), those of :class:`talker_rl.transforms.SpatialRelations`.

Invalid evidence (``invalid="raise"``, the default, raises ``ValueError``; with
``invalid="abstain"`` the entity is treated as not located and listed in
:attr:`EvidenceTuple.abstentions`):

* a located object (source 1 or 2) or a visible gripper whose pixel is NaN or
  outside the image (``-0.5 <= u < W - 0.5``), unless a VLM-sourced object
  carries a qualitative description instead of coordinates;
* a finite depth outside ``[0, 1]``, a score outside ``[0, 1]``.

An unknown source code always raises. An empty object list (``K = 0`` or no
slot in use) is valid: the captions then describe the gripper only.
"""
from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from talker_rl import schema

__all__ = [
    "PIXEL_DEAD_ZONE",
    "DEPTH_DEAD_ZONE",
    "VLM_COORDINATE_CONFIDENCE",
    "GripperEvidence",
    "ObjectEvidence",
    "EvidenceTuple",
    "EvidenceKeys",
]

#: Image offsets up to this many pixels are "aligned" (no left/right/above/below).
PIXEL_DEAD_ZONE: float = 5.0
#: Depth differences up to this are "the same depth" (no nearer/farther). Equal to the
#: default of :class:`talker_rl.transforms.SpatialRelations`, so captions and relation
#: codes agree.
DEPTH_DEAD_ZONE: float = 0.05
#: A VLM-sourced position is stated with coordinates only at or above this confidence.
VLM_COORDINATE_CONFIDENCE: float = 0.8

# Keys written by talker_rl.transforms; they live in talker_rl.schema like every key.
_OBJECT_QUERIES_KEY: NestedKey = schema.OBJECT_QUERIES_KEY
_OBJECT_DESCRIPTIONS_KEY: NestedKey = schema.OBJECT_DESCRIPTIONS_KEY
_MATCHES_UV_KEY: NestedKey = schema.OBJECTS_MATCHES_UV_KEY
_MATCHES_MASK_KEY: NestedKey = schema.OBJECTS_MATCHES_MASK_KEY


@dataclass(frozen=True)
class GripperEvidence:
    """One arm's gripper at a keyframe.

    Attributes:
        uv: ``(u, v)`` pixel, or ``None`` when not visible.
        depth: normalised relative depth (1 = near), or ``None`` when unknown.
        open: grip state, or ``None`` when unknown.
    """

    uv: tuple[float, float] | None
    depth: float | None = None
    open: bool | None = None

    @property
    def visible(self) -> bool:
        return self.uv is not None


@dataclass(frozen=True)
class ObjectEvidence:
    """One task object (one query) at a keyframe.

    Attributes:
        name: the object query ("white mug").
        uv: ``(u, v)`` pixel, or ``None`` (abstained, or a description only).
        depth: normalised relative depth, or ``None``.
        source: :data:`talker_rl.schema.SOURCE_NONE` / ``SOURCE_DETECTOR`` / ``SOURCE_VLM``.
        score: localisation confidence in ``[0, 1]``.
        description: the VLM locator's qualitative description, or ``None``.
        distractors: pixels of the other matches of the same query (best first).
    """

    name: str
    uv: tuple[float, float] | None
    depth: float | None = None
    source: int = schema.SOURCE_DETECTOR
    score: float = 1.0
    description: str | None = None
    distractors: tuple[tuple[float, float], ...] = ()

    @property
    def located(self) -> bool:
        return self.uv is not None


@dataclass(frozen=True)
class EvidenceKeys:
    """Where :meth:`EvidenceTuple.from_tensordict` reads each field (schema defaults)."""

    gripper_uv: NestedKey = schema.GRIPPER_UV_KEY
    gripper_visible: NestedKey = schema.GRIPPER_VISIBLE_KEY
    gripper_depth: NestedKey = schema.GRIPPER_DEPTH_KEY
    gripper_open: NestedKey = schema.GRIPPER_OPEN_KEY
    objects_uv: NestedKey = schema.OBJECTS_UV_KEY
    objects_depth: NestedKey = schema.OBJECTS_DEPTH_KEY
    objects_score: NestedKey = schema.OBJECTS_SCORE_KEY
    objects_source: NestedKey = schema.OBJECTS_SOURCE_KEY
    objects_mask: NestedKey = schema.OBJECTS_MASK_KEY
    object_queries: NestedKey = _OBJECT_QUERIES_KEY
    object_names: NestedKey = schema.OBJECT_NAMES_KEY
    object_descriptions: NestedKey = _OBJECT_DESCRIPTIONS_KEY
    matches_uv: NestedKey = _MATCHES_UV_KEY
    matches_mask: NestedKey = _MATCHES_MASK_KEY
    image: NestedKey = schema.IMAGE_KEY
    depth_image: NestedKey = schema.DEPTH_KEY
    intrinsics: NestedKey = schema.INTRINSICS_KEY


def _strings(value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, str):
        return [value]
    out = []
    for item in value:
        if isinstance(item, (list, tuple)):
            raise ValueError(
                "object names must be one str per slot [K] for one step, got a nested list "
                f"{value!r}: index the batch first (td[i])."
            )
        out.append("" if item is None else str(item))
    return out


def _floats(value, n: int, what: str) -> list[float]:
    flat = value.reshape(-1).tolist()
    if len(flat) != n:
        raise ValueError(f"{what} must hold {n} values for one step, got shape {tuple(value.shape)}.")
    return [float(x) for x in flat]


def _in_image(uv: tuple[float, float], size: tuple[int, int]) -> bool:
    u, v = uv
    h, w = size
    return math.isfinite(u) and math.isfinite(v) and -0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5


@dataclass(frozen=True)
class EvidenceTuple:
    """The evidence of one keyframe: grippers, objects and the image size.

    Attributes:
        grippers: one :class:`GripperEvidence` per arm (at least one).
        objects: one :class:`ObjectEvidence` per used slot, target first.
        image_size: ``(height, width)`` of the evidence image.
        abstentions: ``(entity, reason)`` for invalid evidence turned into
            abstentions (``invalid="abstain"``).

    Raises:
        ValueError: on invalid evidence with ``invalid="raise"`` (see the
            module docstring), an unknown source code or no gripper.

    Examples:
        >>> from talker_rl.captions import EvidenceTuple, GripperEvidence, ObjectEvidence
        >>> t = EvidenceTuple.build(
        ...     grippers=[GripperEvidence((128.0, 96.0), depth=0.71, open=True)],
        ...     objects=[ObjectEvidence("white mug", (170.0, 140.0), depth=0.79)],
        ...     image_size=(224, 224))
        >>> t.offset(t.objects[0].uv, t.grippers[0].uv)
        (42.0, 44.0)
    """

    grippers: tuple[GripperEvidence, ...]
    objects: tuple[ObjectEvidence, ...]
    image_size: tuple[int, int]
    abstentions: tuple[tuple[str, str], ...] = ()
    _fingerprint: int = field(default=0, compare=False, repr=False)

    # -- construction -----------------------------------------------------------
    @classmethod
    def build(
        cls,
        *,
        grippers: Sequence[GripperEvidence],
        objects: Sequence[ObjectEvidence],
        image_size: int | Sequence[int],
        invalid: Literal["raise", "abstain"] = "raise",
    ) -> EvidenceTuple:
        """Validate the parts and build the tuple.

        Keyword Args:
            grippers: per arm; at least one.
            objects: per used slot (may be empty).
            image_size: ``(height, width)`` or one int for a square image.
            invalid: ``"raise"`` or ``"abstain"`` for invalid evidence.

        Raises:
            ValueError: see the class docstring.
        """
        if invalid not in ("raise", "abstain"):
            raise ValueError(f"invalid must be 'raise' or 'abstain', got {invalid!r}.")
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        size = (int(image_size[0]), int(image_size[1]))
        if size[0] < 1 or size[1] < 1:
            raise ValueError(f"image_size must be positive (height, width), got {tuple(image_size)}.")
        if not grippers:
            raise ValueError("grippers must hold at least one GripperEvidence (one per arm), got none.")
        abstentions: list[tuple[str, str]] = []

        def bad(entity: str, message: str) -> None:
            if invalid == "raise":
                raise ValueError(
                    f"{entity}: {message}. Fix the evidence transform that wrote it, or pass "
                    "invalid='abstain' to describe the entity as not located."
                )
            abstentions.append((entity, message))

        def depth_ok(entity: str, depth: float | None) -> float | None:
            if depth is None or not math.isfinite(depth):
                return None
            if not 0.0 <= depth <= 1.0:
                bad(entity, f"depth {depth!r} is outside [0, 1] (normalised relative depth, 1 = near)")
                return None
            return float(depth)

        checked_grippers = []
        for a, g in enumerate(grippers):
            entity = f"gripper {a}"
            uv = g.uv
            if uv is not None and not _in_image(uv, size):
                bad(entity, f"visible gripper pixel {tuple(uv)} is NaN or outside the {size[1]}x{size[0]} image")
                uv = None
            depth = depth_ok(entity, g.depth) if uv is not None else None
            checked_grippers.append(
                GripperEvidence(None if uv is None else (float(uv[0]), float(uv[1])), depth, g.open)
            )
        checked_objects = []
        for k, o in enumerate(objects):
            entity = f"object {k} ({o.name!r})"
            if o.source not in (schema.SOURCE_NONE, schema.SOURCE_DETECTOR, schema.SOURCE_VLM):
                raise ValueError(
                    f"{entity}: unknown source code {o.source!r}. Known codes: "
                    f"{schema.SOURCE_NONE} (none / abstained), {schema.SOURCE_DETECTOR} (detector), "
                    f"{schema.SOURCE_VLM} (VLM fallback)."
                )
            uv, depth, score, description = o.uv, o.depth, float(o.score), o.description
            description = _clean_description(description)
            if o.source == schema.SOURCE_NONE:
                uv, depth, description = None, None, None
            else:
                if not (math.isfinite(score) and 0.0 <= score <= 1.0):
                    bad(entity, f"score {score!r} is outside [0, 1]")
                    uv, depth, description = None, None, None
                elif uv is not None and not _in_image(uv, size):
                    if not (o.source == schema.SOURCE_VLM and description and not all(map(math.isfinite, uv))):
                        bad(entity, f"pixel {tuple(uv)} is NaN or outside the {size[1]}x{size[0]} image")
                    uv = None
                elif uv is None and not (o.source == schema.SOURCE_VLM and description):
                    bad(entity, "a located object (source detector / VLM) has no pixel and no description")
            if o.source == schema.SOURCE_DETECTOR:
                description = None
            if uv is None:
                depth = None
            else:
                uv = (float(uv[0]), float(uv[1]))
                depth = depth_ok(entity, depth)
            distractors = tuple(
                (float(d[0]), float(d[1])) for d in o.distractors if uv is not None and _in_image(d, size)
            )
            checked_objects.append(
                ObjectEvidence(
                    name=" ".join(str(o.name).split()) or f"object {k + 1}",
                    uv=uv,
                    depth=depth,
                    source=int(o.source) if (uv is not None or description) else schema.SOURCE_NONE,
                    score=score if math.isfinite(score) else 0.0,
                    description=description if uv is None else None,
                    distractors=distractors,
                )
            )
        fingerprint = zlib.crc32(repr((checked_grippers, checked_objects, size)).encode())
        return cls(tuple(checked_grippers), tuple(checked_objects), size, tuple(abstentions), fingerprint)

    @classmethod
    def from_tensordict(
        cls,
        td: TensorDictBase,
        *,
        keys: EvidenceKeys | None = None,
        image_size: int | Sequence[int] | None = None,
        invalid: Literal["raise", "abstain"] = "raise",
    ) -> EvidenceTuple:
        """Read one step's evidence (a TensorDict with batch size ``[]``).

        Reads the gripper (``GRIPPER_UV_KEY`` ``[A, 2]``, ``GRIPPER_VISIBLE_KEY``
        ``[A]``, optional ``GRIPPER_DEPTH_KEY`` ``[A]`` and ``GRIPPER_OPEN_KEY``
        ``[A]``), the objects (``OBJECTS_UV_KEY`` ``[K, 2]`` and the depth,
        score, source and mask entries ``[K]``; missing depth = unknown,
        missing score = 1, missing mask = every slot with a name), the names
        (root ``"object_queries"`` if present, else ``schema.OBJECT_NAMES_KEY``),
        and, when present, the VLM descriptions (root ``"object_descriptions"``)
        and every match of each query (``("evidence", "objects", "matches_uv")``
        ``[K, M, 2]`` with its mask ``[K, M]``, best first: matches after the
        first are the distractors).

        The image size comes from ``image_size``, else the image (or depth)
        entry, else the intrinsics (``W = 2 cx + 1``).

        Raises:
            ValueError: for a batched TensorDict, a shape mismatch, invalid
                evidence (see the class docstring) or no way to know the image size.
            KeyError: when the gripper pixel is missing.
        """
        keys = keys or EvidenceKeys()
        if td.batch_dims != 0:
            raise ValueError(
                f"EvidenceTuple.from_tensordict takes one step (batch_size []), got batch_size "
                f"{tuple(td.batch_size)}: index the batch first (td[i]) or use CaptionRenderer."
            )
        size = _image_size(td, keys, image_size)
        guv = td.get(keys.gripper_uv, None)
        if guv is None:
            raise KeyError(
                f"EvidenceTuple.from_tensordict: required key {keys.gripper_uv!r} is missing. "
                "Run GripperProjection first (talker_rl.transforms) or pass keys=EvidenceKeys(gripper_uv=...)."
            )
        guv = guv.reshape(-1, 2).tolist()
        num_arms = len(guv)
        visible = td.get(keys.gripper_visible, None)
        visible = [True] * num_arms if visible is None else [bool(x) for x in visible.reshape(-1).tolist()]
        gdepth = td.get(keys.gripper_depth, None)
        gdepth = [math.nan] * num_arms if gdepth is None else _floats(gdepth, num_arms, "gripper depth")
        gopen = td.get(keys.gripper_open, None)
        gopen = [None] * num_arms if gopen is None else [bool(x) for x in gopen.reshape(-1).tolist()]
        if not (len(visible) == len(gopen) == num_arms):
            raise ValueError(
                f"gripper entries disagree on the number of arms: uv {num_arms}, visible {len(visible)}, "
                f"open {len(gopen)}."
            )
        grippers = [
            GripperEvidence(tuple(guv[a]) if visible[a] else None, gdepth[a], gopen[a]) for a in range(num_arms)
        ]

        ouv = td.get(keys.objects_uv, None)
        names_value = td.get(keys.object_queries, None)
        if names_value is None:
            names_value = td.get(keys.object_names, None)
        names = _strings(names_value)
        if ouv is None:
            if any(names):
                raise KeyError(
                    f"EvidenceTuple.from_tensordict: the step names objects {names} but has no "
                    f"{keys.objects_uv!r}: run the object localisation transforms first."
                )
            return cls.build(grippers=grippers, objects=[], image_size=size, invalid=invalid)
        ouv = ouv.reshape(-1, 2).tolist()
        k_slots = len(ouv)
        if len(names) != k_slots:
            raise ValueError(
                f"object names ({len(names)}: {names}) do not match the {k_slots} object slots of "
                f"{keys.objects_uv!r}; the names must be one str per slot [K]."
            )
        depth = td.get(keys.objects_depth, None)
        depth = [math.nan] * k_slots if depth is None else _floats(depth, k_slots, "object depth")
        score = td.get(keys.objects_score, None)
        score = [1.0] * k_slots if score is None else _floats(score, k_slots, "object score")
        source = td.get(keys.objects_source, None)
        source = (
            [schema.SOURCE_DETECTOR] * k_slots
            if source is None
            else [int(x) for x in source.reshape(-1).tolist()]
        )
        mask = td.get(keys.objects_mask, None)
        mask = [bool(n) for n in names] if mask is None else [bool(x) for x in mask.reshape(-1).tolist()]
        descriptions = _strings(td.get(keys.object_descriptions, None)) or [""] * k_slots
        matches = td.get(keys.matches_uv, None)
        matches_mask = td.get(keys.matches_mask, None)
        objects = []
        for k in range(k_slots):
            if not mask[k]:
                continue
            distractors: list[tuple[float, float]] = []
            if matches is not None:
                rows = matches.reshape(k_slots, -1, 2)[k].tolist()
                used = (
                    matches_mask.reshape(k_slots, -1)[k].tolist()
                    if matches_mask is not None
                    else [all(map(math.isfinite, r)) for r in rows]
                )
                distractors = [tuple(r) for r, m in list(zip(rows, used))[1:] if m]
            uv = tuple(ouv[k])
            objects.append(
                ObjectEvidence(
                    name=names[k],
                    uv=None if not all(map(math.isfinite, uv)) and source[k] == schema.SOURCE_VLM else uv,
                    depth=depth[k],
                    source=source[k],
                    score=score[k],
                    description=descriptions[k] if k < len(descriptions) else None,
                    distractors=tuple(distractors),
                )
            )
        return cls.build(grippers=grippers, objects=objects, image_size=size, invalid=invalid)

    # -- geometry -------------------------------------------------------------------
    @staticmethod
    def offset(uv: tuple[float, float], reference: tuple[float, float]) -> tuple[float, float]:
        """``uv - reference`` (``du`` > 0: right of the reference; ``dv`` > 0: below it)."""
        return (uv[0] - reference[0], uv[1] - reference[1])

    @property
    def centre(self) -> tuple[float, float]:
        """The image centre pixel ``((W - 1) / 2, (H - 1) / 2)``."""
        return ((self.image_size[1] - 1) / 2.0, (self.image_size[0] - 1) / 2.0)

    def region(self, uv: tuple[float, float]) -> tuple[int, int]:
        """Image third of a pixel: ``(horizontal, vertical)`` in ``{-1, 0, 1}``.

        ``-1`` = left / top third, ``0`` = centre, ``1`` = right / bottom third.
        """
        h, w = self.image_size

        def third(x: float, n: int) -> int:
            return -1 if x < n / 3.0 - 0.5 else (1 if x >= 2.0 * n / 3.0 - 0.5 else 0)

        return third(uv[0], w), third(uv[1], h)

    @property
    def fingerprint(self) -> int:
        """A stable hash of the tuple (seeds the realiser: same tuple, same pool)."""
        return self._fingerprint

    def numeric_allowed(self, obj: ObjectEvidence, *, vlm_confidence: float) -> bool:
        """Whether coordinates may be stated: detector, or a VLM at ``>= vlm_confidence``."""
        if not obj.located:
            return False
        return obj.source == schema.SOURCE_DETECTOR or (
            obj.source == schema.SOURCE_VLM and obj.score >= vlm_confidence
        )


def _clean_description(text: str | None) -> str | None:
    """A VLM description safe to quote: no quotes, tags or sentence breaks."""
    if not text:
        return None
    cleaned = " ".join(str(text).replace('"', "'").replace("<", " ").replace(">", " ").split())
    cleaned = cleaned.rstrip(".;")
    return cleaned.replace(";", ",").replace(". ", ", ") or None


def _image_size(td: TensorDictBase, keys: EvidenceKeys, image_size) -> tuple[int, int]:
    if image_size is not None:
        if isinstance(image_size, int):
            return (image_size, image_size)
        return (int(image_size[0]), int(image_size[1]))
    for key in (keys.image, keys.depth_image):
        value = td.get(key, None)
        if value is not None and value.ndim >= 2:
            return (int(value.shape[-2]), int(value.shape[-1]))
    intrinsics = td.get(keys.intrinsics, None)
    if intrinsics is not None:
        k = intrinsics.reshape(3, 3)
        return (int(round(2 * float(k[1, 2]) + 1)), int(round(2 * float(k[0, 2]) + 1)))
    raise ValueError(
        "EvidenceTuple.from_tensordict cannot tell the image size: the step has no image, depth or "
        "intrinsics entry. Pass image_size=(height, width)."
    )


def as_mapping(t: EvidenceTuple) -> Mapping[str, Any]:
    """A JSON-able view of a tuple (used in the paraphrase prompt and for debugging)."""
    return {
        "grippers": [g.__dict__ for g in t.grippers],
        "objects": [o.__dict__ for o in t.objects],
        "image_size": t.image_size,
    }
