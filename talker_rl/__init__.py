"""talker_rl: grounded spatial evidence for vision-language-action policies, as TorchRL components."""
from __future__ import annotations

import os as _os

# Headless offscreen rendering: MuJoCo reads MUJOCO_GL once, when it is first
# imported (torchrl may import it), so the default is set before anything else.
# A user's own choice (glfw, osmesa) is respected.
_os.environ.setdefault("MUJOCO_GL", "egl")
if _os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    _os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
