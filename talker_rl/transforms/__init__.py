"""The evidence pipeline as TorchRL transforms: one concept per class.

Every transform reads and writes TensorDict keys only (defaults from
:mod:`talker_rl.schema` and :mod:`talker_rl.transforms._keys`), works on
batched envs and on replay-buffer samples, and takes its perception backend
(:mod:`talker_rl.tools`) as an argument. Tool transforms run on keyframes
(:class:`KeyframeGate`) and carry the last evidence forward otherwise.
"""
from __future__ import annotations

from talker_rl.transforms._depth import DepthEstimation, DepthSampling, sample_patches
from talker_rl.transforms._detection import ObjectDetection, ToolCascade, VLMLocator
from talker_rl.transforms._gating import KeyframeGate
from talker_rl.transforms._geometry import GripperProjection, project_to_pixels
from talker_rl.transforms._keys import (
    DEPTH_MAP_KEY,
    GRIPPER_OBJECT_DEPTH_DIFF_KEY,
    GRIPPER_OBJECT_OFFSET_KEY,
    GRIPPER_OBJECT_RELATION_KEY,
    LOCATOR_TEXT_KEY,
    OBJECT_DESCRIPTIONS_KEY,
    OBJECT_OBJECT_DEPTH_DIFF_KEY,
    OBJECT_OBJECT_OFFSET_KEY,
    OBJECT_OBJECT_RELATION_KEY,
    OBJECT_QUERIES_KEY,
    OBJECTS_MATCHES_MASK_KEY,
    OBJECTS_MATCHES_SCORE_KEY,
    OBJECTS_MATCHES_UV_KEY,
    RELATIONS_KEY,
    STEPS_SINCE_KEYFRAME_KEY,
    TOOL_NAMES,
    TOOL_TIME_KEY,
)
from talker_rl.transforms._language import InstructionParser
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
from talker_rl.transforms._robustness import CentroidNoise, DetectorDropout

__all__ = [
    # transforms
    "KeyframeGate",
    "InstructionParser",
    "GripperProjection",
    "DepthEstimation",
    "DepthSampling",
    "ObjectDetection",
    "VLMLocator",
    "ToolCascade",
    "SpatialRelations",
    "CentroidNoise",
    "DetectorDropout",
    "make_evidence_pipeline",
    # functions
    "project_to_pixels",
    "sample_patches",
    # keys (to move into talker_rl.schema)
    "OBJECT_QUERIES_KEY",
    "OBJECT_DESCRIPTIONS_KEY",
    "LOCATOR_TEXT_KEY",
    "DEPTH_MAP_KEY",
    "OBJECTS_MATCHES_UV_KEY",
    "OBJECTS_MATCHES_SCORE_KEY",
    "OBJECTS_MATCHES_MASK_KEY",
    "STEPS_SINCE_KEYFRAME_KEY",
    "TOOL_TIME_KEY",
    "TOOL_NAMES",
    "RELATIONS_KEY",
    "GRIPPER_OBJECT_OFFSET_KEY",
    "GRIPPER_OBJECT_DEPTH_DIFF_KEY",
    "GRIPPER_OBJECT_RELATION_KEY",
    "OBJECT_OBJECT_OFFSET_KEY",
    "OBJECT_OBJECT_DEPTH_DIFF_KEY",
    "OBJECT_OBJECT_RELATION_KEY",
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
