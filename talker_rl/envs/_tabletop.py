"""A tabletop pick-and-place scene composed around any robot MJCF.

:class:`MJCFTabletopEnv` loads a robot MJCF with :class:`mujoco.MjSpec`, fixes
its base in front of a table, attaches a parallel-jaw gripper to each wrist
that needs one (:mod:`talker_rl.envs._mjcf_gripper`), adds lights, a head
camera (optionally wrist cameras) and the task objects, and compiles the whole
scene once. :func:`g1_tabletop` is the preset of the paper's real-robot setup:
the Unitree G1 of ``robosuite-models`` with a head camera, two arms of seven
joints and two grippers.

Two action layouts exist:

* **arms** (``arm_joints`` given, e.g. the G1): for each arm in order, the
  joint-position targets of its joints normalised to ``[-1, 1]`` over the joint
  ranges, then (when the arm has a gripper) one gripper channel, ``-1`` fully
  open and ``+1`` closed. The robot's own actuators are replaced by position
  servos on the arm joints, the robot's bodies are gravity compensated, and
  every other joint (legs, waist, ...) is removed, which holds it at the
  MJCF's reference pose. For the G1: ``[left arm 7, left gripper, right arm 7,
  right gripper]`` = 16.
* **generic** (``arm_joints=None``): one channel per actuator of the robot
  MJCF, in model order, normalised to ``[-1, 1]`` over its ``ctrlrange``, then
  one gripper channel per added gripper. The robot's actuators and joints are
  left as they are (only a free root joint is removed).

In the arms layout, ``arm_control="cartesian"`` replaces each arm's joint
targets by an end-effector step, as robosuite's delta operational-space
controller: per arm ``[dpos 3, drot 3, gripper]`` in ``[-1, 1]``, the grip
site's move in the world frame (``dpos * cartesian_step`` m) and its rotation
(axis-angle ``drot * rotation_step`` rad, world frame), from the site's current
pose; damped-least-squares IK (the G1 expert's ``DampedLeastSquaresIK``,
warm-started at the current joints) turns the target pose into the joint servo
targets. A zero step holds the pose. For the G1: ``[left 7, right 7]`` = 14.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from talker_rl.envs._base import MujocoTaskEnv
from talker_rl.envs._camera import RenderPreset
from talker_rl.envs._mjcf_gripper import (
    GRIPPER_OPEN_WIDTH,
    GripperNames,
    attach_parallel_gripper,
)

__all__ = [
    "MJCFTabletopEnv",
    "g1_tabletop",
    "g1_mjcf_path",
    "TABLETOP_TASKS",
    "TABLETOP_CAMERAS",
    "G1_ARM_JOINTS",
    "ARM_CONTROLS",
]

#: The action spaces of the arms layout: joint targets, or end-effector steps through IK.
ARM_CONTROLS: tuple[str, ...] = ("joint", "cartesian")

#: Tasks: name -> instruction template (``{object}``, ``{receptacle}``).
TABLETOP_TASKS: dict[str, str] = {
    "pick-place": "put the {object} in the {receptacle}",
    "pick-named": "put the {object} in the {receptacle}",
    "stack-named": "put the {object} on the {receptacle}",
}

#: Pickable objects per task: ``(default, minimum)``. ``"pick-place"`` always
#: places two (a cube and a can); ``"pick-named"`` places ``num_objects``.
_TASK_NUM_OBJECTS: dict[str, tuple[int, int]] = {
    "pick-place": (2, 2),
    "pick-named": (3, 3),
    "stack-named": (4, 4),
}
# Half width (m) of the base's top kept clear around a stack-named base.
_BASE_MARGIN = 0.03

#: Pickable shapes; each (colour, shape) pair appears at most once per scene.
_SHAPES: tuple[str, ...] = ("cube", "can")

#: Camera options -> model camera names (wrist cameras need ``wrist_cameras=True``).
TABLETOP_CAMERAS: dict[str, str] = {
    "head": "head_camera",
    "front": "front_camera",
    "left_wrist": "left_wrist_camera",
    "right_wrist": "right_wrist_camera",
}

#: The G1's seven arm joints per side, left arm first. The ``robosuite-models``
#: G1 has five (its ``elbow_roll`` is the wrist roll); the wrist pitch and yaw
#: hinges are added with the gripper, as on the 29-dof G1.
G1_ARM_JOINTS: tuple[tuple[str, ...], tuple[str, ...]] = (
    (
        "l_shoulder_pitch_joint",
        "l_shoulder_roll_joint",
        "l_shoulder_yaw_joint",
        "l_elbow_pitch_joint",
        "l_elbow_roll_joint",
        "left_wrist_pitch_joint",
        "left_wrist_yaw_joint",
    ),
    (
        "r_shoulder_pitch_joint",
        "r_shoulder_roll_joint",
        "r_shoulder_yaw_joint",
        "r_elbow_pitch_joint",
        "r_elbow_roll_joint",
        "right_wrist_pitch_joint",
        "right_wrist_yaw_joint",
    ),
)

#: G1 arm rest pose (rad): grip sites 10 cm above the table at its front
#: corners, (0.22, +-0.30, 0.78), pointing down. Found with the expert's IK.
_G1_REST_POSE: dict[str, float] = {}
for _side, _sign in (("r", 1.0), ("l", -1.0)):
    _arm = "right" if _side == "r" else "left"
    _G1_REST_POSE.update(
        {
            f"{_side}_shoulder_pitch_joint": -0.035,
            f"{_side}_shoulder_roll_joint": -0.725 * _sign,
            f"{_side}_shoulder_yaw_joint": 0.015 * _sign,
            f"{_side}_elbow_pitch_joint": 0.049,
            f"{_side}_elbow_roll_joint": 0.062 * _sign,
            f"{_arm}_wrist_pitch_joint": 0.653,
            f"{_arm}_wrist_yaw_joint": 0.663 * _sign,
        }
    )

# Colours of the pickable objects and the receptacles (names are part of the
# instruction, so they must read as the colour they render).
_OBJECT_COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.1, 0.65, 0.15),
    "yellow": (0.9, 0.8, 0.1),
    "purple": (0.5, 0.15, 0.7),
}
_RECEPTACLE_COLOURS: dict[str, tuple[float, float, float]] = {
    "blue": (0.1, 0.25, 0.85),
    "white": (0.9, 0.9, 0.9),
}
_TABLE_RGBA = (0.55, 0.42, 0.3, 1.0)

# Shapes (metres).
_CUBE_HALF = 0.022
_CAN_RADIUS = 0.022
_CAN_HALF_HEIGHT = 0.03
_BIN_INNER_HALF = 0.065
_BIN_WALL = 0.006
_BIN_HEIGHT = 0.035
_BIN_FLOOR = 0.005
# Collision bits: robot geoms (contype 1) and gripper geoms (contype 2) accept
# nothing (conaffinity 0), so neither collides with itself or the other; scene
# geoms (contype 4) accept all three.
_ROBOT_CONTYPE = 1
_SCENE_COLLISION = dict(contype=4, conaffinity=1 | 2 | 4)


class _LayoutError(ValueError):
    """No placement of the task objects fits the workspace."""


def g1_mjcf_path() -> Path:
    """Path of the Unitree G1 ``robot.xml`` shipped by ``robosuite-models``.

    Found with :mod:`importlib.util` (importing the package would import
    robosuite).

    Raises:
        ModuleNotFoundError: when ``robosuite-models`` is not installed.
    """
    found = importlib.util.find_spec("robosuite_models")
    if found is None or not found.submodule_search_locations:
        raise ModuleNotFoundError(
            "g1_tabletop needs the G1 MJCF of robosuite-models: pip install robosuite-models"
        )
    root = Path(next(iter(found.submodule_search_locations)))
    return root / "assets" / "robots" / "g1" / "robot.xml"


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> list[float]:
    """MuJoCo camera ``xyaxes`` (x right, y up) of a camera at ``pos`` looking at ``target``."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight down: image x = world y
        right = np.array([0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return [*right, *up]


@dataclass
class _Arm:
    """Indices of one arm in the compiled model (arms and generic layouts)."""

    name: str
    site_id: int
    joint_names: tuple[str, ...] = ()
    qpos_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    dof_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    low: np.ndarray = field(default_factory=lambda: np.zeros(0))
    high: np.ndarray = field(default_factory=lambda: np.zeros(0))
    actuators: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    gripper: GripperNames | None = None
    finger_qpos_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    finger_actuators: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    finger_geoms: frozenset = frozenset()
    #: Body ids of the gripper subtree (wrist links, palm, fingers).
    gripper_bodies: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    #: Slice of this arm's joint channels / gripper channel in the action
    #: (with ``arm_control="cartesian"``: in the joint targets the IK writes).
    joint_slice: slice = field(default_factory=lambda: slice(0, 0))
    gripper_index: int | None = None
    #: With ``arm_control="cartesian"``: this arm's ``[dpos, drot]`` channels and gripper channel in the action.
    cartesian_slice: slice = field(default_factory=lambda: slice(0, 0))
    cartesian_gripper_index: int | None = None


class MJCFTabletopEnv(MujocoTaskEnv):
    """Tabletop pick-and-place around any robot MJCF (MuJoCo, unbatched).

    The scene: a floor, a table whose top is at ``table_height``, two lights, a
    ``head`` camera (at ``head_camera[0]`` looking at ``head_camera[1]``), a
    ``front`` camera facing the robot, optional wrist cameras, and the objects
    of the task. The robot's root body is placed at ``base_pos``/``base_quat``
    and its free joint, if any, removed (a fixed base).

    Task ``"pick-place"``: two pickable objects (a cube and a can) and one bin
    (a tray with low walls) are placed at random on the table; their colours
    are drawn from a palette each episode. The instruction is ``"put the
    {object} in the {receptacle}"``, e.g. ``"put the red cube in the blue
    bin"``. Task objects, in slot order: ``[object, receptacle, distractor]``
    (``K = 3``). Success: the object's centre is inside the bin's inner walls
    (xy), its bottom within 1.5 cm of the bin floor, and no finger touches it
    (released).

    Task ``"pick-named"`` (grounding): ``num_objects`` pickable objects
    (default 3) and the bin, with the same instruction and success test. The
    target's colour and shape are drawn each episode; the first distractor has
    the target's shape in another colour, the second the target's colour in
    the other shape, further ones any unused (colour, shape) pair, so only the
    full name ``"{colour} {shape}"`` picks out the target. Slots: ``[target,
    receptacle, distractors...]`` (``K = num_objects + 1``). Objects not used
    by a scene are parked on the floor far outside every camera.

    Task ``"stack-named"`` (grounding): ``num_objects`` pickable objects
    (default 4), no bin; the instruction names the object to move and the
    object to put it on, ``"put the {object} on the {base}"``, e.g. ``"put
    the red cube on the green cube"``. The base has the target's shape in
    another colour; the next two objects are look-alikes, the target's
    colour in the other shape and the base's colour in the other shape;
    further ones any unused pair. Slots ``[target, base, distractors...]``
    (``K = num_objects``). Success: the target's centre is within the base's
    top half width (xy), its bottom within 1 cm of the base's top, released.

    Action (``[-1, 1]`` everywhere), see the module docstring for the two
    layouts. With ``arm_joints`` (the G1): per arm ``[joint targets...,
    gripper]``, joint target ``a`` meaning ``low + (a + 1) / 2 * (high - low)``
    over the joint range, gripper ``-1`` open / ``+1`` closed. Physics runs
    ``round(1 / (control_freq * timestep))`` substeps per env step.

    Observation ``state`` (float32): in the arms layout, per arm the joint
    positions normalised like the action, then the gripper's measured opening
    on the action's scale (``-1`` fully open, ``+1`` closed): for the G1 ``[left
    arm 7, left gripper, right arm 7, right gripper]`` (16), so that feeding
    the state back as the action holds the pose. In the generic layout: every
    hinge/slide joint of the robot (model order) normalised over its range
    (unlimited joints raw), then the gripper openings.

    ``robot/eef_pos`` is the world position of each ``eef_sites`` site (one
    row per arm); ``robot/gripper_open`` is the last commanded gripper channel
    ``<= 0`` (arms without a gripper always report open).

    Physics: ``timestep`` 2 ms, implicit-fast integration, elliptic friction
    cones. The robot does not collide with itself nor with its grippers (the
    convex hulls of neighbouring links overlap in most MJCFs), but both collide
    with the table and the objects. In the arms layout the servos are
    ``kp = 200, kv = 12`` position actuators (force limit 80) on joints given an
    armature of at least 0.05, and the robot is gravity compensated.

    Attributes:
        arms (list): per arm, the indices the layout uses (``site_id``,
            ``qpos_adr``, ``dof_adr``, ``low``/``high`` joint ranges, servo
            ``actuators``, ``joint_slice`` and ``gripper_index`` in the action,
            ``gripper_bodies``: body ids of the gripper subtree).
        layout (str): ``"arms"`` or ``"generic"``.
        initial_qpos (np.ndarray): the reset pose (before ``init_noise``).
        eef_sites (tuple[str, ...]): the end-effector sites, one per arm.

    Args:
        robot_mjcf (str | os.PathLike): path of the robot MJCF.

    Keyword Args:
        task (str): a key of :data:`TABLETOP_TASKS`. Default ``"pick-place"``.
        num_objects (int | None): pickable objects in the scene (``None``: the
            task's default; ``"pick-place"`` only takes 2, ``"pick-named"``
            3 to 8, ``"stack-named"`` 4 to 8, as many as ``workspace`` holds).
        camera (str): the evidence camera, a key of :data:`TABLETOP_CAMERAS`
            (``"left_wrist"``/``"right_wrist"`` need ``wrist_cameras``).
        wrist_cameras (bool): add a camera on each gripper's palm.
        eef_sites (Sequence[str] | None): one site per arm; defaults to the
            added grippers' ``{arm}_grip_site`` (required without grippers).
        arm_joints (Sequence[Sequence[str]] | None): joint names per arm (arms
            layout); ``None`` selects the generic layout.
        arm_names (Sequence[str] | None): arm names, used as gripper prefixes
            (``"left"`` -> ``left_grip_site``). Default ``("left", "right")`` for
            two arms, else ``("arm0", ...)``.
        wrist_bodies (Sequence[str] | None): per arm, the body a gripper is
            attached to (``None``: no gripper is added).
        wrist_pos, wrist_quat: pose of the gripper frame in the wrist body
            (the gripper approaches along its local +x).
        wrist_dofs (Sequence[str]): hinges added in front of each gripper
            (``"roll"``, ``"pitch"``, ``"yaw"``).
        base_pos, base_quat: pose of the robot's root body in the world.
        init_qpos (Mapping[str, float] | None): joint name -> initial position.
        init_noise (float): uniform noise (rad or m) added to the initial arm
            joint positions at reset (arms layout).
        table_height (float): height of the table top (m).
        workspace (tuple): ``((x_min, x_max), (y_min, y_max))`` where object
            centres are drawn.
        head_camera (tuple | None): ``(position, look-at point)`` of the head
            camera; default: 0.45 m above the table, 0.13 m behind the
            workspace, looking at the workspace centre.
        control_freq (float): env steps per second.
        arm_control (str): arms layout only: ``"joint"`` (default: joint
            targets) or ``"cartesian"`` (end-effector steps, see the module
            docstring).
        cartesian_step (float): metres of grip-site motion per unit of
            ``dpos`` (``arm_control="cartesian"``). Default 0.05.
        rotation_step (float): radians of grip-site rotation per unit of
            ``drot`` (``arm_control="cartesian"``). Default 0.5.
        image_size, render, depth, segmentation, render_preset, shadows, max_episode_steps,
        terminate_on_success, device: see :class:`~talker_rl.envs.MujocoTaskEnv`.

    Raises:
        FileNotFoundError: when ``robot_mjcf`` does not exist.
        ValueError: for an unknown ``task`` or ``camera`` (listing the
            available ones), a ``num_objects`` the task does not take or the
            workspace cannot hold, an eef site, joint or body missing from the MJCF
            (listing those it has), inconsistent per-arm arguments, an unknown
            ``arm_control``, ``arm_control="cartesian"`` without ``arm_joints``, or
            a ``cartesian_step`` / ``rotation_step`` that is not positive.

    Example:
        >>> from talker_rl.envs import g1_tabletop
        >>> env = g1_tabletop(image_size=64)
        >>> env.action_spec.shape, env.observation_spec["observation", "state"].shape
        (torch.Size([16]), torch.Size([16]))
        >>> td = env.reset()
        >>> td["robot", "eef_pos"].shape
        torch.Size([2, 3])
        >>> env.close()
    """

    def __init__(
        self,
        robot_mjcf: str | os.PathLike,
        *,
        task: str = "pick-place",
        num_objects: int | None = None,
        camera: str = "head",
        wrist_cameras: bool = False,
        eef_sites: Sequence[str] | None = None,
        arm_joints: Sequence[Sequence[str]] | None = None,
        arm_names: Sequence[str] | None = None,
        wrist_bodies: Sequence[str] | None = None,
        wrist_pos: Sequence[float] = (0.0, 0.0, 0.0),
        wrist_quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        wrist_dofs: Sequence[str] = (),
        base_pos: Sequence[float] = (0.0, 0.0, 0.0),
        base_quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        init_qpos: Mapping[str, float] | None = None,
        init_noise: float = 0.0,
        table_height: float = 0.78,
        workspace: tuple[tuple[float, float], tuple[float, float]] = (
            (0.24, 0.40),
            (-0.26, 0.26),
        ),
        head_camera: tuple[Sequence[float], Sequence[float]] | None = None,
        control_freq: float = 20.0,
        arm_control: str = "joint",
        cartesian_step: float = 0.05,
        rotation_step: float = 0.5,
        image_size: int | tuple[int, int] = 128,
        render: bool = True,
        depth: bool = True,
        segmentation: bool = True,
        render_preset: RenderPreset = "fast",
        shadows: bool = False,
        max_episode_steps: int = 250,
        terminate_on_success: bool = True,
        device=None,
    ) -> None:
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

        path = Path(os.fspath(robot_mjcf)).expanduser()
        if not path.is_file():
            raise FileNotFoundError(
                f"robot_mjcf={str(robot_mjcf)!r} does not exist (resolved to "
                f"{str(path.resolve())!r}). Pass the path of a robot MJCF (.xml) file."
            )
        if task not in TABLETOP_TASKS:
            raise ValueError(f"Unknown task {task!r}. Available: {sorted(TABLETOP_TASKS)}.")
        available_cameras = ["head", "front"] + (
            ["left_wrist", "right_wrist"] if wrist_cameras else []
        )
        if camera not in TABLETOP_CAMERAS or camera not in available_cameras:
            hint = (
                ""
                if camera not in TABLETOP_CAMERAS
                else " (wrist cameras need wrist_cameras=True)"
            )
            raise ValueError(f"Unknown camera {camera!r}{hint}. Available: {available_cameras}.")
        if float(control_freq) <= 0:
            raise ValueError(f"control_freq must be > 0, got {control_freq}.")
        if arm_control not in ARM_CONTROLS:
            raise ValueError(f"Unknown arm_control {arm_control!r}. Available: {list(ARM_CONTROLS)}.")
        if arm_control == "cartesian" and arm_joints is None:
            raise ValueError(
                "arm_control='cartesian' drives the arm joints through IK: pass arm_joints (the arms layout), "
                "or use arm_control='joint' with the generic layout."
            )
        if not (float(cartesian_step) > 0 and float(rotation_step) > 0):
            raise ValueError(
                f"cartesian_step and rotation_step must be > 0, got {cartesian_step} and {rotation_step}."
            )
        self.arm_control = arm_control
        self.cartesian_step = float(cartesian_step)
        self.rotation_step = float(rotation_step)
        default_count, min_count = _TASK_NUM_OBJECTS[task]
        if num_objects is None:
            num_objects = default_count
        max_count = default_count if task == "pick-place" else len(_SHAPES) * len(_OBJECT_COLOURS)
        if isinstance(num_objects, bool) or not isinstance(num_objects, (int, np.integer)):
            raise TypeError(f"num_objects must be an int, got {type(num_objects).__name__}.")
        if not min_count <= int(num_objects) <= max_count:
            raise ValueError(
                f"num_objects={num_objects} is out of range for task={task!r}: it takes "
                f"{min_count} to {max_count} objects (each colour and shape pair at most once); "
                f"pass num_objects in [{min_count}, {max_count}]."
            )
        self.num_objects = int(num_objects)
        # bodies per shape: enough for any scene the task draws
        per_shape = 1 if task == "pick-place" else min(self.num_objects, len(_OBJECT_COLOURS))
        self._pool = {
            shape: [shape if i == 0 else f"{shape}_{i}" for i in range(per_shape)]
            for shape in _SHAPES
        }
        self._pickables = [name for names in self._pool.values() for name in names]
        self.task = task
        self.robot_mjcf = path
        self._camera_option = camera
        self.table_height = float(table_height)
        self.workspace = tuple(tuple(float(v) for v in axis) for axis in workspace)
        self.init_noise = float(init_noise)

        robot = mujoco.MjSpec.from_file(str(path))
        num_arms = self._count_arms(arm_joints, wrist_bodies, eef_sites)
        if arm_names is None:
            arm_names = (
                ("left", "right") if num_arms == 2 else tuple(f"arm{i}" for i in range(num_arms))
            )
        arm_names = tuple(str(n) for n in arm_names)
        if len(arm_names) != num_arms:
            raise ValueError(f"arm_names must name {num_arms} arms, got {list(arm_names)}.")
        if wrist_cameras and wrist_bodies is None:
            raise ValueError(
                "wrist_cameras=True needs grippers: pass wrist_bodies (the cameras sit on "
                "the grippers)."
            )
        if wrist_cameras and camera.endswith("_wrist") and camera.split("_")[0] not in arm_names:
            raise ValueError(
                f"camera={camera!r} needs an arm named {camera.split('_')[0]!r}; "
                f"arms: {list(arm_names)}."
            )

        # -- the robot: fixed base, grippers, actuation -------------------------
        for joint in list(robot.joints):
            if joint.type == mujoco.mjtJoint.mjJNT_FREE:
                joint.delete()
        # No robot self-collision (convex hulls of neighbouring links overlap).
        # Collision geoms of bodies that also have a visible visual-only geom
        # move to group 3, hidden by the renderer: same picture, half the
        # triangles for MJCFs (like the G1) that draw each link twice.
        visual_bodies = {
            geom.parent.name
            for geom in robot.geoms
            if not (geom.contype or geom.conaffinity) and geom.group <= 2
        }
        for geom in robot.geoms:
            if geom.contype or geom.conaffinity:
                geom.contype, geom.conaffinity = _ROBOT_CONTYPE, 0
                if geom.parent.name and geom.parent.name in visual_bodies:
                    geom.group = 3
        grippers: list[GripperNames | None] = [None] * num_arms
        if wrist_bodies is not None:
            for i, body in enumerate(wrist_bodies):
                grippers[i] = attach_parallel_gripper(
                    robot,
                    body,
                    prefix=f"{arm_names[i]}_",
                    pos=wrist_pos,
                    quat=wrist_quat,
                    wrist_dofs=wrist_dofs,
                    camera=wrist_cameras,
                )
        gripper_joints = {j for g in grippers if g is not None for j in (*g.finger_joints,)}
        self.layout = "arms" if arm_joints is not None else "generic"
        if arm_joints is not None:
            arm_joints = tuple(tuple(str(j) for j in joints) for joints in arm_joints)
            self._setup_arm_actuation(robot, arm_joints, gripper_joints)

        # -- the scene ------------------------------------------------------------
        scene = self._scene_spec(head_camera)
        # The attached robot's angles are read in the scene's unit: use the
        # robot's (the scene itself writes no angles but fovy, always degrees).
        scene.compiler.degree = robot.compiler.degree
        frame = scene.worldbody.add_frame(
            pos=[float(v) for v in base_pos], quat=[float(v) for v in base_quat]
        )
        scene.attach(robot, prefix="", frame=frame)
        self.mj_model = scene.compile()
        self.mj_data = mujoco.MjData(self.mj_model)
        model = self.mj_model
        self._substeps = max(1, int(round(1.0 / (float(control_freq) * model.opt.timestep))))
        self.control_freq = float(control_freq)

        # -- indices ----------------------------------------------------------------
        if eef_sites is None:
            if any(g is None for g in grippers):
                raise ValueError(
                    "eef_sites is required when no gripper is added (wrist_bodies=None); "
                    f"sites of the MJCF: {self._site_names()}."
                )
            eef_sites = [g.grip_site for g in grippers]  # type: ignore[union-attr]
        eef_sites = [str(s) for s in eef_sites]
        if len(eef_sites) != num_arms:
            raise ValueError(
                f"eef_sites must name one site per arm ({num_arms}), got {eef_sites}."
            )
        self.eef_sites = tuple(eef_sites)
        self.arms: list[_Arm] = []
        for i, site in enumerate(eef_sites):
            site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
            if site_id < 0:
                raise ValueError(
                    f"eef_sites entry {site!r} is not a site of the model. "
                    f"Available: {self._site_names()}."
                )
            self.arms.append(_Arm(name=arm_names[i], site_id=site_id, gripper=grippers[i]))
        self._index_grippers()
        if self.layout == "arms":
            action_dim = self._index_arm_layout(arm_joints, init_qpos or {})
            if self.arm_control == "cartesian":
                action_dim = self._index_cartesian_layout()
        else:
            action_dim = self._index_generic_layout(init_qpos or {})
        self._grip_cmd = np.full(num_arms, -1.0)

        # task objects
        self._objects = {name: model.body(name).id for name in (*self._pickables, "bin")}
        self._object_geoms = {
            name: [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
            for name, body in self._objects.items()
        }
        self._free_qpos = {
            name: int(model.jnt_qposadr[model.body_jntadr[self._objects[name]]])
            for name in self._pickables
        }
        self._free_dof = {
            name: int(model.jnt_dofadr[model.body_jntadr[self._objects[name]]])
            for name in self._pickables
        }
        self._slots = ["cube", "bin", "can"]
        self._names = ["red cube", "blue bin", "green can"]
        self._instruction = TABLETOP_TASKS[task].format(
            object=self._names[0], receptacle=self._names[1]
        )
        try:
            self._sim_reset(np.random.default_rng(0))
        except _LayoutError as err:
            raise ValueError(
                f"num_objects={self.num_objects} does not fit workspace={self.workspace} of "
                f"task={task!r} ({err}): the bin and {self.num_objects} objects with grasping "
                "clearance need more room; pass a smaller num_objects or a larger workspace."
            ) from None
        self._build_specs(
            action_low=-1.0,
            action_high=1.0,
            action_dim=action_dim,
            state_dim=int(self._sim_state().shape[0]),
            num_arms=num_arms,
        )

    # -- construction helpers ---------------------------------------------------
    @staticmethod
    def _count_arms(arm_joints, wrist_bodies, eef_sites) -> int:
        counts = {
            name: len(value)
            for name, value in (
                ("arm_joints", arm_joints),
                ("wrist_bodies", wrist_bodies),
                ("eef_sites", eef_sites),
            )
            if value is not None
        }
        if not counts:
            raise ValueError(
                "Give at least one of arm_joints, wrist_bodies or eef_sites to say where "
                "the arms are."
            )
        if len(set(counts.values())) > 1:
            raise ValueError(
                "arm_joints, wrist_bodies and eef_sites must have one entry per arm, "
                f"got {counts}."
            )
        num = next(iter(counts.values()))
        if num < 1:
            raise ValueError(f"At least one arm is needed, got {counts}.")
        return num

    def _site_names(self) -> list[str]:
        model = self.mj_model
        return [model.site(i).name for i in range(model.nsite)]

    @staticmethod
    def _setup_arm_actuation(robot, arm_joints, gripper_joints) -> None:
        """Arms layout: position servos on the arm joints, every other joint removed."""
        import mujoco

        joints = {j.name: j for j in robot.joints}
        wanted = [j for arm in arm_joints for j in arm]
        missing = [j for j in wanted if j not in joints]
        if missing:
            raise ValueError(
                f"arm_joints {missing} are not joints of the robot MJCF. "
                f"Available: {sorted(joints)}."
            )
        for name in wanted:
            joint = joints[name]
            if joint.type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
                raise ValueError(f"arm joint {name!r} must be a hinge or slide joint.")
            if not joint.range[0] < joint.range[1]:
                raise ValueError(f"arm joint {name!r} needs a range (got {list(joint.range)}).")
        for actuator in list(robot.actuators):
            if actuator.target not in gripper_joints:
                actuator.delete()
        held = [n for n in joints if n not in wanted and n not in gripper_joints]
        for sensor in list(robot.sensors):
            if sensor.objname in held:  # e.g. joint-position sensors of the legs
                sensor.delete()
        for name in held:
            joints[name].delete()
        for name in wanted:
            joint = joints[name]
            # ctrlrange is not converted by the compiler, joint ranges are
            limits = np.asarray(joint.range, dtype=float)
            if robot.compiler.degree and joint.type == mujoco.mjtJoint.mjJNT_HINGE:
                limits = np.deg2rad(limits)
            joint.armature = max(float(joint.armature), 0.05)
            joint.frictionloss = 0.0
            joint.damping = 0.0
            robot.add_actuator(
                name=f"{name}_servo",
                target=name,
                trntype=mujoco.mjtTrn.mjTRN_JOINT,
                gaintype=mujoco.mjtGain.mjGAIN_FIXED,
                biastype=mujoco.mjtBias.mjBIAS_AFFINE,
                gainprm=[200.0] + [0.0] * 9,
                biasprm=[0.0, -200.0, -12.0] + [0.0] * 7,
                ctrlrange=list(limits),
                ctrllimited=1,
                forcerange=[-80.0, 80.0],
                forcelimited=1,
            )
        # the servos hold against gravity without a steady-state error
        for body in robot.bodies:
            body.gravcomp = 1.0

    def _scene_spec(self, head_camera):
        import mujoco

        scene = mujoco.MjSpec()
        scene.modelname = "tabletop"
        scene.option.timestep = 0.002
        scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        scene.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        scene.option.noslip_iterations = 3
        scene.visual.global_.offwidth = 640
        scene.visual.global_.offheight = 480
        scene.visual.headlight.ambient = [0.35, 0.35, 0.35]
        scene.visual.headlight.diffuse = [0.4, 0.4, 0.4]
        world = scene.worldbody
        collision = _SCENE_COLLISION
        world.add_light(
            pos=[0.3, 0.0, 2.5], dir=[0.0, 0.0, -1.0], diffuse=[0.6, 0.6, 0.6], castshadow=False
        )
        world.add_light(
            pos=[1.2, 0.8, 2.0], dir=[-0.5, -0.3, -0.8], diffuse=[0.3, 0.3, 0.3], castshadow=False
        )
        world.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[3, 3, 0.05],
            rgba=[0.35, 0.37, 0.4, 1],
            **collision,
        )
        h = self.table_height
        (x_min, x_max), (y_min, y_max) = self.workspace
        table_x = (0.5 * (x_min + x_max), 0.5 * (x_max - x_min) + 0.14)
        table = world.add_body(name="table", pos=[table_x[0] + 0.06, 0.0, h])
        table.add_geom(
            name="table_top",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[table_x[1] + 0.06, max(abs(y_min), abs(y_max)) + 0.2, 0.02],
            pos=[0, 0, -0.02],
            rgba=list(_TABLE_RGBA),
            **collision,
        )
        for sx in (-1, 1):
            for sy in (-1, 1):
                table.add_geom(
                    type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                    size=[0.02, 0.5 * (h - 0.04), 0],
                    pos=[
                        sx * table_x[1],
                        sy * (max(abs(y_min), abs(y_max)) + 0.15),
                        -0.04 - 0.5 * (h - 0.04),
                    ],
                    rgba=[0.3, 0.25, 0.2, 1],
                    contype=0,
                    conaffinity=0,
                )
        # cameras
        if head_camera is None:
            head_camera = ((x_min - 0.13, 0.0, h + 0.45), (0.5 * (x_min + x_max), 0.0, h))
        pos, target = (np.asarray(v, dtype=float) for v in head_camera)
        world.add_camera(
            name="head_camera", pos=list(pos), xyaxes=_look_at_xyaxes(pos, target), fovy=78.0
        )
        front = np.array([table_x[0] + 0.9, 0.0, h + 0.55])
        world.add_camera(
            name="front_camera",
            pos=list(front),
            xyaxes=_look_at_xyaxes(front, [0.15, 0.0, h + 0.1]),
            fovy=55.0,
        )
        # objects: free bodies placed at reset
        kinds = {
            "cube": (mujoco.mjtGeom.mjGEOM_BOX, [_CUBE_HALF] * 3),
            "can": (mujoco.mjtGeom.mjGEOM_CYLINDER, [_CAN_RADIUS, _CAN_HALF_HEIGHT, 0]),
        }
        for name in self._pickables:
            kind, size = kinds[self._shape_of(name)]
            body = world.add_body(name=name, pos=[0.3, 0.0, h + 0.1])
            body.add_freejoint(name=f"{name}_joint")
            body.add_geom(
                name=f"{name}_geom",
                type=kind,
                size=size,
                rgba=[0.5, 0.5, 0.5, 1],
                density=600.0,
                friction=[1.0, 0.01, 0.001],
                condim=4,
                **collision,
            )
        # the bin: a static tray whose body origin is its centre (mid-height)
        tray = world.add_body(name="bin", pos=[0.3, 0.0, h + 0.5 * _BIN_HEIGHT])
        outer = _BIN_INNER_HALF + _BIN_WALL
        tray.add_geom(
            name="bin_floor",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[outer, outer, 0.5 * _BIN_FLOOR],
            pos=[0, 0, -0.5 * _BIN_HEIGHT + 0.5 * _BIN_FLOOR],
            rgba=[0.5, 0.5, 0.5, 1],
            **collision,
        )
        for axis in (0, 1):
            for sign in (-1, 1):
                size = [outer, outer, 0.5 * _BIN_HEIGHT]
                size[axis] = 0.5 * _BIN_WALL
                wall_pos = [0.0, 0.0, 0.0]
                wall_pos[axis] = sign * (_BIN_INNER_HALF + 0.5 * _BIN_WALL)
                tray.add_geom(
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=size,
                    pos=wall_pos,
                    rgba=[0.5, 0.5, 0.5, 1],
                    **collision,
                )
        return scene

    def _index_grippers(self) -> None:
        model = self.mj_model
        for arm in self.arms:
            if arm.gripper is None:
                continue
            arm.finger_qpos_adr = np.array(
                [model.jnt_qposadr[model.joint(j).id] for j in arm.gripper.finger_joints]
            )
            arm.finger_actuators = np.array(
                [model.actuator(a).id for a in arm.gripper.finger_actuators]
            )
            fingers = {model.body(b).id for b in arm.gripper.finger_bodies}
            arm.finger_geoms = frozenset(
                g for g in range(model.ngeom) if model.geom_bodyid[g] in fingers
            )
            root = model.body(arm.gripper.root_body).id
            bodies = [b for b in range(model.nbody) if self._is_descendant(b, root)]
            arm.gripper_bodies = np.array(bodies, dtype=np.int64)

    def _is_descendant(self, body: int, root: int) -> bool:
        parent = self.mj_model.body_parentid
        while body > 0:
            if body == root:
                return True
            body = int(parent[body])
        return False

    def _index_arm_layout(self, arm_joints, init_qpos) -> int:
        model = self.mj_model
        offset = 0
        self.initial_qpos = self._initial_qpos(init_qpos)
        for arm, joints in zip(self.arms, arm_joints):
            ids = np.array([model.joint(j).id for j in joints])
            arm.joint_names = tuple(joints)
            arm.qpos_adr = model.jnt_qposadr[ids].astype(int)
            arm.dof_adr = model.jnt_dofadr[ids].astype(int)
            arm.low = model.jnt_range[ids, 0].copy()
            arm.high = model.jnt_range[ids, 1].copy()
            arm.actuators = np.array([model.actuator(f"{j}_servo").id for j in joints])
            arm.joint_slice = slice(offset, offset + len(joints))
            offset += len(joints)
            if arm.gripper is not None:
                arm.gripper_index = offset
                offset += 1
        return offset

    def _index_cartesian_layout(self) -> int:
        """Per arm ``[dpos 3, drot 3(, gripper)]`` channels; the IK solver of each arm."""
        from talker_rl.envs.experts._tabletop import DampedLeastSquaresIK

        offset = 0
        self._joint_action_dim = max(
            max(arm.joint_slice.stop, -1 if arm.gripper_index is None else arm.gripper_index + 1) for arm in self.arms
        )
        self._iks = []
        for arm in self.arms:
            arm.cartesian_slice = slice(offset, offset + 6)
            offset += 6
            if arm.gripper is not None:
                arm.cartesian_gripper_index = offset
                offset += 1
            self._iks.append(
                DampedLeastSquaresIK(
                    self.mj_model, arm.site_id, arm.qpos_adr, arm.dof_adr, arm.low, arm.high,
                    rest=self.initial_qpos[arm.qpos_adr],
                )
            )
        return offset

    def joint_action(self, action: np.ndarray) -> np.ndarray:
        """The joint-layout action (normalised joint targets, grippers) of a Cartesian one.

        Per arm: the target pose is the grip site's current pose moved by
        ``dpos * cartesian_step`` and rotated by ``drot * rotation_step``
        (world frame); IK from the current joints gives the joint targets.
        The identity with ``arm_control="joint"``.
        """
        if self.arm_control != "cartesian":
            return np.asarray(action, dtype=np.float64)
        import mujoco

        data = self.mj_data
        out = np.zeros(self._joint_action_dim)
        for arm, ik in zip(self.arms, self._iks):
            step = np.clip(np.asarray(action[arm.cartesian_slice], dtype=np.float64), -1.0, 1.0)
            pos = data.site_xpos[arm.site_id] + step[:3] * self.cartesian_step
            angle = float(np.linalg.norm(step[3:]))
            quat = np.array([1.0, 0.0, 0.0, 0.0])
            if angle > 0:
                mujoco.mju_axisAngle2Quat(quat, step[3:] / angle, angle * self.rotation_step)
            turn = np.zeros(9)
            mujoco.mju_quat2Mat(turn, quat)
            rot = turn.reshape(3, 3) @ data.site_xmat[arm.site_id].reshape(3, 3)
            q_now = data.qpos[arm.qpos_adr].copy()
            q = ik.solve(data, pos, rot, q_now)
            out[arm.joint_slice] = 2.0 * (q - arm.low) / (arm.high - arm.low) - 1.0
            if arm.gripper_index is not None:
                out[arm.gripper_index] = float(np.clip(action[arm.cartesian_gripper_index], -1.0, 1.0))
        return out

    def _index_generic_layout(self, init_qpos) -> int:
        import mujoco

        model = self.mj_model
        self.initial_qpos = self._initial_qpos(init_qpos)
        finger = {int(a) for arm in self.arms for a in arm.finger_actuators}
        self._generic_actuators = np.array(
            [a for a in range(model.nu) if a not in finger], dtype=int
        )
        ranges = model.actuator_ctrlrange[self._generic_actuators]
        limited = model.actuator_ctrllimited[self._generic_actuators].astype(bool)
        if not limited.all():
            bad = [model.actuator(int(a)).name for a in self._generic_actuators[~limited]]
            raise ValueError(
                f"The generic action layout normalises ctrlrange, but actuators {bad} have none. "
                "Give them a ctrlrange in the MJCF or use arm_joints."
            )
        self._generic_low, self._generic_high = ranges[:, 0].copy(), ranges[:, 1].copy()
        gripper_joints = {
            int(model.jnt_qposadr[model.joint(j).id])
            for arm in self.arms
            if arm.gripper
            for j in arm.gripper.finger_joints
        }
        joints = [
            j
            for j in range(model.njnt)
            if model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)
            and int(model.jnt_qposadr[j]) not in gripper_joints
            and model.jnt_bodyid[j]
            not in {model.body(n).id for n in (*self._pickables, "bin")}
        ]
        self._generic_joint_qpos = model.jnt_qposadr[joints].astype(int)
        rng = model.jnt_range[joints]
        lim = model.jnt_limited[joints].astype(bool) & (rng[:, 0] < rng[:, 1])
        self._generic_joint_low = np.where(lim, rng[:, 0], -1.0)
        self._generic_joint_high = np.where(lim, rng[:, 1], 1.0)
        offset = len(self._generic_actuators)
        for arm in self.arms:
            if arm.gripper is not None:
                arm.gripper_index = offset
                offset += 1
        return offset

    def _initial_qpos(self, init_qpos: Mapping[str, float]) -> np.ndarray:
        model = self.mj_model
        qpos = model.qpos0.copy()
        names = [model.joint(j).name for j in range(model.njnt)]
        for name, value in init_qpos.items():
            if name not in names:
                raise ValueError(
                    f"init_qpos names joint {name!r}, not in the model. Available: {names}."
                )
            qpos[model.jnt_qposadr[model.joint(name).id]] = float(value)
        for arm in self.arms:
            if arm.gripper is not None:
                for j in arm.gripper.finger_joints:
                    qpos[model.jnt_qposadr[model.joint(j).id]] = GRIPPER_OPEN_WIDTH
        return qpos

    # -- MujocoTaskEnv hooks ------------------------------------------------------
    @property
    def camera_name(self) -> str:
        return TABLETOP_CAMERAS[self._camera_option]

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def object_names(self) -> list[str]:
        return list(self._names)

    @property
    def num_arms(self) -> int:
        return len(self.arms)

    def _sim_reset(self, rng: np.random.Generator) -> None:
        import mujoco

        model, data = self.mj_model, self.mj_data
        mujoco.mj_resetData(model, data)
        data.qpos[:] = self.initial_qpos
        if self.layout == "arms":
            for arm in self.arms:
                noise = rng.uniform(-self.init_noise, self.init_noise, size=len(arm.qpos_adr))
                data.qpos[arm.qpos_adr] = np.clip(
                    self.initial_qpos[arm.qpos_adr] + noise, arm.low, arm.high
                )
                data.ctrl[arm.actuators] = data.qpos[arm.qpos_adr]
        else:
            mujoco.mj_forward(model, data)
            data.ctrl[self._generic_actuators] = self._generic_hold_ctrl()
        self._grip_cmd[:] = -1.0
        for arm in self.arms:
            if arm.gripper is not None:
                data.ctrl[arm.finger_actuators] = GRIPPER_OPEN_WIDTH

        # scene: the (colour, shape) of each object, colours, placements
        # (the draws keep the order of the first "pick-place" release: same seeds, same scenes)
        looks = self._draw_looks(rng)
        bin_colour = list(_RECEPTACLE_COLOURS)[int(rng.integers(len(_RECEPTACLE_COLOURS)))]
        model.geom_rgba[self._object_geoms["bin"]] = [*_RECEPTACLE_COLOURS[bin_colour], 1.0]
        used = {shape: 0 for shape in _SHAPES}
        bodies = []
        for colour, shape in looks:
            body = self._pool[shape][used[shape]]
            used[shape] += 1
            bodies.append(body)
            model.geom_rgba[self._object_geoms[body]] = [*_OBJECT_COLOURS[colour], 1.0]
        names = [f"{colour} {shape}" for colour, shape in looks]
        h = self.table_height
        if self.task == "stack-named":
            self._slots, self._names = bodies, names
            target_xy, base_xy, others_xy = self._sample_layout(
                rng, len(bodies) - 2, receptacle_margin=_BASE_MARGIN
            )
            placed = dict(zip(bodies, [target_xy, base_xy, *others_xy]))
            # the bin is not part of this task: parked far outside every camera
            model.body_pos[self._objects["bin"]] = [-6.0, -6.0, 0.5 * _BIN_HEIGHT]
        else:
            self._slots = [bodies[0], "bin", *bodies[1:]]
            self._names = [names[0], f"{bin_colour} bin", *names[1:]]
            target_xy, bin_xy, others_xy = self._sample_layout(rng, len(bodies) - 1)
            model.body_pos[self._objects["bin"]] = [*bin_xy, h + 0.5 * _BIN_HEIGHT]
            placed = dict(zip(bodies, [target_xy, *others_xy]))
        self._instruction = TABLETOP_TASKS[self.task].format(
            object=self._names[0], receptacle=self._names[1]
        )
        for k, name in enumerate(self._pickables):
            half = self._half_height(name)
            if name in placed:
                xy, z = placed[name], h + half
                yaw = rng.uniform(-0.5, 0.5) if self._shape_of(name) == "cube" else 0.0
            else:  # parked on the floor, far outside every camera
                xy, z, yaw = np.array([6.0 + 0.2 * k, 6.0]), half, 0.0
            adr = self._free_qpos[name]
            data.qpos[adr : adr + 7] = [*xy, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            data.qvel[self._free_dof[name] : self._free_dof[name] + 6] = 0.0
        mujoco.mj_forward(model, data)

    @staticmethod
    def _shape_of(body: str) -> str:
        return body.split("_")[0]

    def _half_height(self, body: str) -> float:
        return _CUBE_HALF if self._shape_of(body) == "cube" else _CAN_HALF_HEIGHT

    def _draw_looks(self, rng: np.random.Generator) -> list[tuple[str, str]]:
        """``(colour, shape)`` of each pickable object, target first, all distinct.

        ``"pick-place"``: a cube and a can in two colours (target shape drawn).
        ``"pick-named"``: the target, then a look-alike of the same shape, a
        look-alike of the same colour, then unused pairs drawn at random.
        """
        shape, other = _SHAPES if rng.random() < 0.5 else _SHAPES[::-1]
        colours = [str(c) for c in rng.permutation(list(_OBJECT_COLOURS))]
        if self.task == "pick-place":
            return [(colours[0], shape), (colours[1], other)]
        looks = [(colours[0], shape), (colours[1], shape), (colours[0], other)]
        if self.task == "stack-named":  # the base's look-alike in colour, too
            looks.append((colours[1], other))
        rest = [(c, s) for c in colours for s in _SHAPES if (c, s) not in looks]
        order = rng.permutation(len(rest))
        looks += [rest[i] for i in order[: self.num_objects - len(looks)]]
        return looks

    def _sample_layout(
        self, rng: np.random.Generator, num_distractors: int = 1, *, receptacle_margin=None
    ):
        """Object, receptacle (bin or stack base) and distractor centres (xy) on the table.

        With two arms the object and the bin are drawn on the same side (the
        half of the table nearer one arm) so that one arm can reach both.
        Distractors keep 12 cm from the target (the open gripper spans ~6 cm
        either side of it), clear of the bin walls, and 7 cm from each other.

        ``receptacle_margin`` is the receptacle's half width (default: the
        bin's); a stack base keeps the distractors 12 cm away like the target.

        Raises:
            _LayoutError: when no layout is found in 1000 draws.
        """
        (x_min, x_max), (y_min, y_max) = self.workspace
        bin_margin = _BIN_INNER_HALF + _BIN_WALL if receptacle_margin is None else receptacle_margin
        clear = bin_margin + 0.04 if receptacle_margin is None else 0.12
        side = 1.0 if rng.random() < 0.5 else -1.0
        y_mid = 0.5 * (y_min + y_max)
        for _ in range(1000):
            if self.num_arms == 2:
                lo, hi = (y_mid, y_max) if side > 0 else (y_min, y_mid)
                obj = np.array([rng.uniform(x_min, x_max), rng.uniform(lo, hi)])
                tray = np.array(
                    [
                        rng.uniform(x_min + 0.02, x_max - 0.02),
                        (
                            rng.uniform(y_mid - 0.04, y_max - bin_margin + 0.04)
                            if side > 0
                            else rng.uniform(y_min + bin_margin - 0.04, y_mid + 0.04)
                        ),
                    ]
                )
            else:
                obj = np.array([rng.uniform(x_min, x_max), rng.uniform(y_min, y_max)])
                tray = np.array([rng.uniform(x_min, x_max), rng.uniform(y_min, y_max)])
            first = np.array([rng.uniform(x_min, x_max), rng.uniform(y_min, y_max)])
            # the open gripper spans ~6 cm either side of the object: keep the
            # bin's walls and the distractors out of its way
            if not (
                np.abs(obj - tray).max() > bin_margin + 0.075
                and np.abs(first - tray).max() > clear
                and np.linalg.norm(obj - first) > 0.12
            ):
                continue
            others: list[np.ndarray] = [first]
            for _ in range(50 * num_distractors):
                if len(others) == num_distractors:
                    break
                other = np.array([rng.uniform(x_min, x_max), rng.uniform(y_min, y_max)])
                if (
                    np.abs(other - tray).max() > clear
                    and np.linalg.norm(obj - other) > 0.12
                    and all(np.linalg.norm(other - o) > 0.07 for o in others)
                ):
                    others.append(other)
            others = others[:num_distractors] if num_distractors else []
            if len(others) == num_distractors:
                return obj, tray, others
        raise _LayoutError(
            f"Could not place the task objects in workspace={self.workspace}: it is too "
            f"small for the receptacle and {num_distractors + 1} objects; widen it."
        )

    def _generic_hold_ctrl(self) -> np.ndarray:
        """Controls holding the initial pose (joint servos), else the ctrlrange centre."""
        model, data = self.mj_model, self.mj_data
        ctrl = 0.5 * (self._generic_low + self._generic_high)
        for k, a in enumerate(self._generic_actuators):
            if model.actuator_trntype[a] == 0 and model.actuator_biastype[a] != 0:  # a joint servo
                ctrl[k] = data.qpos[model.jnt_qposadr[model.actuator_trnid[a, 0]]]
        return np.clip(ctrl, self._generic_low, self._generic_high)

    def _sim_step(self, action: np.ndarray) -> None:
        import mujoco

        model, data = self.mj_model, self.mj_data
        action = self.joint_action(action)
        if self.layout == "arms":
            for arm in self.arms:
                a = action[arm.joint_slice]
                data.ctrl[arm.actuators] = arm.low + 0.5 * (a + 1.0) * (arm.high - arm.low)
        else:
            a = action[: len(self._generic_actuators)]
            data.ctrl[self._generic_actuators] = self._generic_low + 0.5 * (a + 1.0) * (
                self._generic_high - self._generic_low
            )
        for i, arm in enumerate(self.arms):
            if arm.gripper_index is not None:
                g = float(action[arm.gripper_index])
                self._grip_cmd[i] = g
                data.ctrl[arm.finger_actuators] = GRIPPER_OPEN_WIDTH * 0.5 * (1.0 - g)
        mujoco.mj_step(model, data, nstep=self._substeps)

    def _gripper_state(self, arm: _Arm) -> float:
        if arm.gripper is None:
            return -1.0
        travel = float(np.mean(self.mj_data.qpos[arm.finger_qpos_adr]))
        return float(np.clip(1.0 - 2.0 * travel / GRIPPER_OPEN_WIDTH, -1.0, 1.0))

    def _sim_state(self) -> np.ndarray:
        qpos = self.mj_data.qpos
        parts = []
        if self.layout == "arms":
            for arm in self.arms:
                parts.append(2.0 * (qpos[arm.qpos_adr] - arm.low) / (arm.high - arm.low) - 1.0)
                if arm.gripper is not None:
                    parts.append([self._gripper_state(arm)])
        else:
            q = qpos[self._generic_joint_qpos]
            parts.append(
                2.0
                * (q - self._generic_joint_low)
                / (self._generic_joint_high - self._generic_joint_low)
                - 1.0
            )
            parts.append(
                [self._gripper_state(arm) for arm in self.arms if arm.gripper is not None]
            )
        return np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts]).astype(
            np.float32
        )

    def _sim_eef_pos(self) -> np.ndarray:
        return self.mj_data.site_xpos[[arm.site_id for arm in self.arms]].copy()

    def _sim_gripper_open(self) -> np.ndarray:
        return np.array(
            [arm.gripper is None or self._grip_cmd[i] <= 0 for i, arm in enumerate(self.arms)]
        )

    def _sim_object_pos(self) -> np.ndarray:
        return self.mj_data.xpos[[self._objects[s] for s in self._slots]].copy()

    def _sim_object_ids(self) -> np.ndarray:
        return np.array([self._objects[s] for s in self._slots], dtype=np.int64)

    # -- task ------------------------------------------------------------------------
    def fingers_touch(self, slot: int = 0) -> bool:
        """Whether any finger of any gripper touches task object ``slot``."""
        data = self.mj_data
        geoms = set(self._object_geoms[self._slots[slot]])
        fingers = set().union(*(arm.finger_geoms for arm in self.arms))
        for c in data.contact[: data.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in geoms and g2 in fingers) or (g2 in geoms and g1 in fingers):
                return True
        return False

    def object_half_height(self, slot: int = 0) -> float:
        """Half height (m) of the pickable object in ``slot``."""
        return self._half_height(self._slots[slot])

    def bin_geometry(self) -> dict[str, float | np.ndarray]:
        """The bin's centre, inner half-width, floor-top height and wall-top height."""
        centre = self.mj_data.xpos[self._objects["bin"]].copy()
        return {
            "centre": centre,
            "inner_half": _BIN_INNER_HALF,
            "floor_z": float(centre[2] - 0.5 * _BIN_HEIGHT + _BIN_FLOOR),
            "top_z": float(centre[2] + 0.5 * _BIN_HEIGHT),
        }

    def place_geometry(self) -> dict[str, float | np.ndarray]:
        """Where the task puts the target: :meth:`bin_geometry`, or for ``"stack-named"``
        the base's top (``centre``, ``inner_half`` its half width, ``floor_z`` =
        ``top_z`` its top height) and ``release_gap``, the height (m) above
        ``floor_z`` at which an expert lets go of the target's bottom."""
        if self.task != "stack-named":
            return {**self.bin_geometry(), "release_gap": 0.03}
        centre = self.mj_data.xpos[self._objects[self._slots[1]]].copy()
        top = float(centre[2] + self.object_half_height(1))
        half = _CUBE_HALF if self._shape_of(self._slots[1]) == "cube" else _CAN_RADIUS
        return {"centre": centre, "inner_half": half, "floor_z": top, "top_z": top,
                "release_gap": 0.008}

    def _sim_success(self) -> bool:
        pos = self.mj_data.xpos[self._objects[self._slots[0]]]
        if self.task == "stack-named":
            base = self.place_geometry()
            on = bool(np.linalg.norm(pos[:2] - base["centre"][:2]) < base["inner_half"])
            bottom = pos[2] - self.object_half_height(0)
            return on and abs(bottom - base["top_z"]) < 0.01 and not self.fingers_touch(0)
        tray = self.bin_geometry()
        inside = bool(np.all(np.abs(pos[:2] - tray["centre"][:2]) < tray["inner_half"]))
        bottom = pos[2] - self.object_half_height(0)
        resting = abs(bottom - tray["floor_z"]) < 0.015
        return inside and resting and not self.fingers_touch(0)


