"""What perception backends take and return.

Backends are plain callables that know nothing of TorchRL; the transforms of
:mod:`talker_rl.transforms` call them on keyframes only. Images are numpy
``uint8 [H, W, 3]`` upright RGB; pixel coordinates are ``(u, v)`` = (column,
row) with pixel centres at integers (the OpenCV convention of the env's ``K``).

``context`` carries what a simulator oracle may read (never required by a
model backend): ``"depth"`` (metric ``[H, W]``), ``"segmentation"``
(``[H, W]`` instance ids), ``"object_ids"`` (``[K]``), ``"object_names"``
(list of str), ``"object_pos"`` (``[K, 3]``), ``"intrinsics"``,
``"extrinsics"``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Detection",
    "LocatorAnswer",
    "DepthBackend",
    "DetectorBackend",
    "LocatorBackend",
]


@dataclass(frozen=True)
class Detection:
    """One match of a query: centre pixel, confidence and (optionally) its box.

    Attributes:
        uv: ``(u, v)`` centre in pixels.
        score: confidence in ``[0, 1]``.
        box: ``(u0, v0, u1, v1)`` in pixels, or ``None`` (e.g. a mask oracle).
    """

    uv: tuple[float, float]
    score: float
    box: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class LocatorAnswer:
    """A VLM locator's answer to one query.

    Exactly one of ``uv`` (coordinates) or ``description`` (qualitative text) is
    set for a usable answer; both ``None`` is an abstention, and ``raw_text``
    keeps what the model said, for diagnosis.

    Attributes:
        uv: ``(u, v)`` in pixels, or ``None``.
        description: a qualitative description ("lower left, near the plate"), or ``None``.
        confidence: in ``[0, 1]`` (0 for an abstention).
        raw_text: the model's raw output.
    """

    uv: tuple[float, float] | None = None
    description: str | None = None
    confidence: float = 0.0
    raw_text: str = ""

    @property
    def abstained(self) -> bool:
        return self.uv is None and self.description is None


@runtime_checkable
class DepthBackend(Protocol):
    """``backend(image, context) -> float32 [H, W]`` relative depth in ``[0, 1]``, 1 = near."""

    def __call__(
        self, image: np.ndarray, context: Mapping[str, Any] | None = None
    ) -> np.ndarray: ...


@runtime_checkable
class DetectorBackend(Protocol):
    """``backend(image, queries, context) -> per query, every match`` (best first, may be empty)."""

    def __call__(
        self,
        image: np.ndarray,
        queries: Sequence[str],
        context: Mapping[str, Any] | None = None,
    ) -> list[list[Detection]]: ...


@runtime_checkable
class LocatorBackend(Protocol):
    """``backend(image, query, context) -> LocatorAnswer`` (the VLM fallback)."""

    def __call__(
        self, image: np.ndarray, query: str, context: Mapping[str, Any] | None = None
    ) -> LocatorAnswer: ...
