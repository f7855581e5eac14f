"""Scripted pick-and-place expert for :class:`~talker_rl.envs.RobosuiteEnv`."""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from talker_rl import schema
from talker_rl.envs.experts._base import ScriptedExpert

__all__ = ["RobosuiteExpert"]

# Phases of the state machine, in order. "lift" goes back to "approach" when
# the object is not in the hand any more (a missed or slipped grasp).
_APPROACH, _DESCEND, _GRASP, _LIFT, _CARRY, _LOWER, _RELEASE, _RETREAT = range(8)

def _wrap(angle: float, period: float) -> float:
    """``angle`` wrapped into ``[-period / 2, period / 2)``."""
    return (angle + period / 2.0) % period - period / 2.0


def _quat_of(matrix: np.ndarray) -> np.ndarray:
    import mujoco

    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(matrix, dtype=np.float64).reshape(9))
    return quat


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame axis-angle ``[3]`` taking quaternion ``current`` to ``target``."""
    import mujoco

    inverse = np.zeros(4)
    error = np.zeros(4)
    mujoco.mju_negQuat(inverse, current)
    mujoco.mju_mulQuat(error, target, inverse)
    if error[0] < 0:
        error = -error
    velocity = np.zeros(3)
    mujoco.mju_quat2Vel(velocity, error, 1.0)
    return velocity


class RobosuiteExpert(ScriptedExpert):
    """Phase state machine for Lift, the PickPlace tasks and Stack with the Panda.

    Phases: approach (grip site above the object, fingers turned to close
    across the object's narrowest horizontal side), descend, grasp (close for
    ``grasp_steps``), lift, carry above the target (Lift: straight up),
    lower, release (open for ``release_steps``) and retreat upwards. A grasp
    that misses or slips (object more than 5 cm from the grip site while
    lifting or carrying) restarts from the approach. Targets for PickPlace: the
    centre of the goal compartment; for Stack: the top of the green cube. On
    ``PickPlaceNamed`` the object to move is re-read from the env
    (``env.target_object``) at every new episode; the other objects are left
    where they are.

    Control is proportional on the grip-site position error (``position_gain``
    times the error in metres, clipped to the action box) and on the
    orientation error to the start orientation turned about the vertical
    (``rotation_gain``); the gripper is -1 (open) or +1 (close). The expert
    reads the simulator directly (privileged), never the images.

    Args:
        env (RobosuiteEnv): the env to drive; its robot must be ``"Panda"``.

    Keyword Args:
        position_gain (float): action per metre of position error. Default 10.
        rotation_gain (float): action per radian of orientation error. Default 2.
        hover (float): approach height above the grasp point (m). Default 0.1.
        grasp_steps (int): steps the gripper closes before lifting. Default 12.
        release_steps (int): steps the gripper opens before retreating. Default 8.
        yaw (str): how the hand turns before grasping: ``"align"`` (default:
            fingers across the narrowest horizontal side, a turn of up to
            +-90 degrees), ``"nearest"`` (the same, but for square footprints
            the smaller of the two quarter-turn choices, at most +-45 degrees)
            or ``"none"`` (keep the start orientation: no yaw commands; the
            Lift cube, 4-4.4 cm wide, fits the 8 cm open gripper at any yaw).
        descend_tol (float): the descent ends (and the grasp starts) within this
            distance of the grasp point (m). Default 0.006.
        action_key (NestedKey): where to write the action. Default ``"action"``.

    Raises:
        ValueError: when ``env`` runs another robot than the Panda (the G1
            hands have 7 finger commands and no scripted grasp).

    Examples:
        >>> from talker_rl.envs import RobosuiteEnv
        >>> from talker_rl.envs.experts import RobosuiteExpert
        >>> env = RobosuiteEnv("Lift", render=False)
        >>> _ = env.set_seed(0)
        >>> rollout = env.rollout(200, policy=RobosuiteExpert(env))
        >>> bool(rollout["next", "success"].any())
        True
        >>> env.close()
    """

    def __init__(
        self,
        env,
        *,
        position_gain: float = 10.0,
        rotation_gain: float = 2.0,
        hover: float = 0.1,
        grasp_steps: int = 12,
        release_steps: int = 8,
        yaw: str = "align",
        descend_tol: float = 0.006,
        action_key=schema.ACTION_KEY,
    ) -> None:
        if yaw not in ("align", "nearest", "none"):
            raise ValueError(f"yaw must be 'align', 'nearest' or 'none', got {yaw!r}.")
        if getattr(env, "robot_name", None) != "Panda":
            raise ValueError(
                f"RobosuiteExpert drives robot='Panda' only, got robot="
                f"{getattr(env, 'robot_name', None)!r}. Build the env with RobosuiteEnv(task, "
                "robot='Panda')."
            )
        super().__init__(env, action_key=action_key)
        self.yaw = yaw
        self.descend_tol = float(descend_tol)
        self.position_gain = float(position_gain)
        self.rotation_gain = float(rotation_gain)
        self.hover = float(hover)
        self.grasp_steps = int(grasp_steps)
        self.release_steps = int(release_steps)
        suite = env.robosuite_env
        model = env.mj_model
        self._arm_slice = slice(*env.action_layout["right"])
        self._gripper_index = env.action_layout["right_gripper"][0]
        self._eef_site = suite.robots[0].eef_site_id["right"]
        prefix = suite.robots[0].gripper["right"].naming_prefix
        self._fingers = (
            model.body(f"{prefix}leftfinger").id,
            model.body(f"{prefix}rightfinger").id,
        )
        if env.task == "Lift":
            self._object = suite.cube
        elif env.task == "Stack":
            self._object = suite.cubeA
            self._base = suite.cubeB
        else:  # PickPlace: the target may change every episode (PickPlaceNamed)
            self._object = env.target_object
        self._base_xy = np.asarray(suite.robots[0].base_pos[:2], dtype=np.float64)
        self._source_bin = None
        if env.task.startswith("PickPlace"):
            half = np.asarray(suite.bin_size[:2]) / 2.0
            self._source_bin = (suite.bin1_pos[:2] - half, suite.bin1_pos[:2] + half)
        self.reset()

    # -- state machine -----------------------------------------------------
    def reset(self) -> None:
        if self.env.target_object is not None:
            self._object = self.env.target_object
        model = self.env.mj_model
        self._object_body = model.body(self._object.root_body).id
        self._object_geom = model.geom(self._object.contact_geoms[0]).id
        self.phase = _APPROACH
        self._phase_steps = 0
        self._target_quat: np.ndarray | None = None
        self._grasp_z = 0.0
        self._hang = 0.0
        self._last_eef: np.ndarray | None = None
        self._stalled = 0

    def _set_phase(self, phase: int) -> None:
        self.phase = phase
        self._phase_steps = 0
        self._stalled = 0

    def _box(self, data) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre ``[3]``, axes (columns, ``[3, 3]``) and half sizes ``[3]`` of
        the object's contact geom's bounding box, in world coordinates."""
        model = self.env.mj_model
        geom = self._object_geom
        frame = data.geom_xmat[geom].reshape(3, 3)
        aabb = model.geom_aabb[geom]
        return data.geom_xpos[geom] + frame @ aabb[:3], frame, aabb[3:].copy()

    def _grip_target_quat(self, data) -> np.ndarray:
        """Start orientation turned about world z so that the fingers close
        across the object's narrowest horizontal side.

        Square footprints (and the can) leave a quarter-turn choice: the one
        that keeps the hand, which is long along the finger axis, furthest from
        the walls of the PickPlace source bin is taken.
        """
        import mujoco

        fingers = data.xpos[self._fingers[0]] - data.xpos[self._fingers[1]]
        finger_yaw = np.arctan2(fingers[1], fingers[0])
        centre, frame, half = self._box(data)
        horizontal = np.argsort(-np.abs(frame[2]))[1:]  # the two most horizontal axes
        sizes = half[horizontal]
        axis = frame[:, horizontal[int(np.argmin(sizes))]]
        object_yaw = np.arctan2(axis[1], axis[0])
        candidates = [_wrap(object_yaw - finger_yaw, np.pi)]
        if max(sizes) < 1.25 * min(sizes):
            candidates.append(_wrap(object_yaw + np.pi / 2 - finger_yaw, np.pi))
        if self.yaw == "none":
            yaw = 0.0
        elif self.yaw == "nearest":
            yaw = min(candidates, key=abs)
        else:
            yaw = max(candidates, key=lambda c: self._wall_clearance(centre, finger_yaw + c))
        turn = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, turn, _quat_of(data.site_xmat[self._eef_site]))
        return quat

    def _wall_clearance(self, centre: np.ndarray, finger_yaw: float) -> float:
        """Distance from the hand's ends (10 cm either side along the finger
        axis) to the nearest wall of the source bin (infinite without bins)."""
        if self._source_bin is None:
            return np.inf
        low, high = self._source_bin
        direction = np.array([np.cos(finger_yaw), np.sin(finger_yaw)])
        ends = centre[:2] + np.outer([-0.1, 0.1], direction)
        return float(np.min(np.concatenate([ends - low, high - ends])))

    def _object_extent(self, data) -> tuple[float, float]:
        """World z of the bottom and the top of the object's bounding box."""
        centre, frame, half = self._box(data)
        reach = float(np.abs(frame[2]) @ half)
        return float(centre[2]) - reach, float(centre[2]) + reach

    def _goal(self, data, eef: np.ndarray, obj: np.ndarray) -> tuple[np.ndarray, float, float]:
        """Grip-site goal xy (compensating the object's offset in the hand), carry
        height and place height for the current task."""
        offset = eef[:2] - obj[:2]
        task = self.env.task
        if task == "Lift":
            return eef[:2].copy(), self._grasp_z + 0.15, self._grasp_z + 0.15
        if task == "Stack":
            base = self.env.mj_data.xpos[self.env.mj_model.body(self._base.root_body).id]
            base_top = float(base[2] + self._base.top_offset[2])
            place = base_top + self._hang + 0.01
            return base[:2] + offset, place + 0.05, place
        compartment = self.env._sim_object_pos()[1]
        floor = float(compartment[2])
        # aim 3 cm (of the compartment's +-10 x +-12 cm) towards the robot:
        # the far compartments are at the edge of the Panda's reach
        toward_base = self._base_xy - compartment[:2]
        goal = compartment[:2] + np.clip(toward_base, -0.03, 0.03)
        # clear the bin walls (about 8 cm above the floor) with 4 cm to spare
        carry = floor + 0.12 + self._hang
        return goal + offset, carry, floor + self._hang + 0.02

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        env = self.env
        data = env.mj_data
        eef = data.site_xpos[self._eef_site].copy()
        obj = data.xpos[self._object_body].copy()
        if self._target_quat is None:
            self._target_quat = self._grip_target_quat(data)
        bottom, top = self._object_extent(data)
        # grip near the top of tall objects so the palm stays clear of them
        grasp_z = max(float(obj[2]), top - 0.03)
        self._phase_steps += 1
        # steps in a row the grip site moved less than 1 mm (reach limit, contact)
        moved = np.linalg.norm(eef - self._last_eef) if self._last_eef is not None else 1.0
        self._stalled = self._stalled + 1 if moved < 1e-3 else 0
        self._last_eef = eef
        close = False
        phase = self.phase
        if phase in (_APPROACH, _DESCEND):
            target = np.array([obj[0], obj[1], grasp_z + (self.hover if phase == _APPROACH else 0.0)])
            error = target - eef
            rot_error = np.linalg.norm(
                _rotation_error(self._target_quat, _quat_of(data.site_xmat[self._eef_site]))
            )
            if phase == _APPROACH and (
                (np.linalg.norm(error[:2]) < 0.01 and abs(error[2]) < 0.02 and rot_error < 0.1)
                or self._phase_steps > 80
            ):
                self._set_phase(_DESCEND)
            elif phase == _DESCEND and (
                np.linalg.norm(error) < self.descend_tol or self._stalled >= 5 or self._phase_steps > 40
            ):
                self._grasp_z = grasp_z
                self._hang = grasp_z - bottom
                self._set_phase(_GRASP)
                self._hold = eef.copy()
        elif phase == _GRASP:
            target, close = self._hold, True
            if self._phase_steps >= self.grasp_steps:
                self._set_phase(_LIFT)
        else:
            goal_xy, carry_z, place_z = self._goal(data, eef, obj)
            close = phase in (_LIFT, _CARRY, _LOWER)
            if close and np.linalg.norm(obj - eef) > 0.05 + abs(grasp_z - float(obj[2])):
                # lost the object: start over
                self._set_phase(_APPROACH)
                close = False
                target = np.array([obj[0], obj[1], grasp_z + self.hover])
            elif phase == _LIFT:
                target = np.array([eef[0], eef[1], carry_z])
                if abs(carry_z - eef[2]) < 0.02:
                    self._set_phase(_CARRY)
            elif phase == _CARRY:
                target = np.array([goal_xy[0], goal_xy[1], carry_z])
                if np.linalg.norm(target - eef) < 0.015 or self._stalled >= 5:
                    self._set_phase(_LOWER)
            elif phase == _LOWER:
                target = np.array([goal_xy[0], goal_xy[1], place_z])
                if np.linalg.norm(target - eef) < 0.008 or self._stalled >= 5:
                    self._set_phase(_RELEASE)
                    self._hold = eef.copy()
            elif phase == _RELEASE:
                target = self._hold
                if self._phase_steps >= self.release_steps:
                    self._set_phase(_RETREAT)
            else:
                target = np.array([eef[0], eef[1], carry_z + 0.05])
        return self._action(data, target - eef, close)

    def _action(self, data, position_error: np.ndarray, close: bool) -> torch.Tensor:
        env = self.env
        action = np.zeros(env.action_spec.shape)
        rotation = _rotation_error(self._target_quat, _quat_of(data.site_xmat[self._eef_site]))
        arm = np.concatenate(
            [
                self.position_gain * position_error,
                self.rotation_gain * rotation,
            ]
        )
        action[self._arm_slice] = np.clip(arm, -1.0, 1.0)
        action[self._gripper_index] = 1.0 if close else -1.0
        return torch.as_tensor(action, dtype=torch.float32)
