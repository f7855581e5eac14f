"""A small two-arm, three-object MuJoCo scene for multi-arm / multi-object tests of transforms."""
from __future__ import annotations

import numpy as np

from talker_rl.envs._base import MujocoTaskEnv

__all__ = ["TwoArmTabletopEnv"]

_XML = """
<mujoco model="two_arm_tabletop">
  <option timestep="0.01"/>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <camera name="front" pos="0 -0.9 0.9" xyaxes="1 0 0 0 0.707 0.707" fovy="50"/>
    <geom name="table" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02" rgba="0.6 0.6 0.6 1"/>
    <body name="left_gripper" mocap="true" pos="-0.2 0 0.3">
      <geom type="sphere" size="0.03" rgba="0.1 0.1 0.9 1" contype="0" conaffinity="0"/>
    </body>
    <body name="right_gripper" mocap="true" pos="0.2 0 0.3">
      <geom type="sphere" size="0.03" rgba="0.1 0.9 0.9 1" contype="0" conaffinity="0"/>
    </body>
    <body name="red_cube" pos="-0.1 0.1 0.03">
      <geom type="box" size="0.03 0.03 0.03" rgba="0.9 0.1 0.1 1" contype="0" conaffinity="0"/>
    </body>
    <body name="white_plate" pos="0.15 0.1 0.005">
      <geom type="cylinder" size="0.07 0.005" rgba="0.95 0.95 0.95 1" contype="0" conaffinity="0"/>
    </body>
    <body name="green_cube" pos="0.1 -0.1 0.03">
      <geom type="box" size="0.03 0.03 0.03" rgba="0.1 0.8 0.1 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


class TwoArmTabletopEnv(MujocoTaskEnv):
    """Two mocap "grippers" over a table with a red cube, a white plate and a green cube.

    ``action`` is ``[8]``: per arm a displacement ``action[4 a : 4 a + 3] * 0.05``
    m and a close command ``action[4 a + 3] > 0``. Success when the red cube's
    horizontal distance to the plate is below 4 cm (never reached: objects do
    not move; made for evidence tests, thousands of steps per second).

    Keyword Args:
        **kwargs: of :class:`~talker_rl.envs.MujocoTaskEnv` (``image_size``, ...).

    Examples:
        >>> env = TwoArmTabletopEnv(image_size=32)
        >>> td = env.reset()
        >>> print(td["robot", "eef_pos"].shape, td.get("object_names").tolist())
        torch.Size([2, 3]) ['red cube', 'white plate', 'green cube']
    """

    camera_name = "front"
    instruction = "put the red cube on the white plate next to the green cube"
    object_names = ["red cube", "white plate", "green cube"]

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        import mujoco

        self.mj_model = mujoco.MjModel.from_xml_string(_XML)
        self.mj_data = mujoco.MjData(self.mj_model)
        self._objects = [self.mj_model.body(n).id for n in ("red_cube", "white_plate", "green_cube")]
        self._closed = np.zeros(2, dtype=bool)
        self._build_specs(action_low=-1.0, action_high=1.0, action_dim=8, state_dim=8, num_arms=2)

    def _forward(self) -> None:
        import mujoco

        mujoco.mj_forward(self.mj_model, self.mj_data)

    def _sim_reset(self, rng: np.random.Generator) -> None:
        self.mj_data.mocap_pos[0] = [*rng.uniform([-0.3, -0.2], [-0.05, 0.2]), 0.3]
        self.mj_data.mocap_pos[1] = [*rng.uniform([0.05, -0.2], [0.3, 0.2]), 0.3]
        heights = (0.03, 0.005, 0.03)
        for body, height in zip(self._objects, heights):
            self.mj_model.body_pos[body] = [*rng.uniform(-0.25, 0.25, size=2), height]
        self._closed[:] = False
        self._forward()

    def _sim_step(self, action: np.ndarray) -> None:
        for arm in range(2):
            pos = self.mj_data.mocap_pos[arm] + 0.05 * action[4 * arm : 4 * arm + 3]
            self.mj_data.mocap_pos[arm] = np.clip(pos, [-0.5, -0.5, 0.03], [0.5, 0.5, 0.6])
            self._closed[arm] = bool(action[4 * arm + 3] > 0)
        self._forward()

    def _sim_success(self) -> bool:
        pos = self._sim_object_pos()
        return bool(np.linalg.norm(pos[0, :2] - pos[1, :2]) < 0.04)

    def _sim_state(self) -> np.ndarray:
        return np.concatenate([self.mj_data.mocap_pos[0], [self._closed[0]], self.mj_data.mocap_pos[1], [self._closed[1]]])

    def _sim_eef_pos(self) -> np.ndarray:
        return self.mj_data.mocap_pos[:2].copy()

    def _sim_gripper_open(self) -> np.ndarray:
        return ~self._closed

    def _sim_object_pos(self) -> np.ndarray:
        return self.mj_data.xpos[self._objects].copy()

    def _sim_object_ids(self) -> np.ndarray:
        return np.array(self._objects)
