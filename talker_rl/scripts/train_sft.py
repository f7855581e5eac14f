"""``talker-rl train-sft``: in-context post-training of InContextVLA on demonstrations.

Reads top to bottom: the arguments, :func:`load_dataset` (demos -> action
chunks of ``chunk_size`` steps that never cross an episode, their tokens, the
captions), then :func:`run`: seed, build the policy and
:class:`~talker_rl.objectives.MaskedBCLoss` for the scheme, resume from the
latest checkpoint of ``--out`` when there is one, and the training loop in
plain sight (sample a batch, loss, backward, clip, AdamW step, log,
checkpoint).

Schemes (paper, "Injection vs. Generation under matched evidence"):
    ``inject-action-only`` (c, ours): evidence injected, only the separator
    and the action tokens supervised. ``inject-supervise-text`` (b): evidence
    injected and supervised. ``generate`` (a, Gen-CoT): trained like (b), the
    saved policy writes its evidence at inference (``evidence="generate"``).
Demos without captions (no ``schema.CAPTION_KEY``) train with empty
captions: plain behaviour cloning.

Resume: every ``--checkpoint-every`` steps ``<out>/checkpoints/step_NNNNNN/``
receives the policy (safetensors + JSON) and ``trainer_state.pt`` (optimizer,
the batch sampler's and torch's RNG states; read with ``weights_only=True``).
Started again with the same arguments, the run continues from the latest
checkpoint with the same batches, and its weights equal those of an
uninterrupted run bit for bit.

Metrics (logged every ``--log-every`` steps through a TorchRL logger under
``<out>/logs``; step = optimizer step):
    ``loss_action``: mean cross-entropy of the supervised action tokens and separators.
    ``loss_text``: mean cross-entropy of the evidence tokens, times ``--text-coef`` (schemes a/b).
    ``action_accuracy``: fraction of supervised action tokens predicted exactly (argmax).
    ``separator_accuracy``: fraction of separators predicted exactly.
    ``text_accuracy``: fraction of evidence tokens predicted exactly (schemes a/b).
    ``grad_norm``: gradient norm before clipping.
    ``lr``: learning rate of the step (linear warm-up, then cosine decay to 10 %).
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch

__all__ = ["TrainSFTConfig", "run", "add_arguments", "load_dataset", "latest_checkpoint"]

_CHECKPOINTS = "checkpoints"
_TRAINER_STATE = "trainer_state.pt"
_POLICY = "policy"
_CONFIG = "train_config.json"
# Arguments that may change between an interrupted run and its resumption.
_RESUMABLE = {"steps", "resume", "logger", "log_every", "checkpoint_every", "keep_checkpoints", "threads"}


@dataclass
class TrainSFTConfig:
    """Arguments of ``talker-rl train-sft``."""

    demos: str = ""
    """demo directory written by `talker-rl collect` (optionally annotated with captions)"""
    scheme: Literal["inject-action-only", "inject-supervise-text", "generate"] = "inject-action-only"
    """supervision scheme: (c) inject-action-only, (b) inject-supervise-text, (a) generate (Gen-CoT)"""
    out: str = ""
    """output directory (default: runs/sft-<demos name>-<scheme>-seed<seed>)"""
    steps: int = 2000
    """optimizer steps in total (a resumed run continues up to this number)"""
    batch_size: int = 32
    """samples per step, drawn uniformly with replacement from every demo step"""
    lr: float = 3e-4
    """peak AdamW learning rate"""
    warmup_steps: int = 50
    """linear learning-rate warm-up steps"""
    weight_decay: float = 0.01
    """AdamW weight decay"""
    grad_clip: float = 1.0
    """gradient-norm clipping threshold (0: no clipping)"""
    text_coef: float = 1.0
    """weight of loss_text (schemes inject-supervise-text and generate)"""
    seed: int = 0
    """seed of the initial weights and of the batch sampler"""
    chunk_size: int = 8
    """actions predicted per decision"""
    num_bins: int = 256
    """action-token bins per dimension"""
    action_low: float = -1.0
    """lower action bound of the tokenizer, every dimension (actions are clamped)"""
    action_high: float = 1.0
    """upper action bound of the tokenizer, every dimension"""
    use_state: bool = True
    """feed the proprio state to the policy"""
    backbone: str = ""
    """causal-LM hub id or directory (empty: the default small Qwen2 from the sizes below)"""
    hidden_size: int = 128
    """default backbone width"""
    num_layers: int = 4
    """default backbone layers"""
    num_heads: int = 4
    """default backbone attention heads"""
    image_patch_size: int = 8
    """patch size of the default image encoder"""
    image_grid_size: int = 4
    """image tokens per side of the default image encoder"""
    max_length: int = 256
    """context budget of a prompt in tokens (over-long captions are cut, never the actions)"""
    checkpoint_every: int = 500
    """steps between checkpoints (the last step is always saved)"""
    keep_checkpoints: int = 3
    """checkpoints kept on disk, newest first (0: all)"""
    log_every: int = 10
    """steps between logged metrics"""
    resume: bool = True
    """continue from the latest checkpoint of --out when there is one"""
    logger: Literal["csv", "tensorboard", "none"] = "csv"
    """TorchRL logger (written under <out>/logs)"""
    threads: int = 0
    """torch intra-op threads (0: leave torch's default)"""

    def __post_init__(self) -> None:
        from talker_rl.modules import SCHEMES

        if not self.demos:
            raise ValueError("demos must be set: pass --demos DIR (a directory written by `talker-rl collect`).")
        if self.scheme not in SCHEMES:
            raise ValueError(f"Unknown scheme {self.scheme!r}. Available: {list(SCHEMES)}.")
        for name in ("steps", "batch_size", "chunk_size", "num_bins", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        for name in ("warmup_steps", "keep_checkpoints", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.lr <= 0 or self.grad_clip < 0 or self.weight_decay < 0 or self.text_coef < 0:
            raise ValueError(
                f"lr must be > 0 and grad_clip, weight_decay, text_coef >= 0, got lr={self.lr}, "
                f"grad_clip={self.grad_clip}, weight_decay={self.weight_decay}, text_coef={self.text_coef}."
            )
        if self.action_high <= self.action_low:
            raise ValueError(f"action_high ({self.action_high}) must be > action_low ({self.action_low}).")
        if not self.out:
            name = Path(self.demos).resolve().name
            self.out = str(Path("runs") / f"sft-{name}-{self.scheme}-seed{self.seed}")


# -- data ---------------------------------------------------------------------------------
def load_dataset(config: TrainSFTConfig) -> dict:
    """Every demo step as a training sample: observation, instruction, caption, target chunk.

    Returns:
        ``{"data": TensorDict [N] (image, state, action tokens, action_is_pad),
        "instructions": [N] str, "captions": [N] str, "action_dim", "state_dim",
        "has_captions"}``.

    Raises:
        FileNotFoundError, RuntimeError: from :func:`talker_rl.data.load_demos`.
    """
    from tensordict import TensorDict
    from torchrl.data.vla import UniformActionTokenizer
    from torchrl.envs.transforms import ActionChunkTransform

    from talker_rl import schema
    from talker_rl.data import EPISODE_KEY, load_demos

    stored = load_demos(config.demos)[:]
    steps = stored.shape[0]
    actions = torch.as_tensor(stored.get(schema.ACTION_KEY)).float()
    episodes = torch.as_tensor(stored.get(EPISODE_KEY))
    # An episode ends where the next step belongs to another one: chunks stop there.
    done = torch.ones(steps, 1, dtype=torch.bool)
    done[:-1, 0] = episodes[1:] != episodes[:-1]
    chunks = ActionChunkTransform(config.chunk_size)(
        TensorDict({schema.ACTION_KEY: actions, ("next", "done"): done}, batch_size=[steps])
    )
    tokenizer = UniformActionTokenizer(
        config.num_bins, low=config.action_low, high=config.action_high, action_dim=actions.shape[-1]
    )
    data = TensorDict(
        {
            schema.IMAGE_KEY: torch.as_tensor(stored.get(schema.IMAGE_KEY)),
            schema.ACTION_TOKENS_KEY: tokenizer.encode(chunks.get(schema.ACTION_CHUNK_KEY)),
            schema.ACTION_IS_PAD_KEY: chunks.get(schema.ACTION_IS_PAD_KEY),
        },
        batch_size=[steps],
    )
    state_dim = None
    if config.use_state:
        state = torch.as_tensor(stored.get(schema.STATE_KEY)).float()
        data.set(schema.STATE_KEY, state)
        state_dim = state.shape[-1]
    instructions = list(stored.get(schema.INSTRUCTION_KEY).tolist())
    has_captions = schema.CAPTION_KEY in stored.keys(include_nested=True)
    captions = list(stored.get(schema.CAPTION_KEY).tolist()) if has_captions else [""] * steps
    return {
        "data": data,
        "instructions": instructions,
        "captions": captions,
        "action_dim": actions.shape[-1],
        "state_dim": state_dim,
        "has_captions": has_captions,
    }


def _batch(dataset: dict, indices: torch.Tensor):
    from tensordict import NonTensorStack

    from talker_rl import schema

    batch = dataset["data"][indices]
    rows = indices.tolist()
    batch.set(schema.INSTRUCTION_KEY, NonTensorStack(*[dataset["instructions"][i] for i in rows]))
    batch.set(schema.CAPTION_KEY, NonTensorStack(*[dataset["captions"][i] for i in rows]))
    return batch


# -- model ----------------------------------------------------------------------------------
def _build_policy(config: TrainSFTConfig, dataset: dict):
    from talker_rl.modules import InContextVLA

    return InContextVLA(
        config.backbone or None,
        action_dim=dataset["action_dim"],
        chunk_size=config.chunk_size,
        num_bins=config.num_bins,
        action_low=config.action_low,
        action_high=config.action_high,
        state_dim=dataset["state_dim"],
        max_length=config.max_length,
        evidence="generate" if config.scheme == "generate" else "inject",
        hidden_size=config.hidden_size,
        num_layers=config.num_layers,
        num_heads=config.num_heads,
        image_patch_size=config.image_patch_size,
        image_grid_size=config.image_grid_size,
    )


def _lr(config: TrainSFTConfig, step: int) -> float:
    """Learning rate of optimizer step ``step`` (0-based): warm-up, then cosine to 10 %."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(config.steps - config.warmup_steps, 1)
    progress = min((step - config.warmup_steps) / span, 1.0)
    return config.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


# -- checkpoints ------------------------------------------------------------------------------
def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete checkpoint directory under ``<out>/checkpoints``, or None."""
    root = Path(out) / _CHECKPOINTS
    if not root.is_dir():
        return None
    done = sorted(p for p in root.glob("step_*") if p.is_dir() and not p.name.endswith(".partial"))
    return done[-1] if done else None


def _save_checkpoint(out: Path, step: int, policy, optimizer, sampler: torch.Generator, keep: int) -> Path:
    root = out / _CHECKPOINTS
    final = root / f"step_{step:08d}"
    partial = final.with_name(final.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    policy.save_pretrained(partial / _POLICY)
    torch.save(
        {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "sampler_rng": sampler.get_state(),
            "torch_rng": torch.get_rng_state(),
        },
        partial / _TRAINER_STATE,
    )
    if final.exists():
        shutil.rmtree(final)
    partial.rename(final)
    if keep:
        for old in sorted(p for p in root.glob("step_*") if not p.name.endswith(".partial"))[:-keep]:
            shutil.rmtree(old)
    return final


def _load_checkpoint(path: Path, policy, optimizer, sampler: torch.Generator) -> int:
    from safetensors.torch import load_model

    load_model(policy, str(path / _POLICY / "model.safetensors"), strict=True)
    state = torch.load(path / _TRAINER_STATE, weights_only=True)
    optimizer.load_state_dict(state["optimizer"])
    sampler.set_state(state["sampler_rng"])
    torch.set_rng_state(state["torch_rng"])
    return int(state["step"])


def _check_resumable(out: Path, config: TrainSFTConfig) -> None:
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
    if kind == "none":
        return None
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="train_sft", log_dir=str(out / "logs"))
    from torchrl.record.loggers.csv import CSVLogger

    return CSVLogger(exp_name="train_sft", log_dir=str(out / "logs"))


@torch.no_grad()
def evaluate(policy, loss_fn, dataset: dict, *, batch_size: int) -> dict:
    """Loss terms and accuracies over every demo step (teacher-forced, no sampling).

    Returns:
        ``{"action_accuracy"}`` over the action tokens and ``{"loss_action"}``
        over the action tokens and separators.
    """
    was_training = policy.training
    policy.eval()
    steps = dataset["data"].shape[0]
    correct = actions = nll = supervised = 0.0
    for start in range(0, steps, batch_size):
        rows = torch.arange(start, min(start + batch_size, steps))
        out = loss_fn(_batch(dataset, rows))
        count = float(out["num_action_tokens"])  # action tokens + one separator per row
        nll += float(out["loss_action"]) * count
        supervised += count
        correct += float(out["action_accuracy"]) * (count - rows.numel())
        actions += count - rows.numel()
    policy.train(was_training)
    return {"action_accuracy": correct / max(actions, 1.0), "loss_action": nll / max(supervised, 1.0)}


# -- the run --------------------------------------------------------------------------------------
def run(config: TrainSFTConfig, *, progress: bool = True) -> dict:
    """Train (or continue training) and save the policy under ``config.out``; return a summary.

    Returns:
        ``{"out", "policy", "checkpoint", "start_step", "steps", "metrics",
        "final_action_accuracy", "has_captions", "seconds"}``; ``metrics`` are
        those of the last step, ``final_action_accuracy`` the teacher-forced
        action-token accuracy over every demo step at the end.

    Raises:
        ValueError: when ``out`` holds a run with other arguments.
    """
    from tqdm.auto import tqdm

    from talker_rl.objectives import MaskedBCLoss

    start_time = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    if not config.resume and out.exists():
        shutil.rmtree(out / _CHECKPOINTS, ignore_errors=True)
        (out / _CONFIG).unlink(missing_ok=True)
    _check_resumable(out, config)
    dataset = load_dataset(config)
    num_samples = dataset["data"].shape[0]

    torch.manual_seed(config.seed)
    policy = _build_policy(config, dataset)
    loss_fn = MaskedBCLoss(policy, scheme=config.scheme, text_coef=config.text_coef)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sampler = torch.Generator().manual_seed(config.seed)
    start = 0
    checkpoint = latest_checkpoint(out) if config.resume else None
    if checkpoint is not None:
        start = _load_checkpoint(checkpoint, policy, optimizer, sampler)
    logger = _make_logger(config.logger, out)
    if logger is not None and start == 0:
        logger.log_hparams(asdict(config))

    metrics: dict[str, float] = {}
    policy.train()
    bar = tqdm(range(start, config.steps), initial=start, total=config.steps, desc="train-sft", disable=not progress)
    for step in bar:
        indices = torch.randint(num_samples, (config.batch_size,), generator=sampler)
        losses = loss_fn(_batch(dataset, indices))
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        clip = config.grad_clip if config.grad_clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        for group in optimizer.param_groups:
            group["lr"] = _lr(config, step)
        optimizer.step()
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            metrics = {k: float(v.detach()) for k, v in losses.items() if not k.startswith("num_")}
            metrics.update(grad_norm=float(grad_norm), lr=_lr(config, step))
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(name, value, step=done)
            bar.set_postfix(loss=f"{float(total.detach()):.3f}", acc=f"{metrics['action_accuracy']:.2f}")
        if done % config.checkpoint_every == 0 or done == config.steps:
            checkpoint = _save_checkpoint(out, done, policy, optimizer, sampler, config.keep_checkpoints)
    bar.close()
    final = out / _POLICY
    if final.exists():
        shutil.rmtree(final)
    policy.save_pretrained(final)
    evaluation = evaluate(policy, loss_fn, dataset, batch_size=config.batch_size)
    if logger is not None:
        logger.log_scalar("final_action_accuracy", evaluation["action_accuracy"], step=config.steps)
    return {
        "out": str(out),
        "policy": str(final),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "start_step": start,
        "steps": config.steps,
        "metrics": metrics,
        "final_action_accuracy": evaluation["action_accuracy"],
        "has_captions": dataset["has_captions"],
        "seconds": time.perf_counter() - start_time,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, TrainSFTConfig)
