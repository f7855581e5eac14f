"""Open-vocabulary detectors through transformers zero-shot object detection.

Both backends return, for each query, every box the model keeps above its
threshold, best first, as :class:`~talker_rl.tools.Detection` in the pixel
convention of :mod:`talker_rl.tools._types` (pixel centres at integers).
transformers reports boxes in edge coordinates (0 = the left edge of pixel 0);
they are shifted by -0.5 px to that convention, clipped to the image extent
``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, and a box whose centre lies outside the
image (e.g. in OWLv2's padding) is dropped. The detection's ``uv`` is the centre
of the clipped box, clipped to the pixel-centre range ``[0, W - 1] x [0, H - 1]``
(it moves only for boxes thinner than a pixel on the border).
"""
from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from talker_rl.tools._common import (
    _check_image,
    _import_transformers,
    _pretrained_kwargs,
    _to_pil,
)
from talker_rl.tools._types import Detection

__all__ = ["GroundingDINODetector", "OWLv2Detector"]


def _check_queries(queries: Any) -> list[str]:
    if isinstance(queries, str) or not isinstance(queries, Sequence):
        raise TypeError(
            f"queries must be a sequence of strings, got {type(queries).__name__} ({queries!r}). "
            "Wrap a single query in a list: ['red cube']."
        )
    out = []
    for i, query in enumerate(queries):
        if not isinstance(query, str):
            raise TypeError(f"queries[{i}] must be a str, got {type(query).__name__} ({query!r}).")
        if not query.strip():
            raise ValueError(f"queries[{i}] is empty ({query!r}); every query must name an object.")
        out.append(query)
    return out


def _check_threshold(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}.")
    return float(value)


def _edge_boxes_to_detections(
    boxes: np.ndarray, scores: np.ndarray, *, height: int, width: int
) -> list[Detection]:
    """Boxes in edge coordinates ``[N, 4]`` (x0, y0, x1, y1; 0 = left edge of pixel 0) -> detections.

    Shifts to pixel-centre coordinates (-0.5 px), drops boxes whose centre lies
    outside the image, clips the rest to the image extent (centres to the
    pixel-centre range) and sorts by score, best first.
    """
    dets = []
    lo_u, hi_u, lo_v, hi_v = -0.5, width - 0.5, -0.5, height - 0.5
    for (x0, y0, x1, y1), score in zip(np.asarray(boxes, dtype=np.float64), np.asarray(scores, dtype=np.float64)):
        u0, v0, u1, v1 = x0 - 0.5, y0 - 0.5, x1 - 0.5, y1 - 0.5
        if not all(math.isfinite(c) for c in (u0, v0, u1, v1, score)):
            continue
        u0, u1 = min(u0, u1), max(u0, u1)
        v0, v1 = min(v0, v1), max(v0, v1)
        cu, cv = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
        if not (lo_u <= cu <= hi_u and lo_v <= cv <= hi_v):
            continue
        box = (
            float(np.clip(u0, lo_u, hi_u)),
            float(np.clip(v0, lo_v, hi_v)),
            float(np.clip(u1, lo_u, hi_u)),
            float(np.clip(v1, lo_v, hi_v)),
        )
        uv = (
            float(np.clip(0.5 * (box[0] + box[2]), 0.0, width - 1.0)),
            float(np.clip(0.5 * (box[1] + box[3]), 0.0, height - 1.0)),
        )
        dets.append(Detection(uv=uv, score=float(np.clip(score, 0.0, 1.0)), box=box))
    dets.sort(key=lambda d: -d.score)
    return dets


