"""``talker-rl train-grpo``: trajectory-level RL (GRPO, paper Eq. 4-8) from an SFT checkpoint.

Reads top to bottom: the arguments, then :func:`run`: load the ``--init``
policy (a ``train-sft`` output) and its evidence record, wrap it for tempered
sampling (:class:`~talker_rl.rl.TemperatureSampling`), build
:class:`~talker_rl.objectives.GRPOLoss` (its frozen reference is the
``--init`` policy) and the group env (:func:`~talker_rl.rl.make_group_env`:
the evidence transforms of the record, chunk execution, the sparse reward
``R = success_weight * 1[success] + format_weight * 1[every tool call
parsed]``), resume from the latest checkpoint of ``--out`` when there is one,
then per iteration: collect ``--groups-per-iteration`` groups of
``--group-size`` sampled episodes (:func:`~talker_rl.rl.collect_groups` on
batched envs, or with ``--env-backend multi`` / ``ray``
:func:`~talker_rl.rl.collect_groups_on_collector` on torchrl's
``MultiSyncCollector`` / ``RayCollector`` workers),
update (:func:`~talker_rl.rl.grpo_update`: group-relative advantages, then
``--epochs`` passes of ``--batch-size`` minibatches from a torchrl replay
buffer, AdamW, gradient clipping), log, checkpoint. With ``--eval-episodes
N`` the ``--init`` policy and the trained one are evaluated greedily on the
same ``N`` held-out seeds (:func:`talker_rl.evaluation.evaluate`) at the end.

Seeds: group ``g`` of iteration ``i`` starts from env seed
``1_000_000 * (seed + 1) + i * groups_per_iteration + g``; the held-out
evaluation uses ``eval_seed + k``, ``k < eval_episodes`` (checked disjoint).

Devices and torchrun: ``--device`` places the policy, the loss's frozen
reference and the update minibatches (the envs stay on the CPU; the rollout
moves observations to the policy and actions back). Under ``torchrun
--nproc_per_node N`` (``--groups-per-iteration`` a multiple of ``N``),
rank ``r`` collects the groups ``r * G/N .. (r + 1) * G/N - 1`` of each
iteration (the same seeds and group ids as one process, split; each rank's
token sampling is re-seeded per iteration from ``seed``, the iteration and
the rank, so other tokens are sampled than in one process), the decisions of
all ranks are gathered on every rank, and :func:`~talker_rl.rl.grpo_update`
runs the same minibatches everywhere, each rank the loss of its shard, with
DDP averaging the gradients (the gradient of the whole minibatch). Rank 0
alone writes the logs, checkpoints and policy and runs ``--eval-episodes``.
A run resumes with the same world size exactly; with another one it
continues from the same weights, optimizer and minibatch generator, but the
ranks then sample other tokens.

A full-scale run (about 20 h on a 2-core CPU; ``runs/sft-lift`` from
``talker-rl train-sft --demos <annotated lift demos> --call-coef 0.5 ...``)::

    talker-rl train-grpo --init runs/sft-lift --env robosuite:Lift --out runs/grpo-lift \\
        --tool-calls --iterations 50 --groups-per-iteration 4 --group-size 16 --num-envs 16 \\
        --lr 1e-5 --beta 0.01 --clip-epsilon 0.2 --epochs 1 --batch-size 64 --temperature 1.0 \\
        --eval-episodes 100 --eval-seed 10000 --threads 2 --json

Each iteration plays ``4 * 16`` episodes of up to the env's horizon (Lift:
``max_episode_steps`` env steps each, rendered), so the collection dominates
the wall time. Its summary's ``eval`` entry holds the fields of
``docs/results/grpo.json`` (``task``, ``episodes``, the ``sft`` and
``sft_grpo`` held-out success rates, ``tool_calls_per_episode``, and the
per-seed outcomes of both policies); ``<out>/logs/curves.png`` is the
training-dynamics figure. The committed ``docs/results/grpo.json`` is a
smaller run (6 iterations of 2 x 8 episodes); its file records the commands.

Why not :class:`torchrl.trainers.algorithms.grpo.GRPOTrainer` (torchrl 0.14.1):
it is the generic :class:`~torchrl.trainers.Trainer` loop (``for batch in
collector``, frames counted against ``total_frames``, the replay buffer
extended with each yielded batch in ``pre_epoch``), so it needs a collector
that yields whole groups. The torchrl collectors yield frames (they
auto-reset finished workers and cut batches by frames or first-completed
trajectories); ``--env-backend multi`` / ``ray`` runs them and assembles
whole groups from their batches by episode tag
(:func:`~talker_rl.rl.collect_groups_on_collector`), and the advantage must
be computed on the complete groups before the buffer is filled, which the
trainer's hooks do per collected batch.
Its remaining pieces are LLM-specific (weight-sync to vLLM/SGLang, LLM
logging) or available directly: the loss is a torchrl ``LossModule``, the
buffer a torchrl ``ReplayBuffer``, checkpoints torchrl ``Checkpoint`` /
``CheckpointRotation``. The loop here is those pieces in plain sight.

Resume: every ``--checkpoint-every`` iterations (and after the last) a
torchrl :class:`~torchrl.checkpoint.Checkpoint` is written to
``<out>/checkpoints/step-NNNNNNNNNNNN/`` (step = iteration): the policy
(loadable by ``talker-rl eval``), the optimizer, the replay-buffer sampler's
generator and the global RNG states (Python, NumPy, torch: the token
sampling draws from torch's), the iteration in the metadata. Started again
with the same arguments, the run continues with the same episodes and
minibatches; its weights equal an uninterrupted run's bit for bit.

Metrics (logged per iteration through a TorchRL logger under
``<out>/logs``; step = iteration; with the csv logger and matplotlib,
``<out>/logs/curves.png`` plots them):
    ``success_rate``: fraction of the iteration's sampled episodes that succeeded.
    ``mean_reward``: mean episode reward ``R`` (Eq. 5).
    ``tool_calls_per_episode``: mean evidence-tool calls per sampled episode
    (all tools, from the evidence transforms' counters; 0 without evidence;
    with ``--tool-calls``: the decisions at which the policy called the tools).
    ``mean_decisions``: mean decisions (policy calls) per episode.
    ``loss_objective``: clipped surrogate ``-min(r A, clip(r) A)`` (mean over
    the minibatches of the iteration).
    ``loss_kl_to_ref``: ``beta`` times the k3 KL to the ``--init`` policy.
    ``clip_fraction``: fraction of action (and, with ``--tool-calls``, call) tokens whose ratio left ``[1 - eps, 1 + eps]``.
    ``kl_to_ref``: the k3 KL estimate to the reference (not scaled).
    ``ess``: normalised effective sample size of the per-decision importance weights.
    ``group_reward_std``: mean within-group reward standard deviation.
    ``zero_variance_fraction``: fraction of decisions from groups whose
    rewards are all equal (advantage 0: only the KL term acts on them).
    ``grad_norm``: mean gradient norm before clipping.
"""
from __future__ import annotations

