"""A parallel-jaw gripper written in MuJoCo's spec API, attachable to any wrist.

Robot MJCFs such as the Unitree G1 of ``robosuite-models`` end their arms in a
bare mount body. :func:`attach_parallel_gripper` builds a small gripper
(optionally behind two wrist hinges) as its own :class:`mujoco.MjSpec` and
attaches it to such a body, so that pick-and-place works on any arm.

Geometry, in the frame of the mount (the wrist body moved by ``pos``/``quat``):
the gripper extends along local **+x** (the approach axis), the fingers slide
along local **y** (the closing axis)::

    mount --[wrist_pitch: hinge y]--[wrist_yaw: hinge z]-- palm --+-- finger_l (slide +y)
                                                                  +-- finger_r (slide -y)
                                                      grip_site: between the finger pads

Every name is prefixed (``prefix="left_"`` gives ``left_grip_site``,
``left_wrist_pitch_joint``, ``left_finger_l_joint``, ``left_finger_l_actuator``...).
The fingers are driven by one position actuator per finger with a limited force,
the pads have a high friction, the bodies are gravity compensated. The gripper's
geoms have ``contype = 2, conaffinity = 0``: they touch whatever accepts bit 2
(the scene of :class:`~talker_rl.envs.MJCFTabletopEnv` accepts bits 1, 2 and 4)
but neither the robot (``conaffinity = 0`` there too) nor each other.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["GripperNames", "attach_parallel_gripper", "GRIPPER_OPEN_WIDTH"]

#: Travel of each finger (m): the gap between the pads is ``2 * q``.
GRIPPER_OPEN_WIDTH = 0.045

#: Collision bit of the gripper's geoms (they accept none).
GRIPPER_COLLISION_BIT = 2

_WRIST_DOFS = {"pitch": (0.0, 1.0, 0.0), "yaw": (0.0, 0.0, 1.0), "roll": (1.0, 0.0, 0.0)}


@dataclass(frozen=True)
class GripperNames:
    """Names of the elements of one attached gripper (all prefixed)."""

    #: Root body of the attached subtree (the first wrist link, or the palm).
    root_body: str
    #: The site between the finger pads (the default end-effector site).
    grip_site: str
    #: Hinge joints added in front of the palm, in order (may be empty).
    wrist_joints: tuple[str, ...]
    #: The two finger slide joints.
    finger_joints: tuple[str, str]
    #: The two finger position actuators (targets in metres of travel).
    finger_actuators: tuple[str, str]
    #: The finger bodies (their geoms are the contact surfaces).
    finger_bodies: tuple[str, str]
    #: Wrist-camera name, or ``None`` when no camera was added.
    camera: str | None


def _gripper_spec(
    *,
    wrist_dofs: Sequence[str],
    wrist_range: float,
    camera: bool,
    rgba: Sequence[float],
    degree: bool,
):
    import mujoco

    spec = mujoco.MjSpec()
    # joint ranges are read with the compiler settings of the spec that
    # finally compiles them (the robot's): write them in its unit
    spec.compiler.degree = degree
    if degree:
        wrist_range = float(np.rad2deg(wrist_range))
    collision = dict(contype=GRIPPER_COLLISION_BIT, conaffinity=0)
    parent = spec.worldbody
    wrist_joints = []
    offset = 0.0
    root_name = None
    for dof in wrist_dofs:
        if dof not in _WRIST_DOFS:
            raise ValueError(
                f"wrist_dofs entry {dof!r} is unknown. Available: {sorted(_WRIST_DOFS)}."
            )
        body = parent.add_body(name=f"wrist_{dof}_link", pos=[offset, 0, 0], gravcomp=1.0)
        body.add_joint(
            name=f"wrist_{dof}_joint",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=list(_WRIST_DOFS[dof]),
            range=[-wrist_range, wrist_range],
            armature=0.02,
            damping=0.5,
        )
        # a small knuckle, visual only
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[0.022, 0, 0],
            rgba=list(rgba),
            contype=0,
            conaffinity=0,
            mass=0.05,
        )
        wrist_joints.append(f"wrist_{dof}_joint")
        root_name = root_name or body.name
        parent = body
        offset = 0.02  # the next link sits 2 cm further along the approach axis
    palm = parent.add_body(name="palm", pos=[offset + 0.01, 0, 0], gravcomp=1.0)
    root_name = root_name or palm.name
    palm.add_geom(
        name="palm_geom",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.012, 0.055, 0.02],
        pos=[0.012, 0, 0],
        rgba=list(rgba),
        mass=0.15,
        **collision,
    )
    finger_bodies, finger_joints, actuators = [], [], []
    for side, sign in (("l", 1.0), ("r", -1.0)):
        finger = palm.add_body(name=f"finger_{side}", pos=[0.024, 0, 0], gravcomp=1.0)
        finger.add_joint(
            name=f"finger_{side}_joint",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, sign, 0],
            range=[0.0, GRIPPER_OPEN_WIDTH],
            armature=0.01,
            damping=2.0,
        )
        # the finger: a bar along +x whose inner face sits at y = sign * q
        finger.add_geom(
            name=f"finger_{side}_geom",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.03, 0.005, 0.013],
            pos=[0.03, sign * 0.007, 0],
            rgba=list(rgba),
            mass=0.03,
            friction=[1.5, 0.01, 0.001],
            **collision,
        )
        # a grippy pad on the inner face
        finger.add_geom(
            name=f"finger_{side}_pad",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.022, 0.002, 0.012],
            pos=[0.036, sign * 0.002, 0],
            rgba=[0.15, 0.15, 0.15, 1.0],
            mass=0.005,
            friction=[2.0, 0.02, 0.002],
            condim=4,
            solref=[0.01, 1.0],
            **collision,
        )
        finger_bodies.append(finger.name)
        finger_joints.append(f"finger_{side}_joint")
        actuators.append(f"finger_{side}_actuator")
    palm.add_site(
        name="grip_site",
        pos=[0.024 + 0.04, 0, 0],
        size=[0.006, 0, 0],
        rgba=[1, 0, 0, 0.0],
        group=5,
    )
    for name, joint in zip(actuators, finger_joints):
        spec.add_actuator(
            name=name,
            target=joint,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE,
            gainprm=[800.0] + [0.0] * 9,
            biasprm=[0.0, -800.0, -20.0] + [0.0] * 7,
            ctrlrange=[0.0, GRIPPER_OPEN_WIDTH],
            ctrllimited=1,
            forcerange=[-25.0, 25.0],
            forcelimited=1,
        )
    if camera:
        # looks along the approach axis (MuJoCo cameras look down local -z,
        # y up): local -z -> +x, local y -> +z (the palm's top).
        palm.add_camera(
            name="wrist_camera",
            pos=[-0.01, 0, 0.05],
            xyaxes=[0, -1, 0, 0.35, 0, 0.94],
            fovy=75.0,
        )
    return (
        spec,
        root_name,
        tuple(wrist_joints),
        tuple(finger_joints),
        tuple(actuators),
        tuple(finger_bodies),
    )


def attach_parallel_gripper(
    robot_spec,
    body: str,
    *,
    prefix: str,
    pos: Sequence[float] = (0.0, 0.0, 0.0),
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    wrist_dofs: Sequence[str] = (),
    wrist_range: float = 1.6,
    camera: bool = False,
    rgba: Sequence[float] = (0.25, 0.25, 0.28, 1.0),
) -> GripperNames:
    """Attach a parallel-jaw gripper to ``body`` of ``robot_spec`` (in place).

    Args:
        robot_spec (mujoco.MjSpec): the robot's spec, edited in place.
        body (str): name of the mount body (e.g. a wrist link).

    Keyword Args:
        prefix (str): prepended to every added name, e.g. ``"left_"``.
        pos, quat: pose of the gripper frame in the mount body's frame; the
            gripper approaches along the resulting local +x.
        wrist_dofs (Sequence[str]): hinges added between the mount and the palm,
            in order, from ``"roll"`` (x), ``"pitch"`` (y), ``"yaw"`` (z).
        wrist_range (float): symmetric range of the wrist hinges (rad).
        camera (bool): add a wrist camera ``{prefix}wrist_camera`` on the palm.
        rgba: colour of the gripper's links.

    Returns:
        GripperNames: the (prefixed) names of what was added.

    Raises:
        ValueError: when ``body`` is not a body of the spec (the message lists
            the bodies it has) or a wrist dof is unknown.

    Example:
        >>> import mujoco
        >>> spec = mujoco.MjSpec.from_string(
        ...     '<mujoco><worldbody><body name="hand"/></worldbody></mujoco>')
        >>> names = attach_parallel_gripper(spec, "hand", prefix="left_")
        >>> names.grip_site, spec.compile().nu
        ('left_grip_site', 2)
    """
    mount = robot_spec.body(body)
    if mount is None:
        available = [b.name for b in robot_spec.bodies if b.name]
        raise ValueError(
            f"Gripper mount body {body!r} is not a body of the robot MJCF. "
            f"Available: {available}."
        )
    gripper, root, wrist, fingers, actuators, finger_bodies = _gripper_spec(
        wrist_dofs=tuple(wrist_dofs),
        wrist_range=float(wrist_range),
        camera=camera,
        rgba=rgba,
        degree=bool(robot_spec.compiler.degree),
    )
    frame = mount.add_frame(
        pos=list(np.asarray(pos, dtype=float)), quat=list(np.asarray(quat, dtype=float))
    )
    frame.attach_body(gripper.body(root), prefix, "")
    # The attached actuators/exclude come along with the child spec's body.
    return GripperNames(
        root_body=prefix + root,
        grip_site=prefix + "grip_site",
        wrist_joints=tuple(prefix + j for j in wrist),
        finger_joints=tuple(prefix + j for j in fingers),  # type: ignore[arg-type]
        finger_actuators=tuple(prefix + a for a in actuators),  # type: ignore[arg-type]
        finger_bodies=tuple(prefix + b for b in finger_bodies),  # type: ignore[arg-type]
        camera=(prefix + "wrist_camera") if camera else None,
    )
