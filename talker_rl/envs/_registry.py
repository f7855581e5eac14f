"""Env names for the command line: ``family:task`` strings -> env instances."""
from __future__ import annotations

import difflib

__all__ = ["make_env", "available_envs", "check_env_name", "DEFAULT_ENV"]

#: The env of the quickstart and of every CLI command's default.
DEFAULT_ENV = "robosuite:Lift"

_FAMILIES = ("robosuite", "g1-tabletop", "g1-tabletop-cartesian", "metaworld", "testing")


def available_envs() -> list[str]:
    """Every name :func:`make_env` accepts."""
    from talker_rl.envs._metaworld import METAWORLD_TASKS
    from talker_rl.envs._robosuite import ROBOSUITE_TASKS
    from talker_rl.envs._tabletop import TABLETOP_TASKS

    return (
        [f"robosuite:{task}" for task in ROBOSUITE_TASKS]
        + [f"g1-tabletop:{task}" for task in TABLETOP_TASKS]
        + [f"g1-tabletop-cartesian:{task}" for task in TABLETOP_TASKS]
        + [f"metaworld:{task}" for task in METAWORLD_TASKS]
        + ["testing:point"]
    )


def _suggestions(name: str, names: list[str], count: int = 3) -> list[str]:
    """The known names closest to ``name`` (case-insensitive, :mod:`difflib`), best first."""
    lowered = {n.lower(): n for n in names}
    query = str(name).strip().lower()
    if query in lowered:  # only the case differs
        return [lowered[query]]
    tasks: dict[str, list[str]] = {}
    for low in lowered:
        tasks.setdefault(low.partition(":")[2], []).append(lowered[low])
    family, sep, task = query.partition(":")
    if not sep:  # a bare task ("Lift"): look it up in every family
        if family in tasks:
            return tasks[family][:count]
        return [n for t in difflib.get_close_matches(family, list(tasks), n=count, cutoff=0.6) for n in tasks[t]][:count]
    return [lowered[c] for c in difflib.get_close_matches(query, list(lowered), n=count, cutoff=0.6)]


def check_env_name(name: str) -> str:
    """Check that :func:`make_env` knows ``name`` without building the env.

    Args:
        name (str): an env name, e.g. ``"robosuite:Lift"``; ``"g1-tabletop"``
            alone stands for ``"g1-tabletop:pick-place"``.

    Returns:
        The canonical name.

    Raises:
        ValueError: for an unknown name; the message suggests the closest known
            names ("did you mean ...") when there are some, else lists every name.

    Examples:
        >>> check_env_name("testing:point")
        'testing:point'
        >>> check_env_name("robosuite:lift")
        Traceback (most recent call last):
        ...
        ValueError: Unknown env name 'robosuite:lift'; did you mean 'robosuite:Lift'? (`talker-rl envs` lists every name)
    """
    text = str(name).strip()
    if text == "g1-tabletop":
        text = "g1-tabletop:pick-place"
    names = available_envs()
    if text in names:
        return text
    close = _suggestions(text, names)
    if close:
        raise ValueError(
            f"Unknown env name {name!r}; did you mean {' or '.join(repr(c) for c in close)}? "
            "(`talker-rl envs` lists every name)"
        )
    raise ValueError(
        f"Unknown env name {name!r}: expected 'family:task' with family in {list(_FAMILIES)}. Available: {names}."
    )


def make_env(name: str, **kwargs):
    """Build an env from its name, e.g. ``"robosuite:Lift"``, ``"g1-tabletop:pick-place"``,
    ``"metaworld:pick-place-v3"``, or ``"testing:point"`` (a tiny
    physics-free scene for tests and tutorials); ``kwargs`` go to the env's constructor.

    Grounding tasks, whose instruction names one of several look-alike objects:
    ``"g1-tabletop:pick-named"``, ``"g1-tabletop:stack-named"`` (``num_objects=``
    sets how many) and ``"robosuite:PickPlaceNamed"``. ``"g1-tabletop-cartesian:TASK"`` is
    ``"g1-tabletop:TASK"`` with end-effector steps for actions (``arm_control="cartesian"``:
    per arm ``[dpos 3, drot 3, gripper]``, 14 dimensions) instead of joint targets.

    Raises:
        ValueError: for an unknown family or task (the message suggests the
            closest names, see :func:`check_env_name`).
    """
    family, sep, task = check_env_name(name).partition(":")
    if family == "robosuite":
        from talker_rl.envs._robosuite import RobosuiteEnv

        return RobosuiteEnv(task, **kwargs)
    if family == "g1-tabletop":
        from talker_rl.envs._tabletop import g1_tabletop

        return g1_tabletop(task=task or "pick-place", **kwargs)
    if family == "g1-tabletop-cartesian":
        from talker_rl.envs._tabletop import g1_tabletop

        return g1_tabletop(task=task, arm_control="cartesian", **kwargs)
    if family == "metaworld":
        from talker_rl.envs._metaworld import MetaWorldEnv

        return MetaWorldEnv(task, **kwargs)
    if family == "testing" and task == "point":
        from talker_rl.testing import PointTabletopEnv

        return PointTabletopEnv(**kwargs)
    raise ValueError(f"Unknown env name {name!r}: expected 'family:task' with family in {list(_FAMILIES)}.")
