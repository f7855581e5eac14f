"""
An in-context SFT trainer script, in plain sight
================================================

**What you will learn**

* collecting scripted-expert demos (:func:`talker_rl.scripts.collect.collect`) and
  annotating them with evidence captions (:func:`talker_rl.data.annotate_demos`);
* sampling training chunks from a TorchRL replay buffer (:func:`talker_rl.data.make_sft_buffer`);
* training :class:`~talker_rl.modules.InContextVLA` with
  :class:`~talker_rl.objectives.MaskedBCLoss` (loss on action tokens only, HL-Gauss targets);
* the counterfactual probe (:func:`talker_rl.evaluation.counterfactual_probe`): does the
  policy follow its caption?

Run it with ``python tutorials/sft_trainer.py`` (``TALKER_RL_SMOKE=1`` for a quick run).
"""

# %%
# Setup
# -----
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

import talker_rl  # noqa: E402,F401
from talker_rl.data import EvidenceConfig, annotate_demos, make_sft_buffer  # noqa: E402
from talker_rl.evaluation import counterfactual_probe, episode_steps  # noqa: E402
from talker_rl.modules import InContextVLA, PromptTransform  # noqa: E402
from talker_rl.objectives import MaskedBCLoss  # noqa: E402
from talker_rl.scripts.collect import CollectConfig, collect  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("sft_trainer")
EPISODES = 4 if SMOKE else 40
STEPS = 10 if SMOKE else 2000
IMAGE_SIZE = 32 if SMOKE else 64
torch.manual_seed(0)

# %%
# Demos and captions
# ------------------
# The point env (``testing:point``) is physics-free and fast; use ``robosuite:Lift`` for
# the real thing. ``annotate_demos`` runs the evidence pipeline over every stored
# episode and writes a captioned copy plus its evidence config (``annotation.json``).
demos, captioned = OUT / "demos", OUT / "demos-captioned"
if not (demos / "manifest.json").exists():
    collect(CollectConfig(env="testing:point", episodes=EPISODES, out=str(demos), image_size=IMAGE_SIZE,
                          logger="none", videos=0), progress=False)
stats = annotate_demos(demos, captioned, EvidenceConfig(single_template=True))
print("example captions:", stats["examples"][:2])

# %%
# Policy, buffer and loss
# -----------------------
policy = InContextVLA(action_dim=4, chunk_size=4, hidden_size=32, num_layers=1, num_heads=2, max_length=160)
dataset = make_sft_buffer(
    captioned, chunk_size=4, action_tokenizer=policy.action_tokenizer, batch_size=4,
    transforms=[PromptTransform(policy.prompt_builder, scheme="inject-action-only")],
)
loss_fn = MaskedBCLoss(policy, scheme="inject-action-only", label_sigma=2)
optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)

# %%
# The training loop: sample, loss, backward, step.
history = []
for step in range(STEPS):
    losses = loss_fn(dataset.sample())
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    history.append(float(total.detach()))
print(f"loss: first {history[0]:.3f}, last {history[-1]:.3f}")

# %%
# Counterfactual probe
# --------------------
# Move the target in the caption to where another episode had it: does the first action
# chunk move toward the described location?
policy.eval()
probe = counterfactual_probe(policy, episode_steps(dataset), EvidenceConfig(single_template=True))
print("probe:", probe)
(OUT / "report.json").write_text(json.dumps({"loss": history, "probe": probe}, indent=2, default=str))
print("wrote", OUT / "report.json")

# %%
# Conclusion
# ----------
# The whole SFT stage is a dozen lines of TorchRL: a replay buffer over memory-mapped
# demos, a functional loss and a standard optimizer loop. ``talker-rl train-sft`` adds
# checkpoints, resumption, logging and evaluation around the same pieces.
