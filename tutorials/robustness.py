"""
Robustness studies: detector dropout and centroid noise
=======================================================

**What you will learn**

* how to degrade perception on purpose with ``make_evidence_pipeline(detector_dropout=...,
  centroid_noise_px=...)`` (the :class:`~talker_rl.transforms.DetectorDropout` and
  :class:`~talker_rl.transforms.CentroidNoise` transforms, seeded by the episode);
* how to measure what reaches the policy: the share of keyframes where the target is
  located, and the pixel error against the simulator's ground truth;
* how the VLM fallback of the cascade compares with the detector alone.

Run it with ``python tutorials/robustness.py`` (``TALKER_RL_SMOKE=1`` for a quick run).
"""

# %%
# Setup
# -----
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402

import talker_rl  # noqa: E402,F401
from talker_rl import schema  # noqa: E402
from talker_rl.testing import PointTabletopEnv  # noqa: E402
from talker_rl.transforms import make_evidence_pipeline, project_to_pixels  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("robustness")
EPISODES = 2 if SMOKE else 20
STEPS = 10 if SMOKE else 60
IMAGE_SIZE = 48 if SMOKE else 96

# %%
# One measurement
# ---------------
# A few point-env episodes (a physics-free tabletop) with every step a keyframe. The
# ground truth is the target's world position projected with ``K`` and the extrinsics.


def measure(cascade: str, dropout: float, noise_px: float) -> dict:
    pipeline = make_evidence_pipeline(
        cascade=cascade, detector_dropout=dropout, centroid_noise_px=noise_px, schedule="every_decision"
    )
    env = TransformedEnv(PointTabletopEnv(image_size=IMAGE_SIZE), pipeline)
    located, errors, vlm = [], [], []
    for episode in range(EPISODES):
        env.set_seed(1000 + episode)
        r = env.rollout(STEPS)
        truth, _ = project_to_pixels(r[schema.OBJECT_POS_KEY][:, :1], r[schema.INTRINSICS_KEY], r[schema.EXTRINSICS_KEY],
                                     height=IMAGE_SIZE, width=IMAGE_SIZE)
        source = r["evidence", "objects", "source"][:, 0]
        uv = r["evidence", "objects", "uv"][:, 0]
        found = (source != schema.SOURCE_NONE) & torch.isfinite(uv).all(-1)
        located.append(found.float())
        vlm.append((source == schema.SOURCE_VLM).float())
        errors.append((uv[found] - truth[found, 0]).norm(dim=-1))
    env.close()
    errors = torch.cat(errors)
    return {
        "located": round(torch.cat(located).mean().item(), 3),
        "vlm_share": round(torch.cat(vlm).mean().item(), 3),
        "median_error_px": round(errors.median().item(), 2) if len(errors) else float("nan"),
    }


# %%
# The grid
# --------
# Dropout removes the detector's answer on a keyframe (the cascade then asks the VLM);
# noise moves the detector's centroid (with the cascade, the joint confidence drop of
# ``noise_score_decay_px`` can send it to the VLM as well).
grid = [(0.0, 0.0), (0.5, 0.0), (0.0, 4.0)] if SMOKE else [(d, n) for d in (0.0, 0.25, 0.5, 0.75) for n in (0.0, 2.0, 4.0, 8.0)]
results = []
for dropout, noise in grid:
    for cascade in ("detector", "cascade"):
        row = {"cascade": cascade, "dropout": dropout, "noise_px": noise, **measure(cascade, dropout, noise)}
        results.append(row)
        print(row)
(OUT / "robustness.json").write_text(json.dumps(results, indent=2))
print("wrote", OUT / "robustness.json")

# %%
# Conclusion
# ----------
# With the detector alone, dropout removes the target from the evidence at its rate;
# the cascade's VLM fallback keeps it located at the cost of VLM calls (and of the
# VLM's own pixel noise). The same study on stored demos: annotate them with
# ``talker_rl.data.annotate_demos(source, config={"detector_dropout": ...})``.
