"""Simulator oracles: depth, detection and a scripted VLM locator read from privileged state.

They implement the backend protocols of :mod:`talker_rl.tools._types` from the
``context`` a transform passes (metric depth, instance segmentation, object
ids / names / positions, ``K`` and extrinsics), so that the whole evidence
pipeline runs on a CPU, exactly and reproducibly, and can be degraded on
purpose (noise, descriptions, dropout) for the robustness studies.
"""
from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

from talker_rl.tools._instructions import _DETERMINERS, _DIRECTIONS
from talker_rl.tools._types import Detection, LocatorAnswer

_PLACE_PREPOSITIONS = {"at", "in", "on", "to", "near", "by"}

__all__ = [
    "SimDepth",
    "SegmentationOracle",
    "ScriptedVLM",
    "match_objects",
    "describe_position",
]


def _require_context(owner: str, context: Mapping[str, Any] | None, *names: str) -> list:
    if context is None:
        context = {}
    missing = [name for name in names if context.get(name) is None]
    if missing:
        raise KeyError(
            f"{owner} needs {missing} in its context (simulator state); it got "
            f"{sorted(context)}. Use it on a simulator env that renders them "
            f"(depth=True, segmentation=True), or use a model backend."
        )
    return [context[name] for name in names]


def _words(text: str) -> list[str]:
    return [w for w in "".join(c if c.isalnum() else " " for c in text.lower()).split() if w]


def _singular(word: str) -> str:
    if len(word) > 3 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 3 and word.endswith(("ches", "shes", "xes", "sses")):
        return word[:-2]
    if len(word) > 2 and word.endswith("s") and not word.endswith("ss"):
        return word[:-1]
    return word


def match_objects(query: str, names: Sequence[str]) -> list[int]:
    """Indices of the objects a query refers to.

    Exact (case- and punctuation-insensitive) name matches win; otherwise the
    objects whose head noun (last word, singularised) equals the query's head
    noun and whose name holds every other word of the query (``"mug"`` matches
    ``"white mug"`` and ``"red mug"``; ``"white mug"`` matches ``"mug"``
    only when no object is called ``"white mug"`` and none carries a
    contradicting word; see below). Where the query has modifiers the name
    lacks, a name with no modifier of its own still matches (``"red cube"`` ->
    ``"cube"``), a name with other modifiers does not (``"red cube"`` does not
    match ``"green cube"``).

    Args:
        query: an object query (``"the white mug"``).
        names: the scene's object names.

    Returns:
        The matching indices, in the order of ``names`` (may be empty).

    Examples:
        >>> match_objects("red cube", ["cube", "plate"])
        [0]
        >>> match_objects("mug", ["white mug", "red mug", "plate"])
        [0, 1]
        >>> match_objects("red cube", ["green cube"])
        []
        >>> match_objects("black bowl at the front", ["black bowl", "black bowl", "plate"])
        [0, 1]
    """
    return list(_match_objects(str(query), tuple(str(n) for n in names)))


@functools.lru_cache(maxsize=1024)
def _match_objects(query: str, names: tuple[str, ...]) -> tuple[int, ...]:
    """:func:`match_objects` of strings, cached: the oracles match the same few queries
    against the same scene on every keyframe."""
    return tuple(_match_objects_uncached(query, names))


def _match_objects_uncached(query: str, names: Sequence[str]) -> list[int]:
    articles = {"the", "a", "an", "its", "their", "both"}
    words = _words(query)
    # a place qualifier ("black bowl at the front") tells instances apart, it names no object
    for i, word in enumerate(words):
        rest = [w for w in words[i + 1 :] if w not in _DETERMINERS]
        if i and word in _PLACE_PREPOSITIONS and rest and all(w in _DIRECTIONS for w in rest):
            words = words[:i]
            break
    q_words = [_singular(w) for w in words if w not in articles]
    if not q_words:
        return []
    keyed = [[_singular(w) for w in _words(n) if w not in articles] for n in names]
    exact = [i for i, words in enumerate(keyed) if words == q_words]
    if exact:
        return exact
    head, modifiers = q_words[-1], set(q_words[:-1])
    out = []
    for i, words in enumerate(keyed):
        if not words or words[-1] != head:
            continue
        name_mods = set(words[:-1])
        if modifiers <= name_mods or not name_mods:
            out.append(i)
    return out