import argparse
import functools
import json
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch

# the picklable base-env factory of evaluation (make_env with the horizon); tests swap it
from talker_rl.evaluation._evaluate import _TaskEnv as _BaseEnv

__all__ = ["TrainGRPOConfig", "run", "add_arguments", "train_seeds"]

_CONFIG = "train_config.json"
# Arguments that may change between an interrupted run and its resumption.
_RESUMABLE = {
    "iterations", "resume", "logger", "checkpoint_every", "keep_checkpoints", "threads", "eval_episodes",
    "eval_seed", "env_backend", "num_envs", "device", "ray_address",
}
_SEED_STRIDE = 1_000_000


def train_seeds(seed: int, iteration: int, groups: int) -> list[int]:
    """Env seeds of the groups of one iteration (see the module docstring).

    Examples:
        >>> train_seeds(0, 2, 3)
        [1000006, 1000007, 1000008]
    """
    first = _SEED_STRIDE * (int(seed) + 1) + int(iteration) * int(groups)
    return list(range(first, first + int(groups)))


@dataclass
class TrainGRPOConfig:
    """Arguments of ``talker-rl train-grpo``."""

    init: str = ""
    """the SFT checkpoint to start from (and KL reference): a `talker-rl train-sft` --out directory or its policy/"""
    env: str = ""
    """env name (default: the checkpoint's training env; see `talker-rl envs`)"""
    out: str = ""
    """output directory (default: runs/grpo-<init name>-seed<seed>)"""
    iterations: int = 20
    """GRPO iterations in total (collect, then update; a resumed run continues up to this number)"""
    groups_per_iteration: int = 4
    """groups (initial states) sampled per iteration"""
    group_size: int = 16
    """rollouts per group, M (paper: 16); >= 2"""
    num_envs: int = 0
    """env workers (0: --group-size); serial / parallel: a multiple of --group-size (a wave plays whole groups)"""
    env_backend: Literal["serial", "parallel", "multi", "ray"] = "serial"
    """where the group rollouts run: serial (batched envs in this process), parallel (ParallelEnv, one process per worker; the episodes do not change), multi (torchrl's MultiSyncCollector over --num-envs worker processes) or ray (torchrl's RayCollector, --num-envs Ray actors; pip install talker_rl[distributed]); multi / ray seed each decision's draws from the episode, so they sample other tokens than serial / parallel but the same for any --num-envs"""
    ray_address: str = ""
    """with --env-backend ray: an existing Ray cluster ("auto" or HOST:PORT; empty: start a local one)"""
    lr: float = 1e-5
    """AdamW learning rate"""
    weight_decay: float = 0.0
    """AdamW weight decay"""
    grad_clip: float = 1.0
    """gradient-norm clipping threshold (0: no clipping)"""
    clip_epsilon: float = 0.2
    """ratio clipping range epsilon (Eq. 8)"""
    beta: float = 0.01
    """weight of the k3 KL anchor to the --init policy (paper: 0.01)"""
    epochs: int = 1
    """passes over an iteration's decisions"""
    batch_size: int = 64
    """decisions per minibatch (one optimizer step each)"""
    seed: int = 0
    """seed of the training episodes, the token sampling and the minibatch order"""
    max_steps: int = 0
    """env steps per episode (0: the env's horizon)"""
    replan_every: int = 0
    """actions executed per decision (0: the whole chunk)"""
    temperature: float = 1.0
    """sampling temperature of the action tokens (the loss uses the same tempered distribution)"""
    success_weight: float = 1.0
    """alpha_s: reward of a successful episode (Eq. 5)"""
    format_weight: float = 0.1
    """alpha_f: reward when every tool call of the episode parsed (Eq. 5)"""
    evidence: Literal["auto", "none"] = "auto"
    """auto: the evidence of the checkpoint's record (In-Context: the tool pipeline; BC: empty captions); none: empty"""
    tool_calls: bool = False
    """the policy's call head decides at every decision whether the record's tools run (an --init from `train-sft --call-coef`); the call token enters the GRPO ratio and KL, tool calls per episode count the policy's calls"""
    image_size: int = 0
    """rendered image size (0: the checkpoint's training size)"""
    checkpoint_every: int = 1
    """iterations between checkpoints (the last iteration is always saved)"""
    keep_checkpoints: int = 3
    """checkpoints kept on disk, newest first (0: all)"""
    resume: bool = True
    """continue from the latest checkpoint of --out when there is one"""
    logger: Literal["csv", "tensorboard", "wandb", "none"] = "csv"
    """TorchRL logger (written under <out>/logs; tensorboard / wandb need their extras, wandb runs offline)"""
    threads: int = 0
    """torch intra-op threads (0: leave torch's default)"""
    device: str = "auto"
    """auto (CUDA when available, else CPU), cpu, cuda, cuda:N or mps: the policy, its frozen KL reference and the update batches (the envs stay on the CPU; observations and actions are moved)"""
    eval_episodes: int = 0
    """held-out greedy episodes for the --init and the trained policy at the end (0: no evaluation)"""
    eval_seed: int = 10000
    """first seed of the held-out evaluation episodes"""

    def __post_init__(self) -> None:
        if not self.init:
            raise ValueError("init must be set: pass --init CKPT (the --out directory of `talker-rl train-sft`).")
        if int(self.group_size) < 2:
            raise ValueError(
                f"group_size must be >= 2 for a group-relative advantage, got {self.group_size}. "
                "Use --group-size 16 (the paper's M) or at least 2."
            )
        for name in ("iterations", "groups_per_iteration", "epochs", "batch_size", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        for name in ("num_envs", "max_steps", "replan_every", "keep_checkpoints", "threads", "eval_episodes",
                     "image_size", "seed", "eval_seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.env_backend not in ("serial", "parallel", "multi", "ray"):
            raise ValueError(
                f"env_backend must be 'serial', 'parallel', 'multi' or 'ray', got {self.env_backend!r}."
            )
        if self.ray_address and self.env_backend != "ray":
            raise ValueError(f"ray_address={self.ray_address!r} needs --env-backend ray, got {self.env_backend!r}.")
        if self.num_envs and self.num_envs % self.group_size and self.env_backend in ("serial", "parallel"):
            raise ValueError(
                f"num_envs={self.num_envs} must be a multiple of group_size={self.group_size} (the workers of a "
                f"wave play whole groups); use --num-envs {self.group_size * max(1, self.num_envs // self.group_size)}."
            )
        if not self.lr > 0 or self.grad_clip < 0 or self.weight_decay < 0:
            raise ValueError(
                f"lr must be > 0 and grad_clip, weight_decay >= 0, got lr={self.lr}, grad_clip={self.grad_clip}, "
                f"weight_decay={self.weight_decay}."
            )
        if not 0.0 < self.clip_epsilon < 1.0:
            raise ValueError(f"clip_epsilon must lie in (0, 1), got {self.clip_epsilon}.")
        if not self.beta >= 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}.")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}.")
        if self.success_weight < 0 or self.format_weight < 0 or self.success_weight + self.format_weight == 0:
            raise ValueError(
                f"success_weight and format_weight must be >= 0 and not both 0, got {self.success_weight} and "
                f"{self.format_weight}."
            )
        if self.evidence not in ("auto", "none"):
            raise ValueError(f"Unknown evidence {self.evidence!r}. Available: ['auto', 'none'].")
        if self.tool_calls and self.evidence == "none":
            raise ValueError(
                "--tool-calls runs the checkpoint's evidence tools when the policy calls them, but --evidence none "
                "removes them; pass --evidence auto."
            )
        from talker_rl._device import resolve_device

        resolve_device(self.device, argument="--device")  # ValueError naming the fix: no such device here
        first = train_seeds(self.seed, 0, 1)[0]
        last = first + self.iterations * self.groups_per_iteration
        if self.eval_episodes and self.eval_seed < last and first < self.eval_seed + self.eval_episodes:
            raise ValueError(
                f"the evaluation seeds [{self.eval_seed}, {self.eval_seed + self.eval_episodes}) overlap the "
                f"training seeds [{first}, {last}); pass an --eval-seed outside them (default 10000)."
            )
        if not self.out:
            self.out = str(Path("runs") / f"grpo-{Path(self.init).resolve().name}-seed{self.seed}")


