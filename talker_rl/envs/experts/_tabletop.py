"""Scripted pick-and-place for :class:`~talker_rl.envs.MJCFTabletopEnv` (the G1 preset).

The expert plans Cartesian waypoints of the grip site (above the object,
descend, close, lift, carry above the bin, lower, open, retreat) and turns each
into joint targets with damped-least-squares inverse kinematics on the MuJoCo
site Jacobian (``mujoco.mj_jacSite``), computed on a scratch ``MjData`` so the
simulation is never disturbed. Its output is the env's normalised action.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from talker_rl import schema
from talker_rl.envs.experts._base import ScriptedExpert

__all__ = ["G1TabletopExpert", "DampedLeastSquaresIK", "top_down_rotation"]


def top_down_rotation(yaw: float) -> np.ndarray:
    """Rotation (columns = gripper axes in the world) of a gripper pointing down.

    The approach axis (gripper x) is world -z; the closing axis (gripper y) is
    world y turned by ``yaw`` about z.
    """
    closing = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    approach = np.array([0.0, 0.0, -1.0])
    return np.stack([approach, closing, np.cross(approach, closing)], axis=1)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _spd_solver(matrix: np.ndarray):
    """``b -> matrix^-1 b`` for a small SPD matrix, with MuJoCo's Cholesky.

    LAPACK's threaded ``gesv`` is orders of magnitude slower than this on tiny
    matrices when the cores are busy.
    """
    import mujoco

    factor = np.ascontiguousarray(matrix, dtype=np.float64).copy()
    mujoco.mju_cholFactor(factor, 1e-12)

    def solve(vector: np.ndarray) -> np.ndarray:
        out = np.zeros(len(vector))
        mujoco.mju_cholSolve(out, factor, np.ascontiguousarray(vector, dtype=np.float64))
        return out

    return solve


class DampedLeastSquaresIK:
    """Position + orientation IK of one arm's end-effector site.

    Solves ``min |J dq - e|^2 + damping^2 |dq|^2`` iteratively, ``e`` the
    stacked position error and the (weighted) errors of the site's x and y
    axes, with a null-space
    pull toward ``rest`` and the joint limits enforced by clipping. Works on its
    own ``MjData`` (a scratch copy), reading the other joints from ``data``.

    Args:
        model: the ``mujoco.MjModel``.
        site_id (int): the end-effector site.
        qpos_adr, dof_adr (np.ndarray): the arm joints' qpos / dof addresses.
        low, high (np.ndarray): the arm joints' ranges.

    Keyword Args:
        damping (float): DLS damping. Default 0.05.
        approach_weight (float): weight (m per unit of axis error) of aligning
            the site's x axis (the gripper's approach axis) with the target's;
            lower than ``closing_weight`` so the grasp may tilt to reach.
        closing_weight (float): weight of aligning the site's y axis (the
            fingers' closing axis).
        rest (np.ndarray | None): null-space target posture.
        rest_gain (float): strength of the null-space pull.

    Example:
        >>> from talker_rl.envs import g1_tabletop
        >>> env = g1_tabletop(render=False); _ = env.reset()
        >>> arm = env.arms[1]
        >>> ik = DampedLeastSquaresIK(env.mj_model, arm.site_id, arm.qpos_adr,
        ...                           arm.dof_adr, arm.low, arm.high)
        >>> goal = env.mj_data.site_xpos[arm.site_id] + [0.0, 0.0, 0.03]
        >>> q = ik.solve(env.mj_data, goal, None, env.mj_data.qpos[arm.qpos_adr])
        >>> bool(np.linalg.norm(ik.site_pos(env.mj_data, q) - goal) < 1e-3)
        True
        >>> env.close()
    """

    def __init__(
        self,
        model,
        site_id: int,
        qpos_adr: np.ndarray,
        dof_adr: np.ndarray,
        low: np.ndarray,
        high: np.ndarray,
        *,
        damping: float = 0.05,
        approach_weight: float = 0.15,
        closing_weight: float = 1.0,
        rest: np.ndarray | None = None,
        rest_gain: float = 0.05,
    ) -> None:
        import mujoco

        self.model = model
        self.scratch = mujoco.MjData(model)
        self.site_id = int(site_id)
        self.qpos_adr = np.asarray(qpos_adr, dtype=int)
        self.dof_adr = np.asarray(dof_adr, dtype=int)
        self.low = np.asarray(low, dtype=float)
        self.high = np.asarray(high, dtype=float)
        self.damping = float(damping)
        self.approach_weight = float(approach_weight)
        self.closing_weight = float(closing_weight)
        self.rest = None if rest is None else np.asarray(rest, dtype=float)
        self.rest_gain = float(rest_gain)
        #: Weighted error norm (m) of the solution last returned by :meth:`solve`.
        self.residual = float("inf")
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _kinematics(self, data, q: np.ndarray) -> None:
        import mujoco

        scratch = self.scratch
        scratch.qpos[:] = data.qpos
        scratch.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, scratch)
        mujoco.mj_comPos(self.model, scratch)

    def site_pos(self, data, q: np.ndarray) -> np.ndarray:
        """World position of the site with the arm at ``q``."""
        self._kinematics(data, q)
        return self.scratch.site_xpos[self.site_id].copy()

    def solve(
        self,
        data,
        target_pos: np.ndarray,
        target_rot: np.ndarray | None,
        q_init: np.ndarray,
        *,
        iterations: int = 30,
        tolerance: float = 5e-4,
    ) -> np.ndarray:
        """Joint positions that bring the site to ``target_pos`` (and ``target_rot``).

        Args:
            data: the live ``MjData`` (other joints are read from it).
            target_pos (np.ndarray): world position ``[3]``.
            target_rot (np.ndarray | None): world rotation ``[3, 3]`` of the
                site, or ``None`` for position only.
            q_init (np.ndarray): the starting joint positions.

        Keyword Args:
            iterations (int): maximum number of DLS iterations.
            tolerance (float): stop when the weighted error norm is below it.
        """
        import mujoco

        q = np.clip(np.asarray(q_init, dtype=float).copy(), self.low, self.high)
        for iteration in range(int(iterations) + 1):
            self._kinematics(data, q)
            scratch = self.scratch
            pos = scratch.site_xpos[self.site_id]
            mujoco.mj_jacSite(self.model, scratch, self._jacp, self._jacr, self.site_id)
            err = [np.asarray(target_pos, dtype=float) - pos]
            jac = [self._jacp[:, self.dof_adr]]
            if target_rot is not None:
                # axis tasks: d(axis)/dt = omega x axis = -[axis]_x J_r qdot
                rot = scratch.site_xmat[self.site_id].reshape(3, 3)
                jacr = self._jacr[:, self.dof_adr]
                for column, weight in ((0, self.approach_weight), (1, self.closing_weight)):
                    axis = rot[:, column]
                    err.append(weight * (target_rot[:, column] - axis))
                    jac.append(-weight * _skew(axis) @ jacr)
            e = np.concatenate(err)
            J = np.concatenate(jac)
            self.residual = float(np.linalg.norm(e))
            if self.residual < tolerance or iteration == iterations:
                break  # the residual is the one of the returned q
            JJt = J @ J.T + self.damping**2 * np.eye(J.shape[0])
            solve = _spd_solver(JJt)
            dq = J.T @ solve(e)
            if self.rest is not None:
                pull = self.rest_gain * (self.rest - q)
                dq += pull - J.T @ solve(J @ pull)
            step = np.abs(dq).max()
            if step > 0.3:
                dq *= 0.3 / step
            q = np.clip(q + dq, self.low, self.high)
        return q


class G1TabletopExpert(ScriptedExpert):
    """Scripted pick-and-place on :class:`~talker_rl.envs.MJCFTabletopEnv` (arms layout).

    Picks the arm whose end-effector is nearest the object and the bin (sum of
    the two horizontal distances), then drives its
    grip site through Cartesian waypoints (gripper pointing down, closing axis
    aligned with the object's yaw): above the object, down to it, close, lift,
    above the bin, down into it, open, up. The place comes from the env's
    ``place_geometry()``: the bin, or on ``"stack-named"`` the top of the
    named base (let go 8 mm above it instead of 3 cm above the bin floor). Each waypoint is approached at most
    ``speed`` metres per step; the joint targets come from
    :class:`DampedLeastSquaresIK`, warm-started from the previous targets. The
    other arm holds its initial pose. Reads privileged state from the env.

    Args:
        env: an :class:`~talker_rl.envs.MJCFTabletopEnv` with the arms layout
            and grippers (e.g. :func:`~talker_rl.envs.g1_tabletop`).

    Keyword Args:
        speed (float): maximal waypoint motion per env step (m). Default 0.02.
        action_key (NestedKey): where to write the action.

    Raises:
        TypeError: when the env does not use the arms layout or an arm has
            no gripper.

    Example:
        >>> from talker_rl.envs import g1_tabletop
        >>> env = g1_tabletop(render=False)
        >>> _ = env.set_seed(0)
        >>> expert = G1TabletopExpert(env)
        >>> rollout = env.rollout(300, policy=expert, break_when_any_done=True)
        >>> bool(rollout["next", "success"].any())
        True
        >>> env.close()
    """

    #: Phases of the state machine, in order.
    PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "open", "retreat")

    def __init__(self, env, *, speed: float = 0.02, action_key=schema.ACTION_KEY) -> None:
        super().__init__(env, action_key=action_key)
        if getattr(env, "layout", None) != "arms" or any(arm.gripper is None for arm in env.arms):
            raise TypeError(
                "G1TabletopExpert needs an MJCFTabletopEnv with arm_joints and a gripper on "
                "every arm (e.g. g1_tabletop())."
            )
        self.speed = float(speed)
        model = env.mj_model
        self._iks = [
            DampedLeastSquaresIK(
                model,
                arm.site_id,
                arm.qpos_adr,
                arm.dof_adr,
                arm.low,
                arm.high,
                rest=env.initial_qpos[arm.qpos_adr],
            )
            for arm in env.arms
        ]
        self.reset()

    # -- helpers -----------------------------------------------------------------
    def _normalise(self, arm, q: np.ndarray) -> np.ndarray:
        return 2.0 * (q - arm.low) / (arm.high - arm.low) - 1.0

    def _object_yaw(self) -> float:
        """Yaw of the object's closing axis, folded to the gripper's natural range."""
        data = self.env.mj_data
        body = int(self.env._sim_object_ids()[0])
        xmat = data.xmat[body].reshape(3, 3)
        yaw = float(np.arctan2(xmat[1, 0], xmat[0, 0]))
        # a cube is symmetric every 90 degrees: pick the grasp nearest yaw 0
        return (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4

    def reset(self) -> None:
        env = self.env
        if env.mj_data is None:
            return
        data = env.mj_data
        self._phase = 0
        self._phase_steps = 0
        objects = env._sim_object_pos()
        eef = env._sim_eef_pos()
        # the arm nearest the object and the receptacle together
        cost = np.linalg.norm(eef[:, :2] - objects[0, :2], axis=1) + np.linalg.norm(
            eef[:, :2] - objects[1, :2], axis=1
        )
        self._arm = int(np.argmin(cost))
        self._q = [data.qpos[arm.qpos_adr].copy() for arm in env.arms]
        self._hold = [q.copy() for q in self._q]
        self._cmd = eef[self._arm].copy()
        self._grip = -1.0
        self._yaw = self._object_yaw()
        self._rot = top_down_rotation(self._yaw)

    def _waypoint(self) -> tuple[np.ndarray, float]:
        """The current phase's grip-site target and gripper command."""
        env = self.env
        phase = self.PHASES[self._phase]
        obj = env._sim_object_pos()[0]
        half = env.object_half_height(0)
        tray = env.place_geometry()
        grasp_z = obj[2] + max(0.0, half - 0.025)
        carry_z = tray["top_z"] + 2 * half + 0.06
        above_bin = np.array([*tray["centre"][:2], carry_z])
        if phase == "approach":
            return np.array([obj[0], obj[1], obj[2] + half + 0.08]), -1.0
        if phase == "descend":
            return np.array([obj[0], obj[1], grasp_z]), -1.0
        if phase == "close":
            return self._cmd, 1.0
        if phase == "lift":
            return np.array([self._cmd[0], self._cmd[1], carry_z]), 1.0
        if phase == "carry":
            return above_bin, 1.0
        if phase == "lower":
            release_z = tray["floor_z"] + half + tray["release_gap"]
            return np.array([*tray["centre"][:2], release_z]), 1.0
        if phase == "open":
            return self._cmd, -1.0
        return np.array([*self._cmd[:2], carry_z + 0.05]), -1.0

    def _advance(self, reached: bool) -> None:
        phase = self.PHASES[self._phase]
        timeouts = {"close": 8, "open": 8}
        limit = timeouts.get(phase)
        done = (
            self._phase_steps >= limit
            if limit is not None
            else (reached or self._phase_steps > 60)
        )
        if done and self._phase < len(self.PHASES) - 1:
            self._phase += 1
            self._phase_steps = 0

    def _cartesian_action(self) -> torch.Tensor:
        """The end-effector step toward the command point and rotation (``arm_control="cartesian"``)."""
        import mujoco

        env, data, k = self.env, self.env.mj_data, self._arm
        arm = env.arms[k]
        action = np.zeros(env.action_spec.shape, dtype=np.float64)
        action[arm.cartesian_slice.start : arm.cartesian_slice.start + 3] = (
            self._cmd - data.site_xpos[arm.site_id]
        ) / env.cartesian_step
        turn = self._rot @ data.site_xmat[arm.site_id].reshape(3, 3).T
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(turn).ravel())
        if quat[0] < 0:  # the shorter way round
            quat = -quat
        rotvec = np.zeros(3)
        mujoco.mju_quat2Vel(rotvec, quat, 1.0)  # axis * angle
        action[arm.cartesian_slice.start + 3 : arm.cartesian_slice.stop] = rotvec / env.rotation_step
        for i, other in enumerate(env.arms):
            if other.cartesian_gripper_index is not None:
                action[other.cartesian_gripper_index] = self._grip if i == k else -1.0
        return torch.as_tensor(np.clip(action, -1.0, 1.0), dtype=torch.float32)

    def act(self, tensordict: TensorDictBase) -> torch.Tensor:
        env = self.env
        data = env.mj_data
        target, grip = self._waypoint()
        delta = target - self._cmd
        dist = float(np.linalg.norm(delta))
        if dist > self.speed:
            delta *= self.speed / dist
        self._cmd = self._cmd + delta
        self._grip = grip
        k = self._arm
        if getattr(env, "arm_control", "joint") == "cartesian":
            eef = env._sim_eef_pos()[k]
            reached = dist <= self.speed and float(np.linalg.norm(eef - target)) < 0.012
            action = self._cartesian_action()
            self._phase_steps += 1
            self._advance(reached)
            return action
        ik = self._iks[k]
        q = ik.solve(data, self._cmd, self._rot, self._q[k])
        residual = ik.residual
        if residual > 0.004:
            # the warm start is trapped (typically at a joint limit): restart
            # from the rest posture and keep the restart if it is much better
            restart = ik.solve(data, self._cmd, self._rot, ik.rest, iterations=60)
            if ik.residual < 0.5 * residual:
                q = restart
        self._q[k] = q
        eef = env._sim_eef_pos()[k]
        reached = dist <= self.speed and float(np.linalg.norm(eef - target)) < 0.012
        self._phase_steps += 1
        self._advance(reached)
        action = np.zeros(env.action_spec.shape, dtype=np.float64)
        for i, other in enumerate(env.arms):
            q = self._q[i] if i == k else self._hold[i]
            action[other.joint_slice] = self._normalise(other, q)
            action[other.gripper_index] = self._grip if i == k else -1.0
        return torch.as_tensor(np.clip(action, -1.0, 1.0), dtype=torch.float32)