def describe_position(u: float, v: float, width: int, height: int) -> str:
    """A qualitative image region for a pixel: a 3 x 3 grid of the image.

    Returns one of ``"upper left"``, ``"upper center"``, ``"upper right"``,
    ``"center left"``, ``"center"``, ``"center right"``, ``"lower left"``,
    ``"lower center"``, ``"lower right"``.

    Examples:
        >>> describe_position(5, 60, 64, 64)
        'lower left'
    """
    column = ("left", "center", "right")[min(2, max(0, int(3 * (u + 0.5) / width)))]
    row = ("upper", "center", "lower")[min(2, max(0, int(3 * (v + 0.5) / height)))]
    if row == "center" and column == "center":
        return "center"
    return f"{row} {column}"


class SimDepth:
    """Normalised relative depth (1 = near, 0 = far) from the simulator's metric depth.

    ``context["depth"]`` (metres, ``[H, W]``) becomes
    ``clip((far - z) / (far - near), 0, 1)``. With ``near`` / ``far`` left
    ``None`` they are the per-image minimum and maximum of the finite depth of
    the scene (as a monocular model's relative output is normalised), so the
    nearest pixel is 1 and the farthest 0; fixed values make maps comparable
    across frames. Background pixels (no geom in ``context["segmentation"]``
    and at the image's deepest value: the renderer's far plane) are left out
    of the minimum and maximum and map to 0, so that the sky does not squash
    the scene into a sliver of the range. A constant image maps to 1 everywhere.

    Keyword Args:
        near (float | None): metres mapped to 1. Default None (per image).
        far (float | None): metres mapped to 0. Default None (per image).
        invalid (Literal["raise", "propagate"]): what a NaN depth pixel does:
            ``"raise"`` (default) a ValueError; ``"propagate"`` keeps NaN at
            those pixels (the samplers then ignore them). Infinite depth is
            treated as far.

    Raises:
        ValueError: when ``near >= far``, when ``invalid`` is unknown, when the
            depth holds NaN and ``invalid="raise"``, or when it is not 2-D.
        KeyError: when the context has no ``"depth"``.

    Examples:
        >>> import numpy as np
        >>> depth = SimDepth(near=0.5, far=1.5)
        >>> z = np.array([[0.5, 1.0], [1.5, 3.0]], dtype=np.float32)
        >>> print(depth(np.zeros((2, 2, 3), np.uint8), {"depth": z}).tolist())
        [[1.0, 0.5], [0.0, 0.0]]
    """

    def __init__(
        self,
        *,
        near: float | None = None,
        far: float | None = None,
        invalid: Literal["raise", "propagate"] = "raise",
    ) -> None:
        if near is not None and far is not None and not float(near) < float(far):
            raise ValueError(f"near must be < far, got near={near}, far={far}.")
        if invalid not in ("raise", "propagate"):
            raise ValueError(f"invalid must be 'raise' or 'propagate', got {invalid!r}.")
        self.near = None if near is None else float(near)
        self.far = None if far is None else float(far)
        self.invalid = invalid

    def __call__(self, image: np.ndarray, context: Mapping[str, Any] | None = None) -> np.ndarray:
        (depth,) = _require_context("SimDepth", context, "depth")
        depth = np.asarray(depth, dtype=np.float64)
        if depth.ndim == 3 and depth.shape[0] == 1:
            depth = depth[0]
        if depth.ndim != 2:
            raise ValueError(f"SimDepth: context['depth'] must be [H, W], got {depth.shape}.")
        finite = np.isfinite(depth)
        # one pass for the common all-finite frame: no NaN, no inf, every mask below is cheaper
        all_finite = depth.size > 0 and bool(finite.all())
        nan = None if all_finite else np.isnan(depth)
        if nan is not None and nan.any() and self.invalid == "raise":
            raise ValueError(
                f"SimDepth: the metric depth holds {int(nan.sum())} NaN pixel(s) of "
                f"{depth.size}. Fix the renderer, or pass invalid='propagate' to keep NaN "
                f"there (the depth samplers ignore NaN pixels)."
            )
        background = None
        segmentation = None if context is None else context.get("segmentation")
        if segmentation is not None:
            segmentation = np.asarray(segmentation)
            segmentation = segmentation[0] if segmentation.ndim == 3 else segmentation
            if segmentation.shape == depth.shape and (all_finite or finite.any()):
                # no geom there and at the far plane (the deepest value of the image)
                deepest = float(depth.max() if all_finite else depth[finite].max())
                background = (segmentation < 0) & (depth >= deepest * (1 - 1e-4))
        if background is None:
            scene = finite
        else:
            scene = ~background if all_finite else finite & ~background
            if not scene.any():
                scene = finite
        if not all_finite and not finite.any():
            out = np.full(depth.shape, np.nan)
            out[np.isposinf(depth)] = 0.0
            return out.astype(np.float32)
        if self.near is None or self.far is None:
            values = depth if scene is finite and all_finite else depth[scene]  # one copy for both
        near = self.near if self.near is not None else float(values.min())
        far = self.far if self.far is not None else float(values.max())
        if far <= near:
            out = np.where(np.isnan(depth) if nan is None else nan, np.nan, 1.0)
        else:
            with np.errstate(invalid="ignore"):
                out = np.subtract(far, depth)
                out /= far - near  # in place: the same float64 quotient
                np.clip(out, 0.0, 1.0, out=out)
        # zero on +inf and on the background (finite there by construction when all are finite)
        zero = None if all_finite else np.isposinf(depth)
        if background is not None:
            zero = background if zero is None else zero | (background & finite)
        if zero is not None:
            out = np.where(zero, 0.0, out)
        return out.astype(np.float32)