def _check_resumable(out: Path, config: TrainGRPOConfig) -> None:
    path = out / _CONFIG
    current = {k: v for k, v in asdict(config).items() if k not in _RESUMABLE}
    if path.exists():
        previous = {k: v for k, v in json.loads(path.read_text()).items() if k not in _RESUMABLE}
        changed = sorted(k for k in current if previous.get(k) != current[k])
        if changed:
            raise ValueError(
                f"{out} holds a run with other arguments ({', '.join(f'{k}={previous.get(k)!r}' for k in changed)}); "
                "resume with the same arguments, or use another --out (or --no-resume to start over)."
            )
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(asdict(config), indent=1))


def _make_logger(kind: str, out: Path):
    """A TorchRL logger from ``get_logger`` (``None`` for ``"none"``); wandb runs offline."""
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {"wandb_kwargs": {"mode": "offline", "dir": str(out / "logs")}} if kind == "wandb" else {}
    return get_logger(kind, logger_name=str(out / "logs"), experiment_name="train_grpo", **kwargs)


def _load_init(init: str) -> dict:
    from talker_rl.evaluation import load_policy

    path = Path(init)
    if not path.exists():
        raise FileNotFoundError(
            f"--init {init}: no such checkpoint. Pass the --out directory of `talker-rl train-sft` (or its policy/ "
            "or checkpoints/step-N/ sub-directory)."
        )
    return load_policy(path)


