"""The caption data engine: evidence tuples -> diverse, round-trip-filtered ``<spatial>`` captions.

* :class:`EvidenceTuple` (with :class:`GripperEvidence`, :class:`ObjectEvidence`):
  one keyframe's evidence, read from a step's TensorDict.
* :class:`CaptionEngine`: the controlled slot-grammar realiser over the paper's
  six axes; ``engine.pool(td)`` returns the filtered realisations of a step.
* :func:`parse_spatial_caption` and :class:`RoundTripFilter`: the rule-based
  parser and the check every realisation passes.
* :class:`Lexicon`: the paraphrase tables; :class:`ParaphraseExpander` grows
  them offline with a causal LM, keeping only entries that pass the filter.
* :func:`load_heldout_instructions` and :class:`HeldoutInstructions`: the stored
  set of paraphrased instructions held out from training (the diversity study).

The caption is written at the root key :data:`CAPTION_KEY` (``"caption"``):
torchrl 0.14.1's ``ParallelEnv`` cannot step a sub-tensordict that mixes
tensors and non-tensor data (``'TensorDict' object has no attribute
'stack_dim'``), so the string cannot live under ``"evidence"``.
"""
from __future__ import annotations

import importlib


from talker_rl.captions._lexicon import Lexicon, normalise_phrase
from talker_rl.captions._parser import (
    CLOSE_TAG,
    OPEN_TAG,
    CheckResult,
    Claim,
    EntityTable,
    ParsedCaption,
    RoundTripFilter,
    entity_table,
    parse_spatial_caption,
)
from talker_rl.captions._realiser import DEFAULT_DEPTH_WEIGHTS, CaptionEngine
from talker_rl.captions._tuple import (
    DEPTH_DEAD_ZONE,
    PIXEL_DEAD_ZONE,
    VLM_COORDINATE_CONFIDENCE,
    EvidenceKeys,
    EvidenceTuple,
    GripperEvidence,
    ObjectEvidence,
)

#: Where :class:`~talker_rl.transforms.CaptionRenderer` writes the caption
#: (NonTensor, root level); the constant of :mod:`talker_rl.schema`.
from talker_rl.schema import CAPTION_KEY  # noqa: E402

__all__ = [
    "CAPTION_KEY",
    "OPEN_TAG",
    "CLOSE_TAG",
    "PIXEL_DEAD_ZONE",
    "DEPTH_DEAD_ZONE",
    "VLM_COORDINATE_CONFIDENCE",
    "DEFAULT_DEPTH_WEIGHTS",
    "EvidenceKeys",
    "EvidenceTuple",
    "GripperEvidence",
    "ObjectEvidence",
    "Lexicon",
    "normalise_phrase",
    "CaptionEngine",
    "Claim",
    "ParsedCaption",
    "CheckResult",
    "EntityTable",
    "entity_table",
    "parse_spatial_caption",
    "RoundTripFilter",
    "ParaphraseExpander",
    "RENDERER_PROMPT",
    "HELDOUT_INSTRUCTIONS_FILE",
    "build_heldout_instructions",
    "load_heldout_instructions",
    "heldout_instruction",
    "HeldoutInstructions",
]

_LAZY = {"ParaphraseExpander": "talker_rl.captions._paraphrase", "RENDERER_PROMPT": "talker_rl.captions._paraphrase",
         **{name: "talker_rl.captions._heldout" for name in (
             "HELDOUT_INSTRUCTIONS_FILE", "build_heldout_instructions", "load_heldout_instructions",
             "heldout_instruction", "HeldoutInstructions")}}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
