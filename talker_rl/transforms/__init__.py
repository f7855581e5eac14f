"""The evidence pipeline as TorchRL transforms: one concept per class.

Every transform reads and writes TensorDict keys only (defaults from
:mod:`talker_rl.schema`, the one home of the keys), works on batched envs and
on replay-buffer samples, and takes its perception backend
(:mod:`talker_rl.tools`) as an argument. Tool transforms run on keyframes
(:class:`KeyframeGate`, aligned with the policy's decisions) and carry the
last evidence forward otherwise. State lives in the TensorDict, rows of
stored data are independent unless time is declared, and random draws follow
the episode seed (:class:`EpisodeSeed`): see :mod:`talker_rl.transforms._base`.
"""
from __future__ import annotations

from talker_rl.transforms._adapter import MujocoGeometry
from talker_rl.transforms._base import mix_seed
from talker_rl.transforms._captions import CaptionRenderer
from talker_rl.transforms._depth import DepthEstimation, DepthSampling, sample_patches
from talker_rl.transforms._detection import ObjectDetection, ToolCascade, VLMLocator
from talker_rl.transforms._gating import GATING_SCHEDULES, KeyframeGate
from talker_rl.transforms._geometry import GripperProjection, project_to_pixels
from talker_rl.transforms._language import InstructionParser, RedirectTarget
from talker_rl.transforms._pipeline import make_evidence_pipeline
from talker_rl.transforms._relations import (
    RELATION_ABOVE,
    RELATION_BELOW,
    RELATION_FARTHER,
    RELATION_LEFT,
    RELATION_NEARER,
    RELATION_NEITHER,
    RELATION_RIGHT,
    RELATION_UNKNOWN,
    SpatialRelations,
)
from talker_rl.transforms._chunking import ChunkExecution
from talker_rl.transforms._ensembling import TemporalEnsembling, ensemble_weights
from talker_rl.transforms._reward import SparseTaskReward
from talker_rl.transforms._robustness import CentroidNoise, DetectorDropout
from talker_rl.transforms._seeding import EpisodeSeed

__all__ = [
    "SparseTaskReward",
    "ChunkExecution",
    "TemporalEnsembling",
    "MujocoGeometry",
    # transforms
    "EpisodeSeed",
    "KeyframeGate",
    "InstructionParser",
    "RedirectTarget",
    "GripperProjection",
    "DepthEstimation",
    "DepthSampling",
    "ObjectDetection",
    "VLMLocator",
    "ToolCascade",
    "SpatialRelations",
    "CaptionRenderer",
    "CentroidNoise",
    "DetectorDropout",
    "make_evidence_pipeline",
    # functions and constants
    "project_to_pixels",
    "ensemble_weights",
    "sample_patches",
    "mix_seed",
    "GATING_SCHEDULES",
    # relation codes
    "RELATION_UNKNOWN",
    "RELATION_NEITHER",
    "RELATION_LEFT",
    "RELATION_RIGHT",
    "RELATION_ABOVE",
    "RELATION_BELOW",
    "RELATION_NEARER",
    "RELATION_FARTHER",
]