class _ZeroShotDetector:
    """Loading, input checks and duplicate-query handling shared by the detectors."""

    _default_model: str

    def __init__(
        self,
        model: str,
        *,
        device: str,
        dtype: Any,
        local_files_only: bool | None,
        revision: str | None,
        trust_remote_code: bool,
    ) -> None:
        transformers = _import_transformers()
        kwargs = _pretrained_kwargs(
            local_files_only=local_files_only, revision=revision, trust_remote_code=trust_remote_code
        )
        model_kwargs = dict(kwargs)
        if dtype is not None:
            model_kwargs["dtype"] = dtype
        self.model_name = str(model)
        self.device = device
        self.processor = transformers.AutoProcessor.from_pretrained(self.model_name, **kwargs)
        self.model = transformers.AutoModelForZeroShotObjectDetection.from_pretrained(
            self.model_name, **model_kwargs
        )
        self.model.to(device).eval()

    def _inputs(self, **encoded) -> dict[str, Any]:
        out = {}
        for key, value in encoded.items():
            if hasattr(value, "to"):
                value = value.to(self.device)
                if value.is_floating_point():
                    value = value.to(self.model.dtype)
            out[key] = value
        return out

    @staticmethod
    def _normalise(query: str) -> str:
        return " ".join(query.strip().lower().split())

    def __call__(
        self,
        image: np.ndarray,
        queries: Sequence[str],
        context: Mapping[str, Any] | None = None,
    ) -> list[list[Detection]]:
        """Detect every query in one image.

        Args:
            image: numpy ``uint8 [H, W, 3]`` upright RGB.
            queries: object phrases (``["red cube", "left plate"]``).
            context: ignored (the protocol's simulator context).

        Returns:
            One list per query (same order), every kept match, best first; empty
            when the model found nothing above the thresholds. Queries that are
            equal up to case and spacing get the same list.

        Raises:
            TypeError: ``image`` is not a ``uint8`` numpy array, or ``queries`` is
                not a sequence of strings.
            ValueError: ``image`` is not ``[H, W, 3]``, or a query is empty.
        """
        image = _check_image(image)
        queries = _check_queries(queries)
        if not queries:
            return []
        normalised = [self._normalise(q) for q in queries]
        unique = list(dict.fromkeys(normalised))
        found = self._detect(image, unique)
        by_query = dict(zip(unique, found))
        return [list(by_query[q]) for q in normalised]

    def _detect(self, image: np.ndarray, queries: list[str]) -> list[list[Detection]]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(model={self.model_name!r}, device={self.device!r})"


def _assign_boxes_to_queries(
    probs: np.ndarray, spans: Sequence[Sequence[int]], *, text_threshold: float
) -> list[tuple[int, float] | None]:
    """Map GroundingDINO boxes to queries through the token spans of the prompt.

    GroundingDINO scores each box against every token of ``"q1. q2. ..."``; a
    box belongs to the query whose tokens it matches best. This replaces
    decoding the above-threshold tokens back to a string (the processor's
    ``text_labels``), which breaks on sub-word pieces and on boxes matching
    tokens of two phrases.

    Args:
        probs: ``[N, T]`` sigmoid token scores of the kept boxes.
        spans: for each query, the token positions of its phrase.
        text_threshold: a box matches a query only when its best token score
            in that query's span exceeds this.

    Returns:
        Per box, ``(query index, score)`` or ``None`` when no span passes.
    """
    out: list[tuple[int, float] | None] = []
    for row in np.asarray(probs, dtype=np.float64):
        per_query = [float(row[list(span)].max()) if len(span) else -math.inf for span in spans]
        if not per_query:
            out.append(None)
            continue
        best = int(np.argmax(per_query))
        out.append((best, per_query[best]) if per_query[best] > text_threshold else None)
    return out


def _phrase_spans(input_ids: Sequence[int], separator_ids: set[int], special_ids: set[int]) -> list[list[int]]:
    """Token positions of each ``.``-terminated phrase in a GroundingDINO prompt."""
    spans: list[list[int]] = []
    current: list[int] = []
    for pos, tok in enumerate(input_ids):
        if tok in separator_ids:
            spans.append(current)
            current = []
        elif tok not in special_ids:
            current.append(pos)
    return spans


