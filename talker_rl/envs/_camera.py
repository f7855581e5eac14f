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
pixel of the upright image where the renderer draws it, at every render preset
(:data:`RENDER_PRESETS`): the presets change how a pixel is shaded, never where.

Rendering costs (96 px Lift scene, llvmpipe on 2 CPU cores): the ``"quality"``
preset's RGB pass with 4x multisampling, reflections and skybox is about 4x
the ``"fast"`` one; an extra segmentation pass costs about half an RGB pass.
"""
from __future__ import annotations

import atexit
import os
import weakref
from typing import Literal

import numpy as np

__all__ = [
    "camera_intrinsics",
    "camera_extrinsics",
    "project_points",
    "MujocoCamera",
    "RENDER_PRESETS",
    "RenderPreset",
    "ensure_offscreen_gl",
]

RenderPreset = Literal["fast", "quality"]

#: The render presets of :class:`MujocoCamera` (and of every env's ``render_preset``):
#:
#: * ``"fast"`` (the default): no multisampling (``model.vis.quality.offsamples``
#:   is 0 while the camera's GL context is made), no reflections, no skybox
#:   (the background is black). Without segmentation, RGB and depth are read
#:   from the same ``mjr_render`` pass (one ``mjr_readPixels`` call reading both
#:   buffers); with segmentation, depth is read with the segmentation from its
#:   flat pass: two passes for the three images.
#: * ``"quality"``: MuJoCo's own look: the model's multisampling (4x by
#:   default), reflections and skybox; depth always comes from the flat pass
#:   (the way :class:`mujoco.Renderer` reads depth), since multisampled and
#:   reflected buffers blur it.
#:
#: Shadows follow the separate ``shadows`` option at both presets.
RENDER_PRESETS: tuple[str, ...] = ("fast", "quality")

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


def check_render_preset(preset) -> str:
    """Return ``preset`` if it names a render preset, else raise a ``ValueError``."""
    if preset not in RENDER_PRESETS:
        raise ValueError(
            f"render_preset must be one of {list(RENDER_PRESETS)}, got {preset!r}."
        )
    return str(preset)


class MujocoCamera:
    """Offscreen RGB, metric depth and instance segmentation of one camera.

    Images are upright (row 0 = top), the same size as ``K`` describes, at
    every preset. One :meth:`render` call updates the MuJoCo scene once and
    draws at most two passes:

    * the shaded pass, for RGB; at ``preset="fast"`` without segmentation it
      also yields depth (both buffers read by one ``mjr_readPixels``);
    * the flat pass (id colours), when segmentation is requested, or for
      depth at ``preset="quality"`` or without RGB; depth is read with it
      (one buffer read, not a pass) whenever it is drawn.

    Depth is metric (metres along the optical axis) and, like
    :class:`mujoco.Renderer`'s, equals the far clipping distance where
    nothing is drawn. In the flat pass every drawn geom is opaque; in the
    shaded pass translucent geoms (alpha < 1, e.g. robosuite's eef target
    markers) write no depth, so fast-preset depth without segmentation is
    that of the opaque surface behind them (as robosuite's own renderer
    reads it).

    Args:
        model: the ``mujoco.MjModel``.
        camera: camera name in the model.
        height, width: image size in pixels.

    Keyword Args:
        preset (str): a name of :data:`RENDER_PRESETS`. Default ``"fast"``.
        shadows (bool): render shadows (slow on a CPU rasteriser). Default False.
        geom_instance (np.ndarray | None): ``[ngeom]`` int64 lookup from geom id
            to instance id; defaults to each geom's body id.
        geom_groups (Sequence[int] | None): the geom groups drawn (RGB, depth
            and segmentation alike), e.g. ``(1, 2)`` to hide robosuite's
            collision geoms of group 0. ``None``: MuJoCo's default (0-2).

    Raises:
        ValueError: when ``camera`` is not a camera of the model (the message
            lists the cameras it has), for an unknown ``preset`` or for geom
            groups outside 0-5.

    Examples:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string(
        ...     '<mujoco><worldbody><camera name="cam" pos="0 0 1"/>'
        ...     '<geom type="box" size=".1 .1 .1"/></worldbody></mujoco>')
        >>> data = mujoco.MjData(model)
        >>> mujoco.mj_forward(model, data)
        >>> camera = MujocoCamera(model, "cam", 32, 32)
        >>> images = camera.render(data)
        >>> images["rgb"].shape, images["segmentation"][16, 16].item()
        ((32, 32, 3), 0)
        >>> round(float(images["depth"][16, 16]), 3)  # box top 0.1 m above the origin
        0.9
        >>> camera.close()
    """

    def __init__(
        self,
        model,
        camera: str,
        height: int,
        width: int,
        *,
        preset: RenderPreset = "fast",
        shadows: bool = False,
        geom_instance: np.ndarray | None = None,
        geom_groups=None,
    ) -> None:
        ensure_offscreen_gl()
        import mujoco

        self.preset = check_render_preset(preset)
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
        self._scene_option = mujoco.MjvOption()
        if geom_groups is not None:
            groups = [int(g) for g in geom_groups]
            if any(not 0 <= g < 6 for g in groups):
                raise ValueError(
                    f"geom_groups must hold MuJoCo geom groups 0-5, got {list(geom_groups)}."
                )
            for group in range(6):
                self._scene_option.geomgroup[group] = int(group in groups)
        # GL objects are made on the first render() call: geometry alone
        # (K, extrinsics) needs no GL context, e.g. for envs with render=False.
        self._renderer = None
        if geom_instance is None:
            geom_instance = np.asarray(model.geom_bodyid, dtype=np.int64)
        self._geom_instance = np.asarray(geom_instance, dtype=np.int64)

    def intrinsics(self) -> np.ndarray:
        return camera_intrinsics(self.model, self.camera_id, self.height, self.width)

    def extrinsics(self, data) -> np.ndarray:
        return camera_extrinsics(data, self.camera_id)

    # -- GL ------------------------------------------------------------------------
    def _context(self) -> dict:
        if self._renderer is None:
            import mujoco
            from mujoco import gl_context

            model = self.model
            context = gl_context.GLContext(self.width, self.height)
            context.make_current()
            # MjrContext sizes its offscreen buffers from the model when it is
            # made: the fast preset asks for single-sample buffers, then the
            # model's own setting is put back for every other renderer.
            samples = int(model.vis.quality.offsamples)
            if self.preset == "fast":
                model.vis.quality.offsamples = 0
            try:
                mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
            finally:
                model.vis.quality.offsamples = samples
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, mjr)
            mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
            camera = mujoco.MjvCamera()
            camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            camera.fixedcamid = self.camera_id
            self._renderer = {
                "context": context,
                "mjr": mjr,
                "scene": mujoco.MjvScene(model, maxgeom=10000),
                "camera": camera,
                "rect": mujoco.MjrRect(0, 0, self.width, self.height),
                "rgb": np.empty((self.height, self.width, 3), dtype=np.uint8),
                "ids": np.empty((self.height, self.width, 3), dtype=np.uint8),
                "depth": np.empty((self.height, self.width), dtype=np.float32),
            }
            _OPEN_CAMERAS.add(self)
            _register_atexit_once()
        return self._renderer

    def _metric_depth(self, buffer: np.ndarray) -> np.ndarray:
        # The reversed-z depth buffer to metres, as mujoco.Renderer does it
        # (float32 projection coefficients like glFrustum's, float64 inversion).
        extent = self.model.stat.extent
        znear = np.float32(self.model.vis.map.znear * extent)
        zfar = np.float32(self.model.vis.map.zfar * extent)
        c_coef = -(zfar + znear) / (zfar - znear)
        d_coef = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c_coef = np.float32(-0.5) * c_coef - np.float32(0.5)
        d_coef = np.float32(-0.5) * d_coef
        return (d_coef / (buffer[::-1].astype(np.float64) + c_coef)).astype(np.float32)

    def _instances(self, scene, ids: np.ndarray) -> np.ndarray:
        import mujoco

        # Each drawn geom has the colour of its segid + 1 (0 = background).
        ngeom = int(scene.ngeom)
        lut = np.full(ngeom + 1, -1, dtype=np.int64)
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for index in range(ngeom):
            geom = scene.geoms[index]
            if geom.segid >= 0 and geom.objtype == geom_type:
                lut[geom.segid + 1] = self._geom_instance[geom.objid]
        flipped = ids[::-1].astype(np.int32)
        segid = flipped[..., 0] | (flipped[..., 1] << 8) | (flipped[..., 2] << 16)
        return lut[np.clip(segid, 0, ngeom)]

    def render(
        self, data, *, rgb: bool = True, depth: bool = True, segmentation: bool = True
    ) -> dict[str, np.ndarray]:
        """Render the requested images: ``rgb`` uint8 ``[H, W, 3]``, ``depth``
        float32 ``[H, W]`` (metres), ``segmentation`` int64 ``[H, W]``
        (instance ids, -1 where no geom is drawn). Every array is a new,
        C-contiguous array."""
        import mujoco

        if not (rgb or depth or segmentation):
            return {}
        gl = self._context()
        gl["context"].make_current()
        scene, mjr, rect = gl["scene"], gl["mjr"], gl["rect"]
        mujoco.mjv_updateScene(
            self.model, data, self._scene_option, None, gl["camera"],
            mujoco.mjtCatBit.mjCAT_ALL, scene,
        )
        flags = mujoco.mjtRndFlag
        fast = self.preset == "fast"
        scene.flags[flags.mjRND_SHADOW] = self.shadows
        scene.flags[flags.mjRND_REFLECTION] = not fast
        scene.flags[flags.mjRND_SKYBOX] = not fast
        scene.flags[flags.mjRND_SEGMENT] = False
        scene.flags[flags.mjRND_IDCOLOR] = False
        out: dict[str, np.ndarray] = {}
        # Depth is read from the flat pass whenever one is drawn (the same values
        # at both presets), from the shaded one only when it is the only pass.
        depth_in_shaded = depth and rgb and fast and not segmentation
        if rgb:
            mujoco.mjr_render(rect, scene, mjr)
            mujoco.mjr_readPixels(gl["rgb"], gl["depth"] if depth_in_shaded else None, rect, mjr)
            out["rgb"] = np.ascontiguousarray(gl["rgb"][::-1])
            if depth_in_shaded:
                out["depth"] = self._metric_depth(gl["depth"])
        depth_in_ids = depth and not depth_in_shaded
        if segmentation or depth_in_ids:
            scene.flags[flags.mjRND_SEGMENT] = True
            scene.flags[flags.mjRND_IDCOLOR] = True
            try:
                mujoco.mjr_render(rect, scene, mjr)
                mujoco.mjr_readPixels(
                    gl["ids"] if segmentation else None,
                    gl["depth"] if depth_in_ids else None,
                    rect,
                    mjr,
                )
            finally:
                scene.flags[flags.mjRND_SEGMENT] = False
                scene.flags[flags.mjRND_IDCOLOR] = False
            if depth_in_ids:
                out["depth"] = self._metric_depth(gl["depth"])
            if segmentation:
                out["segmentation"] = self._instances(scene, gl["ids"])
        return out

    def close(self) -> None:
        gl, self._renderer = getattr(self, "_renderer", None), None
        if gl is not None:
            gl["context"].make_current()
            gl["mjr"].free()
            gl["context"].free()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # the GL display may already be gone at interpreter exit
            pass