def _episode_metrics(episodes) -> dict[str, float]:
    return {
        "success_rate": float(episodes["success"].float().mean()),
        "mean_reward": float(episodes["reward"].mean()),
        "tool_calls_per_episode": float(episodes["tool_calls"].float().mean()),
        "mean_decisions": float(episodes["decisions"].float().mean()),
    }


def _batched_backend(config: TrainGRPOConfig) -> str:
    """The batched-env backend of the held-out evaluation (the collector backends evaluate on ParallelEnv)."""
    return config.env_backend if config.env_backend in ("serial", "parallel") else "parallel"


def _held_out(checkpoint, config: TrainGRPOConfig, env_name: str, execute: int, progress: bool) -> dict:
    from talker_rl.evaluation import evaluate

    results = evaluate(
        checkpoint, env=env_name, episodes=config.eval_episodes, seed=config.eval_seed, max_steps=config.max_steps,
        replan_every=execute, evidence=config.evidence, image_size=config.image_size,
        num_envs=min(config.num_envs or config.group_size, config.eval_episodes), backend=_batched_backend(config),
        progress=progress,
    )
    rows = results["episodes"]
    return _held_out_summary([config.eval_seed + k for k in range(len(rows))], [bool(r["success"]) for r in rows],
                             [sum(r["tool_calls"].values()) for r in rows])


