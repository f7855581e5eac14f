"""
Composing an evidence pipeline
==============================

**What you will learn**

* how to wrap a talker_rl env (robosuite Lift, the Unitree G1 MJCF tabletop) in a
  :class:`~torchrl.envs.TransformedEnv` with :func:`~talker_rl.transforms.make_evidence_pipeline`;
* which evidence keys the pipeline writes and how :class:`~talker_rl.transforms.CaptionRenderer`
  turns them into ``<spatial>...</spatial>`` captions;
* how to draw the evidence on a frame with :func:`talker_rl.viz.overlay_frame` and save it as PNG.

Run it with ``python tutorials/evidence_pipeline.py`` (``TALKER_RL_SMOKE=1`` for a quick run).
"""

# %%
# Setup
# -----
# ``import talker_rl`` selects MuJoCo's headless EGL backend before anything renders.
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from PIL import Image  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402

import talker_rl  # noqa: E402,F401
from talker_rl import schema  # noqa: E402
from talker_rl.envs import RobosuiteEnv, g1_tabletop  # noqa: E402
from talker_rl.envs.experts import make_expert  # noqa: E402
from talker_rl.transforms import CaptionRenderer, make_evidence_pipeline  # noqa: E402
from talker_rl.viz import overlay_frame  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("evidence_pipeline")
IMAGE_SIZE = 64 if SMOKE else 128
STEPS = 6 if SMOKE else 60

# %%
# The pipeline on robosuite Lift
# ------------------------------
# ``make_evidence_pipeline`` is a :class:`~torchrl.envs.Compose` of one transform per
# concept: the keyframe gate, the episode seed, the instruction parser, the gripper
# projection, depth, the detector (+ VLM fallback), depth sampling and the spatial
# relations. ``backend="oracle"`` uses the simulator's segmentation and depth as
# perfect tools; ``backend="hf"`` loads real models. We append a caption renderer.
# The gate fires every ``period`` steps and after a gripper change.
env = TransformedEnv(
    RobosuiteEnv("Lift", image_size=IMAGE_SIZE),
    make_evidence_pipeline(backend="oracle", period=3),
)
env.append_transform(CaptionRenderer())
env.set_seed(0)
rollout = env.rollout(STEPS, policy=make_expert(env.base_env), break_when_any_done=False)
print("instruction:", rollout[0][schema.INSTRUCTION_KEY])

# %%
# Everything the tools measured sits under ``"evidence"``:
for key in sorted(rollout["evidence"].keys(include_nested=True, leaves_only=True), key=str):
    print(f"  evidence/{'/'.join(key) if isinstance(key, tuple) else key}: {tuple(rollout['evidence'].get(key).shape)}")

# %%
# Captions are written on keyframes only (``""`` elsewhere: nothing is injected).
for step, (keyframe, caption) in enumerate(zip(rollout["evidence", "keyframe"].squeeze(-1).tolist(), rollout["caption"])):
    print(f"  step {step:3d} keyframe={keyframe!s:5} {caption}")

# %%
# An overlay frame: magenta gripper, green detector centroids, a yellow border on keyframes.
frame = overlay_frame(rollout[0]["observation", "image"], rollout[0], caption=rollout[0]["caption"], step=0)
Image.fromarray(frame).save(OUT / "lift_overlay.png")
print("wrote", OUT / "lift_overlay.png")
env.close()

# %%
# The same pipeline on the G1 tabletop
# ------------------------------------
# Nothing changes: the G1 MJCF tabletop env writes the same key contract (two arms,
# so ``("evidence", "gripper", "uv")`` is ``[2, 2]``).
env = TransformedEnv(g1_tabletop(image_size=IMAGE_SIZE), make_evidence_pipeline(backend="oracle"))
env.append_transform(CaptionRenderer())
env.set_seed(0)
td = env.reset()
print("G1 instruction:", td[schema.INSTRUCTION_KEY])
print("G1 gripper uv:", td["evidence", "gripper", "uv"].tolist())
print("G1 caption:", td["caption"])
Image.fromarray(overlay_frame(td["observation", "image"], td, caption=td["caption"])).save(OUT / "g1_overlay.png")
print("wrote", OUT / "g1_overlay.png")
env.close()

# %%
# Conclusion
# ----------
# An evidence pipeline is a plain TorchRL ``Compose``: it runs on any env that writes the
# :mod:`talker_rl.schema` keys, batched or not, and on stored data (see
# ``tutorials/foreign_env.py`` for envs that do not write them, and
# ``tutorials/custom_detector.py`` for your own perception backends).
