"""
Plugging in your own detector
=============================

**What you will learn**

* the detector backend protocol of :mod:`talker_rl.tools`: a plain callable
  ``detector(image, queries, context) -> [[Detection, ...] per query]``;
* how to put it into :func:`~talker_rl.transforms.make_evidence_pipeline` (the
  ``hf_models`` mapping takes built backends) or into a hand-made
  :class:`~talker_rl.transforms.ToolCascade`;
* how the VLM fallback of the cascade takes over where your detector is unsure.

Run it with ``python tutorials/custom_detector.py`` (``TALKER_RL_SMOKE=1`` for a quick run).
"""

# %%
# Setup
# -----
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from torchrl.envs import Compose, TransformedEnv  # noqa: E402

import talker_rl  # noqa: E402,F401
from talker_rl import schema  # noqa: E402
from talker_rl.testing import PointTabletopEnv  # noqa: E402
from talker_rl.tools import Detection, ScriptedVLM, SegmentationOracle, SimDepth  # noqa: E402
from talker_rl.transforms import CaptionRenderer, InstructionParser, ToolCascade, make_evidence_pipeline  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("custom_detector")
STEPS = 8 if SMOKE else 100

# %%
# A colour-threshold detector
# ---------------------------
# Backends know nothing about TorchRL: they take an ``[H, W, 3]`` uint8 image and the
# query strings parsed from the instruction and return, per query, every match best
# first. This one finds "red" things by colour; it is unsure (score 0.2) when few
# pixels match, and it returns no match for anything else.
COLOURS = {"red": (200, 40, 40)}


def colour_detector(image: np.ndarray, queries, context=None):
    answers = []
    for query in queries:
        colour = next((rgb for name, rgb in COLOURS.items() if name in query), None)
        if colour is None:
            answers.append([])
            continue
        close = np.abs(image.astype(int) - np.array(colour)).sum(-1) < 120
        rows, cols = np.nonzero(close)
        if len(rows) == 0:
            answers.append([])
            continue
        score = 0.9 if len(rows) >= 6 else 0.2
        answers.append([Detection(uv=(float(cols.mean()), float(rows.mean())), score=score)])
    return answers


env = PointTabletopEnv(image_size=48)
env.set_seed(0)
td = env.reset()
image = td["observation", "image"].permute(1, 2, 0).numpy()
print("instruction:", td[schema.INSTRUCTION_KEY])
print("colour detector:", colour_detector(image, ["red cube", "blue plate"]))
print("oracle detector:", SegmentationOracle()(image, ["red cube"], {"segmentation": td["observation", "segmentation"][0].numpy(),
                                                                      "object_ids": td["privileged", "object_ids"].numpy(),
                                                                      "object_names": list(td["object_names"])}))

# %%
# In the full pipeline
# --------------------
# ``make_evidence_pipeline(backend="hf", hf_models=...)`` accepts built backends per role
# (``"depth"``, ``"detector"``, ``"vlm"``); here the simulator's depth, our detector and
# the scripted VLM oracle as the fallback. The cascade asks the VLM only for the queries
# whose best detection scores below ``detector_threshold``.
pipeline = make_evidence_pipeline(
    backend="hf",
    hf_models={"depth": SimDepth(), "detector": colour_detector, "vlm": ScriptedVLM()},
    detector_threshold=0.5,
    period=2,
)
env = TransformedEnv(PointTabletopEnv(image_size=48), pipeline)
env.append_transform(CaptionRenderer())
env.set_seed(0)
rollout = env.rollout(STEPS)
sources = rollout["evidence", "objects", "source"][:, 0].tolist()
print("source of the target per step (1 detector, 2 VLM, 0 none):", sources)
print("tool calls (depth, detector, vlm) after the episode:", rollout[-1]["evidence", "tool_calls"].tolist())
print("first caption:", rollout[0]["caption"])

# %%
# Detector only versus the cascade
# --------------------------------
# ``cascade="detector"`` drops the fallback: unsure detections stay what they are.
# :class:`~talker_rl.transforms.ToolCascade` is the same cascade as one transform (after the
# :class:`~talker_rl.transforms.InstructionParser` that writes the queries).
results = {}
for name, transform in {
    "detector only": make_evidence_pipeline(backend="hf", cascade="detector", hf_models={
        "depth": SimDepth(), "detector": colour_detector, "vlm": ScriptedVLM()}),
    "cascade (ToolCascade)": Compose(InstructionParser(), ToolCascade(colour_detector, ScriptedVLM(), threshold=0.5)),
}.items():
    env = TransformedEnv(PointTabletopEnv(image_size=48), transform)
    env.set_seed(0)
    r = env.rollout(STEPS)
    located = (r["evidence", "objects", "source"][:, 0] != schema.SOURCE_NONE).float().mean().item()
    results[name] = {"target located": located, "tool calls": r[-1]["evidence", "tool_calls"].tolist()}
    print(f"  {name}: {results[name]}")
(OUT / "results.json").write_text(json.dumps(results, indent=2))
print("wrote", OUT / "results.json")

# %%
# Conclusion
# ----------
# Any callable with the backend signature is a detector (or depth model, or VLM
# locator) for talker_rl; the transforms handle keyframes, batching, carrying evidence
# forward and tool-call accounting. The real model wrappers (GroundingDINO, OWLv2,
# DepthAnything, Qwen2.5-VL) in :mod:`talker_rl.tools` are such callables too.