class SegmentationOracle:
    """Detector oracle: centroids of the queried objects' instance masks.

    Each query is matched to the scene's object names (:func:`match_objects`:
    exact name, then head noun); every matched object seen in the segmentation
    is one :class:`Detection` (best first), with

    * ``uv``: the centroid (mean column, mean row) of its mask pixels;
    * ``box``: the mask's pixel bounding box;
    * ``score``: its visible fraction. With ``full_areas`` (the apparent
      areas of the unoccluded objects) it is ``area / full_area``, ``area``
      the mask's *apparent metric area* ``pixels * z**2 / (fx * fy)`` (``z``
      the camera depth of the object's position: invariant to distance and
      resolution). Otherwise it is estimated from the frame alone:
      ``pixels / (pixels + occluders)``, where the occluders are the pixels of
      other instances in a window around the mask (its bounding box grown by
      half its larger side) that are nearer to the camera than the object's
      median depth (every other instance when the context has no depth).
      The oracle keeps no state between calls, so the score of a frame never
      depends on the frames seen before (replay-buffer rows, branches).

    An object seen with a score below ``min_visible`` (occluded) or not seen
    at all gives no detection: the oracle abstains, honestly, rather than
    guessing. An unknown query abstains too (``on_unknown="abstain"``) or
    raises (``"raise"``).

    Keyword Args:
        min_visible (float): abstain below this visible fraction. Default 0.2.
        full_areas (Mapping[str, float] | None): apparent areas (m^2) of the
            unoccluded objects by name, overriding the running maximum.
        on_unknown (Literal["abstain", "raise"]): a query matching no object
            name. Default ``"abstain"``.

    Raises:
        KeyError: when the context lacks the segmentation, object ids or
            names; or for an unknown query with ``on_unknown="raise"``.
        ValueError: when ``min_visible`` is outside ``[0, 1]``.

    Examples:
        >>> import numpy as np
        >>> seg = np.full((8, 8), -1); seg[2:4, 5:7] = 7
        >>> oracle = SegmentationOracle()
        >>> out = oracle(np.zeros((8, 8, 3), np.uint8), ["red cube", "plate"],
        ...              {"segmentation": seg, "object_ids": [7], "object_names": ["cube"]})
        >>> print(out[0][0].uv, out[0][0].score, out[1])
        (5.5, 2.5) 1.0 []
    """

    def __init__(
        self,
        *,
        min_visible: float = 0.2,
        full_areas: Mapping[str, float] | None = None,
        on_unknown: Literal["abstain", "raise"] = "abstain",
    ) -> None:
        if not 0.0 <= float(min_visible) <= 1.0:
            raise ValueError(f"min_visible must be in [0, 1], got {min_visible}.")
        if on_unknown not in ("abstain", "raise"):
            raise ValueError(f"on_unknown must be 'abstain' or 'raise', got {on_unknown!r}.")
        self.min_visible = float(min_visible)
        self.full_areas = dict(full_areas or {})
        self.on_unknown = on_unknown

    def _apparent_area(self, pixels: int, index: int, context: Mapping[str, Any]) -> float:
        pos, intrinsics, extrinsics = (
            context.get("object_pos"),
            context.get("intrinsics"),
            context.get("extrinsics"),
        )
        if pos is None or intrinsics is None or extrinsics is None:
            return float(pixels)  # no geometry: compare raw pixel counts
        pos = np.asarray(pos, dtype=np.float64).reshape(-1, 3)[index]
        extrinsics = np.asarray(extrinsics, dtype=np.float64)
        intrinsics = np.asarray(intrinsics, dtype=np.float64)
        z = float(extrinsics[2, :3] @ pos + extrinsics[2, 3])
        if z <= 0:
            return float(pixels)
        return pixels * z * z / (intrinsics[0, 0] * intrinsics[1, 1])

    @staticmethod
    def _visible_fraction(seg: np.ndarray, rows, cols, instance: int, context: Mapping[str, Any]) -> float:
        r0, r1, c0, c1 = int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())
        pad = -(-max(r1 - r0 + 1, c1 - c0 + 1) // 2)
        window = (slice(max(0, r0 - pad), r1 + pad + 1), slice(max(0, c0 - pad), c1 + pad + 1))
        patch = seg[window]
        occluders = (patch >= 0) & (patch != instance)
        depth = context.get("depth") if context is not None else None
        if depth is not None:
            depth = np.asarray(depth)
            depth = depth[0] if depth.ndim == 3 else depth
            if depth.shape == seg.shape:
                # float64 of the pixels read only (not of the whole map): the same values
                own = float(np.median(np.asarray(depth[rows, cols], dtype=np.float64)))
                occluders &= np.asarray(depth[window], dtype=np.float64) < own
        pixels = int(rows.size)
        return pixels / (pixels + int(occluders.sum()))

    def __call__(
        self,
        image: np.ndarray,
        queries: Sequence[str],
        context: Mapping[str, Any] | None = None,
    ) -> list[list[Detection]]:
        seg, ids, names = _require_context(
            "SegmentationOracle", context, "segmentation", "object_ids", "object_names"
        )
        seg = np.asarray(seg)
        if seg.ndim == 3 and seg.shape[0] == 1:
            seg = seg[0]
        ids = [int(i) for i in np.asarray(ids).reshape(-1)]
        names = [str(n) for n in names]
        out: list[list[Detection]] = []
        for query in queries:
            matches = match_objects(query, names)
            if not matches and self.on_unknown == "raise":
                raise KeyError(
                    f"SegmentationOracle: query {query!r} matches no object of the scene. "
                    f"Available: {names}."
                )
            found = []
            for index in matches:
                rows, cols = np.nonzero(seg == ids[index])
                if rows.size == 0:
                    continue
                full = self.full_areas.get(names[index])
                if full is not None:
                    area = self._apparent_area(int(rows.size), index, context)
                    score = float(min(1.0, area / full)) if full > 0 else 0.0
                else:
                    score = self._visible_fraction(seg, rows, cols, ids[index], context)
                if score < self.min_visible:
                    continue
                found.append(
                    Detection(
                        uv=(float(cols.mean()), float(rows.mean())),
                        score=score,
                        box=(float(cols.min()), float(rows.min()), float(cols.max()), float(rows.max())),
                    )
                )
            found.sort(key=lambda d: -d.score)
            out.append(found)
        return out


class ScriptedVLM:
    """A scripted stand-in for the VLM locator: the true position, degraded on purpose.

    The query is matched to the scene's objects (:func:`match_objects`; the
    first match). Its true pixel is the projection of ``object_pos`` with the
    context's ``K`` and extrinsics (``position="projection"``) or the centroid
    of its instance mask (``"mask"``). Then, drawing from a seeded generator:

    * with probability ``describe_prob`` the answer is qualitative
      (:func:`describe_position`, e.g. ``"lower left"``) with confidence
      ``description_confidence``;
    * otherwise the pixel plus isotropic Gaussian noise of ``noise_px``
      (clipped to the image) with confidence ``confidence``.

    An unknown object, or one behind the camera / outside the image (or
    without mask pixels with ``"mask"``) is an abstention whose ``raw_text``
    says why. With ``occlusion_aware`` it also abstains when the target is
    hidden: fewer than ``min_visible_px`` of its pixels in the segmentation,
    as a real VLM cannot point at what it does not see. ``raw_text`` otherwise
    holds the JSON a real model would answer to the paper's locator prompt.

    Randomness: when the context carries ``"seed"`` (as
    :class:`~talker_rl.transforms.VLMLocator` passes, derived from the
    episode seed, step and slot) the answer is a function of ``(seed,
    context seed)`` alone, so it is reproducible per call in any order;
    without it the draws come from the instance's generator (reproducible for
    a seed and call sequence).

    Keyword Args:
        noise_px (float): standard deviation of the pixel noise. Default 0.
        describe_prob (float): probability of a qualitative answer. Default 0.
        confidence (float): confidence of coordinate answers. Default 0.8.
        description_confidence (float): of qualitative answers. Default 0.5.
        position (Literal["projection", "mask"]): where the truth comes from.
            Default ``"projection"``.
        occlusion_aware (bool): abstain on hidden targets (needs the
            segmentation and object ids in the context). Default False.
        min_visible_px (int): visible pixels below which a target is hidden.
            Default 4.
        seed (int | None): generator seed. Default 0.

    Raises:
        ValueError: for a negative ``noise_px`` or ``min_visible_px``, or
            probabilities / confidences outside ``[0, 1]``.
        KeyError: when the context lacks what ``position`` or
            ``occlusion_aware`` needs.

    Examples:
        >>> import numpy as np
        >>> vlm = ScriptedVLM()
        >>> answer = vlm(np.zeros((64, 64, 3), np.uint8), "cube", {
        ...     "object_names": ["cube"], "object_pos": [[0.0, 0.0, 1.0]],
        ...     "intrinsics": [[50, 0, 31.5], [0, 50, 31.5], [0, 0, 1]], "extrinsics": np.eye(4)})
        >>> print(answer.uv, answer.confidence, answer.raw_text)
        (31.5, 31.5) 0.8 {"x": 32, "y": 32, "confidence": 0.8}
    """

    def __init__(
        self,
        *,
        noise_px: float = 0.0,
        describe_prob: float = 0.0,
        confidence: float = 0.8,
        description_confidence: float = 0.5,
        position: Literal["projection", "mask"] = "projection",
        occlusion_aware: bool = False,
        min_visible_px: int = 4,
        seed: int | None = 0,
    ) -> None:
        if float(noise_px) < 0:
            raise ValueError(f"noise_px must be >= 0, got {noise_px}.")
        if int(min_visible_px) < 0:
            raise ValueError(f"min_visible_px must be >= 0, got {min_visible_px}.")
        for name, value in (
            ("describe_prob", describe_prob),
            ("confidence", confidence),
            ("description_confidence", description_confidence),
        ):
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}.")
        if position not in ("projection", "mask"):
            raise ValueError(f"position must be 'projection' or 'mask', got {position!r}.")
        self.noise_px = float(noise_px)
        self.describe_prob = float(describe_prob)
        self.confidence = float(confidence)
        self.description_confidence = float(description_confidence)
        self.position = position
        self.occlusion_aware = bool(occlusion_aware)
        self.min_visible_px = int(min_visible_px)
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    def _visible_pixels(self, index: int, context: Mapping[str, Any]) -> int:
        seg, ids = _require_context("ScriptedVLM (occlusion_aware)", context, "segmentation", "object_ids")
        seg = np.asarray(seg)
        seg = seg[0] if seg.ndim == 3 else seg
        return int(np.count_nonzero(seg == int(np.asarray(ids).reshape(-1)[index])))

    def _truth(self, index: int, context: Mapping[str, Any]) -> tuple[float, float] | None:
        if self.position == "mask":
            seg, ids = _require_context("ScriptedVLM", context, "segmentation", "object_ids")
            seg = np.asarray(seg)
            seg = seg[0] if seg.ndim == 3 else seg
            rows, cols = np.nonzero(seg == int(np.asarray(ids).reshape(-1)[index]))
            if rows.size == 0:
                return None
            return float(cols.mean()), float(rows.mean())
        pos, intrinsics, extrinsics = _require_context(
            "ScriptedVLM", context, "object_pos", "intrinsics", "extrinsics"
        )
        point = np.asarray(pos, dtype=np.float64).reshape(-1, 3)[index]
        extrinsics = np.asarray(extrinsics, dtype=np.float64)
        camera = extrinsics[:3, :3] @ point + extrinsics[:3, 3]
        if camera[2] <= 1e-6:
            return None
        pixel = np.asarray(intrinsics, dtype=np.float64) @ camera
        return float(pixel[0] / pixel[2]), float(pixel[1] / pixel[2])

    def __call__(
        self, image: np.ndarray, query: str, context: Mapping[str, Any] | None = None
    ) -> LocatorAnswer:
        height, width = int(image.shape[0]), int(image.shape[1])
        (names,) = _require_context("ScriptedVLM", context, "object_names")
        matches = match_objects(query, [str(n) for n in names])
        if not matches:
            text = json.dumps({"description": f"no {query} in view", "confidence": 0.0})
            return LocatorAnswer(raw_text=text)
        truth = self._truth(matches[0], context)
        inside = truth is not None and (-0.5 <= truth[0] < width - 0.5) and (
            -0.5 <= truth[1] < height - 0.5
        )
        if not inside:
            text = json.dumps({"description": f"{query} not visible", "confidence": 0.0})
            return LocatorAnswer(raw_text=text)
        if self.occlusion_aware and self._visible_pixels(matches[0], context) < self.min_visible_px:
            text = json.dumps({"description": f"{query} is hidden", "confidence": 0.0})
            return LocatorAnswer(raw_text=text)
        call_seed = None if context is None else context.get("seed")
        rng = self._rng if call_seed is None else np.random.default_rng([int(self.seed or 0), int(call_seed)])
        if rng.random() < self.describe_prob:
            description = describe_position(truth[0], truth[1], width, height)
            confidence = self.description_confidence
            text = json.dumps({"description": description, "confidence": confidence})
            return LocatorAnswer(description=description, confidence=confidence, raw_text=text)
        u, v = truth
        if self.noise_px > 0:
            du, dv = rng.normal(0.0, self.noise_px, size=2)
            u = float(np.clip(u + du, 0.0, width - 1.0))
            v = float(np.clip(v + dv, 0.0, height - 1.0))
        text = json.dumps({"x": int(round(u)), "y": int(round(v)), "confidence": self.confidence})
        return LocatorAnswer(uv=(u, v), confidence=self.confidence, raw_text=text)
