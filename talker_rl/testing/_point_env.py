"""A tiny MuJoCo scene with the full key contract, for fast tests of transforms."""
from __future__ import annotations

import numpy as np
import torch

from talker_rl.envs._base import MujocoTaskEnv
from talker_rl.envs.experts._base import ScriptedExpert

__all__ = ["PointTabletopEnv", "PointTabletopExpert", "FaultyPointEnv"]

_XML = """
<mujoco model="point_tabletop">
  <option timestep="0.01"/>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <camera name="front" pos="0 -0.9 0.9" xyaxes="1 0 0 0 0.707 0.707" fovy="50"/>
    <geom name="table" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02" rgba="0.6 0.6 0.6 1"/>
    <body name="gripper" mocap="true" pos="0 0 0.3">
      <geom name="gripper_geom" type="sphere" size="0.03" rgba="0.1 0.1 0.9 1" contype="0" conaffinity="0"/>
      <site name="grip_site" size="0.005"/>
    </body>
    <body name="cube" pos="0.1 0.1 0.03">
      <geom name="cube_geom" type="box" size="0.03 0.03 0.03" rgba="0.9 0.1 0.1 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


POINT_TASKS = ("reach",)


class PointTabletopEnv(MujocoTaskEnv):
    """A mocap "gripper" sphere that moves by ``action[:3] * 0.05`` m per step
    over a table with one red cube; ``action[3] > 0`` closes the gripper.
    Success when the gripper is within 3 cm of the cube. Physics-free (mocap
    only), so it runs at thousands of steps per second; made for tests.
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        import mujoco

        self.mj_model = mujoco.MjModel.from_xml_string(_XML)
        self.mj_data = mujoco.MjData(self.mj_model)
        self._cube = self.mj_model.body("cube").id
        self._closed = False
        self._build_specs(action_low=-1.0, action_high=1.0, action_dim=4, state_dim=4, num_arms=1)

    camera_name = "front"
    instruction = "pick up the red cube"
    object_names = ["red cube"]

    def _forward(self) -> None:
        import mujoco

        mujoco.mj_forward(self.mj_model, self.mj_data)

    def _sim_reset(self, rng: np.random.Generator) -> None:
        self.mj_data.mocap_pos[0] = [*rng.uniform(-0.2, 0.2, size=2), 0.3]
        self.mj_model.body_pos[self._cube] = [*rng.uniform(-0.25, 0.25, size=2), 0.03]
        self._closed = False
        self._forward()

    def _sim_step(self, action: np.ndarray) -> None:
        pos = self.mj_data.mocap_pos[0] + 0.05 * action[:3]
        self.mj_data.mocap_pos[0] = np.clip(pos, [-0.5, -0.5, 0.03], [0.5, 0.5, 0.6])
        self._closed = bool(action[3] > 0)
        self._forward()

    def _sim_success(self) -> bool:
        return bool(np.linalg.norm(self._sim_eef_pos()[0] - self._sim_object_pos()[0]) < 0.03)

    def _sim_state(self) -> np.ndarray:
        return np.append(self.mj_data.mocap_pos[0], float(self._closed))

    def _sim_eef_pos(self) -> np.ndarray:
        return self.mj_data.mocap_pos[:1].copy()

    def _sim_gripper_open(self) -> np.ndarray:
        return np.array([not self._closed])

    def _sim_object_pos(self) -> np.ndarray:
        return self.mj_data.xpos[[self._cube]].copy()

    def _sim_object_ids(self) -> np.ndarray:
        return np.array([self._cube])


class PointTabletopExpert(ScriptedExpert):
    """Moves the point gripper straight to the cube (success within ~10 steps)."""

    def reset(self) -> None:
        pass

    def act(self, tensordict) -> torch.Tensor:
        error = self.env._sim_object_pos()[0] - self.env._sim_eef_pos()[0]
        move = np.clip(error / 0.05, -1.0, 1.0)
        return torch.as_tensor(np.append(move, 1.0), dtype=torch.float32)


class FaultyPointEnv(PointTabletopEnv):
    """The point env whose simulator fails at one step of one seed: fault injection for tests.

    Played with seed ``fail_seed``, the ``fail_step``-th step (1-based) after
    a reset raises a ``RuntimeError`` (``mode="raise"``) or returns NaN in the
    proprio state (``mode="nan"``); every other seed and step behaves as
    :class:`PointTabletopEnv`. Picklable (module-level), so it also runs in
    ``ParallelEnv`` workers.

    Keyword Args:
        fail_seed (int): the seed whose episode fails.
        fail_step (int): the failing step (>= 1).
        mode (str): ``"raise"`` or ``"nan"``.
        **kwargs: :class:`PointTabletopEnv` arguments.

    Raises:
        ValueError: for ``fail_step < 1`` or an unknown mode.
    """

    def __init__(self, *, fail_seed: int = 0, fail_step: int = 1, mode: str = "raise", **kwargs) -> None:
        if fail_step < 1:
            raise ValueError(f"fail_step must be >= 1, got {fail_step}.")
        if mode not in ("raise", "nan"):
            raise ValueError(f"Unknown mode {mode!r}. Available: ['raise', 'nan'].")
        super().__init__(**kwargs)
        self.fail_seed, self.fail_step, self.mode = int(fail_seed), int(fail_step), mode
        self._seed_played: int | None = None
        self._steps_since_reset = 0

    def _set_seed(self, seed):
        self._seed_played = None if seed is None else int(seed)
        return super()._set_seed(seed)

    def _reset(self, tensordict=None, **kwargs):
        self._steps_since_reset = 0
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        self._steps_since_reset += 1
        failing = self._seed_played == self.fail_seed and self._steps_since_reset == self.fail_step
        if failing and self.mode == "raise":
            raise RuntimeError(f"injected simulator fault (seed {self.fail_seed}, step {self.fail_step})")
        out = super()._step(tensordict)
        if failing:
            out.set(("observation", "state"), torch.full_like(out.get(("observation", "state")), float("nan")))
        return out
