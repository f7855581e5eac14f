"""Fixtures shared by the transform tests."""
from __future__ import annotations

import pytest
from torchrl.envs import ParallelEnv

from _battery import MP_START, point_env


@pytest.fixture(scope="session")
def shared_parallel_env():
    """One ParallelEnv(2) of PointTabletopEnv for every ``TransformedEnv(ParallelEnv)`` check."""
    env = ParallelEnv(2, point_env, mp_start_method=MP_START)
    yield env
    if not env.is_closed:
        env.close()
