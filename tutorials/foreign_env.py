"""
Evidence on an env we did not write
===================================

**What you will learn**

* how :class:`~talker_rl.transforms.MujocoGeometry` reads the camera ``K``, the OpenCV
  world->camera extrinsics, the end-effector and object positions and the image
  from a gymnasium MuJoCo env's live ``(model, data)``, through torchrl's
  :class:`~torchrl.envs.GymEnv`;
* how to reuse single transforms (:class:`~talker_rl.transforms.GripperProjection`,
  :class:`~talker_rl.transforms.KeyframeGate`, :class:`~talker_rl.transforms.CaptionRenderer`)
  in another RL project;
* how to annotate a replay buffer offline, every row computed alone (``forward`` mode).

Run it with ``python tutorials/foreign_env.py`` (``TALKER_RL_SMOKE=1`` for a quick run).
"""

# %%
# Setup
# -----
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from PIL import Image  # noqa: E402
from torchrl.data import LazyTensorStorage, ReplayBuffer  # noqa: E402
from torchrl.envs import Compose, GymEnv, TransformedEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import talker_rl  # noqa: E402,F401  (headless rendering)
from talker_rl import schema  # noqa: E402
from talker_rl.transforms import CaptionRenderer, GripperProjection, KeyframeGate, MujocoGeometry  # noqa: E402
from talker_rl.viz import overlay_frame  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("foreign_env")
IMAGE_SIZE = 64 if SMOKE else 128
STEPS = 12 if SMOKE else 200

# %%
# The geometry adapter
# --------------------
# gymnasium's ``Reacher-v5`` has no camera in its model, so we look at it from a MuJoCo
# free camera straight above the arena. The fingertip body is the "gripper" and the
# target body the task object. ``MujocoGeometry`` finds the model on ``GymEnv``
# itself (``base_env._env.unwrapped``); pass ``handle=lambda: (model, data)`` for any
# other env (dm_control: ``(env.physics.model.ptr, env.physics.data.ptr)``).
# Reacher's vector observation moves to ``("observation", "state")`` so that the image
# can sit at ``("observation", "image")``, the schema key the detectors read.
geometry = MujocoGeometry(
    eef=["fingertip"],
    objects=["target"],
    object_names=["red target"],
    image_size=IMAGE_SIZE,
    free_camera={"lookat": (0.0, 0.0, 0.0), "distance": 0.6, "azimuth": 90.0, "elevation": -90.0},
)
env = TransformedEnv(GymEnv("Reacher-v5"), geometry)
check_env_specs(env)

# %%
# Single transforms on top
# ------------------------
# A gate every 4 steps (Reacher has no gripper to watch), the projection of the
# fingertip, and a second projection used as an oracle "detector" of the target (its
# world position projected into ``("evidence", "objects", "uv")``), then the captions.
evidence = Compose(
    KeyframeGate(period=4, on_gripper_change=False),
    GripperProjection(),
    GripperProjection(
        eef_pos_key=schema.OBJECT_POS_KEY, uv_key=schema.OBJECTS_UV_KEY, visible_key=schema.OBJECTS_MASK_KEY
    ),
    CaptionRenderer(),
)
online = TransformedEnv(GymEnv("Reacher-v5"), Compose(geometry.clone(), evidence.clone()))
online.set_seed(0)
rollout = online.rollout(STEPS)
for step in range(min(STEPS, 8)):
    print(f"  step {step}: {rollout[step]['caption']}")
frame = overlay_frame(rollout[0]["observation", "image"], rollout[0], caption=rollout[0]["caption"], step=0)
Image.fromarray(frame).save(OUT / "reacher_overlay.png")
print("wrote", OUT / "reacher_overlay.png")
online.close()

# %%
# Annotating a replay buffer offline
# ----------------------------------
# Collect with the geometry adapter only (it needs the live simulator), store the
# rollout, and run the evidence transforms on the stored rows afterwards. Without
# ``time_dim`` / ``traj_key`` every row is computed alone: each sampled row is a keyframe
# of its own (there is no previous step to carry evidence from).
env.set_seed(1)
data = env.rollout(STEPS)
buffer = ReplayBuffer(storage=LazyTensorStorage(STEPS), batch_size=4)
buffer.extend(data)
sample = buffer.sample()
annotated = evidence(sample.clone())
print("offline gripper uv:", annotated["evidence", "gripper", "uv"].squeeze(1).tolist())
for caption in annotated["caption"]:
    print("  offline caption:", caption)

# %%
# The same transforms can run inside the buffer, on every sample:
buffer.append_transform(evidence.clone())
print("sampled keys:", sorted(str(k) for k in buffer.sample().keys()))
env.close()

# %%
# Conclusion
# ----------
# Three things make an env usable by the evidence transforms: ``K``, the OpenCV
# world->camera extrinsics and the end-effector positions ``[*B, A, 3]``.
# ``MujocoGeometry`` supplies them (and the image) for any MuJoCo env, and each evidence
# transform then runs online in a ``TransformedEnv`` or offline on replay-buffer rows.