def g1_tabletop(**kwargs) -> MJCFTabletopEnv:
    """The Unitree G1 (``robosuite-models``) at the table: head camera, 16-dim actions.

    With ``arm_control="cartesian"`` (env names ``"g1-tabletop-cartesian:TASK"``) the
    action is 14-dim instead: per arm ``[dpos 3, drot 3, gripper]``, end-effector steps
    through IK (see the module docstring).

    Action ``[left arm 7, left gripper, right arm 7, right gripper]``: joint
    targets normalised over the joint ranges (:data:`G1_ARM_JOINTS`: shoulder
    pitch/roll/yaw, elbow pitch, wrist roll (``elbow_roll``), wrist pitch and
    yaw), gripper ``-1`` open / ``+1`` closed. Legs and waist are held at the
    standing pose, the base is fixed at the origin facing +x, the table is in
    front. Keyword arguments override the G1 defaults and go to
    :class:`MJCFTabletopEnv`.

    Raises:
        ModuleNotFoundError: when ``robosuite-models`` is not installed.

    Examples:
        >>> env = g1_tabletop(render=False)
        >>> env.rollout(3)["next", "success"].shape
        torch.Size([3, 1])
        >>> env.close()

        A grounding task: the target shares its shape with one object and its
        colour with another.

        >>> env = g1_tabletop(task="pick-named", render=False)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["language_instruction"], list(td["object_names"])
        ('put the purple can in the blue bin', ['purple can', 'blue bin', 'red can', 'purple cube'])
        >>> env.close()
    """
    defaults = dict(
        arm_joints=G1_ARM_JOINTS,
        arm_names=("left", "right"),
        wrist_bodies=("l_elbow_roll_link", "r_elbow_roll_link"),
        wrist_pos=(0.12, 0.0, 0.0),
        # pitched 0.9 rad down: the wrist-pitch range then covers a top-down
        # grasp with the forearm level or raised (the elbow barely extends)
        wrist_quat=(float(np.cos(0.45)), 0.0, float(np.sin(0.45)), 0.0),
        wrist_dofs=("pitch", "yaw"),
        table_height=0.68,
        workspace=((0.23, 0.33), (-0.26, 0.26)),
        # in front of the G1's face, looking down at the table
        head_camera=((0.1, 0.0, 1.2), (0.3, 0.0, 0.68)),
        init_qpos=_G1_REST_POSE,
        init_noise=0.03,
    )
    defaults.update(kwargs)
    return MJCFTabletopEnv(g1_mjcf_path(), **defaults)
