"""Shared test set-up: headless rendering before anything imports mujoco."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("RL_WARNINGS", "0")

import talker_rl  # noqa: E402,F401  (sets the rendering defaults)

import pytest  # noqa: E402

from talker_rl.testing import PointTabletopEnv  # noqa: E402


class ReachRightPointEnv(PointTabletopEnv):
    """The point env where success is moving the gripper 4 cm to the right: random episodes succeed sometimes."""

    def _sim_reset(self, rng):
        super()._sim_reset(rng)
        self._start_x = float(self.mj_data.mocap_pos[0][0])

    def _sim_success(self) -> bool:
        return float(self.mj_data.mocap_pos[0][0]) > self._start_x + 0.04


class _ReachRightFactory:
    """train-grpo's ``_BaseEnv`` signature: ``(name, size, horizon)``, called in each worker."""

    def __init__(self, name, size, horizon):
        self.size, self.horizon = size, horizon

    def __call__(self):
        return ReachRightPointEnv(image_size=self.size or 16, max_episode_steps=self.horizon)


@pytest.fixture
def reach_right(monkeypatch):
    """train-grpo's rollouts play ReachRightPointEnv (the rewards of a group differ, so the policy is updated)."""
    from talker_rl.scripts import train_grpo

    monkeypatch.setattr(train_grpo, "_BaseEnv", _ReachRightFactory)


@pytest.fixture
def strip_segmentation():
    """``strip(demos, out)``: a copy of the demo directory ``demos`` at ``out`` without the segmentation
    (root and ``next``), as demos from a source without one; returns ``out``."""
    from talker_rl import schema
    from talker_rl.data import DemoWriter, load_episode, read_manifest

    def strip(demos, out):
        writer = DemoWriter(out, env_name="testing:point", seed=0)
        for record in read_manifest(demos)["episodes"]:
            episode = load_episode(demos, record["index"])
            writer.write_episode(record["index"], episode.exclude("episode", schema.SEGMENTATION_KEY,
                                                                  ("next", *schema.SEGMENTATION_KEY)))
        writer.consolidate()
        return out

    return strip
