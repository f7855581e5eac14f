"""Shared check of the render presets: the fast preset pictures the same scene as the quality one.

The presets differ in shading only (multisampled edges, reflections, and the
skybox, which the fast preset does not draw: its background is black), never
in where things are. So on the pixels where the scene is drawn:

* the instance segmentation is identical;
* depth (read from the flat segmentation pass at both presets when
  segmentation is rendered) agrees within 1 mm;
* the RGB mean absolute difference (0-255 scale) is below
  :data:`PRESET_RGB_MAD_BOUND`. Measured at 96 px: Lift 1.4, PickPlaceCan 2-6,
  G1 tabletop 2.6, Meta-World pick-place 1.3; a black or shifted image would
  give 40-120.
"""
from __future__ import annotations

import numpy as np

from talker_rl.envs import RENDER_PRESETS, MujocoCamera

#: Bound on the mean absolute RGB difference between the presets over the scene's pixels.
PRESET_RGB_MAD_BOUND = 8.0


def render_presets(env, size: int = 96) -> dict[str, dict[str, np.ndarray]]:
    """RGB, depth and segmentation of the env's current state at every preset."""
    out = {}
    for preset in RENDER_PRESETS:
        camera = MujocoCamera(
            env.mj_model, env.camera_name, size, size, preset=preset, shadows=env.shadows,
            geom_instance=env._geom_instance(), geom_groups=env.visible_geom_groups,
        )
        try:
            out[preset] = camera.render(env.mj_data)
        finally:
            camera.close()
    return out


def assert_presets_agree(env, size: int = 96) -> float:
    """Check the module's three criteria on the env's current state; return the RGB MAD."""
    images = render_presets(env, size)
    fast, quality = images["fast"], images["quality"]
    assert fast["rgb"].shape == quality["rgb"].shape == (size, size, 3)
    far = env.mj_model.vis.map.zfar * env.mj_model.stat.extent
    scene = quality["depth"] < 0.999 * far
    assert scene.mean() > 0.3, "the camera sees hardly anything"
    np.testing.assert_array_equal(fast["segmentation"], quality["segmentation"])
    np.testing.assert_allclose(fast["depth"][scene], quality["depth"][scene], rtol=0, atol=1e-3)
    mad = float(np.abs(fast["rgb"].astype(np.float64) - quality["rgb"])[scene].mean())
    assert mad < PRESET_RGB_MAD_BOUND, mad
    return mad
