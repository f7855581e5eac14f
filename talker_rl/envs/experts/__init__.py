"""Scripted experts, one per env family; :func:`make_expert` picks the right one."""
from __future__ import annotations

import importlib

from talker_rl.envs.experts._base import ScriptedExpert

__all__ = [
    "ScriptedExpert",
    "RobosuiteExpert",
    "G1TabletopExpert",
    "MetaWorldExpert",
    "PerturbedExpert",
    "relabel",
    "make_expert",
]

_LAZY = {
    "RobosuiteExpert": "talker_rl.envs.experts._robosuite",
    "G1TabletopExpert": "talker_rl.envs.experts._tabletop",
    "MetaWorldExpert": "talker_rl.envs.experts._metaworld",
    "PerturbedExpert": "talker_rl.envs.experts._perturbed",
    "relabel": "talker_rl.envs.experts._perturbed",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_expert(env, **kwargs) -> ScriptedExpert:
    """The scripted expert for ``env`` (a RobosuiteEnv, MJCFTabletopEnv or MetaWorldEnv).

    Raises:
        TypeError: when no expert exists for the env's type.
    """
    from talker_rl.testing import PointTabletopEnv, PointTabletopExpert

    if isinstance(env, PointTabletopEnv):
        return PointTabletopExpert(env, **kwargs)
    from talker_rl.envs import MetaWorldEnv, MJCFTabletopEnv, RobosuiteEnv

    if isinstance(env, RobosuiteEnv):
        return __getattr__("RobosuiteExpert")(env, **kwargs)
    if isinstance(env, MJCFTabletopEnv):
        return __getattr__("G1TabletopExpert")(env, **kwargs)
    if isinstance(env, MetaWorldEnv):
        return __getattr__("MetaWorldExpert")(env, **kwargs)
    raise TypeError(
        f"make_expert: no scripted expert for env of type {type(env).__name__}. "
        "Available for: RobosuiteEnv, MJCFTabletopEnv, MetaWorldEnv."
    )
