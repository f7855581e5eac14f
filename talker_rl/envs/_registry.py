"""Env names for the command line: ``family:task`` strings -> env instances."""
from __future__ import annotations

__all__ = ["make_env", "available_envs", "DEFAULT_ENV"]

#: The env of the quickstart and of every CLI command's default.
DEFAULT_ENV = "robosuite:Lift"

_FAMILIES = ("robosuite", "g1-tabletop", "metaworld", "testing")


def available_envs() -> list[str]:
    """Every name :func:`make_env` accepts."""
    from talker_rl.envs._metaworld import METAWORLD_TASKS
    from talker_rl.envs._robosuite import ROBOSUITE_TASKS
    from talker_rl.envs._tabletop import TABLETOP_TASKS

    return (
        [f"robosuite:{task}" for task in ROBOSUITE_TASKS]
        + [f"g1-tabletop:{task}" for task in TABLETOP_TASKS]
        + [f"metaworld:{task}" for task in METAWORLD_TASKS]
        + ["testing:point"]
    )


def make_env(name: str, **kwargs):
    """Build an env from its name, e.g. ``"robosuite:Lift"``, ``"g1-tabletop:pick-place"``,
    ``"metaworld:pick-place-v3"``, or ``"testing:point"`` (a tiny
    physics-free scene for tests and tutorials); ``kwargs`` go to the env's constructor.

    Grounding tasks, whose instruction names one of several look-alike objects:
    ``"g1-tabletop:pick-named"``, ``"g1-tabletop:stack-named"`` (``num_objects=``
    sets how many) and ``"robosuite:PickPlaceNamed"``.

    Raises:
        ValueError: for an unknown family or task (the message lists the names).
    """
    family, sep, task = str(name).partition(":")
    if family == "robosuite":
        from talker_rl.envs._robosuite import RobosuiteEnv

        return RobosuiteEnv(task, **kwargs)
    if family == "g1-tabletop":
        from talker_rl.envs._tabletop import g1_tabletop

        return g1_tabletop(task=task or "pick-place", **kwargs)
    if family == "metaworld":
        from talker_rl.envs._metaworld import MetaWorldEnv

        return MetaWorldEnv(task, **kwargs)
    if family == "testing" and task == "point":
        from talker_rl.testing import PointTabletopEnv

        return PointTabletopEnv(**kwargs)
    raise ValueError(
        f"Unknown env name {name!r}: expected 'family:task' with family in {list(_FAMILIES)}. "
        f"Available: {available_envs()}."
    )
