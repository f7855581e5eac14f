"""Training curves (loss_action, action_accuracy) of train-sft runs -> one PNG.

usage: python runs/plot_curves.py OUT.png LABEL=RUN_DIR [LABEL=RUN_DIR ...]
"""
import csv, sys
from pathlib import Path
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

def read(run, name):
    path = Path(run) / "logs" / "train_sft" / "scalars" / f"{name}.csv"
    if not path.exists():
        return [], []
    rows = [r for r in csv.reader(path.open()) if len(r) == 2]
    return [int(float(r[0])) for r in rows], [float(r[1]) for r in rows]

def smooth(v, k=10):
    out = []
    for i in range(len(v)):
        w = v[max(0, i - k + 1): i + 1]
        out.append(sum(w) / len(w))
    return out

out = sys.argv[1]
fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), dpi=80)
for spec in sys.argv[2:]:
    label, run = spec.rsplit("=", 1)
    for ax, name in zip(axes, ("loss_action", "action_accuracy")):
        x, y = read(run, name)
        if x:
            ax.plot(x, smooth(y), label=label, lw=1.2)
for ax, name in zip(axes, ("loss_action (train batch, smoothed)", "action token accuracy (train batch)")):
    ax.set_title(name, fontsize=9); ax.set_xlabel("optimizer step", fontsize=8); ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)
axes[0].set_yscale("log")
axes[1].legend(fontsize=7)
fig.tight_layout()
fig.savefig(out)
print(out)
