"""Small envs and model factories for tests and tutorials (importable by users).

The tiny-model factories build random-weight transformers models from configs
(nothing is downloaded) and save them to a directory that the real backends of
:mod:`talker_rl.tools` load offline.
"""
from talker_rl.testing._mock_envs import TwoArmTabletopEnv
from talker_rl.testing._point_env import FaultyPointEnv, PointTabletopEnv, PointTabletopExpert
from talker_rl.testing._tiny_models import (
    make_tiny_depth_anything,
    make_tiny_grounding_dino,
    make_tiny_owlv2,
    make_tiny_qwen2_5_vl,
)

__all__ = [
    "FaultyPointEnv",
    "PointTabletopEnv",
    "PointTabletopExpert",
    "TwoArmTabletopEnv",
    "make_tiny_depth_anything",
    "make_tiny_grounding_dino",
    "make_tiny_owlv2",
    "make_tiny_qwen2_5_vl",
]