def _held_out_summary(seeds: list[int], successes: list[bool], tool_calls: list[int]) -> dict:
    """Rates over the held-out episodes, and per episode (seed order) for paired comparisons."""
    return {
        "success_rate": sum(successes) / len(successes),
        "tool_calls_per_episode": sum(tool_calls) / len(tool_calls),
        "per_episode": {"seed": list(seeds), "success": list(successes), "tool_calls": list(tool_calls)},
    }


def _held_out_calls(checkpoint, config: TrainGRPOConfig, env_name: str, execute: int, progress: bool, *, calls: dict,
                    size, max_steps: int) -> dict:
    """Greedy held-out episodes of a tool-calling policy (``--tool-calls``): its own calls run the tools.

    :func:`talker_rl.evaluation.evaluate` runs the evidence in the env (heuristic keyframes), not the policy's
    calls, so the comparison of ``--tool-calls`` runs plays the seeds here: worker ``i`` of a wave gets seed
    ``eval_seed + k`` (``set_seed(static_seed=True)``, as evaluation seeds each worker), the policy acts greedily
    through a :class:`~talker_rl.modules.ToolCallingPolicy`, the tool calls are the policy's.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from tqdm.auto import tqdm

    from talker_rl import schema
    from talker_rl.modules import ToolCallingPolicy
    from talker_rl.rl import make_group_env

    policy = _load_init(str(checkpoint))["policy"].eval()
    caller = ToolCallingPolicy(policy, calls)
    workers = max(1, min(config.num_envs or config.group_size, config.eval_episodes))
    env = make_group_env(_BaseEnv(env_name, size, max_steps), num_envs=workers, max_steps=max_steps, execute=execute,
                         success_weight=config.success_weight, format_weight=config.format_weight,
                         backend=_batched_backend(config), tool_calls=True)
    seeds = [config.eval_seed + k for k in range(config.eval_episodes)]
    successes, tool_calls = [], []
    try:
        for first in tqdm(range(0, len(seeds), workers), desc="held-out", disable=not progress):
            wave = seeds[first:first + workers]
            if env.is_closed:
                env.start()
            for i in range(workers):  # extra workers of the last wave replay a seed; dropped
                (env if workers == 1 else env[i:i + 1]).set_seed(wave[i % len(wave)], static_seed=True)
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                rollout = env.rollout(max_steps, caller, tensordict=env.reset(), auto_reset=False,
                                      break_when_any_done=False, break_when_all_done=True)
            done = rollout.get(("next", schema.DONE_KEY)).reshape(workers, rollout.shape[1], -1).any(-1)
            success = rollout.get(("next", schema.SUCCESS_KEY)).reshape(workers, rollout.shape[1], -1).any(-1)
            count = rollout.get(schema.TOOL_CALL_COUNT_KEY).reshape(workers, rollout.shape[1])
            for i in range(len(wave)):
                end = int(done[i].nonzero()[0]) + 1 if bool(done[i].any()) else rollout.shape[1]
                successes.append(bool(success[i, :end].any()))
                tool_calls.append(int(count[i, :end].sum()))
    finally:
        if not env.is_closed:
            env.close()
    return _held_out_summary(seeds, successes, tool_calls)


def run(config: TrainGRPOConfig, *, progress: bool = True) -> dict:
    """Train (or continue training) with GRPO and save the policy under ``config.out``; return a summary.

    Returns:
        ``{"out", "policy", "checkpoint", "start_iteration", "iterations",
        "metrics" (those of the last iteration), "history" (one metrics dict
        per iteration run by this call), "eval" (None, or the held-out
        comparison: ``task``, ``episodes``, ``sft``, ``sft_grpo``,
        ``tool_calls_per_episode``), "curves", "seconds"}``.

    Raises:
        FileNotFoundError: when ``init`` does not exist or holds no policy.
        ValueError: when ``out`` holds a run with other arguments, the
            checkpoint is a Gen-CoT policy or does not fit the env, or a
            reward is not finite.
    """
    from talker_rl.distributed import init_distributed

    ctx = init_distributed(config.device)  # joins the torchrun process group when launched by torchrun
    try:
        return _run(config, ctx, progress=progress)
    finally:
        ctx.close()


def _rank_seed(seed: int, iteration: int, rank: int) -> int:
    """The torch seed of rank ``rank``'s token sampling in iteration ``iteration`` under torchrun.

    Re-seeding every iteration makes a resumed run (same world size) sample
    the same tokens without saving each rank's RNG state.

    Examples:
        >>> _rank_seed(0, 2, 1) != _rank_seed(0, 2, 0) != _rank_seed(0, 3, 0)
        True
    """
    return ((int(seed) + 1) * 1_000_003 + int(iteration)) * 4_099 + int(rank)


def _gather(data, ctx):
    """Every rank's ``data`` ``[N_r]`` concatenated in rank order, on every rank (CPU)."""
    parts = [None] * ctx.world_size
    torch.distributed.all_gather_object(parts, data.cpu())
    return torch.cat(parts)


