"""Draws docs/figures/dataflow.png, the data-flow diagram of docs/architecture.rst.

usage: python docs/figures/make_dataflow.py [OUT.png]   (default: dataflow.png beside this script)

One row of stages, env -> evidence transforms -> captions -> policy -> loss, with the TensorDict
keys each arrow carries and the action chunk going back to the env. Plain matplotlib (no
graphviz binary is needed); rerun it after renaming a stage or a key.
"""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

STAGES = [
    ("env", "robosuite, G1 MJCF,\nMeta-World, LIBERO,\nGymEnv + MujocoGeometry", "#dbe9f6"),
    ("evidence transforms", "KeyframeGate\nInstructionParser\nGripperProjection\nDepth, ToolCascade\n(detector -> VLM)\nSpatialRelations", "#e2f0d9"),
    ("captions", "CaptionRenderer\n(paraphrased,\nround-trip filtered)", "#fff2cc"),
    ("policy", "InContextVLA\n(instruction, image,\nstate, caption)\n-> action tokens", "#fce4d6"),
    ("loss", "MaskedBCLoss (SFT)\nGRPOLoss (RL,\ngroup advantages,\nKL to SFT)", "#ead1f5"),
]
# what each arrow carries (TensorDict keys of talker_rl.schema)
EDGES = [
    "image, depth,\nstate, K, extrinsics,\neef_pos, instruction",
    '("evidence", ...)\ngripper / objects:\nuv, depth, score',
    '"caption"\n<spatial>...</spatial>',
    '("vla_action",\n"tokens" / "logits")',
]


def draw(out: Path) -> Path:
    width, height, gap = 2.3, 2.3, 1.35
    fig, ax = plt.subplots(figsize=(16, 5), dpi=110)
    ax.set_xlim(-0.3, len(STAGES) * (width + gap) - gap + 0.3)
    ax.set_ylim(-2.0, height + 0.7)
    ax.axis("off")
    centres = []
    for i, (title, body, colour) in enumerate(STAGES):
        x = i * (width + gap)
        ax.add_patch(FancyBboxPatch((x, 0), width, height, boxstyle="round,pad=0.05,rounding_size=0.15",
                                    facecolor=colour, edgecolor="#333333", linewidth=1.2))
        ax.text(x + width / 2, height - 0.25, title, ha="center", va="top", fontsize=12, weight="bold")
        ax.text(x + width / 2, height - 0.7, body, ha="center", va="top", fontsize=9, linespacing=1.35)
        centres.append(x + width / 2)
    for i, label in enumerate(EDGES):
        x0 = i * (width + gap) + width + 0.05
        x1 = x0 + gap - 0.1
        ax.add_patch(FancyArrowPatch((x0, height / 2), (x1, height / 2), arrowstyle="-|>", mutation_scale=18,
                                     color="#333333", linewidth=1.4))
        ax.text((x0 + x1) / 2, height / 2 + 0.12, label, ha="center", va="bottom", fontsize=7, color="#1f4e79")
    # the chunk goes back to the env (ChunkExecution executes it open loop)
    ax.add_patch(FancyArrowPatch((centres[3], -0.08), (centres[0], -0.08), connectionstyle="arc3,rad=-0.22",
                                 arrowstyle="-|>", mutation_scale=18, color="#c55a11", linewidth=1.4))
    ax.text((centres[0] + centres[3]) / 2, -1.45, 'action chunk ("vla_action", "chunk") -> ChunkExecution -> env.step',
            ha="center", va="center", fontsize=9, color="#c55a11")
    ax.text(centres[4], -0.3, "replay buffers:\ndemos (SFT), group rollouts (GRPO)", ha="center", va="top",
            fontsize=8, color="#5b2c6f")
    ax.set_title("talker_rl data flow: one TensorDict from the env to the loss", fontsize=13)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "dataflow.png"
    print("wrote", draw(target))
