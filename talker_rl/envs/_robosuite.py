"""robosuite 1.5 manipulation tasks under the talker_rl key contract.

:class:`RobosuiteEnv` wraps one robosuite single-robot task (``Lift``, the four
single-object ``PickPlace*`` tasks, ``Stack``) with the Panda arm or the
Unitree G1 humanoid of ``robosuite-models``. robosuite only steps the physics:
images, depth, segmentation and the camera matrices come from the shared
:class:`~talker_rl.envs.MujocoTaskEnv` machinery, rendered with
:class:`mujoco.Renderer` straight on robosuite's ``MjModel`` / ``MjData``.
"""
from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import torch

from talker_rl.envs._base import MujocoTaskEnv
from talker_rl.envs._camera import RenderPreset

__all__ = ["ROBOSUITE_TASKS", "ROBOSUITE_ROBOTS", "RobosuiteEnv"]

#: Tasks :class:`RobosuiteEnv` supports (robosuite env names).
ROBOSUITE_TASKS: tuple[str, ...] = (
    "Lift",
    "PickPlaceCan",
    "PickPlaceBread",
    "PickPlaceCereal",
    "PickPlaceMilk",
    "PickPlaceNamed",
    "Stack",
)

#: Robots :class:`RobosuiteEnv` supports. ``G1FixedLowerBody`` and
#: ``G1ArmsOnly`` are the Unitree G1 humanoid of ``robosuite-models`` (legs
#: fixed / removed), two arms with three-finger hands.
ROBOSUITE_ROBOTS: tuple[str, ...] = ("Panda", "G1FixedLowerBody", "G1ArmsOnly")

# PickPlace target compartments of robosuite's goal bin ("bin2"), named as they
# appear from the default "agentview" camera (which faces the robot across the
# table): robosuite's bin index i puts object i in the far (top of the image)
# half when i in {0, 2} and in the left half when i < 2.
_PICK_PLACE = {
    # task: (robosuite object name, bin index, object phrase, compartment phrase)
    "PickPlaceMilk": ("Milk", 0, "milk carton", "top left bin"),
    "PickPlaceBread": ("Bread", 1, "bread", "bottom left bin"),
    "PickPlaceCereal": ("Cereal", 2, "cereal box", "top right bin"),
    "PickPlaceCan": ("Can", 3, "can", "bottom right bin"),
}

# Ready pose of the G1 arms (radians), replacing robosuite-models' default.
_G1_READY_POSE = {"shoulder_pitch_joint": -1.0, "elbow_pitch_joint": 0.9}

# robosuite's PickPlace objects in its own order (its bin index = position here).
_PICK_PLACE_OBJECTS = ("PickPlaceMilk", "PickPlaceBread", "PickPlaceCereal", "PickPlaceCan")

_DEFAULT_MAX_STEPS = {"Lift": 200, "Stack": 300}
_PICK_PLACE_MAX_STEPS = 400


@dataclasses.dataclass(frozen=True)
class _TaskObject:
    """One slot of ``privileged/object_*``: a phrase, a body, and (for the bin
    compartment) a fixed world position that replaces the body position."""

    name: str
    body_id: int
    position: np.ndarray | None = None


def _import_robosuite():
    # robosuite_models registers the G1 / H1 robots with robosuite on import.
    import robosuite

    if importlib.util.find_spec("robosuite_models") is not None:
        import robosuite_models  # noqa: F401
    return robosuite


