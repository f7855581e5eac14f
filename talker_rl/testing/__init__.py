"""Small envs and model factories for tests and tutorials (importable by users)."""
from talker_rl.testing._point_env import PointTabletopEnv, PointTabletopExpert

__all__ = ["PointTabletopEnv", "PointTabletopExpert"]
