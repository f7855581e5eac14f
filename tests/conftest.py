"""Shared test set-up: headless rendering before anything imports mujoco."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("RL_WARNINGS", "0")

import talker_rl  # noqa: E402,F401  (sets the rendering defaults)