class RobosuiteEnv(MujocoTaskEnv):
    """A robosuite 1.5 manipulation task with camera geometry and privileged state.

    The robosuite env is built with the ``BASIC`` composite controller (arms:
    ``OSC_POSE`` in delta mode, grippers: position control), no robosuite
    renderer, soft resets (``hard_reset=False``, so the ``MjModel`` that
    talker_rl renders stays the same object for the env's life) and
    ``ignore_done=True`` (termination and truncation are talker_rl's).

    Observation contents (see :class:`~talker_rl.envs.MujocoTaskEnv` for the
    full key list):

    * ``observation/state`` ``[S]``: for each arm in ``robot.arms`` order
      (Panda: ``["right"]``; G1: ``["right", "left"]``), the end-effector
      (grip site) world position (3), its world orientation as a unit
      quaternion ``(w, x, y, z)`` (4, MuJoCo convention) and the gripper joint
      positions (Panda: 2 finger joints; G1 hand: 7 finger joints). Panda:
      ``S = 9``; G1: ``S = 28``.
    * ``robot/eef_pos`` ``[A, 3]``: the grip sites; ``robot/gripper_open``
      ``[A]``: ``True`` unless the last gripper command of that arm asked to
      close (Panda: gripper action > 0; G1: mean of the hand's 7 commands > 0).
      It reflects the command, not the finger positions, which stay apart
      when the gripper closes on an object. ``True`` after a reset.
    * The G1 starts in a ready pose (shoulder pitch -1.0 rad, elbow pitch
      0.9 rad, both arms) with the hands above the table, where ``agentview``
      sees them; robosuite-models' own default holds them under the table top.
    * ``privileged/object_*``, ``object_names``: ``Lift``: ``["red cube"]``;
      ``Stack``: ``["red cube", "green cube"]`` (robosuite's cubeA is red,
      cubeB green); ``PickPlace<Obj>``: the object, then its goal
      compartment, e.g. ``["can", "bottom right bin"]``. The goal bin is one
      body with four compartments: the compartment slot carries the bin's body
      id (its segmentation mask is the whole goal bin, including the
      translucent object ghosts robosuite draws in the compartments) and the
      position of the compartment's floor centre, where robosuite's success
      test wants the object. Compartments are named as seen from
      ``agentview``.
    * ``language_instruction``: ``"pick up the red cube"``,
      ``"stack the red cube on the green cube"``,
      ``"place the can in the bottom right bin"`` (bread: bottom left, cereal
      box: top right, milk carton: top left).
    * ``PickPlaceNamed`` (grounding): robosuite's ``PickPlace`` with all four
      objects in the source bin at random places (``single_object_mode=0``);
      each episode one of them, drawn from the env's rng, is named, e.g.
      ``"place the cereal box in the top right bin"``. Slots: the target, its
      compartment, then the three other objects in robosuite's order (milk
      carton, bread, cereal box, can), ``K = 5``. Look-alikes: the milk carton
      and the cereal box are both boxes, the cereal box and the can are both
      red; the bread has none. Success: the named object alone is in its
      compartment (robosuite's per-object test), the others may stay.
    * ``success``: robosuite's ``_check_success()``.

    The action is robosuite's action vector, in ``[-1, 1]``; :attr:`action_layout`
    maps each part to its slice. Panda (7): ``dpos (3), drot (3)`` of the
    operational-space controller (scaled by 0.05 m and 0.5 rad, in the robot
    base frame, which is the world frame for robosuite's Panda) and the
    gripper (1; -1 opens, +1 closes). ``G1ArmsOnly`` (26): right arm dpos/drot
    (0:6), left arm (6:12), right hand (12:19), left hand (19:26);
    ``G1FixedLowerBody`` (27) adds the torso joint at 12:13 and shifts the
    hands to 13:20 and 20:27. Hand commands: 0 is the open hand, +1 closes.

    Resets draw robosuite's randomness (object placements, joint noise) from
    a generator seeded by the env's own rng, so ``set_seed`` makes the
    sequence of episodes reproducible. What robosuite draws when it builds the
    model (object sizes) uses a fixed seed: every env of a task has the same
    scene.

    Args:
        task (str): one of :data:`ROBOSUITE_TASKS`.

    Keyword Args:
        robot (str): one of :data:`ROBOSUITE_ROBOTS`. Default ``"Panda"``.
        camera (str): evidence camera, a camera of the robosuite model
            (``"agentview"``, ``"frontview"``, ``"birdview"``, ``"sideview"``,
            and for the Panda ``"robot0_robotview"``, ``"robot0_eye_in_hand"``).
            Default ``"agentview"``.
        image_size (int | tuple[int, int]): image height and width. Default 128.
        render (bool): render images. With ``False`` no image key is written
            and no renderer is created (fast expert rollouts). Default True.
        depth (bool): write metric depth. Default True.
        segmentation (bool): write instance segmentation (an extra render
            pass; the oracle detector reads it). Default True.
        render_preset (str): ``"fast"`` or ``"quality"``, see
            :data:`~talker_rl.envs.RENDER_PRESETS`. Default ``"fast"``.
        shadows (bool): render shadows (slow on a CPU rasteriser). Default False.
        max_episode_steps (int | None): truncation horizon; ``None`` picks the
            task's default (Lift 200, Stack 300, PickPlace 400).
        control_freq (int): robosuite control frequency in Hz. Default 20.
        terminate_on_success (bool): end the episode on success. Default True.
        device (torch.device | str | None): device of the output tensors.

    Raises:
        ValueError: for an unknown ``task``, ``robot``, ``camera`` (the
            message lists the available ones) or ``render_preset``.
        ModuleNotFoundError: when robosuite is not installed.

    Examples:
        >>> from talker_rl.envs import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift", image_size=64)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["language_instruction"], list(td["object_names"])
        ('pick up the red cube', ['red cube'])
        >>> td["observation", "image"].shape, env.action_spec.shape
        (torch.Size([3, 64, 64]), torch.Size([7]))
        >>> env.close()
    """

    # robosuite keeps collision geoms in group 0 (flat green/blue robot links,
    # a dark duplicate of each object) and visual meshes in group 1; its own
    # renderer hides group 0, and so do we (RGB, depth and segmentation alike).
    visible_geom_groups = (1, 2)

    def __init__(
        self,
        task: str,
        *,
        robot: str = "Panda",
        camera: str = "agentview",
        image_size: int | tuple[int, int] = 128,
        render: bool = True,
        depth: bool = True,
        segmentation: bool = True,
        render_preset: RenderPreset = "fast",
        shadows: bool = False,
        max_episode_steps: int | None = None,
        control_freq: int = 20,
        terminate_on_success: bool = True,
        device: torch.device | str | None = None,
    ) -> None:
        if task not in ROBOSUITE_TASKS:
            raise ValueError(f"Unknown task {task!r}. Available: {list(ROBOSUITE_TASKS)}.")
        if robot not in ROBOSUITE_ROBOTS:
            raise ValueError(f"Unknown robot {robot!r}. Available: {list(ROBOSUITE_ROBOTS)}.")
        if max_episode_steps is None:
            max_episode_steps = _DEFAULT_MAX_STEPS.get(task, _PICK_PLACE_MAX_STEPS)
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
        self.task = task
        #: The ``PickPlace<Obj>`` task whose object is the target now (``None``
        #: for Lift and Stack); drawn at every reset for ``PickPlaceNamed``.
        self.target_task: str | None = task if task in _PICK_PLACE else None
        if task == "PickPlaceNamed":
            self.target_task = _PICK_PLACE_OBJECTS[0]
        self.robot_name = robot
        self._camera_name = camera
        robosuite = _import_robosuite()
        from robosuite.controllers import load_composite_controller_config

        named = task == "PickPlaceNamed"
        self._env = robosuite.make(
            "PickPlace" if named else task,
            # every object in the source bin; success is judged on the named one
            **({"single_object_mode": 0} if named else {}),
            robots=robot,
            controller_configs=load_composite_controller_config(controller="BASIC", robot=robot),
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            hard_reset=False,
            ignore_done=True,
            reward_shaping=False,
            control_freq=int(control_freq),
            # robosuite draws object sizes (Lift's cube: 2.0-2.2 cm) from env.rng
            # when it builds the model; a fixed build seed makes every env of
            # a task the same scene, and _sim_reset reseeds the episodes.
            seed=0,
        )
        try:
            self._setup()
        except BaseException:
            self._sim_close()
            raise

    def _setup(self) -> None:
        import mujoco

        env = self._env
        self.mj_model = env.sim.model._model
        self.mj_data = env.sim.data._data
        model = self.mj_model
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self._camera_name) < 0:
            available = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(
                f"Unknown camera {self._camera_name!r} for task {self.task!r} with robot "
                f"{self.robot_name!r}. Available: {available}."
            )
        self._robot = env.robots[0]
        if self.robot_name.startswith("G1"):
            self._raise_g1_arms()
        self.arms: list[str] = list(self._robot.arms)
        self._eef_sites = np.array([self._robot.eef_site_id[arm] for arm in self.arms])
        self._gripper_qpos = [
            np.asarray(self._robot._ref_gripper_joint_pos_indexes[arm], dtype=np.int64)
            for arm in self.arms
        ]
        info = self._robot.composite_controller.get_action_info_dict()
        #: Action slice ``(start, stop)`` of each controller part, e.g.
        #: ``{"right": (0, 6), "right_gripper": (6, 7)}`` for the Panda.
        self.action_layout: dict[str, tuple[int, int]] = {
            name: (int(span[0]), int(span[1]))
            for name, span in info.items()
            if name != "Action Dimension"
        }
        self._gripper_slices = [self.action_layout[f"{arm}_gripper"] for arm in self.arms]
        self._gripper_command = np.zeros(len(self.arms))
        #: Body ids of each arm's gripper (its root body and the whole subtree).
        self.gripper_body_ids: list[np.ndarray] = [
            self._subtree(model.body(self._robot.gripper[arm].root_body).id) for arm in self.arms
        ]
        self._objects = self._task_objects()
        low, high = env.action_spec
        state_dim = sum(7 + len(index) for index in self._gripper_qpos)
        self._build_specs(
            action_low=np.asarray(low, dtype=np.float64),
            action_high=np.asarray(high, dtype=np.float64),
            action_dim=int(np.asarray(low).shape[0]),
            state_dim=state_dim,
            num_arms=len(self.arms),
        )

    def _raise_g1_arms(self) -> None:
        # robosuite-models' G1 starts with its hands below the table top, out of
        # sight of every scene camera; start with the upper arms raised forward
        # and the elbows bent, hands ~14 cm above the table at its near edge.
        robot = self._robot
        init_qpos = np.array(robot.init_qpos, dtype=np.float64)
        for index, joint in enumerate(robot.robot_joints):
            for suffix, angle in _G1_READY_POSE.items():
                if joint.endswith(suffix):
                    init_qpos[index] = angle
        robot.init_qpos = init_qpos
        self._env.reset()

    def _subtree(self, root: int) -> np.ndarray:
        model = self.mj_model
        bodies = []
        for body in range(model.nbody):
            walk = body
            while walk > 0 and walk != root:
                walk = int(model.body_parentid[walk])
            if walk == root:
                bodies.append(body)
        return np.asarray(bodies, dtype=np.int64)

    def _task_objects(self) -> list[_TaskObject]:
        env, model = self._env, self.mj_model

        def body(name: str) -> int:
            return int(model.body(name).id)

        if self.task == "Lift":
            return [_TaskObject("red cube", body(env.cube.root_body))]
        if self.task == "Stack":
            return [
                _TaskObject("red cube", body(env.cubeA.root_body)),
                _TaskObject("green cube", body(env.cubeB.root_body)),
            ]
        _, bin_index, obj_phrase, bin_phrase = _PICK_PLACE[self.target_task]
        bin_id = body("bin2")
        slots = [
            _TaskObject(obj_phrase, body(self.target_object.root_body)),
            _TaskObject(bin_phrase, bin_id, self._compartment_centre(bin_id, bin_index)),
        ]
        if self.task == "PickPlaceNamed":
            for other in _PICK_PLACE_OBJECTS:
                if other != self.target_task:
                    name, _, phrase, _ = _PICK_PLACE[other]
                    suite_object = next(obj for obj in env.objects if obj.name == name)
                    slots.append(_TaskObject(phrase, body(suite_object.root_body)))
        return slots

    @property
    def target_object(self):
        """robosuite's ``MujocoObject`` of the PickPlace target (``None`` for Lift, Stack)."""
        if self.target_task is None:
            return None
        name = _PICK_PLACE[self.target_task][0]
        return next(obj for obj in self._env.objects if obj.name == name)

    def _compartment_centre(self, bin_id: int, bin_index: int) -> np.ndarray:
        """Floor centre of compartment ``bin_index`` of the goal bin (robosuite's
        ``target_bin_placements`` in x, y; the top of the bin's floor in z)."""
        model, data = self.mj_model, self.mj_data
        import mujoco

        mujoco.mj_forward(model, data)
        geoms = [
            g
            for g in range(model.ngeom)
            if model.geom_bodyid[g] == bin_id and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
        ]
        floor = max(geoms, key=lambda g: model.geom_size[g][0] * model.geom_size[g][1])
        x, y, _ = self._env.target_bin_placements[bin_index]
        return np.array([x, y, data.geom_xpos[floor][2] + model.geom_size[floor][2]])

    # -- MujocoTaskEnv hooks ------------------------------------------------
    @property
    def camera_name(self) -> str:
        return self._camera_name

    @property
    def instruction(self) -> str:
        if self.task == "Lift":
            return "pick up the red cube"
        if self.task == "Stack":
            return "stack the red cube on the green cube"
        _, _, obj_phrase, bin_phrase = _PICK_PLACE[self.target_task]
        return f"place the {obj_phrase} in the {bin_phrase}"

    @property
    def object_names(self) -> list[str]:
        return [obj.name for obj in self._objects]

    def _geom_instance(self) -> np.ndarray:
        # PickPlace draws a translucent "ghost" of each object at the centre of
        # its goal compartment (robosuite's visual objects): count them as part
        # of the goal bin, so that the compartment centre falls on the bin.
        lut = super()._geom_instance()
        if self.target_task is not None:
            model = self.mj_model
            ghosts = {int(model.body(obj.root_body).id) for obj in self._env.visual_objects}
            bin_id = self._objects[1].body_id
            for geom in range(model.ngeom):
                if int(model.geom_bodyid[geom]) in ghosts:
                    lut[geom] = bin_id
        return lut

    @property
    def robosuite_env(self):
        """The wrapped robosuite env (privileged access for experts and tests)."""
        return self._env

    def _sim_reset(self, rng: np.random.Generator) -> None:
        # robosuite's placement samplers and robot joint noise all hold a
        # reference to env.rng: reseed that generator in place.
        seed = int(rng.integers(2**63 - 1))
        self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        self._env.reset()
        self._gripper_command[:] = 0.0
        if self.task == "PickPlaceNamed":
            self.target_task = _PICK_PLACE_OBJECTS[int(rng.integers(len(_PICK_PLACE_OBJECTS)))]
            self._objects = self._task_objects()

    def _sim_step(self, action: np.ndarray) -> None:
        for arm, (start, stop) in enumerate(self._gripper_slices):
            self._gripper_command[arm] = float(np.mean(action[start:stop]))
        self._env.step(action)

    def _sim_success(self) -> bool:
        success = bool(self._env._check_success())
        if self.task == "PickPlaceNamed":  # robosuite's test updates every object's flag
            return bool(self._env.objects_in_bins[_PICK_PLACE[self.target_task][1]])
        return success

    def _sim_state(self) -> np.ndarray:
        import mujoco

        data = self.mj_data
        parts = []
        quat = np.zeros(4)
        for site, qpos_index in zip(self._eef_sites, self._gripper_qpos):
            mujoco.mju_mat2Quat(quat, data.site_xmat[site])
            parts += [data.site_xpos[site], quat.copy(), data.qpos[qpos_index]]
        return np.concatenate(parts)

    def _sim_eef_pos(self) -> np.ndarray:
        return self.mj_data.site_xpos[self._eef_sites].copy()

    def _sim_gripper_open(self) -> np.ndarray:
        return self._gripper_command <= 0.0

    def _sim_object_pos(self) -> np.ndarray:
        data = self.mj_data
        return np.stack(
            [
                obj.position if obj.position is not None else data.xpos[obj.body_id]
                for obj in self._objects
            ]
        )

    def _sim_object_ids(self) -> np.ndarray:
        return np.array([obj.body_id for obj in self._objects], dtype=np.int64)

    def _sim_close(self) -> None:
        env, self._env = getattr(self, "_env", None), None
        if env is not None:
            env.close()