class GroundingDINODetector(_ZeroShotDetector):
    """Open-vocabulary detection with GroundingDINO (``AutoModelForZeroShotObjectDetection``).

    The queries are lower-cased, stripped of ``.`` and ``?`` (GroundingDINO's
    phrase separators) and joined as ``"red cube. left plate."``, the prompt
    format the model was trained on; one forward pass scores every box against
    every token. The boxes come from the processor's
    ``post_process_grounded_object_detection`` (``box_threshold`` on the best
    token score, boxes scaled to the image); each kept box is assigned to the
    query whose phrase tokens it matches best (above ``text_threshold``), and
    its score is that phrase's best token score. All boxes of a query are
    kept, best first.

    Args:
        model: a hub id or a local directory saved with ``save_pretrained``.

    Keyword Args:
        box_threshold: minimum best-token score of a kept box. Default 0.25,
            below the cascade's fallback threshold (0.3 in
            :class:`~talker_rl.transforms.ToolCascade` and
            :func:`~talker_rl.transforms.make_evidence_pipeline`): boxes the
            model keeps but is unsure of (scores in [0.25, 0.3)) reach the
            VLM fallback. The reference implementation's 0.35 would drop them
            before the cascade sees them.
        text_threshold: minimum score of the box on its query's tokens (0.25).
        device: torch device.
        dtype: model dtype; ``None`` keeps the checkpoint's.
        local_files_only: passed to ``from_pretrained``; ``None`` defers to transformers.
        revision: a hub revision.
        trust_remote_code: allow a checkpoint's own code (off by default).

    Raises:
        ModuleNotFoundError: transformers is not installed (``pip install talker_rl[hf]``).
        ValueError: a threshold outside ``[0, 1]``; at call time, queries whose
            prompt exceeds the model's ``max_text_len`` tokens.

    Examples:
        >>> import numpy as np, tempfile
        >>> from talker_rl.testing import make_tiny_grounding_dino
        >>> det = GroundingDINODetector(make_tiny_grounding_dino(tempfile.mkdtemp()), box_threshold=0.0)
        >>> out = det(np.zeros((48, 64, 3), dtype=np.uint8), ["red cube", "plate"])
        >>> len(out), all(0.0 <= d.score <= 1.0 for q in out for d in q)
        (2, True)
    """

    def __init__(
        self,
        model: str = "IDEA-Research/grounding-dino-tiny",
        *,
        box_threshold: float = 0.25,
        text_threshold: float = 0.25,
        device: str = "cpu",
        dtype: Any = None,
        local_files_only: bool | None = None,
        revision: str | None = None,
        trust_remote_code: bool = False,
    ) -> None:
        self.box_threshold = _check_threshold("box_threshold", box_threshold)
        self.text_threshold = _check_threshold("text_threshold", text_threshold)
        super().__init__(
            model,
            device=device,
            dtype=dtype,
            local_files_only=local_files_only,
            revision=revision,
            trust_remote_code=trust_remote_code,
        )
        tokenizer = self.processor.tokenizer
        self._separator_ids = {tokenizer.convert_tokens_to_ids(t) for t in (".", "?")}
        self._special_ids = set(tokenizer.all_special_ids)
        self._max_text_len = int(getattr(self.model.config, "max_text_len", 256))

    @staticmethod
    def _normalise(query: str) -> str:
        return " ".join(re.sub(r"[.?]", " ", query).strip().lower().split())

    @staticmethod
    def format_prompt(queries: Sequence[str]) -> str:
        """The GroundingDINO prompt for normalised queries: ``"red cube. left plate."``."""
        return ". ".join(queries) + "."

    def _detect(self, image: np.ndarray, queries: list[str]) -> list[list[Detection]]:
        import torch

        height, width = image.shape[:2]
        if any(not q for q in queries):
            raise ValueError(f"A query is empty once '.' and '?' are removed: {queries!r}.")
        encoded = self.processor(images=_to_pil(image), text=self.format_prompt(queries), return_tensors="pt")
        ids = encoded["input_ids"][0].tolist()
        max_len = self._max_text_len
        spans = _phrase_spans(ids[:max_len], self._separator_ids, self._special_ids)
        if len(ids) > max_len or len(spans) != len(queries):
            raise ValueError(
                f"The prompt for {len(queries)} queries is {len(ids)} tokens, over the model's "
                f"max_text_len={max_len}; call the detector on fewer or shorter queries."
            )
        with torch.inference_mode():
            outputs = self.model(**self._inputs(**encoded))
        outputs.logits = outputs.logits.float()
        outputs.pred_boxes = outputs.pred_boxes.float()
        results = self.processor.post_process_grounded_object_detection(
            outputs,
            encoded["input_ids"],
            threshold=self.box_threshold,
            text_threshold=self.text_threshold,
            target_sizes=[(height, width)],
        )[0]
        probs = torch.sigmoid(outputs.logits[0])
        keep = probs.max(dim=-1).values > self.box_threshold  # the post-processor's own rule
        kept_probs = probs[keep].cpu().numpy()
        boxes = results["boxes"].detach().float().cpu().numpy()
        if len(boxes) != len(kept_probs):
            raise RuntimeError(
                "post_process_grounded_object_detection kept a different box set than its documented "
                f"rule ({len(boxes)} vs {len(kept_probs)}); this transformers version is not supported."
            )
        assignment = _assign_boxes_to_queries(kept_probs, spans, text_threshold=self.text_threshold)
        per_query: list[tuple[list, list]] = [([], []) for _ in queries]
        for box, match in zip(boxes, assignment):
            if match is not None:
                per_query[match[0]][0].append(box)
                per_query[match[0]][1].append(match[1])
        return [
            _edge_boxes_to_detections(np.reshape(b, (-1, 4)), np.asarray(s), height=height, width=width)
            for b, s in per_query
        ]


