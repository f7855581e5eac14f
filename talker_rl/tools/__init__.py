"""Perception backends as plain callables (no TorchRL): sim oracles and transformers models.

Model backends import transformers lazily, so ``import talker_rl.tools`` works
without the ``[hf]`` extra.
"""
from __future__ import annotations

import importlib

from talker_rl.tools._types import (
    DepthBackend,
    Detection,
    DetectorBackend,
    LocatorAnswer,
    LocatorBackend,
)

__all__ = [
    "Detection",
    "LocatorAnswer",
    "DepthBackend",
    "DetectorBackend",
    "LocatorBackend",
    "parse_instruction",
    "SimDepth",
    "SegmentationOracle",
    "ScriptedVLM",
    "match_objects",
    "TransformersDepth",
    "GroundingDINODetector",
    "OWLv2Detector",
    "TransformersVLMLocator",
    "LOCATOR_PROMPT",
    "LocatorPrompt",
    "parse_locator_answer",
    "GuardedBackend",
]

_LAZY = {
    "parse_instruction": "talker_rl.tools._instructions",
    "SimDepth": "talker_rl.tools._oracle",
    "SegmentationOracle": "talker_rl.tools._oracle",
    "ScriptedVLM": "talker_rl.tools._oracle",
    "match_objects": "talker_rl.tools._oracle",
    "TransformersDepth": "talker_rl.tools._hf_depth",
    "GroundingDINODetector": "talker_rl.tools._hf_detection",
    "OWLv2Detector": "talker_rl.tools._hf_detection",
    "TransformersVLMLocator": "talker_rl.tools._hf_vlm",
    "LOCATOR_PROMPT": "talker_rl.tools._hf_vlm",
    "LocatorPrompt": "talker_rl.tools._hf_vlm",
    "parse_locator_answer": "talker_rl.tools._hf_vlm",
    "GuardedBackend": "talker_rl.tools._guard",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
