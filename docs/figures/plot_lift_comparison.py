"""Bar plot of docs/results/lift_bc_vs_in_context.json: success with 95 % Wilson intervals.

Run: ``python docs/figures/plot_lift_comparison.py`` (writes docs/figures/lift_bc_vs_in_context.png).
"""
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

root = Path(__file__).resolve().parents[1]
data = json.loads((root / "results" / "lift_bc_vs_in_context.json").read_text())
labels, rates, lows, highs = [], [], [], []
for key, label in (("bc", "BC"), ("in_context", "In-Context")):
    row = data[key]
    labels.append(f"{label}\n{row['successes']}/{row['episodes']}")
    rates.append(100 * row["success_rate"])
    lows.append(100 * (row["success_rate"] - row["ci95"][0]))
    highs.append(100 * (row["ci95"][1] - row["success_rate"]))
fig, ax = plt.subplots(figsize=(4, 3.2), dpi=120)
ax.bar(labels, rates, yerr=[lows, highs], capsize=6, color=["#888888", "#3a7dc9"])
ax.set_ylabel("success (%), 95 % Wilson interval")
ax.set_ylim(0, 100)
paired = data["paired_outcomes"]
ax.set_title(f"robosuite Lift, {data['episodes']} seeded episodes\n"
             f"paired: {paired['in_context_only']} IC-only vs {paired['bc_only']} BC-only wins", fontsize=9)
fig.tight_layout()
fig.savefig(root / "figures" / "lift_bc_vs_in_context.png")
