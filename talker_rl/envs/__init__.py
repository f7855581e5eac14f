"""Simulator envs exposing camera geometry under the talker_rl key contract.

Simulator modules are imported lazily: ``import talker_rl.envs`` does not import
robosuite or metaworld until their env class is used.
"""
from __future__ import annotations

import importlib

from talker_rl.envs._base import MujocoTaskEnv
from talker_rl.envs._camera import (
    RENDER_PRESETS,
    MujocoCamera,
    camera_extrinsics,
    camera_intrinsics,
    project_points,
)
from talker_rl.envs._registry import available_envs, make_env

__all__ = [
    "MujocoTaskEnv",
    "MujocoCamera",
    "RENDER_PRESETS",
    "camera_extrinsics",
    "camera_intrinsics",
    "project_points",
    "RobosuiteEnv",
    "MJCFTabletopEnv",
    "g1_tabletop",
    "MetaWorldEnv",
    "make_env",
    "available_envs",
]

_LAZY = {
    "RobosuiteEnv": "talker_rl.envs._robosuite",
    "MJCFTabletopEnv": "talker_rl.envs._tabletop",
    "g1_tabletop": "talker_rl.envs._tabletop",
    "MetaWorldEnv": "talker_rl.envs._metaworld",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
