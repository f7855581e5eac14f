"""
An in-context SFT trainer script, in plain sight
================================================

**What you will learn**

* collecting scripted-expert demos (:func:`talker_rl.scripts.collect.collect`) and
  annotating them with evidence captions (:func:`talker_rl.data.annotate_demos`);
* sampling training chunks from a TorchRL replay buffer (:func:`talker_rl.data.make_sft_buffer`);
* training :class:`~talker_rl.modules.InContextVLA` with
  :class:`~talker_rl.objectives.MaskedBCLoss` (loss on action tokens only, HL-Gauss targets);
* evaluating the trained policy with evidence in seeded episodes: the evidence pipeline the
  demos were annotated with runs in every worker env (:func:`talker_rl.evaluation.make_eval_env`)
  and the policy reads its captions (:func:`talker_rl.evaluation.run_episodes`);
* the counterfactual probe (:func:`talker_rl.evaluation.counterfactual_probe`): does the
  policy follow its caption?

Run it with ``python tutorials/sft_trainer.py`` (``TALKER_RL_SMOKE=1`` for a quick run).
"""

# %%
# Setup
# -----
import functools
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

import talker_rl  # noqa: E402,F401
from talker_rl.data import (  # noqa: E402
    EvidenceConfig,
    annotate_demos,
    build_evidence,
    make_sft_buffer,
    read_annotation,
)
from talker_rl.envs import make_env  # noqa: E402
from talker_rl.evaluation import (  # noqa: E402
    EvalPolicy,
    counterfactual_probe,
    episode_steps,
    make_eval_env,
    run_episodes,
    summarize_task,
)
from talker_rl.modules import InContextVLA, PromptTransform  # noqa: E402
from talker_rl.objectives import MaskedBCLoss  # noqa: E402
from talker_rl.scripts.collect import CollectConfig, collect  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("sft_trainer")
EPISODES = 4 if SMOKE else 40
STEPS = 10 if SMOKE else 2000
IMAGE_SIZE = 32 if SMOKE else 64
EVAL_EPISODES = 4 if SMOKE else 20
EVAL_STEPS = 16 if SMOKE else 60  # env steps per evaluation episode
torch.manual_seed(0)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # torchrl logs every buffer and transform at INFO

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
# Evaluation with evidence
# ------------------------
# The policy acts in a fresh env, on held-out seeds, and reads captions that the evidence
# pipeline computes live: the same transforms the demos were annotated with
# (``annotation.json``), with their keyframes on the policy's decisions (``decision_every``:
# one decision per executed chunk). :func:`~talker_rl.evaluation.make_eval_env` builds the
# batched env (a ``SerialEnv`` of workers, each ``TransformedEnv(base, Compose(*evidence,
# StepCounter(), RewardSum(), ChunkExecution()))``); :class:`~talker_rl.evaluation.EvalPolicy`
# runs the policy greedily, row by row, on the env's captions (``caption_mode="pipeline"``;
# ``"empty"`` would evaluate it as a plain VLA); :func:`~talker_rl.evaluation.run_episodes`
# seeds worker ``j`` with its episode's seed, so episode ``i`` is the same whatever the number
# of workers. ``talker_rl.evaluation.evaluate(checkpoint)`` (``talker-rl eval``) is this, for a
# saved checkpoint, with videos and a summary table.
policy.eval()
evidence = {**read_annotation(captioned).to_dict(), "decision_every": 4}
env, workers = make_eval_env(
    functools.partial(make_env, "testing:point", image_size=IMAGE_SIZE, max_episode_steps=EVAL_STEPS),
    num_envs=2, evidence=functools.partial(build_evidence, evidence),
)
try:
    rows = run_episodes(env, workers, EvalPolicy(policy, caption_mode="pipeline", execute=4),
                        seeds=[10_000 + i for i in range(EVAL_EPISODES)], max_steps=EVAL_STEPS)
finally:
    env.close()
summary = summarize_task(rows)
for row in rows:
    print(f"seed {row['seed']}: success {row['success']}, {row['decisions']} decisions, "
          f"{row['decisions_with_evidence']} with a caption, tool calls {row['tool_calls']}")
print(f"success rate {summary['success_rate']:.2f} (95% CI {summary['ci95']})")
evaluation = {
    "episodes": len(rows),
    "success_rate": summary["success_rate"],
    "ci95": summary["ci95"],
    "rows": [{k: row[k] for k in ("seed", "success", "steps", "decisions", "decisions_with_evidence", "tool_calls")}
             for row in rows],
}

# %%
# Counterfactual probe
# --------------------
# Move the target in the caption to where another episode had it: does the first action
# chunk move toward the described location?
probe = counterfactual_probe(policy, episode_steps(dataset), EvidenceConfig(single_template=True))
print("probe:", probe)
report = {"loss": history, "evaluation": evaluation, "probe": probe}
(OUT / "report.json").write_text(json.dumps(report, indent=2, default=str))
print("wrote", OUT / "report.json")

# %%
# Conclusion
# ----------
# The whole SFT stage is a dozen lines of TorchRL: a replay buffer over memory-mapped
# demos, a functional loss and a standard optimizer loop. ``talker-rl train-sft`` adds
# checkpoints, resumption, logging and evaluation around the same pieces.