def _run(config: TrainGRPOConfig, ctx, *, progress: bool) -> dict:
    """The body of :func:`run` on this rank of ``ctx`` (a :class:`~talker_rl.distributed.DistributedContext`)."""
    from tqdm.auto import tqdm

    from talker_rl.data import build_evidence
    from talker_rl.distributed import LossForDDP
    from talker_rl.envs import make_env
    from talker_rl.evaluation import checkpoint_rotation, latest_checkpoint, save_curves, save_policy, training_checkpoint
    from talker_rl.evaluation._evaluate import _check_compatible, caption_mode
    from talker_rl.objectives import GRPOLoss
    from talker_rl.modules import ToolCallingPolicy
    from talker_rl.rl import TemperatureSampling, collect_groups, collect_groups_on_collector, grpo_update, make_group_env

    start_time = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    if config.groups_per_iteration % ctx.world_size:
        raise ValueError(
            f"--groups-per-iteration {config.groups_per_iteration} must be a multiple of the world size "
            f"{ctx.world_size} (each rank collects whole groups); pass e.g. --groups-per-iteration "
            f"{(config.groups_per_iteration // ctx.world_size + 1) * ctx.world_size}."
        )
    device = ctx.device
    loaded = _load_init(config.init)  # FileNotFoundError / ValueError before anything is written
    mode = caption_mode(loaded["kind"], config.evidence, loaded.get("evidence"), path=loaded["path"])
    if mode == "generate":
        raise ValueError(
            f"{loaded['path']!r} is a Gen-CoT policy; train-grpo trains In-Context or BC policies (its generated "
            "evidence would be sampled again at loss time)."
        )
    env_name = config.env or loaded.get("env") or ""
    if not env_name:
        raise ValueError("env must be set: the checkpoint does not record its training env; pass --env NAME.")
    policy = loaded["policy"]
    if config.replan_every > policy.chunk_size:
        raise ValueError(
            f"replan_every={config.replan_every} exceeds the policy's chunk_size={policy.chunk_size}; use "
            f"--replan-every between 1 and {policy.chunk_size} (0: the whole chunk)."
        )
    execute = config.replan_every or policy.chunk_size
    trained_size = loaded.get("image_size")
    size = config.image_size or (tuple(trained_size) if trained_size else 0)
    probe = make_env(env_name, **({"image_size": size} if size else {}))
    try:
        _check_compatible(loaded, probe, env_name)
        max_steps = config.max_steps or int(probe.max_episode_steps)
    finally:
        probe.close()
    out = Path(config.out)
    if ctx.is_main:  # rank 0 alone writes
        if not config.resume and out.exists():
            shutil.rmtree(out / "checkpoints", ignore_errors=True)
            shutil.rmtree(out / "logs", ignore_errors=True)
            (out / _CONFIG).unlink(missing_ok=True)
        _check_resumable(out, config)
    ctx.barrier()
    evidence = None
    if mode == "pipeline":
        recorded = loaded["evidence"]
        recorded = recorded.to_dict() if hasattr(recorded, "to_dict") else dict(recorded)
        evidence = functools.partial(build_evidence, {**recorded, "decision_every": execute})
    record = {k: (loaded["record"] or {}).get(k) for k in ("kind", "evidence", "env", "image_size", "demos")}
    record["kind"] = record["kind"] or "bc"
    record["env"] = record["env"] or env_name
    calls = None  # the record's evidence, run by the policy's calls (--tool-calls) instead of the env
    if config.tool_calls:
        if mode != "pipeline" or not getattr(policy, "tool_calls", False):
            raise ValueError(
                f"--tool-calls needs an In-Context policy with a tool-call head and an evidence record; "
                f"{loaded['path']!r} has {'no call head' if not getattr(policy, 'tool_calls', False) else 'no evidence'}"
                ". Train it with `talker-rl train-sft --call-coef 0.5` on annotated demos."
            )
        calls, evidence = recorded, None

    torch.manual_seed(config.seed)
    policy.to(device)  # before the loss: its frozen reference copy is made on the same device
    actor = TemperatureSampling(policy, temperature=config.temperature, blank_captions=mode == "empty")
    loss_fn = GRPOLoss(actor, clip_epsilon=config.clip_epsilon, beta=config.beta)  # reference: the --init weights
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sampler = torch.Generator().manual_seed(config.seed)
    saver = training_checkpoint(policy, optimizer, sampler, record)
    rotation = checkpoint_rotation(out, config.keep_checkpoints)
    on_collector = config.env_backend in ("multi", "ray")
    env = None if on_collector else make_group_env(
        _BaseEnv(env_name, size, max_steps), num_envs=config.num_envs or config.group_size, max_steps=max_steps,
        evidence=evidence, execute=execute, success_weight=config.success_weight,
        format_weight=config.format_weight, backend=config.env_backend, tool_calls=config.tool_calls,
    )
    # --tool-calls: the policy calls the tools itself; the loss recomputes its stored decisions with `actor`
    rollout_policy = actor if calls is None else ToolCallingPolicy(actor, calls)
    logger = _make_logger(config.logger, out) if ctx.is_main else None
    policy.eval()  # no dropout: the sampled episodes and the loss's ratio see the same network
    if env is not None:
        env.start()  # before the RNG states are restored, as in an uninterrupted run
    start = 0
    checkpoint = latest_checkpoint(out) if config.resume else None
    if checkpoint is not None:
        saver.load(checkpoint, map_location=device)  # last: restores the RNG states the next iteration draws from
        start = int(saver.manifest(checkpoint)["metadata"]["step"])
    elif logger is not None:
        logger.log_hparams(asdict(config))

    history: list[dict] = []
    metrics: dict[str, float] = {}
    ddp = None
    if ctx.enabled:  # after the resume: DDP broadcasts rank 0's weights
        ddp = torch.nn.parallel.DistributedDataParallel(
            LossForDDP(loss_fn), device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True, broadcast_buffers=False,
        )
    share = config.groups_per_iteration // ctx.world_size
    bar = tqdm(range(start, config.iterations), initial=start, total=config.iterations, desc="train-grpo",
               unit="iter", disable=not progress or not ctx.is_main)
    try:
        for iteration in bar:
            seeds = train_seeds(config.seed, iteration, config.groups_per_iteration)
            if ctx.enabled:  # this rank's groups: disjoint seeds, its own token-sampling stream
                torch.manual_seed(_rank_seed(config.seed, iteration, ctx.rank))
                seeds = seeds[ctx.rank * share:(ctx.rank + 1) * share]
            offset = iteration * config.groups_per_iteration + ctx.rank * share
            if on_collector:  # the workers sample, each decision seeded from the iteration, rank and episode
                decisions, episodes = collect_groups_on_collector(
                    rollout_policy, _BaseEnv(env_name, size, max_steps), seeds=seeds, group_size=config.group_size,
                    max_steps=max_steps, evidence=evidence, execute=execute, success_weight=config.success_weight,
                    format_weight=config.format_weight, group_offset=offset, backend=config.env_backend,
                    workers=config.num_envs or config.group_size, sample_seed=_rank_seed(config.seed, iteration, ctx.rank),
                    torch_threads=1, ray_address=config.ray_address or None, device=device,
                )
            else:  # sampled under InteractionType.RANDOM inside collect_groups
                decisions, episodes = collect_groups(
                    rollout_policy, env, seeds=seeds, group_size=config.group_size, max_steps=max_steps,
                    group_offset=offset,
                )
            if ctx.enabled:  # every rank updates on the whole iteration (its shard of each minibatch)
                decisions, episodes = _gather(decisions, ctx), _gather(episodes, ctx)
            update = grpo_update(
                loss_fn, optimizer, decisions, epochs=config.epochs, batch_size=config.batch_size,
                generator=sampler, grad_clip=config.grad_clip, device=device, distributed=ctx, ddp_module=ddp,
            )
            done = iteration + 1
            metrics = {**_episode_metrics(episodes), **update}
            history.append(metrics)
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(name, float(value), step=done)
            bar.set_postfix(success=f"{metrics['success_rate']:.2f}", reward=f"{metrics['mean_reward']:.3f}",
                            kl=f"{metrics['kl_to_ref']:.4f}")
            if done % config.checkpoint_every == 0 or done == config.iterations:
                if ctx.is_main:
                    checkpoint = rotation.save(saver, step=done, metadata={"step": done, "world_size": ctx.world_size})
                ctx.barrier()  # no rank runs ahead of a checkpoint being written
    finally:
        bar.close()
        if env is not None and not env.is_closed:
            env.close()
    final = out / "policy"
    if ctx.is_main:
        if final.exists():
            shutil.rmtree(final)
        save_policy(policy, final, record)
    curves = save_curves(out / "logs") if logger is not None and config.logger == "csv" else None
    held_out = None
    if config.eval_episodes and ctx.is_main:
        evaluate_ = _held_out if calls is None else functools.partial(_held_out_calls, calls=calls, size=size,
                                                                      max_steps=max_steps)
        sft = evaluate_(config.init, config, env_name, execute, progress)
        grpo = evaluate_(final, config, env_name, execute, progress)
        held_out = {
            "task": env_name,
            "episodes": config.eval_episodes,
            "sft": sft["success_rate"],
            "sft_grpo": grpo["success_rate"],
            "tool_calls_per_episode": {"sft": sft["tool_calls_per_episode"], "sft_grpo": grpo["tool_calls_per_episode"]},
            "per_episode": {
                "seed": sft["per_episode"]["seed"],
                "sft": {k: sft["per_episode"][k] for k in ("success", "tool_calls")},
                "sft_grpo": {k: grpo["per_episode"][k] for k in ("success", "tool_calls")},
            },
        }
    return {
        "out": str(out),
        "policy": str(final),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "start_iteration": start,
        "iterations": config.iterations,
        "metrics": metrics,
        "history": history,
        "eval": held_out,
        "curves": None if curves is None else str(curves),
        "seconds": time.perf_counter() - start_time,
        "rank": ctx.rank,
        "world_size": ctx.world_size,
        "device": str(device),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, TrainGRPOConfig)