def _owlv2_boxes_to_image(boxes: np.ndarray, *, height: int, width: int) -> np.ndarray:
    """OWLv2 boxes, normalised to its padded square input, -> edge coordinates of the original image.

    OWLv2's processor pads the image at the bottom and right to a square of side
    ``max(H, W)`` before resizing it, so a normalised coordinate ``c`` is
    ``c * max(H, W)`` pixels from the top-left corner in both axes (not
    ``c * W`` and ``c * H``, which is right only for square images).

    Args:
        boxes: ``[N, 4]`` ``(x0, y0, x1, y1)`` in ``[0, 1]`` of the padded square.
        height: original image height.
        width: original image width.

    Returns:
        ``[N, 4]`` edge coordinates (0 = left/top edge of the first pixel).
    """
    side = float(max(height, width))
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4) * side


class OWLv2Detector(_ZeroShotDetector):
    """Open-vocabulary detection with OWLv2 (``AutoModelForZeroShotObjectDetection``).

    Each query is its own text embedding (no prompt joining); the processor's
    ``post_process_object_detection`` gives, per box, its best query and score
    (``threshold`` on the sigmoid score). OWLv2 pads images to a square
    (bottom/right) before resizing, so box coordinates are normalised to the
    padded square: they are mapped back to the original image by the padded
    side ``max(H, W)`` (see :func:`_owlv2_boxes_to_image`), and boxes centred in
    the padding are dropped. All boxes of a query are kept, best first.
    Queries longer than the text model's context (16 tokens for the released
    checkpoints) are truncated.

    Args:
        model: a hub id or a local directory saved with ``save_pretrained``.

    Keyword Args:
        threshold: minimum score of a kept box (transformers' default 0.1).
        device: torch device.
        dtype: model dtype; ``None`` keeps the checkpoint's.
        local_files_only: passed to ``from_pretrained``; ``None`` defers to transformers.
        revision: a hub revision.
        trust_remote_code: allow a checkpoint's own code (off by default).

    Raises:
        ModuleNotFoundError: transformers is not installed (``pip install talker_rl[hf]``).
        ValueError: ``threshold`` outside ``[0, 1]``.

    Examples:
        >>> import numpy as np, tempfile
        >>> from talker_rl.testing import make_tiny_owlv2
        >>> det = OWLv2Detector(make_tiny_owlv2(tempfile.mkdtemp()), threshold=0.0)
        >>> out = det(np.zeros((48, 64, 3), dtype=np.uint8), ["red cube"])
        >>> all(0.0 <= d.uv[1] <= 47.0 for d in out[0])
        True
    """

    def __init__(
        self,
        model: str = "google/owlv2-base-patch16-ensemble",
        *,
        threshold: float = 0.1,
        device: str = "cpu",
        dtype: Any = None,
        local_files_only: bool | None = None,
        revision: str | None = None,
        trust_remote_code: bool = False,
    ) -> None:
        self.threshold = _check_threshold("threshold", threshold)
        super().__init__(
            model,
            device=device,
            dtype=dtype,
            local_files_only=local_files_only,
            revision=revision,
            trust_remote_code=trust_remote_code,
        )

    def _detect(self, image: np.ndarray, queries: list[str]) -> list[list[Detection]]:
        import torch

        height, width = image.shape[:2]
        encoded = self.processor(
            images=_to_pil(image), text=[queries], return_tensors="pt", truncation=True
        )
        with torch.inference_mode():
            outputs = self.model(**self._inputs(**encoded))
        outputs.logits = outputs.logits.float()
        outputs.pred_boxes = outputs.pred_boxes.float()
        # No target_sizes: normalised boxes, mapped to the image by the padded side below.
        results = self.processor.image_processor.post_process_object_detection(
            outputs, threshold=self.threshold, target_sizes=None
        )[0]
        boxes = _owlv2_boxes_to_image(results["boxes"].cpu().numpy(), height=height, width=width)
        scores = results["scores"].cpu().numpy()
        labels = results["labels"].cpu().numpy()
        return [
            _edge_boxes_to_detections(boxes[labels == q], scores[labels == q], height=height, width=width)
            for q in range(len(queries))
        ]
