"""Meta-World (3.1.1, v3 tasks) under the talker_rl key contract.

:class:`MetaWorldEnv` wraps one of the 50 v3 tasks of Meta-World's registry
(:data:`metaworld.env_dict.ALL_V3_ENVIRONMENTS`) as a
:class:`~talker_rl.envs.MujocoTaskEnv`: the goal is observable (the MT
benchmarks' setting, so metaworld's scripted policies can be used as experts),
goals and object placements are redrawn at every reset from the env's own
random generator, and images come from :class:`mujoco.Renderer` on
metaworld's ``model`` / ``data``.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
import torch

from talker_rl.envs._base import MujocoTaskEnv
from talker_rl.envs._camera import RenderPreset

__all__ = [
    "METAWORLD_TASKS",
    "METAWORLD_INSTRUCTIONS",
    "METAWORLD_OBJECTS",
    "GRIPPER_OPEN_THRESHOLD",
    "MetaWorldEnv",
]


def _registry():
    # metaworld's registry of the 50 v3 task classes; imported here so that the
    # original ModuleNotFoundError (with its name) stays visible.
    from metaworld.env_dict import (
        ALL_V3_ENVIRONMENTS,
        ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE,
    )

    return ALL_V3_ENVIRONMENTS, ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE


#: The 50 v3 task names of metaworld 3.1.1, in its registry's order.
METAWORLD_TASKS: tuple[str, ...] = tuple(_registry()[0])

#: One natural-language instruction per task.
METAWORLD_INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the round nut and place it onto the peg",
    "basketball-v3": "pick up the basketball and dunk it into the hoop",
    "bin-picking-v3": "pick up the green block and place it into the blue bin",
    "box-close-v3": "pick up the box lid and put it on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top, behind the wall",
    "button-press-v3": "press the button from the front",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial a full quarter",
    "disassemble-v3": "pick the round nut up off the peg",
    "door-close-v3": "push the door closed",
    "door-lock-v3": "turn the door lock down to lock the door",
    "door-open-v3": "pull the door open by its handle",
    "door-unlock-v3": "turn the door lock to unlock the door",
    "hand-insert-v3": "push the block into the hole in the table",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "open the drawer",
    "faucet-open-v3": "turn the faucet handle to the left to open it",
    "faucet-close-v3": "turn the faucet handle to the right to close it",
    "hammer-v3": "pick up the hammer and hammer the nail into the block",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the red block out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the puck into the goal net",
    "plate-slide-side-v3": "slide the puck sideways into the goal net",
    "plate-slide-back-v3": "slide the puck back out of the goal net",
    "plate-slide-back-side-v3": "slide the puck sideways out of the goal net",
    "peg-insert-side-v3": "pick up the peg and insert it into the hole from the side",
    "peg-unplug-side-v3": "pull the plug out of the socket sideways",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-push-v3": "grab the stick and push the thermos to the goal with it",
    "stick-pull-v3": "grab the stick and pull the thermos to the goal with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "push-back-v3": "pull the puck back to the goal",
    "reach-v3": "reach the goal position with the gripper and leave the puck where it is",
    "reach-wall-v3": "reach over the wall to the goal position and leave the puck where it is",
    "shelf-place-v3": "pick up the blue block and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the block off the edge of the table",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
}


class _ObjectSpec(NamedTuple):
    name: str
    #: body name, or "parent/" for the first child body of ``parent`` (several
    #: metaworld bodies are unnamed).
    body: str


#: Task objects per task, in the slot order of metaworld's
#: ``env._get_pos_objects()`` (one slot for most tasks, two for hammer and the
#: stick tasks). ``object_pos`` is that metaworld position: the point the
#: task's reward and scripted policy use. For free objects (pucks, blocks,
#: balls, mug, peg, hammer) it is the object's centre; for articulated ones it
#: is the functional part of the named body: the drawer / door / window handle,
#: the button tip, the dial knob, the faucet handle, the lever end, the nut's
#: handle, the plug end, the lid handle. ``object_ids`` is the body whose
#: subtree's geoms the segmentation marks with that id (a drawer's id covers
#: the whole sliding drawer, not only its handle). Goals are sites, not bodies:
#: they are not task objects here (the goal position is in the state).
METAWORLD_OBJECTS: dict[str, tuple[_ObjectSpec, ...]] = {
    "assembly-v3": (_ObjectSpec("round nut", "asmbly_peg"),),
    "basketball-v3": (_ObjectSpec("basketball", "basketball"),),
    "bin-picking-v3": (_ObjectSpec("green block", "objA"),),
    "box-close-v3": (_ObjectSpec("box lid", "top_link"),),
    "button-press-topdown-v3": (_ObjectSpec("red button", "button"),),
    "button-press-topdown-wall-v3": (_ObjectSpec("red button", "button"),),
    "button-press-v3": (_ObjectSpec("red button", "button"),),
    "button-press-wall-v3": (_ObjectSpec("red button", "button"),),
    "coffee-button-v3": (_ObjectSpec("coffee machine button", "cmbutton"),),
    "coffee-pull-v3": (_ObjectSpec("mug", "mug"),),
    "coffee-push-v3": (_ObjectSpec("mug", "mug"),),
    "dial-turn-v3": (_ObjectSpec("dial", "dial/"),),
    "disassemble-v3": (_ObjectSpec("round nut", "asmbly_peg"),),
    "door-close-v3": (_ObjectSpec("door", "door_link"),),
    "door-lock-v3": (_ObjectSpec("door lock", "lock_link"),),
    "door-open-v3": (_ObjectSpec("door", "door_link"),),
    "door-unlock-v3": (_ObjectSpec("door lock", "lock_link"),),
    "hand-insert-v3": (_ObjectSpec("block", "obj"),),
    "drawer-close-v3": (_ObjectSpec("drawer", "drawer_link"),),
    "drawer-open-v3": (_ObjectSpec("drawer", "drawer_link"),),
    "faucet-open-v3": (_ObjectSpec("faucet handle", "faucet_link2"),),
    "faucet-close-v3": (_ObjectSpec("faucet handle", "faucet_link2"),),
    "hammer-v3": (_ObjectSpec("hammer", "hammer"), _ObjectSpec("nail", "nail_link")),
    "handle-press-side-v3": (_ObjectSpec("handle", "handle_link"),),
    "handle-press-v3": (_ObjectSpec("handle", "handle_link"),),
    "handle-pull-side-v3": (_ObjectSpec("handle", "handle_link"),),
    "handle-pull-v3": (_ObjectSpec("handle", "handle_link"),),
    "lever-pull-v3": (_ObjectSpec("lever", "lever_link1"),),
    "pick-place-wall-v3": (_ObjectSpec("red puck", "obj"),),
    "pick-out-of-hole-v3": (_ObjectSpec("red block", "obj"),),
    "pick-place-v3": (_ObjectSpec("red puck", "obj"),),
    "plate-slide-v3": (_ObjectSpec("puck", "puck_channel/"),),
    "plate-slide-side-v3": (_ObjectSpec("puck", "puck_channel/"),),
    "plate-slide-back-v3": (_ObjectSpec("puck", "puck_channel/"),),
    "plate-slide-back-side-v3": (_ObjectSpec("puck", "puck_channel/"),),
    "peg-insert-side-v3": (_ObjectSpec("peg", "peg"),),
    "peg-unplug-side-v3": (_ObjectSpec("plug", "plug"),),
    "soccer-v3": (_ObjectSpec("soccer ball", "soccer_ball1"),),
    "stick-push-v3": (_ObjectSpec("stick", "stick/"), _ObjectSpec("thermos", "object/")),
    "stick-pull-v3": (_ObjectSpec("stick", "stick/"), _ObjectSpec("thermos", "object/")),
    "push-v3": (_ObjectSpec("red puck", "obj"),),
    "push-wall-v3": (_ObjectSpec("red puck", "obj"),),
    "push-back-v3": (_ObjectSpec("puck", "obj"),),
    "reach-v3": (_ObjectSpec("red puck", "obj"),),
    "reach-wall-v3": (_ObjectSpec("red puck", "obj"),),
    "shelf-place-v3": (_ObjectSpec("blue block", "obj"),),
    "sweep-into-v3": (_ObjectSpec("puck", "obj"),),
    "sweep-v3": (_ObjectSpec("block", "obj/"),),
    "window-open-v3": (_ObjectSpec("window", "windowb_a"),),
    "window-close-v3": (_ObjectSpec("window", "windowb_a"),),
}

#: ``gripper_open`` is True when the claws are more than this fraction of their
#: full opening (0.1 m) apart, i.e. ``state[3] > 0.85``. Measured: 1.0 fully
#: open, 0.45 closed on the pick-place puck, 0.30 closed on nothing.
GRIPPER_OPEN_THRESHOLD: float = 0.85

_DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0])

#: Bodies of the gripper: the subtree of this body (hand, claws and pads).
_GRIPPER_ROOT = "hand"


def _find_body(model, spec: str, task: str) -> int:
    import mujoco

    if spec.endswith("/"):
        parent = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec[:-1])
        children = [
            b for b in range(model.nbody) if b != parent and model.body_parentid[b] == parent
        ]
        body = children[0] if parent >= 0 and children else -1
    else:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, spec)
    if body < 0:  # the object table disagrees with metaworld's model
        raise RuntimeError(f"MetaWorldEnv: no body {spec!r} in the model of task {task!r}.")
    return int(body)


def _texture_mean_rgb(model, texture: int) -> np.ndarray:
    start = int(model.tex_adr[texture])
    channels = int(model.tex_nchannel[texture])
    size = int(model.tex_width[texture]) * int(model.tex_height[texture]) * channels
    pixels = np.asarray(model.tex_data[start : start + size], dtype=np.float64)
    return pixels.reshape(-1, channels)[:, :3].mean(0) / 255.0


def _subtree(model, root: int) -> list[int]:
    bodies = []
    for body in range(model.nbody):
        b = body
        while b > 0 and b != root:
            b = int(model.body_parentid[b])
        if b == root:
            bodies.append(body)
    return bodies


def _reference_color(model, body: int) -> np.ndarray:
    """Mean albedo (RGB in [0, 1]) of the opaque visible geoms of a body's subtree,
    weighted by geom size: the rgba MuJoCo draws them with times the mean texel
    of their RGB texture (unlit, so rendered pixels are darker or brighter)."""
    import mujoco

    bodies = set(_subtree(model, body))
    colors, weights = [], []
    for geom in range(model.ngeom):
        if int(model.geom_bodyid[geom]) not in bodies or model.geom_group[geom] > 2:
            continue
        material = int(model.geom_matid[geom])
        rgba = np.asarray(model.geom_rgba[geom], dtype=np.float64)
        # MuJoCo's visualiser takes the material's rgba only where the geom's
        # own rgba was left at its default; the texture modulates either.
        if material >= 0 and np.allclose(rgba, _DEFAULT_GEOM_RGBA):
            rgba = np.asarray(model.mat_rgba[material], dtype=np.float64)
        if rgba[3] < 0.5:  # glass and other see-through parts
            continue
        rgb = np.asarray(rgba[:3], dtype=np.float64)
        if material >= 0:
            texture = int(model.mat_texid[material, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)])
            if texture >= 0:
                rgb = rgb * _texture_mean_rgb(model, texture)
        colors.append(rgb)
        weights.append(float(np.prod(model.geom_size[geom][model.geom_size[geom] > 0])) or 1.0)
    if not colors:
        return np.full(3, np.nan)
    weights = np.asarray(weights)
    return (np.asarray(colors) * weights[:, None]).sum(0) / weights.sum()


class MetaWorldEnv(MujocoTaskEnv):
    """One Meta-World v3 task with camera geometry and the talker_rl keys.

    The underlying env is metaworld's goal-observable class of the task
    (``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE``, the MT benchmarks' setting:
    ``_partially_observable = False``, so the goal is in the state) with its
    random-vector mode switched to ``seeded_rand_vec``: every reset draws a new
    goal / object placement from metaworld's own ``_random_reset_space`` (the
    distribution MT1's 50 train tasks are sampled from), seeded by an integer
    drawn from this env's generator. Resets therefore depend only on
    :meth:`set_seed`.

    Observation (on top of the contract of :class:`~talker_rl.envs.MujocoTaskEnv`):

    * ``("observation", "state")``: metaworld's 39-dim observation, float32:
      ``[0:3]`` hand position, ``[3]`` claw opening in [0, 1], ``[4:18]`` object
      positions and quaternions (``(pos, quat)`` per object, zero padded),
      ``[18:36]`` the same 18 values of the previous step, ``[36:39]`` the goal.
    * ``("robot", "eef_pos")`` ``[1, 3]``: the tool centre point, midway
      between the two fingertip sites (metaworld's ``env.tcp_center``), about
      4.5 cm below the hand body position ``state[0:3]``.
    * ``("robot", "gripper_open")`` ``[1]``: ``state[3] > GRIPPER_OPEN_THRESHOLD``.
    * ``("privileged", ...)``: the task objects of :data:`METAWORLD_OBJECTS`
      (positions from ``env._get_pos_objects()``, ids = their body ids in the
      segmentation), names in ``"object_names"``.
    * ``"success"``: ``info["success"]`` of the last metaworld step (False at reset).

    The action is metaworld's: 4 values in [-1, 1], ``dx, dy, dz`` (x 1 cm per
    unit and step) and the gripper effort (+1 closes, -1 opens).

    Images come from :class:`mujoco.Renderer` (metaworld's renderer is not
    used). The fixed cameras of metaworld's scene (``corner``, ``corner2``,
    ``corner3``, ``corner4``) are defined with their image y axis pointing
    down in the world, so they render upside down; they are rolled by 180
    degrees about their optical axis in the model (the image is rotated, not
    mirrored, and ``("camera", "extrinsics")`` follows the rolled frame), so
    that every image is upright.

    Args:
        task (str): a name of :data:`METAWORLD_TASKS`, e.g. ``"pick-place-v3"``.

    Keyword Args:
        camera (str): evidence camera; one of the model's cameras
            (``topview``, ``corner``, ``corner2``, ``corner3``, ``corner4``,
            ``behindGripper``, ``gripperPOV``). Default ``"corner"``.
        image_size (int | tuple[int, int]): image side or ``(height, width)``.
        render (bool): render images; False gives state-only observations (no
            image keys, no renderer; camera K/E are still reported).
        depth, segmentation (bool): also render metric depth / instance ids
            (segmentation is an extra render pass).
        render_preset (str): ``"fast"`` or ``"quality"``, see
            :data:`~talker_rl.envs.RENDER_PRESETS`. Default ``"fast"``.
        shadows (bool): render shadows (slow on CPU rasterisers).
        max_episode_steps (int): truncation horizon. Default 500 (metaworld's).
        terminate_on_success (bool): end the episode on success.
        device: torch device of the output.

    Raises:
        ValueError: for an unknown ``task`` or ``camera`` (the message lists
            the available names) or ``render_preset``.

    Examples:
        >>> from talker_rl.envs import MetaWorldEnv
        >>> env = MetaWorldEnv("pick-place-v3", image_size=64)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["language_instruction"]
        'pick up the puck and place it at the goal'
        >>> td["observation", "image"].shape, td["observation", "state"].shape
        (torch.Size([3, 64, 64]), torch.Size([39]))
        >>> list(td["object_names"])
        ['red puck']
        >>> env.close()
    """

    def __init__(
        self,
        task: str,
        *,
        camera: str = "corner",
        image_size: int | tuple[int, int] = 128,
        render: bool = True,
        depth: bool = True,
        segmentation: bool = True,
        render_preset: RenderPreset = "fast",
        shadows: bool = False,
        max_episode_steps: int = 500,
        terminate_on_success: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        if task not in METAWORLD_TASKS:
            raise ValueError(
                f"Unknown task {task!r}. Available: {list(METAWORLD_TASKS)}."
            )
        super().__init__(
            image_size=image_size,
            render=render,
            depth=depth,
            segmentation=segmentation,
            render_preset=render_preset,
            shadows=shadows,
            max_episode_steps=max_episode_steps,
            terminate_on_success=terminate_on_success,
            device=device,
        )
        import mujoco

        self.task = task
        env_cls = _registry()[1][f"{task}-goal-observable"]
        # The class resets once with seed 0 (restoring numpy's global state).
        env = env_cls(seed=0)
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        # metaworld raises past its own 500-step limit; truncation is ours.
        env.max_path_length = np.iinfo(np.int64).max
        self._mw_env = env
        self.mj_model = env.model
        self.mj_data = env.data

        model = self.mj_model
        cameras = [model.camera(i).name for i in range(model.ncam)]
        if camera not in cameras:
            raise ValueError(
                f"camera={camera!r} is not a camera of the Meta-World scene. "
                f"Available: {cameras}."
            )
        self._camera_name = camera
        self._upright_fixed_cameras()
        mujoco.mj_forward(model, self.mj_data)

        specs = METAWORLD_OBJECTS[task]
        self._object_names = [spec.name for spec in specs]
        self._object_bodies = np.array(
            [_find_body(model, spec.body, task) for spec in specs], dtype=np.int64
        )
        #: Reference albedo (RGB in [0, 1]) of each task object, ``[K, 3]``.
        self.object_colors = np.stack(
            [_reference_color(model, int(body)) for body in self._object_bodies]
        )
        #: Body ids of the gripper (the ``hand`` subtree: hand, claws, pads).
        self.gripper_body_ids = np.array(
            _subtree(model, model.body(_GRIPPER_ROOT).id), dtype=np.int64
        )
        #: metaworld's last raw observation (float64 ``[39]``), what its
        #: scripted policies read.
        self.raw_observation = np.asarray(env._get_obs(), dtype=np.float64)
        #: metaworld's ``info`` of the last step (empty after a reset).
        self.last_info: dict = {}
        self._success = False
        self._build_specs(
            action_low=-1.0,
            action_high=1.0,
            action_dim=4,
            state_dim=int(self.raw_observation.shape[0]),
            num_arms=1,
        )

    def _upright_fixed_cameras(self) -> None:
        # Roll world-fixed cameras whose image "up" points down by 180 degrees
        # about their optical axis: q <- q * (0, 0, 0, 1).
        import mujoco

        model, data = self.mj_model, self.mj_data
        mujoco.mj_kinematics(model, data)
        roll = np.array([0.0, 0.0, 0.0, 1.0])
        for cam in range(model.ncam):
            if model.cam_bodyid[cam] != 0:
                continue
            up = data.cam_xmat[cam].reshape(3, 3)[:, 1]
            if up[2] < 0:
                quat = np.empty(4)
                mujoco.mju_mulQuat(quat, model.cam_quat[cam].copy(), roll)
                model.cam_quat[cam] = quat

    # -- MujocoTaskEnv hooks --------------------------------------------------
    @property
    def camera_name(self) -> str:
        return self._camera_name

    @property
    def instruction(self) -> str:
        return METAWORLD_INSTRUCTIONS[self.task]

    @property
    def object_names(self) -> list[str]:
        return list(self._object_names)

    def _sim_reset(self, rng: np.random.Generator) -> None:
        self._mw_env.seed(int(rng.integers(2**31 - 1)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # gymnasium's passive checks
            obs, _ = self._mw_env.reset()
        self.raw_observation = np.asarray(obs, dtype=np.float64)
        self.last_info = {}
        self._success = False

    def _sim_step(self, action: np.ndarray) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, _, _, _, info = self._mw_env.step(np.asarray(action, dtype=np.float32))
        self.raw_observation = np.asarray(obs, dtype=np.float64)
        self.last_info = dict(info)
        self._success = bool(info["success"])

    def _sim_success(self) -> bool:
        return self._success

    def _sim_state(self) -> np.ndarray:
        return self.raw_observation.astype(np.float32)

    def _sim_eef_pos(self) -> np.ndarray:
        return np.asarray(self._mw_env.tcp_center, dtype=np.float64).reshape(1, 3)

    def _sim_gripper_open(self) -> np.ndarray:
        return np.array([self.raw_observation[3] > GRIPPER_OPEN_THRESHOLD])

    def _sim_object_pos(self) -> np.ndarray:
        return np.asarray(self._mw_env._get_pos_objects(), dtype=np.float64).reshape(-1, 3)

    def _sim_object_ids(self) -> np.ndarray:
        return self._object_bodies.copy()

    def _sim_close(self) -> None:
        env, self._mw_env = getattr(self, "_mw_env", None), None
        if env is not None:
            env.close()
