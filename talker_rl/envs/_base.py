"""The common TorchRL face of every talker_rl simulator env.

:class:`MujocoTaskEnv` owns what all envs share: the specs of the key contract
(``talker_rl.schema``), action validation, seeding, rendering through
:class:`~talker_rl.envs._camera.MujocoCamera`, sparse success, termination and
truncation. A subclass only drives its simulator through the ``_sim_*`` hooks.
"""
from __future__ import annotations

import abc
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from talker_rl import schema
from talker_rl.envs._camera import MujocoCamera, RenderPreset, check_render_preset

__all__ = ["MujocoTaskEnv"]


def _check_image_size(image_size) -> tuple[int, int]:
    if isinstance(image_size, int):
        image_size = (image_size, image_size)
    try:
        height, width = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise TypeError(
            f"image_size must be an int or a (height, width) pair, got {image_size!r}."
        ) from None
    if height < 8 or width < 8:
        raise ValueError(f"image_size must be at least 8 x 8 pixels, got {image_size!r}.")
    return height, width


class MujocoTaskEnv(EnvBase):
    """Base class of the talker_rl envs over a MuJoCo simulation (unbatched).

    Every observation (reset and step) holds the environment keys of the
    contract, shapes without batch dims (``A`` arms, ``K`` task objects)::

        observation/image          uint8   [3, H, W]   upright RGB
        observation/depth          float32 [1, H, W]   metric depth (m)
        observation/segmentation   int64   [1, H, W]   body ids, -1 background
        observation/state          float32 [S]         proprioception
        language_instruction       str
        camera/intrinsics          float32 [3, 3]      K (OpenCV)
        camera/extrinsics          float32 [4, 4]      world -> camera (OpenCV)
        robot/eef_pos              float32 [A, 3]
        robot/gripper_open         bool    [A]
        privileged/object_pos      float32 [K, 3]
        privileged/object_ids      int64   [K]
        object_names               str     [K]         NonTensorStack
        success                    bool    [1]

    Only the image keys asked for exist, in the specs and in the data:
    ``render=False`` drops all three, ``depth=False`` / ``segmentation=False``
    drop one. Segmentation is privileged (the oracle detector and demo stores
    read it) and costs an extra render pass; turn it off where nothing reads
    it. RGB and depth come from one render pass at the default ``"fast"``
    preset (see :data:`~talker_rl.envs.RENDER_PRESETS`).

    The reward is the sparse success (1.0 on success steps, else 0.0). An
    episode terminates on success when ``terminate_on_success`` is set and is
    truncated after ``max_episode_steps`` steps.

    Subclasses call :meth:`_build_specs` at the end of ``__init__`` and
    implement the ``_sim_*`` hooks. ``self.mj_model`` / ``self.mj_data`` are the
    MuJoCo model and data being rendered.

    Keyword Args:
        image_size (int | tuple[int, int]): ``H`` (square) or ``(H, W)``. Default 128.
        render (bool): render the evidence camera; ``False`` drops the image
            keys (camera matrices stay) and makes no GL context. Default True.
        depth (bool): also render metric depth. Default True.
        segmentation (bool): also render instance segmentation. Default True.
        render_preset (str): ``"fast"`` (no multisampling, reflections or
            skybox) or ``"quality"`` (MuJoCo's defaults); the camera geometry
            is the same at both. Default ``"fast"``.
        shadows (bool): render shadows (about 10x slower on a CPU). Default False.
        max_episode_steps (int): truncation horizon. Default 200.
        terminate_on_success (bool): end the episode on success. Default True.
        device: the TensorDict device. Default CPU.

    Raises:
        ValueError: for an image smaller than 8 x 8 pixels, ``max_episode_steps < 1``
            or an unknown ``render_preset``;
            from :meth:`step`, for an action of the wrong shape or with NaN / inf
            (the simulation is left untouched).
        TypeError: for an ``image_size`` that is neither an int nor a pair.

    Examples:
        >>> from talker_rl.testing import PointTabletopEnv
        >>> env = PointTabletopEnv(image_size=32)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["observation", "image"].shape, td["camera", "intrinsics"][0, 2].item()
        (torch.Size([3, 32, 32]), 15.5)
        >>> td["language_instruction"], td.get("object_names").tolist()
        ('pick up the red cube', ['red cube'])
        >>> td = env.step(td.set("action", torch.zeros(4)))
        >>> td["next", "success"].tolist(), td["next", "reward"].tolist()
        ([False], [0.0])
        >>> env.close()
    """

    #: MuJoCo model and data (set by subclasses).
    mj_model = None
    mj_data = None
    #: Geom groups the camera draws (``None``: MuJoCo's default 0-2).
    visible_geom_groups: tuple[int, ...] | None = None

    def __init__(
        self,
        *,
        image_size: int | tuple[int, int] = 128,
        render: bool = True,
        depth: bool = True,
        segmentation: bool = True,
        render_preset: RenderPreset = "fast",
        shadows: bool = False,
        max_episode_steps: int = 200,
        terminate_on_success: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        self.image_size = _check_image_size(image_size)
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}.")
        self.render_rgb = bool(render)
        self.render_depth = bool(render) and bool(depth)
        self.render_segmentation = bool(render) and bool(segmentation)
        self.render_preset = check_render_preset(render_preset)
        self.shadows = bool(shadows)
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        self._rng = np.random.default_rng()
        self._episode_steps = 0
        #: Number of resets so far (scripted experts watch it to restart).
        self.episode_index = -1
        self._camera: MujocoCamera | None = None

    # -- hooks ---------------------------------------------------------------
    @property
    @abc.abstractmethod
    def camera_name(self) -> str:
        """Name of the evidence camera in ``self.mj_model``."""

    @property
    @abc.abstractmethod
    def instruction(self) -> str:
        """The task instruction of the current episode."""

    @property
    @abc.abstractmethod
    def object_names(self) -> list[str]:
        """Names of the task objects, in slot order."""

    @abc.abstractmethod
    def _sim_reset(self, rng: np.random.Generator) -> None:
        """Reset the simulation, drawing every random choice from ``rng``."""

    @abc.abstractmethod
    def _sim_step(self, action: np.ndarray) -> None:
        """Apply one (validated, finite, in-shape) action."""

    @abc.abstractmethod
    def _sim_success(self) -> bool: ...

    @abc.abstractmethod
    def _sim_state(self) -> np.ndarray: ...

    @abc.abstractmethod
    def _sim_eef_pos(self) -> np.ndarray:
        """End-effector world positions ``[A, 3]``."""

    @abc.abstractmethod
    def _sim_gripper_open(self) -> np.ndarray:
        """Gripper open state ``[A]`` (bool)."""

    @abc.abstractmethod
    def _sim_object_pos(self) -> np.ndarray:
        """Task objects' world positions ``[K, 3]``."""

    @abc.abstractmethod
    def _sim_object_ids(self) -> np.ndarray:
        """Task objects' instance ids ``[K]`` in the segmentation."""

    def _geom_instance(self) -> np.ndarray:
        """``[ngeom]`` geom id -> instance id lookup used by the segmentation.

        Each geom maps to its body id, except that every geom in the subtree of
        a task object's body maps to that body (so one object = one id).
        """
        model = self.mj_model
        lut = np.asarray(model.geom_bodyid, dtype=np.int64).copy()
        objects = set(int(i) for i in self._sim_object_ids())
        for geom in range(model.ngeom):
            body = int(model.geom_bodyid[geom])
            while body > 0:
                if body in objects:
                    lut[geom] = body
                    break
                body = int(model.body_parentid[body])
        return lut

    # -- specs -----------------------------------------------------------------
    def _build_specs(
        self,
        *,
        action_low: np.ndarray | float,
        action_high: np.ndarray | float,
        action_dim: int,
        state_dim: int,
        num_arms: int,
    ) -> None:
        height, width = self.image_size
        num_objects = len(self.object_names)
        device = self.device
        observation = Composite(
            state=Unbounded(shape=(state_dim,), device=device),
            device=device,
        )
        if self.render_rgb:
            observation["image"] = Bounded(
                0, 255, shape=(3, height, width), dtype=torch.uint8, device=device
            )
        if self.render_depth:
            observation["depth"] = Unbounded(shape=(1, height, width), device=device)
        if self.render_segmentation:
            observation["segmentation"] = Unbounded(
                shape=(1, height, width), dtype=torch.int64, device=device
            )
        self.observation_spec = Composite(
            {
                schema.OBSERVATION_KEY: observation,
                schema.INSTRUCTION_KEY: NonTensor(
                    shape=(), example_data=self.instruction, device=device
                ),
                schema.CAMERA_KEY: Composite(
                    intrinsics=Unbounded(shape=(3, 3), device=device),
                    extrinsics=Unbounded(shape=(4, 4), device=device),
                    device=device,
                ),
                schema.ROBOT_KEY: Composite(
                    eef_pos=Unbounded(shape=(num_arms, 3), device=device),
                    gripper_open=Categorical(
                        2, shape=(num_arms,), dtype=torch.bool, device=device
                    ),
                    device=device,
                ),
                schema.PRIVILEGED_KEY: Composite(
                    object_pos=Unbounded(shape=(num_objects, 3), device=device),
                    object_ids=Unbounded(
                        shape=(num_objects,), dtype=torch.int64, device=device
                    ),
                    device=device,
                ),
                # one string per slot: a NonTensorStack of shape [K]
                schema.OBJECT_NAMES_KEY: NonTensor(
                    shape=(num_objects,),
                    example_data=self.object_names[0] if num_objects else "",
                    device=device,
                ),
                schema.SUCCESS_KEY: Categorical(
                    2, shape=(1,), dtype=torch.bool, device=device
                ),
            },
            device=device,
        )
        low = torch.as_tensor(
            np.broadcast_to(action_low, (action_dim,)).copy(), dtype=torch.float32
        )
        high = torch.as_tensor(
            np.broadcast_to(action_high, (action_dim,)).copy(), dtype=torch.float32
        )
        self.action_spec = Bounded(low, high, shape=(action_dim,), device=device)
        self.reward_spec = Unbounded(shape=(1,), device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=device),
            device=device,
        )

    # -- rendering -------------------------------------------------------------
    @property
    def camera(self) -> MujocoCamera:
        """The evidence camera (created on first use, after the model exists)."""
        if self._camera is None:
            height, width = self.image_size
            self._camera = MujocoCamera(
                self.mj_model,
                self.camera_name,
                height,
                width,
                preset=self.render_preset,
                shadows=self.shadows,
                geom_instance=self._geom_instance(),
                geom_groups=self.visible_geom_groups,
            )
        return self._camera

    def _observation(self, success: bool) -> TensorDict:
        device = self.device
        observation = {"state": torch.as_tensor(self._sim_state(), dtype=torch.float32)}
        if self.render_rgb:
            images = self.camera.render(
                self.mj_data,
                rgb=True,
                depth=self.render_depth,
                segmentation=self.render_segmentation,
            )
            observation["image"] = torch.from_numpy(images["rgb"]).permute(2, 0, 1).contiguous()
            if self.render_depth:
                observation["depth"] = torch.from_numpy(images["depth"])[None]
            if self.render_segmentation:
                observation["segmentation"] = torch.from_numpy(images["segmentation"])[None]
        camera = self.camera
        out = TensorDict(
            {
                schema.OBSERVATION_KEY: observation,
                schema.CAMERA_KEY: {
                    "intrinsics": torch.as_tensor(camera.intrinsics(), dtype=torch.float32),
                    "extrinsics": torch.as_tensor(
                        camera.extrinsics(self.mj_data), dtype=torch.float32
                    ),
                },
                schema.ROBOT_KEY: {
                    "eef_pos": torch.as_tensor(self._sim_eef_pos(), dtype=torch.float32),
                    "gripper_open": torch.as_tensor(
                        np.asarray(self._sim_gripper_open(), dtype=bool)
                    ),
                },
                schema.PRIVILEGED_KEY: {
                    "object_pos": torch.as_tensor(
                        self._sim_object_pos(), dtype=torch.float32
                    ).reshape(-1, 3),
                    "object_ids": torch.as_tensor(
                        np.asarray(self._sim_object_ids(), dtype=np.int64)
                    ),
                },
                schema.SUCCESS_KEY: torch.tensor([bool(success)]),
            },
            batch_size=(),
            device=device,
        )
        out.set_non_tensor(schema.INSTRUCTION_KEY, self.instruction)
        out.set(
            schema.OBJECT_NAMES_KEY,
            NonTensorStack(*(NonTensorData(name) for name in self.object_names)),
        )
        return out

    # -- EnvBase ---------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._sim_reset(self._rng)
        self._episode_steps = 0
        self.episode_index += 1
        out = self._observation(success=bool(self._sim_success()))
        out.update(self.full_done_spec.zero())
        return out

    def validate_action(self, action: torch.Tensor) -> np.ndarray:
        """Check an action against the spec and return it as a float64 array.

        Raises:
            ValueError: when the shape differs from ``action_spec.shape`` or the
                action holds NaN or infinite values. The simulation is not
                touched in that case.
        """
        expected = tuple(self.action_spec.shape)
        if tuple(action.shape) != expected:
            raise ValueError(
                f"{type(self).__name__}: action must have shape {expected}, got "
                f"{tuple(action.shape)}. Reshape the policy output to the env's action_spec."
            )
        if not torch.isfinite(action).all():
            raise ValueError(
                f"{type(self).__name__}: action holds NaN or infinite values "
                f"({action.tolist()}); the simulation was not stepped."
            )
        low = self.action_spec.space.low.cpu().numpy()
        high = self.action_spec.space.high.cpu().numpy()
        return np.clip(action.detach().cpu().double().numpy(), low, high)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self.validate_action(tensordict.get(schema.ACTION_KEY))
        self._sim_step(action)
        self._episode_steps += 1
        success = bool(self._sim_success())
        out = self._observation(success=success)
        terminated = success and self.terminate_on_success
        truncated = self._episode_steps >= self.max_episode_steps
        out.set(schema.REWARD_KEY, torch.tensor([float(success)], device=self.device))
        out.set(schema.TERMINATED_KEY, torch.tensor([terminated], device=self.device))
        out.set(schema.TRUNCATED_KEY, torch.tensor([truncated], device=self.device))
        out.set(schema.DONE_KEY, torch.tensor([terminated or truncated], device=self.device))
        return out

    @property
    def episode_steps(self) -> int:
        """Steps taken in the current episode."""
        return self._episode_steps

    def close(self, *, raise_if_closed: bool = True) -> None:
        camera, self._camera = self._camera, None
        if camera is not None:
            camera.close()
        self._sim_close()
        super().close(raise_if_closed=raise_if_closed)

    def _sim_close(self) -> None:
        """Release simulator resources (optional hook)."""
