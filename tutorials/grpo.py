"""
GRPO fine-tuning with policy-driven tool calls
==============================================

**What you will learn**

* starting the RL stage from an in-context SFT policy with a tool-call head
  (``InContextVLA(tool_calls=True)``, trained here in a few lines as in the SFT tutorial: the
  call label of a demo step is "the step has a caption");
* letting the policy decide when the evidence tools run
  (:class:`~talker_rl.modules.ToolCallingPolicy`), so that GRPO also learns when calling them
  pays off;
* building the batched group env (:func:`talker_rl.rl.make_group_env`: the evidence
  transforms, chunk execution and the sparse task reward of paper Eq. 5 on every worker);
* sampling ``M`` episodes from each seeded initial state with
  :func:`talker_rl.rl.collect_groups` and a tempered policy
  (:class:`~talker_rl.rl.TemperatureSampling`);
* reading the group-relative advantages (:class:`~talker_rl.objectives.GroupRelativeAdvantage`,
  Eq. 7) and running :class:`~talker_rl.objectives.GRPOLoss` (Eq. 8) through
  :func:`talker_rl.rl.grpo_update`, with the rewards, advantages and success rate of every
  iteration printed, with the tool calls per episode.

Run it with ``python tutorials/grpo.py`` (``TALKER_RL_SMOKE=1`` for a quick run). The point env
(``testing:point``) is physics-free; pass ``robosuite:Lift`` as ``ENV`` for the real task
(slower: every env step renders). ``talker-rl train-grpo`` is the same loop with checkpoints,
resumption, logging and a held-out evaluation.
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
from talker_rl import schema  # noqa: E402
from talker_rl.data import (  # noqa: E402
    EvidenceConfig,
    annotate_demos,
    build_evidence,
    make_sft_buffer,
    read_annotation,
)
from talker_rl.envs import make_env  # noqa: E402
from talker_rl.modules import CallTargetFromCaption, InContextVLA, PromptTransform, ToolCallingPolicy  # noqa: E402
from talker_rl.objectives import GroupRelativeAdvantage, GRPOLoss, MaskedBCLoss  # noqa: E402
from talker_rl.rl import TemperatureSampling, collect_groups, grpo_update, make_group_env  # noqa: E402
from talker_rl.scripts.collect import CollectConfig, collect  # noqa: E402

from _common import SMOKE, out_dir  # noqa: E402

OUT = out_dir("grpo")
ENV = "testing:point"
DEMOS = 4 if SMOKE else 40
SFT_STEPS = 10 if SMOKE else 1500
IMAGE_SIZE = 32 if SMOKE else 64
CHUNK = 4  # actions per decision (the policy's chunk, executed open loop)
MAX_STEPS = 12 if SMOKE else 40  # env steps per episode
GROUP_SIZE = 4 if SMOKE else 8  # M: sampled episodes per initial state
GROUPS = 2 if SMOKE else 4  # initial states per iteration
ITERATIONS = 2 if SMOKE else 10
# True: the policy's call head decides when the tools run; False: the env runs them on the
# heuristic keyframes of the evidence config (every decision of a gripper change, every K, ...)
TOOL_CALLS = True
torch.manual_seed(0)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # torchrl logs every buffer and transform at INFO

# %%
# The SFT policy
# --------------
# GRPO starts from a policy that already acts on its captions. Demos of the scripted expert
# are annotated with evidence captions and an :class:`~talker_rl.modules.InContextVLA` is
# trained on them with :class:`~talker_rl.objectives.MaskedBCLoss` (the loop of the SFT
# tutorial, shortened). With a call head, ``call_coef`` adds the call-token term: the demos'
# captions are empty on non-keyframes (``non_keyframe="empty"``, the default), so
# :class:`~talker_rl.modules.CallTargetFromCaption` labels "call" exactly where the tools ran.
demos, captioned = OUT / "demos", OUT / "demos-captioned"
if not (demos / "manifest.json").exists():
    collect(CollectConfig(env=ENV, episodes=DEMOS, out=str(demos), image_size=IMAGE_SIZE, logger="none", videos=0),
            progress=False)
annotate_demos(demos, captioned, EvidenceConfig(single_template=True))
policy = InContextVLA(action_dim=4, chunk_size=CHUNK, hidden_size=32, num_layers=1, num_heads=2, max_length=160,
                      tool_calls=TOOL_CALLS)
dataset = make_sft_buffer(
    captioned, chunk_size=CHUNK, action_tokenizer=policy.action_tokenizer, batch_size=8,
    transforms=[PromptTransform(policy.prompt_builder, scheme="inject-action-only")]
    + ([CallTargetFromCaption()] if TOOL_CALLS else []),
)
bc_loss = MaskedBCLoss(policy, scheme="inject-action-only", label_sigma=2, call_coef=0.5 if TOOL_CALLS else 0.0)
if TOOL_CALLS:
    bc_loss.set_keys(call_target=schema.TOOL_CALL_TARGET_KEY)
optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
for _ in range(SFT_STEPS):
    losses = bc_loss(dataset.sample())
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
print(f"SFT: {SFT_STEPS} steps, last loss {float(total.detach()):.3f}")

# %%
# The group env
# -------------
# Every worker is ``TransformedEnv(base, Compose(*evidence, StepCounter(MAX_STEPS),
# ChunkExecution(CHUNK), SparseTaskReward()))``. With heuristic keyframes the evidence
# transforms are those the demos were annotated with, keyframes on the policy's decisions
# (``decision_every``). With policy-driven calls the env runs no tools (``evidence=None``) and
# ``tool_calls=True`` adds the record of the policy's calls that the reward's format term reads.
# ``num_envs`` is a multiple of the group size: here one group per wave.
evidence = {**read_annotation(captioned).to_dict(), "decision_every": CHUNK}
make_base = functools.partial(make_env, ENV, image_size=IMAGE_SIZE)
env = make_group_env(make_base, num_envs=GROUP_SIZE, max_steps=MAX_STEPS, execute=CHUNK,
                     evidence=None if TOOL_CALLS else functools.partial(build_evidence, evidence),
                     tool_calls=TOOL_CALLS)

# %%
# Sampler and loss
# ----------------
# :class:`~talker_rl.rl.TemperatureSampling` samples the action tokens (and writes their
# log-probs); the *same* wrapper goes to the loss, so the behaviour log-probs and the
# recomputed ones are those of one distribution. :class:`~talker_rl.objectives.GRPOLoss`
# keeps a frozen copy of the SFT weights as the reference of its KL anchor (``beta``).
# :class:`~talker_rl.modules.ToolCallingPolicy` acts in two passes: the call decision with an
# empty caption, then, on the rows that call, the tools and the caption renderer of the
# evidence config and the policy again on the caption. The loss recomputes the stored
# decisions (call token included) with ``sampler``.
sampler = TemperatureSampling(policy, temperature=1.0)
rollout_policy = ToolCallingPolicy(sampler, evidence) if TOOL_CALLS else sampler
loss_fn = GRPOLoss(sampler, clip_epsilon=0.2, beta=0.01)
rl_optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
generator = torch.Generator().manual_seed(0)  # the replay buffer's minibatch order

# %%
# The loop: collect groups, read the advantages, update
# -----------------------------------------------------
# ``collect_groups`` returns one row per decision and one row per episode. The advantage of
# an episode is its reward minus the mean of its group, over the group's standard deviation
# (0 when all episodes of a group succeed or all fail: such a group carries no signal).
history = []
policy.eval()  # no dropout, in the rollouts nor in the update: the loss's ratio sees the sampling network
try:
    for iteration in range(ITERATIONS):
        seeds = [1000 * (iteration + 1) + g for g in range(GROUPS)]
        decisions, episodes = collect_groups(rollout_policy, env, seeds=seeds, group_size=GROUP_SIZE,
                                             max_steps=MAX_STEPS, group_offset=iteration * GROUPS)
        rewards = episodes["reward"].view(GROUPS, GROUP_SIZE)
        advantages = GroupRelativeAdvantage()(decisions.clone())
        # one advantage per trajectory: the value on its last decision
        last = decisions["next", "done"].squeeze(-1)
        per_episode = advantages["advantage"][last].view(GROUPS, GROUP_SIZE)
        metrics = grpo_update(loss_fn, rl_optimizer, decisions, epochs=1, batch_size=16, generator=generator)
        row = {
            "iteration": iteration,
            "success_rate": float(episodes["success"].float().mean()),
            "rewards": [[round(r, 3) for r in group] for group in rewards.tolist()],
            "advantages": [[round(a, 3) for a in group] for group in per_episode.tolist()],
            "decisions": int(decisions.shape[0]),
            "tool_calls_per_episode": float(episodes["tool_calls"].float().mean()),
            **{k: metrics[k] for k in ("loss_objective", "kl_to_ref", "clip_fraction", "zero_variance_fraction")},
        }
        history.append(row)
        print(f"iteration {iteration}: success {row['success_rate']:.2f}  rewards {row['rewards']}  "
              f"tool calls per episode {row['tool_calls_per_episode']:.2f}")
        print(f"  advantages {row['advantages']}  kl {row['kl_to_ref']:.4f}  "
              f"zero-variance groups {row['zero_variance_fraction']:.2f}")
finally:
    env.close()

(OUT / "history.json").write_text(json.dumps(history, indent=1))
print("wrote", OUT / "history.json")

# %%
# Conclusion
# ----------
# The RL stage is three public calls around torchrl pieces: a batched env of evidence
# transforms (``make_group_env``), group rollouts through ``env.rollout``
# (``collect_groups``) and a replay buffer of decisions consumed by a ``LossModule``
# (``grpo_update`` + ``GRPOLoss``); a :class:`~talker_rl.modules.ToolCallingPolicy` puts the
# tools under the policy's control, and the call token is one more sampled decision the loss
# reinforces. On the point env with a briefly trained SFT policy, most
# groups are all-fail at first (zero variance, no signal but the KL anchor); groups with mixed
# outcomes are where the policy improves. ``talker-rl train-grpo --init <train-sft out>`` runs
# the same loop on Lift with checkpoints and a held-out evaluation.
