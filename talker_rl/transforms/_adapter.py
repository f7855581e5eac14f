"""Camera geometry for envs we did not write: read it from their live MuJoCo model and data."""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import atexit
import weakref

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = ["MujocoGeometry"]

_KINDS = ("site", "body", "geom")
_OPEN: weakref.WeakSet = weakref.WeakSet()
_ATEXIT = [False]


def _close_open() -> None:
    # free the GL contexts while the EGL display still exists (see talker_rl.envs._camera)
    for transform in list(_OPEN):
        transform.close()


def _as_tuple(key: NestedKey) -> tuple:
    return (key,) if isinstance(key, str) else tuple(key)


class MujocoGeometry(Transform):
    """Writes the camera geometry, end-effector and object positions (and the
    image) of a foreign MuJoCo env under the :mod:`talker_rl.schema` keys.

    The evidence transforms (:class:`GripperProjection`, :class:`KeyframeGate`,
    :class:`CaptionRenderer`, the detectors) read ``K``, the world -> camera
    extrinsics and the end-effector positions that talker_rl's own envs
    write. This transform supplies them for any env that exposes its MuJoCo
    ``(model, data)``: gymnasium MuJoCo envs through torchrl's
    :class:`~torchrl.envs.GymEnv` (found automatically), dm_control
    (``handle=lambda: (env.physics.model.ptr, env.physics.data.ptr)``), or any
    other. After every reset and step it writes::

        ("camera", "intrinsics")      float32 [*B, 3, 3]   K, OpenCV (pixel centres at integers)
        ("camera", "extrinsics")      float32 [*B, 4, 4]   world -> camera, OpenCV axes
        ("robot", "eef_pos")          float32 [*B, A, 3]   one row per name of ``eef``
        ("privileged", "object_pos")  float32 [*B, K, 3]   one row per name of ``objects``
        "object_names"                str      [*B, K]     ``object_names`` (when objects are given)
        ("observation", "image")      uint8    [*B, 3, H, W] (``render=True``)

    The geometry is read from the same :class:`mujoco.MjvGLCamera` that
    MuJoCo renders with (``mjv_updateCamera``), so it holds for a model
    camera (fixed or tracking) and for a free camera alike: ``K`` has
    ``fy = H * near / (top - bottom)`` of the frustum, square pixels, and the
    extrinsics take the camera's ``forward`` as OpenCV ``z`` and ``-up`` as
    ``y``. For a model camera they equal
    :func:`talker_rl.envs.camera_intrinsics` / :func:`~talker_rl.envs.camera_extrinsics`.

    Many envs (gymnasium's Reacher and Pusher) have no camera in their model:
    then pass ``camera=None`` and a ``free_camera`` view (``lookat``,
    ``distance``, ``azimuth``, ``elevation`` in degrees, MuJoCo's
    :class:`mujoco.MjvCamera` fields).

    Where the wrapped env's ``"observation"`` is a plain tensor (every
    :class:`~torchrl.envs.GymEnv` with a Box observation) and ``image_key``
    lies under it, that tensor moves to ``state_key`` (default
    ``("observation", "state")``, :data:`talker_rl.schema.STATE_KEY`), so that
    the image can sit at its schema key: read the env's vector observation
    there.

    Args:
        handle (Callable[[], tuple] | None): returns the live ``(model, data)``
            of the wrapped env, or a sequence of such pairs, one per element
            of a batched env (in batch order). None: the parent env's base env
            must be a gymnasium env wrapper (``base_env._env.unwrapped.model``
            / ``.data``). Called on every reset and step (envs may rebuild
            their data).

    Keyword Args:
        camera (str | int | None): a camera of the model, by name or id; None
            for ``free_camera``. Default None.
        free_camera (Mapping[str, Any] | None): the free camera's ``lookat``
            (3 floats), ``distance``, ``azimuth``, ``elevation``. Required when
            ``camera`` is None.
        eef (Sequence[str]): end-effector names, one per arm (at least one).
            A name is looked up as a site, then a body, then a geom;
            ``"body:name"``, ``"site:name"`` or ``"geom:name"`` chooses.
        objects (Sequence[str]): task object names, looked up the same way.
            Default ``()`` (no object keys are written).
        object_names (Sequence[str] | None): the words that name the objects
            in captions and instructions. Default: ``objects`` without prefixes.
        image_size (int | tuple[int, int]): ``(height, width)`` of the image and
            of ``K``. Default 96.
        render (bool): render the RGB image with :class:`mujoco.Renderer`
            (shadows, reflections and skybox off, no multisampling). Default True.
        image_key, state_key, intrinsics_key, extrinsics_key, eef_pos_key,
            object_pos_key, object_names_key (NestedKey): the keys. Defaults
            from :mod:`talker_rl.schema`.

    Raises:
        ValueError: for an unknown camera, body, site or geom name (the
            message lists the ones the model has), an orthographic camera, no
            ``eef``, ``camera=None`` without ``free_camera``, or a handle count
            that does not match the batch.
        RuntimeError: in :meth:`forward`: the geometry is read from a live
            simulator, not from stored data.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from talker_rl.transforms import MujocoGeometry
        >>> env = TransformedEnv(GymEnv("Reacher-v5"), MujocoGeometry(
        ...     eef=["fingertip"], objects=["target"], image_size=32,
        ...     free_camera={"lookat": (0, 0, 0), "distance": 0.6, "azimuth": 90, "elevation": -90}))
        >>> td = env.reset()
        >>> td["robot", "eef_pos"].shape, td["observation", "image"].shape, td["observation", "state"].shape
        (torch.Size([1, 3]), torch.Size([3, 32, 32]), torch.Size([10]))
        >>> print(td["camera", "intrinsics"][0, 0])  # fy = 16 / tan(45 deg / 2)
        tensor(38.6274)
        >>> env.close()
    """

    def __init__(
        self,
        handle: Callable[[], Any] | None = None,
        *,
        camera: str | int | None = None,
        free_camera: Mapping[str, Any] | None = None,
        eef: Sequence[str] = (),
        objects: Sequence[str] = (),
        object_names: Sequence[str] | None = None,
        image_size: int | Sequence[int] = 96,
        render: bool = True,
        image_key: NestedKey = schema.IMAGE_KEY,
        state_key: NestedKey = schema.STATE_KEY,
        intrinsics_key: NestedKey = schema.INTRINSICS_KEY,
        extrinsics_key: NestedKey = schema.EXTRINSICS_KEY,
        eef_pos_key: NestedKey = schema.EEF_POS_KEY,
        object_pos_key: NestedKey = schema.OBJECT_POS_KEY,
        object_names_key: NestedKey = schema.OBJECT_NAMES_KEY,
    ) -> None:
        eef, objects = [str(n) for n in eef], [str(n) for n in objects]
        if not eef:
            raise ValueError("MujocoGeometry needs at least one end-effector name (eef=[...]).")
        if camera is None and free_camera is None:
            raise ValueError(
                "MujocoGeometry: give a model camera (camera=name or id) or a free camera "
                "(free_camera={'lookat': ..., 'distance': ..., 'azimuth': ..., 'elevation': ...})."
            )
        if object_names is None:
            object_names = [n.split(":", 1)[-1] for n in objects]
        object_names = [str(n) for n in object_names]
        if len(object_names) != len(objects):
            raise ValueError(
                f"object_names has {len(object_names)} names for {len(objects)} objects."
            )
        out_keys = [intrinsics_key, extrinsics_key, eef_pos_key]
        if objects:
            out_keys += [object_pos_key, object_names_key]
        if render:
            out_keys.append(image_key)
        super().__init__(in_keys=[], out_keys=out_keys)
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.height, self.width = int(image_size[0]), int(image_size[1])
        self.handle = handle
        self.camera = camera
        self.free_camera = None if free_camera is None else dict(free_camera)
        self.eef, self.objects, self.object_names = eef, objects, object_names
        self.render = bool(render)
        self.image_key, self.state_key = image_key, state_key
        self.intrinsics_key, self.extrinsics_key = intrinsics_key, extrinsics_key
        self.eef_pos_key, self.object_pos_key = eef_pos_key, object_pos_key
        self.object_names_key = object_names_key
        self._cache: dict[int, dict] = {}  # per handle: ids, camera, renderer
        self._move_observation: bool | None = None

    # -- the simulator -------------------------------------------------------------
    def _handles(self) -> list:
        if self.handle is not None:
            out = self.handle()
        else:
            parent = self.parent
            base = None if parent is None else parent.base_env
            gym_env = getattr(base, "_env", None)
            unwrapped = getattr(gym_env, "unwrapped", None)
            if unwrapped is None or not hasattr(unwrapped, "model"):
                raise ValueError(
                    "MujocoGeometry could not find a MuJoCo model on the parent env "
                    f"({type(base).__name__}): pass handle=lambda: (model, data)."
                )
            out = (unwrapped.model, unwrapped.data)
        if len(out) == 2 and not isinstance(out[0], (tuple, list)):
            out = [out]
        return list(out)

    def _state(self, model) -> dict:
        import mujoco

        state = self._cache.get(id(model))
        if state is not None and state["model"] is model:
            return state

        def lookup(name: str):
            kind, _, bare = name.rpartition(":")
            kinds = (kind,) if kind else _KINDS
            if kind and kind not in _KINDS:
                raise ValueError(f"MujocoGeometry: unknown prefix {kind!r} in {name!r}; use {list(_KINDS)}.")
            for k in kinds:
                index = mujoco.mj_name2id(model, getattr(mujoco.mjtObj, f"mjOBJ_{k.upper()}"), bare)
                if index >= 0:
                    return k, index
            have = {
                k: [getattr(model, k)(i).name for i in range(getattr(model, f"n{k}"))] for k in kinds
            }
            raise ValueError(f"MujocoGeometry: no {'/'.join(kinds)} named {bare!r} in the model. It has {have}.")

        camera = mujoco.MjvCamera()
        if self.camera is None:
            camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            view = self.free_camera
            camera.lookat[:] = np.asarray(view.get("lookat", (0.0, 0.0, 0.0)), dtype=np.float64)
            camera.distance = float(view.get("distance", 1.0))
            camera.azimuth = float(view.get("azimuth", 90.0))
            camera.elevation = float(view.get("elevation", -45.0))
        else:
            cam_id = self.camera
            if isinstance(cam_id, str):
                cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam_id)
            if not 0 <= int(cam_id) < model.ncam:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"MujocoGeometry: camera={self.camera!r} is not a camera of the model. It has {names}.")
            camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            camera.fixedcamid = int(cam_id)
        state = {
            "model": model,
            "eef": [lookup(n) for n in self.eef],
            "objects": [lookup(n) for n in self.objects],
            "camera": camera,
            "scene": mujoco.MjvScene(model, maxgeom=0),
            "renderer": None,
        }
        self._cache[id(model)] = state
        return state

    def _renderer(self, state: dict):
        if state["renderer"] is None:
            import mujoco

            from talker_rl.envs._camera import ensure_offscreen_gl

            ensure_offscreen_gl()
            model = state["model"]
            model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.width)
            model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.height)
            samples = int(model.vis.quality.offsamples)
            model.vis.quality.offsamples = 0
            try:
                state["renderer"] = mujoco.Renderer(model, self.height, self.width)
            finally:
                model.vis.quality.offsamples = samples
            _OPEN.add(self)
            if not _ATEXIT[0]:  # after mujoco.egl's own teardown was registered: runs before it
                atexit.register(_close_open)
                _ATEXIT[0] = True
        return state["renderer"]

    def _geometry(self, model, data, state: dict) -> tuple[np.ndarray, np.ndarray]:
        import mujoco

        scene = state["scene"]
        mujoco.mjv_updateCamera(model, data, state["camera"], scene)
        gl = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])
        if gl.orthographic:
            raise ValueError("MujocoGeometry: orthographic cameras are not supported.")
        focal = self.height * gl.frustum_near / (gl.frustum_top - gl.frustum_bottom)
        intrinsics = np.array(
            [[focal, 0.0, (self.width - 1) / 2.0], [0.0, focal, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]]
        )
        forward = np.asarray(gl.forward, dtype=np.float64)
        up = np.asarray(gl.up, dtype=np.float64)
        rotation = np.stack([np.cross(forward, up), -up, forward])  # rows: camera axes in world
        extrinsics = np.eye(4)
        extrinsics[:3, :3] = rotation
        extrinsics[:3, 3] = -rotation @ np.asarray(gl.pos, dtype=np.float64)
        return intrinsics, extrinsics

    @staticmethod
    def _positions(data, entries) -> np.ndarray:
        table = {"site": data.site_xpos, "body": data.xpos, "geom": data.geom_xpos}
        return np.stack([table[kind][index] for kind, index in entries]).astype(np.float32)

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        import mujoco

        self._maybe_move_observation(td)
        handles = self._handles()
        batch = td.batch_size
        count = int(np.prod(batch)) if len(batch) else 1
        if len(handles) != count:
            raise ValueError(
                f"MujocoGeometry: the handle gave {len(handles)} (model, data) pairs for a batch of {tuple(batch)}."
            )
        rows: dict[str, list] = {"K": [], "E": [], "eef": [], "obj": [], "img": []}
        for model, data in handles:
            state = self._state(model)
            intrinsics, extrinsics = self._geometry(model, data, state)
            rows["K"].append(intrinsics)
            rows["E"].append(extrinsics)
            rows["eef"].append(self._positions(data, state["eef"]))
            if self.objects:
                rows["obj"].append(self._positions(data, state["objects"]))
            if self.render:
                renderer = self._renderer(state)
                renderer.update_scene(data, camera=state["camera"])
                flags = renderer.scene.flags
                flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
                flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
                flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
                rows["img"].append(renderer.render().transpose(2, 0, 1).copy())

        def stacked(name: str, dtype) -> torch.Tensor:
            value = torch.as_tensor(np.stack(rows[name]), dtype=dtype)
            return value.reshape(*batch, *value.shape[1:])

        td.set(self.intrinsics_key, stacked("K", torch.float32))
        td.set(self.extrinsics_key, stacked("E", torch.float32))
        td.set(self.eef_pos_key, stacked("eef", torch.float32))
        if self.objects:
            td.set(self.object_pos_key, stacked("obj", torch.float32))
            td.set(self.object_names_key, self._names(batch))
        if self.render:
            td.set(self.image_key, stacked("img", torch.uint8))
        return td

    def _names(self, batch: torch.Size) -> NonTensorStack:
        def build(dims):
            if not dims:
                return NonTensorStack(*(NonTensorData(name) for name in self.object_names))
            return NonTensorStack(*(build(dims[1:]) for _ in range(dims[0])))

        return build(list(batch))

    def _maybe_move_observation(self, td: TensorDictBase) -> None:
        root = _as_tuple(self.image_key)[:-1]
        if not self.render or not root:
            return
        value = td.get(root if len(root) > 1 else root[0], None)
        if isinstance(value, torch.Tensor) and not isinstance(value, TensorDictBase):
            td.del_(root if len(root) > 1 else root[0])
            td.set(self.state_key, value)

    # -- torchrl hooks --------------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "MujocoGeometry reads the live simulator of its env and cannot run on stored data: "
            "store its outputs with the rollout and run the evidence transforms on them."
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        device = observation_spec.device
        root = _as_tuple(self.image_key)[:-1]
        if self.render and root:
            key = root if len(root) > 1 else root[0]
            leaf = observation_spec.get(key, None)
            if leaf is not None and not isinstance(leaf, Composite):
                del observation_spec[key]
                observation_spec[self.state_key] = leaf
        f32 = torch.float32
        observation_spec[self.intrinsics_key] = Unbounded((*batch, 3, 3), dtype=f32, device=device)
        observation_spec[self.extrinsics_key] = Unbounded((*batch, 4, 4), dtype=f32, device=device)
        observation_spec[self.eef_pos_key] = Unbounded((*batch, len(self.eef), 3), dtype=f32, device=device)
        if self.objects:
            from torchrl.data import NonTensor

            observation_spec[self.object_pos_key] = Unbounded(
                (*batch, len(self.objects), 3), dtype=f32, device=device
            )
            observation_spec[self.object_names_key] = NonTensor(
                shape=(*batch, len(self.objects)), device=device, example_data=self.object_names[0]
            )
        if self.render:
            observation_spec[self.image_key] = Bounded(
                0, 255, (*batch, 3, self.height, self.width), dtype=torch.uint8, device=device
            )
        return observation_spec

    def close(self) -> None:
        """Free the renderers' GL contexts (also done at interpreter exit)."""
        for state in self._cache.values():
            renderer, state["renderer"] = state["renderer"], None
            if renderer is not None:
                renderer.close()

    def __repr__(self) -> str:
        camera = self.camera if self.camera is not None else "free"
        return (
            f"{type(self).__name__}(camera={camera!r}, eef={self.eef}, objects={self.objects}, "
            f"image_size={(self.height, self.width)}, render={self.render})"
        )
