"""Object localisation: an open-vocabulary detector, a VLM locator, and their cascade."""
from __future__ import annotations

import math
import time

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.envs.transforms import Compose

from talker_rl import schema
from talker_rl.tools._types import DetectorBackend, LocatorAnswer, LocatorBackend
from talker_rl.transforms._base import (
    mix_seed,
    _row_seeds,
    _check_image,
    _context_row,
    _flat_strings,
    _get,
    _get_many,
    _image_row,
    _KeyframeToolTransform,
    _numpy,
    _require,
    _rows,
    _same_layout,
    _set_many,
    _spec_shape,
    _store,
    _string_stack,
    _check_batch,
)
from talker_rl.schema import (
    LOCATOR_TEXT_KEY,
    OBJECT_DESCRIPTIONS_KEY,
    OBJECT_QUERIES_KEY,
    OBJECTS_MATCHES_MASK_KEY,
    OBJECTS_MATCHES_SCORE_KEY,
    OBJECTS_MATCHES_UV_KEY,
    TOOL_NAMES,
)

__all__ = ["ObjectDetection", "VLMLocator", "ToolCascade"]

_NAN = float("nan")
_NP_DTYPES = {torch.float32: np.float32, torch.int64: np.int64, torch.bool: np.bool_}


def _context_keys(
    depth_key, segmentation_key, object_ids_key, object_names_key, object_pos_key,
    intrinsics_key, extrinsics_key,
) -> dict:
    return {
        "depth": depth_key,
        "segmentation": segmentation_key,
        "object_ids": object_ids_key,
        "object_names": object_names_key,
        "object_pos": object_pos_key,
        "intrinsics": intrinsics_key,
        "extrinsics": extrinsics_key,
    }


def _filled(shape: tuple, dtype, fill) -> np.ndarray:
    """``np.full(shape, fill, dtype)`` (what it does, without its Python wrapper)."""
    array = np.empty(shape, dtype=dtype)
    array.fill(fill)
    return array


def _inside(uv, width: int, height: int) -> bool:
    u, v = float(uv[0]), float(uv[1])
    return math.isfinite(u) and math.isfinite(v) and -0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5


