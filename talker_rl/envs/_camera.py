"""Camera geometry and offscreen rendering shared by every MuJoCo-backed env.

All envs of talker_rl render with :class:`mujoco.Renderer` (upright images, row
0 = top, metric depth) and describe the camera with the same two matrices:

* ``K`` (:func:`camera_intrinsics`): pinhole intrinsics in the OpenCV
  convention, pixel centres at integer coordinates, so the principal point of
  a ``W x H`` image is ``((W - 1) / 2, (H - 1) / 2)``.
* ``E`` (:func:`camera_extrinsics`): the world -> camera transform in OpenCV
  axes (x right, y down, z forward). MuJoCo cameras look down their local -z
  with y up, hence the ``diag(1, -1, -1)`` flip.

With these, ``uv = project(K @ (E @ [p, 1])[:3])`` of a world point lands on the
pixel of the upright image where the renderer draws it.
"""
from __future__ import annotations

import atexit
import os
import weakref

import numpy as np

__all__ = [
    "camera_intrinsics",
    "camera_extrinsics",
    "project_points",
    "MujocoCamera",
    "ensure_offscreen_gl",
]

_CV_FROM_MUJOCO = np.diag([1.0, -1.0, -1.0])


def ensure_offscreen_gl() -> None:
    """Make sure MuJoCo renders headless (EGL) unless the user chose a backend.

    ``import talker_rl`` sets ``MUJOCO_GL=egl`` by default, but MuJoCo reads the
    variable when it is first imported, and torchrl imports it. When MuJoCo was
    imported with no backend chosen and there is no display, the EGL context is
    swapped in here, before the first renderer is made.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    from mujoco import gl_context

    if gl_context._MUJOCO_GL in ("", "glfw") and not os.environ.get("DISPLAY"):
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


def camera_intrinsics(model, camera_id: int, height: int, width: int) -> np.ndarray:
    """Pinhole intrinsics ``K`` (float64 ``[3, 3]``) of a MuJoCo camera.

    MuJoCo's ``fovy`` is the vertical field of view in degrees and pixels are
    square, so ``fx = fy = (H / 2) / tan(fovy / 2)``.
    """
    fovy = np.deg2rad(float(model.cam_fovy[camera_id]))
    focal = 0.5 * height / np.tan(0.5 * fovy)
    return np.array(
        [
            [focal, 0.0, (width - 1) / 2.0],
            [0.0, focal, (height - 1) / 2.0],
            [0.0, 0.0, 1.0],
        ]
    )


def camera_extrinsics(data, camera_id: int) -> np.ndarray:
    """World -> camera transform ``E`` (float64 ``[4, 4]``) in OpenCV axes."""
    rotation_cv = data.cam_xmat[camera_id].reshape(3, 3) @ _CV_FROM_MUJOCO
    extrinsics = np.eye(4)
    extrinsics[:3, :3] = rotation_cv.T
    extrinsics[:3, 3] = -rotation_cv.T @ data.cam_xpos[camera_id]
    return extrinsics


def project_points(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points ``[N, 3]`` to pixels ``[N, 2]`` (u, v) and camera depth ``[N]``.

    Points behind the camera (depth <= 0) get NaN pixels.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    camera = points @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    depth = camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (camera @ intrinsics.T)[:, :2] / depth[:, None]
    pixels[depth <= 0] = np.nan
    return pixels, depth


_OPEN_CAMERAS: weakref.WeakSet = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_open_cameras() -> None:
    # Freeing an EGL context from __del__ during interpreter teardown raises
    # (the display is already terminated); free them while it still exists.
    for camera in list(_OPEN_CAMERAS):
        camera.close()


def _register_atexit_once() -> None:
    # Registered after mujoco.egl registered its own display teardown, so that
    # (atexit runs last-in first-out) the contexts are freed before it.
    global _ATEXIT_REGISTERED
    if not _ATEXIT_REGISTERED:
        atexit.register(_close_open_cameras)
        _ATEXIT_REGISTERED = True


class MujocoCamera:
    """Offscreen RGB, metric depth and instance segmentation of one camera.

    Args:
        model: the ``mujoco.MjModel``.
        camera: camera name in the model.
        height, width: image size in pixels.

    Keyword Args:
        shadows (bool): render shadows (slow on a CPU rasteriser). Default False.
        geom_instance (np.ndarray | None): ``[ngeom]`` int64 lookup from geom id
            to instance id; defaults to each geom's body id.
        geom_groups (Sequence[int] | None): the geom groups drawn (RGB, depth
            and segmentation alike), e.g. ``(1, 2)`` to hide robosuite's
            collision geoms of group 0. ``None``: MuJoCo's default (0-2).

    Raises:
        ValueError: when ``camera`` is not a camera of the model (the message
            lists the cameras it has).
    """

    def __init__(
        self,
        model,
        camera: str,
        height: int,
        width: int,
        *,
        shadows: bool = False,
        geom_instance: np.ndarray | None = None,
        geom_groups=None,
    ) -> None:
        ensure_offscreen_gl()
        import mujoco

        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.camera_id < 0:
            available = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(
                f"camera={camera!r} is not a camera of this model. Available: {available}."
            )
        self.model = model
        self.camera = camera
        self.height = int(height)
        self.width = int(width)
        self.shadows = bool(shadows)
        # The offscreen framebuffer must hold the image.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
        self._scene_option = None
        if geom_groups is not None:
            groups = [int(g) for g in geom_groups]
            if any(not 0 <= g < 6 for g in groups):
                raise ValueError(f"geom_groups must hold MuJoCo geom groups 0-5, got {list(geom_groups)}.")
            self._scene_option = mujoco.MjvOption()
            for group in range(6):
                self._scene_option.geomgroup[group] = int(group in groups)
        # The GL renderer is made on the first render() call: geometry alone
        # (K, extrinsics) needs no GL context, e.g. for envs with render=False.
        self._renderer = None
        if geom_instance is None:
            geom_instance = np.asarray(model.geom_bodyid, dtype=np.int64)
        # index -1 (no geom) maps to -1 through the appended entry
        self._instance_lut = np.append(np.asarray(geom_instance, dtype=np.int64), -1)

    def intrinsics(self) -> np.ndarray:
        return camera_intrinsics(self.model, self.camera_id, self.height, self.width)

    def extrinsics(self, data) -> np.ndarray:
        return camera_extrinsics(data, self.camera_id)

    def _get_renderer(self):
        if self._renderer is None:
            import mujoco

            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            _OPEN_CAMERAS.add(self)
            _register_atexit_once()
        return self._renderer

    def _scene(self, data) -> None:
        import mujoco

        renderer = self._get_renderer()
        renderer.update_scene(data, camera=self.camera_id, scene_option=self._scene_option)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows

    def render(
        self, data, *, rgb: bool = True, depth: bool = True, segmentation: bool = True
    ) -> dict[str, np.ndarray]:
        """Render the requested images: ``rgb`` uint8 ``[H, W, 3]``, ``depth``
        float32 ``[H, W]`` (metres), ``segmentation`` int64 ``[H, W]``."""
        out: dict[str, np.ndarray] = {}
        renderer = self._get_renderer()
        if rgb:
            self._scene(data)
            out["rgb"] = renderer.render().copy()
        if depth:
            renderer.enable_depth_rendering()
            self._scene(data)
            out["depth"] = renderer.render().astype(np.float32, copy=True)
            renderer.disable_depth_rendering()
        if segmentation:
            renderer.enable_segmentation_rendering()
            self._scene(data)
            seg = renderer.render()
            renderer.disable_segmentation_rendering()
            import mujoco

            geom_ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
            out["segmentation"] = self._instance_lut[geom_ids]
        return out

    def close(self) -> None:
        renderer, self._renderer = getattr(self, "_renderer", None), None
        if renderer is not None:
            renderer.close()