class _ObjectTool(_KeyframeToolTransform):
    """Shared arguments and context of the object tools."""

    def __init__(
        self,
        *,
        in_keys,
        out_keys,
        max_objects: int | None,
        image_key: NestedKey,
        queries_key: NestedKey,
        mask_key: NestedKey,
        uv_key: NestedKey,
        score_key: NestedKey,
        source_key: NestedKey,
        context_keys: dict,
        keyframe_key: NestedKey,
        tool_calls_key: NestedKey,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if max_objects is not None and int(max_objects) < 1:
            raise ValueError(f"max_objects must be >= 1 or None, got {max_objects}.")
        super().__init__(
            in_keys=in_keys,
            out_keys=out_keys,
            keyframe_key=keyframe_key,
            tool_calls_key=tool_calls_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.max_objects = None if max_objects is None else int(max_objects)
        self.image_key = image_key
        self.queries_key = queries_key
        self.mask_key = mask_key
        self.uv_key = uv_key
        self.score_key = score_key
        self.source_key = source_key
        self._context_keys = context_keys

    def _num_slots(self, td: TensorDictBase) -> int:
        queries = _require(self, td, self.queries_key, "queries_key")
        if self.max_objects is not None:
            return self.max_objects  # the strings need not be read
        rows = _flat_strings(queries, td.batch_size)
        width = len(rows[0]) if rows else 0
        return self.max_objects if self.max_objects is not None else width

    def _num_slots_spec(self, observation_spec: Composite) -> int:
        shape = _spec_shape(self, observation_spec, self.queries_key, "queries_key")
        return self.max_objects if self.max_objects is not None else int(shape[-1])

    def _queries(self, td: TensorDictBase, rows: torch.Tensor, width: int) -> list[list[str]]:
        queries, mask = _get_many(td, (self.queries_key, self.mask_key))
        all_rows = _flat_strings(td.get(self.queries_key) if queries is None else queries, td.batch_size)
        if mask is not None:
            # Python bools once (indexing the tensor per slot cost more than the detector)
            mask = _numpy(mask).reshape(td.batch_size.numel(), -1).astype(bool).tolist()
        out = []
        for row in rows.tolist():
            queries = [str(q) for q in all_rows[row]][:width]
            queries += [""] * (width - len(queries))
            if mask is not None:
                slots = mask[row]
                queries = [q if (i < len(slots) and slots[i]) else "" for i, q in enumerate(queries)]
            out.append(queries)
        return out

    def _image(self, td: TensorDictBase) -> torch.Tensor:
        image = _require(self, td, self.image_key, "image_key")
        _check_image(self, image, td.batch_dims, "image_key")
        return image


class ObjectDetection(_ObjectTool):
    """Localises the object queries with a detector backend (the first tool of the cascade).

    Reads the image, ``"object_queries"`` ``[*B, K]`` (and the slot mask) and,
    for oracle backends, the simulator context (segmentation, object ids /
    names / positions, ``K``, extrinsics). On each keyframe row it calls
    ``backend(image, queries, context)`` once with the row's non-empty
    queries, and writes::

        ("evidence", "objects", "uv")             float32 [*B, K, 2]  best match, NaN if none
        ("evidence", "objects", "score")          float32 [*B, K]     its score, 0 if none
        ("evidence", "objects", "source")         int64   [*B, K]     1 (detector) or 0 (none)
        ("evidence", "objects", "matches_uv")     float32 [*B, K, M, 2]  every match, best first
        ("evidence", "objects", "matches_score")  float32 [*B, K, M]
        ("evidence", "objects", "matches_mask")   bool    [*B, K, M]

    All matches are kept (up to ``max_matches``) for disambiguation
    downstream; matches whose centre lies outside the image or scores below
    ``min_score`` are dropped. Calls and wall time count under ``"detector"``
    in ``("evidence", "tool_calls")`` / ``("evidence", "tool_time")``.
    Non-keyframe rows carry the last keyframe's result.

    Args:
        backend (DetectorBackend): ``backend(image, queries, context) -> list[list[Detection]]``,
            e.g. :class:`~talker_rl.tools.SegmentationOracle`,
            :class:`~talker_rl.tools.GroundingDINODetector`, :class:`~talker_rl.tools.OWLv2Detector`.

    Keyword Args:
        max_objects (int | None): slots ``K`` (default: the width of the queries).
        max_matches (int): ``M``. Default 4.
        min_score (float): drop matches scoring below. Default 0.
        image_key, queries_key, mask_key (NestedKey): inputs.
        uv_key, score_key, source_key, matches_uv_key, matches_score_key,
        matches_mask_key (NestedKey): outputs.
        depth_key, segmentation_key, object_ids_key, object_names_key,
        object_pos_key, intrinsics_key, extrinsics_key (NestedKey): context
            passed to the backend when present.
        keyframe_key (NestedKey): keyframe flag to obey.
        tool_calls_key (NestedKey): the per-tool call counters.
        time_dim (int | None), traj_key (NestedKey | None): ``forward``'s time
            mode (see :class:`~talker_rl.transforms.GripperProjection`).

    Raises:
        TypeError: for a non-callable backend or a non-uint8 image.
        ValueError: for a bad image shape, ``max_matches < 1``, or a backend
            returning a list of the wrong length.
        KeyError: when the image or the queries are missing.

    Examples:
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.tools import SegmentationOracle
        >>> from talker_rl.transforms import InstructionParser, ObjectDetection
        >>> env = TransformedEnv(PointTabletopEnv(image_size=64), Compose(
        ...     InstructionParser(max_objects=2), ObjectDetection(SegmentationOracle())))
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> print(td.get("object_queries").tolist(), td["evidence", "objects", "source"].tolist())
        ['red cube', ''] [1, 0]
        >>> print(td["evidence", "objects", "uv"])
        tensor([[16.8261, 41.0000],
                [    nan,     nan]])
    """

    tool_slots = (TOOL_NAMES.index("detector"),)

    def __init__(
        self,
        backend: DetectorBackend,
        *,
        max_objects: int | None = None,
        max_matches: int = 4,
        min_score: float = 0.0,
        image_key: NestedKey = schema.IMAGE_KEY,
        queries_key: NestedKey = OBJECT_QUERIES_KEY,
        mask_key: NestedKey = schema.OBJECTS_MASK_KEY,
        uv_key: NestedKey = schema.OBJECTS_UV_KEY,
        score_key: NestedKey = schema.OBJECTS_SCORE_KEY,
        source_key: NestedKey = schema.OBJECTS_SOURCE_KEY,
        matches_uv_key: NestedKey = OBJECTS_MATCHES_UV_KEY,
        matches_score_key: NestedKey = OBJECTS_MATCHES_SCORE_KEY,
        matches_mask_key: NestedKey = OBJECTS_MATCHES_MASK_KEY,
        depth_key: NestedKey = schema.DEPTH_KEY,
        segmentation_key: NestedKey = schema.SEGMENTATION_KEY,
        object_ids_key: NestedKey = schema.OBJECT_IDS_KEY,
        object_names_key: NestedKey = schema.OBJECT_NAMES_KEY,
        object_pos_key: NestedKey = schema.OBJECT_POS_KEY,
        intrinsics_key: NestedKey = schema.INTRINSICS_KEY,
        extrinsics_key: NestedKey = schema.EXTRINSICS_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        tool_calls_key: NestedKey = schema.TOOL_CALLS_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if not callable(backend):
            raise TypeError(
                f"ObjectDetection: backend must be callable as backend(image, queries, context), "
                f"got {type(backend).__name__}."
            )
        if int(max_matches) < 1:
            raise ValueError(f"max_matches must be >= 1, got {max_matches}.")
        super().__init__(
            in_keys=[image_key, queries_key],
            out_keys=[uv_key, score_key, source_key, matches_uv_key, matches_score_key, matches_mask_key],
            max_objects=max_objects,
            image_key=image_key,
            queries_key=queries_key,
            mask_key=mask_key,
            uv_key=uv_key,
            score_key=score_key,
            source_key=source_key,
            context_keys=_context_keys(
                depth_key, segmentation_key, object_ids_key, object_names_key,
                object_pos_key, intrinsics_key, extrinsics_key,
            ),
            keyframe_key=keyframe_key,
            tool_calls_key=tool_calls_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.backend = backend
        self.max_matches = int(max_matches)
        self.min_score = float(min_score)
        self.matches_uv_key = matches_uv_key
        self.matches_score_key = matches_score_key
        self.matches_mask_key = matches_mask_key

    def _out(self, k: int) -> dict:
        m = self.max_matches
        return {
            self.uv_key: ((k, 2), torch.float32, _NAN),
            self.score_key: ((k,), torch.float32, 0.0),
            self.source_key: ((k,), torch.int64, schema.SOURCE_NONE),
            self.matches_uv_key: ((k, m, 2), torch.float32, _NAN),
            self.matches_score_key: ((k, m), torch.float32, 0.0),
            self.matches_mask_key: ((k, m), torch.bool, False),
        }

    def _fields(self, td: TensorDictBase):
        self._image(td)
        return self._out(self._num_slots(td))

    def _spec_fields(self, observation_spec: Composite):
        _spec_shape(self, observation_spec, self.image_key, "image_key")
        return self._out(self._num_slots_spec(observation_spec))

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        batch_shape = td.batch_size
        k, m = self._num_slots(td), self.max_matches
        n = rows.numel()
        fields = self._out(k)
        # filled in numpy (a few scalars per match: numpy item assignment is much cheaper than
        # torch's; the same float32 / int64 / bool values), handed over as tensors at the end
        out = {key: _filled((n, *shape), _NP_DTYPES[dtype], fill) for key, (shape, dtype, fill) in fields.items()}
        uv, score, source = out[self.uv_key], out[self.score_key], out[self.source_key]
        matches_uv, matches_score = out[self.matches_uv_key], out[self.matches_score_key]
        matches_mask = out[self.matches_mask_key]
        calls = np.zeros((n, 1), dtype=np.int64)
        seconds = np.zeros((n, 1), dtype=np.float32)
        height, width = (int(size) for size in self._image(td).shape[-2:])
        min_score = self.min_score
        for i, (row, queries) in enumerate(zip(rows.tolist(), self._queries(td, rows, k))):
            active = [j for j, q in enumerate(queries) if q]
            if not active:
                continue
            image = _image_row(td, self.image_key, row, batch_shape)
            context = _context_row(td, self._context_keys, row, batch_shape)
            start = time.perf_counter()
            results = self.backend(image, [queries[j] for j in active], context)
            seconds[i, 0] = time.perf_counter() - start
            calls[i, 0] = 1
            if len(results) != len(active):
                raise ValueError(
                    f"ObjectDetection: the backend {type(self.backend).__name__} returned "
                    f"{len(results)} result lists for {len(active)} queries; it must return one "
                    f"(possibly empty) list per query."
                )
            for j, detections in zip(active, results):
                kept = [d for d in detections if float(d.score) >= min_score and _inside(d.uv, width, height)]
                kept.sort(key=lambda d: -float(d.score))
                kept = kept[:m]
                for r, det in enumerate(kept):
                    # element by element: the same float32 roundings as one array assignment
                    matches_uv[i, j, r, 0] = float(det.uv[0])
                    matches_uv[i, j, r, 1] = float(det.uv[1])
                    matches_score[i, j, r] = float(det.score)
                    matches_mask[i, j, r] = True
                if kept:
                    uv[i, j] = matches_uv[i, j, 0]
                    score[i, j] = float(kept[0].score)
                    source[i, j] = schema.SOURCE_DETECTOR
        out = {key: torch.from_numpy(value) for key, value in out.items()}
        return out, {}, torch.from_numpy(calls), torch.from_numpy(seconds)


class VLMLocator(_ObjectTool):
    """Asks a VLM locator backend where the objects are (alone, or as the cascade's fallback).

    On each keyframe row, for each used slot that needs it, calls
    ``backend(image, query, context) -> LocatorAnswer`` (one call per slot).
    A slot needs it when ``threshold`` is None (VLM-only: every used slot) or
    when its current source is 0 (missed) or its score is below ``threshold``
    (the fallback of :class:`ToolCascade`). The answer sets the slot:

    * coordinates inside the image: ``uv``, ``score = confidence``, source 2;
    * a qualitative description: ``uv`` NaN, ``score = confidence``, source 2,
      and the text in ``"object_descriptions"``;
    * an abstention (malformed, truncated or out-of-image answers included):
      ``uv`` NaN, score 0, source 0 -- never coordinates.

    The raw answer of every asked slot is kept in ``"object_locator_text"``.
    The backend's context carries ``"seed"``, derived from ``(seed, episode
    seed, episode step, slot)`` (or the row's image and object positions
    without an episode seed): a stochastic backend such as
    :class:`~talker_rl.tools.ScriptedVLM` draws from it, so its answers are
    reproducible per row, in any batch and order.
    Slots not asked keep the values already in the TensorDict (the
    detector's). Writes ``("evidence", "objects", "uv" | "score" | "source")``
    and the two root string entries ``[*B, K]``. Calls and wall time count
    under ``"vlm"``. The prompt is the backend's (see
    :data:`~talker_rl.tools.LOCATOR_PROMPT` for the transformers one).

    Args:
        backend (LocatorBackend): e.g. :class:`~talker_rl.tools.ScriptedVLM`,
            :class:`~talker_rl.tools.TransformersVLMLocator`.

    Keyword Args:
        threshold (float | None): see above. Default None.
        max_objects (int | None): slots ``K`` (default: the width of the queries).
        image_key, queries_key, mask_key, uv_key, score_key, source_key,
        descriptions_key, raw_text_key (NestedKey): inputs / outputs.
        depth_key, segmentation_key, object_ids_key, object_names_key,
        object_pos_key, intrinsics_key, extrinsics_key (NestedKey): context.
        keyframe_key (NestedKey): keyframe flag to obey.
        tool_calls_key (NestedKey): the per-tool call counters.
        seed (int): mixed into the backend's per-call seed. Default 0.
        episode_seed_key, episode_step_key (NestedKey): the seed entries.
        time_dim (int | None), traj_key (NestedKey | None): ``forward``'s time
            mode (see :class:`~talker_rl.transforms.GripperProjection`).

    Raises:
        TypeError: for a non-callable backend, a backend not returning a
            :class:`~talker_rl.tools.LocatorAnswer`, or a non-uint8 image.
        ValueError: for a bad image shape or a threshold outside ``[0, 1]``.
        KeyError: when the image or the queries are missing.

    Examples:
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.tools import ScriptedVLM
        >>> from talker_rl.transforms import InstructionParser, VLMLocator
        >>> env = TransformedEnv(PointTabletopEnv(image_size=64), Compose(
        ...     InstructionParser(max_objects=1), VLMLocator(ScriptedVLM(noise_px=0.0))))
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> print(td["evidence", "objects", "source"].tolist(), td.get("object_locator_text").tolist())
        [2] ['{"x": 17, "y": 41, "confidence": 0.8}']
        >>> print(td["evidence", "objects", "uv"])
        tensor([[16.9252, 41.0077]])
    """

    tool_slots = (TOOL_NAMES.index("vlm"),)

    def __init__(
        self,
        backend: LocatorBackend,
        *,
        threshold: float | None = None,
        max_objects: int | None = None,
        image_key: NestedKey = schema.IMAGE_KEY,
        queries_key: NestedKey = OBJECT_QUERIES_KEY,
        mask_key: NestedKey = schema.OBJECTS_MASK_KEY,
        uv_key: NestedKey = schema.OBJECTS_UV_KEY,
        score_key: NestedKey = schema.OBJECTS_SCORE_KEY,
        source_key: NestedKey = schema.OBJECTS_SOURCE_KEY,
        descriptions_key: NestedKey = OBJECT_DESCRIPTIONS_KEY,
        raw_text_key: NestedKey = LOCATOR_TEXT_KEY,
        depth_key: NestedKey = schema.DEPTH_KEY,
        segmentation_key: NestedKey = schema.SEGMENTATION_KEY,
        object_ids_key: NestedKey = schema.OBJECT_IDS_KEY,
        object_names_key: NestedKey = schema.OBJECT_NAMES_KEY,
        object_pos_key: NestedKey = schema.OBJECT_POS_KEY,
        intrinsics_key: NestedKey = schema.INTRINSICS_KEY,
        extrinsics_key: NestedKey = schema.EXTRINSICS_KEY,
        keyframe_key: NestedKey = schema.KEYFRAME_KEY,
        tool_calls_key: NestedKey = schema.TOOL_CALLS_KEY,
        seed: int = 0,
        episode_seed_key: NestedKey = schema.EPISODE_SEED_KEY,
        episode_step_key: NestedKey = schema.EPISODE_STEP_KEY,
        time_dim: int | None = None,
        traj_key: NestedKey | None = None,
    ) -> None:
        if not callable(backend):
            raise TypeError(
                f"VLMLocator: backend must be callable as backend(image, query, context), "
                f"got {type(backend).__name__}."
            )
        if threshold is not None and not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold must be in [0, 1] or None, got {threshold}.")
        super().__init__(
            in_keys=[image_key, queries_key],
            out_keys=[uv_key, score_key, source_key, descriptions_key, raw_text_key],
            max_objects=max_objects,
            image_key=image_key,
            queries_key=queries_key,
            mask_key=mask_key,
            uv_key=uv_key,
            score_key=score_key,
            source_key=source_key,
            context_keys=_context_keys(
                depth_key, segmentation_key, object_ids_key, object_names_key,
                object_pos_key, intrinsics_key, extrinsics_key,
            ),
            keyframe_key=keyframe_key,
            tool_calls_key=tool_calls_key,
            time_dim=time_dim,
            traj_key=traj_key,
        )
        self.backend = backend
        self.seed = int(seed)
        self.episode_seed_key, self.episode_step_key = episode_seed_key, episode_step_key
        self.threshold = None if threshold is None else float(threshold)
        self.descriptions_key = descriptions_key
        self.raw_text_key = raw_text_key

    def _out(self, k: int) -> dict:
        return {
            self.uv_key: ((k, 2), torch.float32, _NAN),
            self.score_key: ((k,), torch.float32, 0.0),
            self.source_key: ((k,), torch.int64, schema.SOURCE_NONE),
        }

    def _fields(self, td: TensorDictBase):
        self._image(td)
        self._k = self._num_slots(td)  # the width of the string outputs, read next
        return self._out(self._k)

    def _spec_fields(self, observation_spec: Composite):
        _spec_shape(self, observation_spec, self.image_key, "image_key")
        return self._out(self._num_slots_spec(observation_spec))

    def _string_fields(self) -> dict:
        k = getattr(self, "_k", None)
        return {self.descriptions_key: k, self.raw_text_key: k}

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._k = self._num_slots_spec(observation_spec)
        return super().transform_observation_spec(observation_spec)

    def _current(self, td: TensorDictBase, rows: torch.Tensor, k: int):
        """The detector's values of the rows (empty when there is no detector before)."""
        n = rows.numel()
        defaults = self._out(k)
        out = {}
        for key, (shape, dtype, fill) in defaults.items():
            if td.get(key, None) is not None:
                value = _rows(td, key, rows).to(dtype).cpu().clone()
                if value.shape[1:] == shape:
                    out[key] = value
                    continue
            out[key] = torch.full((n, *shape), fill, dtype=dtype)
        return out

    def _needs(self, source: int, score: float) -> bool:
        if self.threshold is None:
            return True
        return source == schema.SOURCE_NONE or score < self.threshold

    def _unasked(self, td: TensorDictBase, rows: torch.Tensor, k: int, queries: list):
        """The outputs when no slot of the rows needs the VLM (the cascade's common case
        with a good detector): the detector's values themselves (views of its entries,
        not written into), without the copies of :meth:`_current`; None when a slot needs
        the VLM or an entry is missing or not as the detector writes it."""
        defaults = self._out(k)
        out = {}
        for key, (shape, dtype, _) in defaults.items():
            value = _get(td, key)
            if type(value) is not torch.Tensor or value.dtype is not dtype or not value.is_cpu:
                return None
            if tuple(value.shape[td.batch_dims :]) != shape:
                return None
            out[key] = _rows(td, key, rows)
        sources, scores = out[self.source_key].tolist(), out[self.score_key].tolist()
        for row_queries, row_sources, row_scores in zip(queries, sources, scores):
            for q, source, score in zip(row_queries, row_sources, row_scores):
                if q and self._needs(int(source), float(score)):
                    return None
        n = rows.numel()
        strings = {key: [[""] * k for _ in range(n)] for key in (self.descriptions_key, self.raw_text_key)}
        return out, strings, torch.zeros(n, 1, dtype=torch.int64), torch.zeros(n, 1, dtype=torch.float32)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        out = self._step_unasked(tensordict, next_tensordict)
        return super()._step(tensordict, next_tensordict) if out is None else out

    def _step_unasked(self, prev: TensorDictBase, td: TensorDictBase) -> TensorDictBase | None:
        """An env step where every row is a keyframe and no slot needs the VLM (the
        cascade's common case with a good detector): what :meth:`_update` writes then
        (the detector's values kept, the empty strings, the counters plus zero calls),
        without its per-row work. None (the general path) otherwise, or when an input is
        not as the detector writes it."""
        if self.threshold is None:
            return None  # VLM-only: every used slot asks
        _check_batch(self, prev, td)
        batch_shape = td.batch_size
        n = batch_shape.numel()
        flag = _get(td, self.keyframe_key)
        if n == 0 or (flag is not None and not (type(flag) is torch.Tensor and flag.is_cpu)):
            return None
        if flag is not None:
            flags = _numpy(flag)
            # one flag per row: all set is n nonzero flags (numpy's any / all cost more)
            every = np.count_nonzero(flags) == n if flags.size == n else bool(flags.reshape(n, -1).any(-1).all())
            if not every:
                return None
        self._image(td)  # the general path's checks and errors
        k = self._num_slots(td)
        if self.__dict__.get("_k") != k:  # the width of the string outputs (as _fields sets it)
            self._k = k
        values = _get_many(td, (self.score_key, self.source_key, self.uv_key))
        shapes = ((k,), (k,), (k, 2))
        for value, dtype, shape in zip(values, (torch.float32, torch.int64, torch.float32), shapes):
            if type(value) is not torch.Tensor or value.dtype is not dtype or not value.is_cpu:
                return None
            if tuple(value.shape[td.batch_dims :]) != shape:
                return None
        rows = torch.from_numpy(np.arange(n, dtype=np.int64))
        scores = _numpy(values[0]).reshape(n, k).tolist()
        sources = _numpy(values[1]).reshape(n, k).tolist()
        for row_queries, row_sources, row_scores in zip(self._queries(td, rows, k), sources, scores):
            for q, source, score in zip(row_queries, row_sources, row_scores):
                if q and self._needs(int(source), float(score)):
                    return None
        layout = _same_layout(prev, td)
        fresh = torch.from_numpy(np.zeros(n, dtype=bool))
        calls = torch.from_numpy(np.zeros((n, 1), dtype=np.int64))
        seconds = torch.from_numpy(np.zeros((n, 1), dtype=np.float32))
        counters = self._counter_items(td, prev, fresh, rows, calls, seconds, n, True)
        if layout:
            _store(td, tuple(key for key, _ in counters), [value for _, value in counters])
        else:
            _set_many(td, counters)
        empty = _string_stack([[""] * k for _ in range(n)], batch_shape)  # the shared empty entry
        strings = [(self.descriptions_key, empty), (self.raw_text_key, empty)]
        return _set_many(td, strings, validated=layout and td.device is None)

    def _compute(self, td: TensorDictBase, rows: torch.Tensor):
        batch_shape = td.batch_size
        k = self._num_slots(td)
        height, width = (int(s) for s in self._image(td).shape[-2:])
        all_queries = self._queries(td, rows, k)
        unasked = self._unasked(td, rows, k, all_queries)
        if unasked is not None:
            return unasked
        out = self._current(td, rows, k)
        n = rows.numel()
        seeds = None  # drawn only when a slot needs the VLM (the cascade rarely does)
        descriptions = [[""] * k for _ in range(n)]
        texts = [[""] * k for _ in range(n)]
        calls = torch.zeros(n, 1, dtype=torch.int64)
        seconds = torch.zeros(n, 1, dtype=torch.float32)
        # the detector's values as Python numbers once (row i is only rewritten after its
        # asked slots are chosen)
        current_source, current_score = out[self.source_key].tolist(), out[self.score_key].tolist()
        for i, (row, queries) in enumerate(zip(rows.tolist(), all_queries)):
            asked = [
                j for j, q in enumerate(queries)
                if q and self._needs(int(current_source[i][j]), float(current_score[i][j]))
            ]
            if not asked:
                continue
            if seeds is None:
                seeds = _row_seeds(
                    td, rows, salt=("VLMLocator", self.seed), seed_key=self.episode_seed_key,
                    step_key=self.episode_step_key, content_keys=(self.image_key, self._context_keys["object_pos"]),
                )
            image = _image_row(td, self.image_key, row, batch_shape)
            context = _context_row(td, self._context_keys, row, batch_shape)
            for j in asked:
                # the backend's randomness follows (episode seed, step, slot): see EpisodeSeed
                context["seed"] = mix_seed(seeds[i], j)
                start = time.perf_counter()
                answer = self.backend(image, queries[j], context)
                seconds[i, 0] += time.perf_counter() - start
                calls[i, 0] += 1
                if not isinstance(answer, LocatorAnswer):
                    raise TypeError(
                        f"VLMLocator: the backend {type(self.backend).__name__} returned "
                        f"{type(answer).__name__}; it must return a talker_rl.tools.LocatorAnswer."
                    )
                texts[i][j] = str(answer.raw_text)
                confidence = min(1.0, max(0.0, float(answer.confidence)))
                if answer.uv is not None and _inside(answer.uv, width, height):
                    out[self.uv_key][i, j] = torch.tensor([float(answer.uv[0]), float(answer.uv[1])])
                    out[self.score_key][i, j] = confidence
                    out[self.source_key][i, j] = schema.SOURCE_VLM
                elif answer.uv is None and answer.description:
                    out[self.uv_key][i, j] = _NAN
                    out[self.score_key][i, j] = confidence
                    out[self.source_key][i, j] = schema.SOURCE_VLM
                    descriptions[i][j] = str(answer.description)
                else:  # abstention, or coordinates outside the image: never coordinates
                    out[self.uv_key][i, j] = _NAN
                    out[self.score_key][i, j] = 0.0
                    out[self.source_key][i, j] = schema.SOURCE_NONE
        strings = {self.descriptions_key: descriptions, self.raw_text_key: texts}
        return out, strings, calls, seconds


class ToolCascade(Compose):
    """Detector first, VLM locator only where the detector missed or is unsure.

    A :class:`~torchrl.envs.Compose` of :class:`ObjectDetection` (``detector``),
    optionally :class:`~talker_rl.transforms.DetectorDropout` (simulated
    detector failure on a fraction of keyframes, for the robustness study) and
    :class:`VLMLocator` (``vlm``) with ``threshold``: the VLM is called exactly
    for the used slots whose detector source is 0 or score is below
    ``threshold``. Source codes per slot: 1 detector, 2 VLM fallback, 0 none.
    ``("evidence", "tool_calls")`` counts detector calls (one per keyframe
    image) and VLM calls (one per fallback slot) cumulatively per episode;
    ``("evidence", "tool_time")`` their wall time (order :data:`TOOL_NAMES`).

    Args:
        detector (DetectorBackend): the open-vocabulary detector backend.
        vlm (LocatorBackend): the VLM locator backend.

    Keyword Args:
        threshold (float): fallback below this detector score. Default 0.3.
        max_objects (int | None): slots ``K``. Default: the width of the queries.
        max_matches (int): detector matches kept per slot. Default 4.
        detector_dropout (float): probability of dropping the detector's
            output on a keyframe. Default 0.
        seed (int): seed of the dropout and of the VLM's draws. Default 0.
        **kwargs: keys, passed to both :class:`ObjectDetection` and
            :class:`VLMLocator` (``image_key``, ``queries_key``, ``uv_key``, ...).

    Raises:
        ValueError: for a threshold outside ``[0, 1]``.

    Examples:
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from talker_rl.testing import PointTabletopEnv
        >>> from talker_rl.tools import ScriptedVLM, SegmentationOracle
        >>> from talker_rl.transforms import InstructionParser, ToolCascade
        >>> env = TransformedEnv(PointTabletopEnv(image_size=64), Compose(
        ...     InstructionParser(max_objects=2),
        ...     ToolCascade(SegmentationOracle(), ScriptedVLM(), threshold=0.5)))
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> print(td["evidence", "objects", "source"].tolist(), td["evidence", "tool_calls"].tolist())
        [1, 0] [0, 1, 0]
    """

    def __init__(
        self,
        detector: DetectorBackend,
        vlm: LocatorBackend,
        *,
        threshold: float = 0.3,
        max_objects: int | None = None,
        max_matches: int = 4,
        detector_dropout: float = 0.0,
        seed: int = 0,
        **kwargs,
    ) -> None:
        if not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {threshold}.")
        from talker_rl.transforms._robustness import DetectorDropout

        common = {k: v for k, v in kwargs.items()}
        detector_only = {
            k: common.pop(k)
            for k in ("matches_uv_key", "matches_score_key", "matches_mask_key")
            if k in common
        }
        vlm_only = {k: common.pop(k) for k in ("descriptions_key", "raw_text_key") if k in common}
        transforms = [
            ObjectDetection(
                detector, max_objects=max_objects, max_matches=max_matches, **common, **detector_only
            )
        ]
        if detector_dropout > 0:
            dropout_keys = {
                k: v
                for k, v in {**common, **detector_only}.items()
                if k in (
                    "uv_key", "score_key", "source_key", "matches_uv_key",
                    "matches_score_key", "matches_mask_key", "keyframe_key", "time_dim", "traj_key",
                )
            }
            transforms.append(DetectorDropout(detector_dropout, seed=seed, **dropout_keys))
        transforms.append(
            VLMLocator(vlm, threshold=threshold, max_objects=max_objects, seed=seed, **common, **vlm_only)
        )
        super().__init__(*transforms)
        self.threshold = float(threshold)

    @property
    def detection(self) -> ObjectDetection:
        """The detector stage."""
        return self.transforms[0]

    @property
    def locator(self) -> VLMLocator:
        """The VLM fallback stage."""
        return self.transforms[-1]
