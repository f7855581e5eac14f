"""``talker-rl train-sft``: in-context post-training of InContextVLA on demonstrations.

Reads top to bottom: the arguments, then :func:`run`: seed, build the
policy, the SFT dataset (:func:`talker_rl.data.make_sft_buffer`: the demos'
memory-mapped TorchRL replay buffer, sampled uniformly over every demo step,
with action chunks of ``chunk_size`` steps that never cross an episode, their
tokens and the prompts of the scheme built by torchrl transforms on every
sample; no demo image is loaded into RAM beyond the sampled rows) and
:class:`~talker_rl.objectives.MaskedBCLoss` for the scheme, resume from the
latest checkpoint of ``--out`` when there is one, and the training loop in
plain sight (sample a batch, loss, backward, clip, AdamW step, log,
checkpoint).

Schemes (paper, "Injection vs. Generation under matched evidence"):
    ``inject-action-only`` (c, ours): evidence injected, only the separator
    and the action tokens supervised. ``inject-supervise-text`` (b): evidence
    injected and supervised. ``generate`` (a, Gen-CoT): trained like (b), the
    saved policy writes its evidence at inference (``evidence="generate"``).
Evidence (``--evidence``): ``demos`` (the default) trains on the demos'
captions and requires annotated demos (``talker-rl data-engine --demos D
--write-to OUT``): plain demos raise a ``ValueError`` naming the fix, since an
In-Context scheme on them would silently be plain BC. ``none`` trains plain
behaviour cloning (every caption empty) on any demos. Every saved policy
directory holds ``evidence.json`` (:mod:`talker_rl.evaluation`): the kind
(in-context / bc / gen-cot), the complete evidence configuration of the
demos' ``annotation.json``, the env and the image size; ``talker-rl eval``
reads it from the checkpoint.

Resume: every ``--checkpoint-every`` steps a torchrl
:class:`~torchrl.checkpoint.Checkpoint` is written by a
:class:`~torchrl.checkpoint.CheckpointRotation` (``--keep-checkpoints``
newest kept) to ``<out>/checkpoints/step-NNNNNNNNNNNN/``: the policy
(``components/*-policy/``: safetensors + JSON + ``evidence.json``, loadable
by ``talker-rl eval``), the optimizer, the replay buffer's sampler RNG state
and the global RNG states (Python, NumPy, torch), the step in the manifest's
metadata.
Started again with the same arguments, the run continues from the latest
checkpoint with the same batches, and its weights equal those of an
uninterrupted run bit for bit, also after a ``SIGKILL`` in the middle of a
checkpoint write (checkpoints are staged and renamed into place; each one gets
a ``digest.json`` of its files' sizes and SHA-256). A newest checkpoint that
is corrupt (truncated or garbled file, unreadable manifest) is renamed
``corrupt-step-...`` (kept on disk) and the run resumes from the newest intact
one, with a warning (:func:`talker_rl.evaluation.load_latest_intact`). On
resume, the CSV metrics logged after the checkpoint's step are dropped, so
the curves hold each step once.

Devices and torchrun (``docs/scale_out.md``): ``--device`` places the policy,
the loss and the batches; ``--precision`` autocasts the forward (bf16 / fp16,
fp16 with a gradient scaler). ``--batch-size`` is the global batch of an
optimizer step: under ``torchrun --nproc_per_node N`` every rank draws the
same batch indices and trains on its disjoint ``1/N`` shard
(:meth:`~talker_rl.data.SFTDataset.shard`) in a
:class:`~torch.nn.parallel.DistributedDataParallel`, split into
``--grad-accum-steps`` micro-batches (``no_sync`` but on the last); each
loss term is weighted by its micro-batch's share of the global supervised
tokens (:func:`talker_rl.distributed.token_weights`), so the gradient is the
whole batch's whatever the world size and the accumulation, up to the order
of the float sums. Rank 0 alone writes (config, logs, checkpoints, policy);
the sampler state is the same on every rank, so a run resumes with another
world size, ``--grad-accum-steps`` or ``--device`` (``--prefetch 1`` is
refused under torchrun).

Data safety: ``--no-resume`` on an ``--out`` that holds a run (a checkpoint,
``policy/`` or logs) is refused; ``--overwrite`` moves the old run aside to
``<out>.old-<timestamp>`` (nothing is deleted) and starts over. The run
folder is relocatable: ``train_config.json`` is compared ignoring ``out``
(and the arguments of ``_RESUMABLE``), with ``demos`` compared as resolved
paths, and it is written only once every argument, the demos and the
policy have been validated; a stored config blocks other arguments only
while the folder holds a checkpoint to resume, so a failed start never
blocks its corrected command.

Metrics (logged every ``--log-every`` steps through a TorchRL logger,
``torchrl.record.loggers.get_logger``, under ``<out>/logs``; step = optimizer
step; with the csv logger and matplotlib installed, ``<out>/logs/curves.png``
plots them next to the CSV files):
    ``loss_action``: mean cross-entropy of the supervised action tokens and separators.
    ``loss_text``: mean cross-entropy of the evidence tokens, times ``--text-coef`` (schemes a/b).
    ``action_accuracy``: fraction of supervised action tokens predicted exactly (argmax).
    ``action_bin_error``: mean distance in bins between the argmax and the label of the action tokens.
    ``separator_accuracy``: fraction of separators predicted exactly.
    ``text_accuracy``: fraction of evidence tokens predicted exactly (schemes a/b).
    ``loss_target``: Huber loss of the target head's pixel estimate, times ``--target-coef``.
    ``target_pixel_error``: mean distance in pixels of that estimate from the oracle's.
    ``grad_norm``: gradient norm before clipping.
    ``lr``: learning rate of the step (linear warm-up, then cosine decay to 10 %).
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import torch

from talker_rl.evaluation._checkpoint import CHECKPOINTS_DIR as _CHECKPOINTS
from talker_rl.evaluation._checkpoint import POLICY_DIR as _POLICY
from talker_rl.evaluation._checkpoint import latest_checkpoint

__all__ = ["TrainSFTConfig", "run", "add_arguments", "latest_checkpoint"]

_CONFIG = "train_config.json"
# Arguments that may change between an interrupted run and its resumption.
# device and grad_accum_steps change where and in how many pieces a step runs, not its batch (see "Devices").
_RESUMABLE = {"steps", "resume", "overwrite", "logger", "log_every", "checkpoint_every", "keep_checkpoints", "threads",
              "device", "grad_accum_steps"}
# Compared as resolved paths (a run folder that was moved, or a relative path given from elsewhere).
_PATH_ARGS = ("demos", "backbone")


@dataclass
class TrainSFTConfig:
    """Arguments of ``talker-rl train-sft``."""

    demos: str = ""
    """demo directory: annotated by `talker-rl data-engine --write-to` (or plain, with --evidence none)"""
    evidence: Literal["demos", "none"] = "demos"
    """demos: train on the demos' captions (annotated demos required); none: plain BC, empty captions"""
    augment: Literal["none", "shift"] = "none"
    """image augmentation of the samples: none, or shift (random shift with replicate padding, DrQ-style)"""
    augment_pad: int = 4
    """largest shift in pixels of --augment shift"""
    occlude_target: float = 0.0
    """fraction of the samples whose named object is painted over in the image (its segmentation mask grown by --occlude-margin, filled with the image's median colour): the policy must take its position from the caption there; demos with segmentation; 0: off"""
    occlude_margin: int = 2
    """pixels added around the object's mask by --occlude-target"""
    occlude_fill: Literal["median", "interpolate"] = "median"
    """how --occlude-target paints: the image's median colour, or each row interpolated across the mask (follows the table's shading)"""
    scheme: Literal["inject-action-only", "inject-supervise-text", "generate"] = "inject-action-only"
    """supervision scheme: (c) inject-action-only, (b) inject-supervise-text, (a) generate (Gen-CoT)"""
    out: str = ""
    """output directory (default: runs/sft-<demos name>-<scheme>-seed<seed>)"""
    steps: int = 2000
    """optimizer steps in total (a resumed run continues up to this number)"""
    batch_size: int = 32
    """samples per optimizer step, drawn uniformly with replacement from every demo step (global: split over the torchrun ranks and the --grad-accum-steps micro-batches)"""
    grad_accum_steps: int = 1
    """micro-batches per optimizer step (gradient accumulation): each forward sees batch_size / (world_size * grad_accum_steps) samples"""
    device: str = "auto"
    """auto (CUDA when available, else CPU), cpu, cuda, cuda:N or mps; under torchrun each rank uses cuda:LOCAL_RANK"""
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    """autocast of the forward: auto (bf16 on a CUDA GPU that has it, else fp32), fp32, bf16, fp16 (CUDA, with a gradient scaler)"""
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
    call_coef: float = 0.0
    """weight of loss_call: build the policy with a tool-call head and train it to call where the demo step's stored caption is non-empty (the tools ran there; annotated demos, non_keyframe=empty); 0: no call head"""
    target_coef: float = 0.0
    """weight of loss_target: build the policy with a target head and train it to locate the object the instruction names (its pixel in every sampled row, from the simulator oracle's detection on the demos' segmentation; any --evidence); 0: no target head"""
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
    relative_action_dims: str = ""
    """action dimensions tokenized relative to the state at the decision (delta joint targets), e.g. 0-6,8-14 for the G1's two arms (grippers stay absolute); the state's same dimensions must be on the action's scale; empty: absolute actions"""
    relative_action_scale: float = 0.25
    """state units per relative action unit of --relative-action-dims (the bins cover +-scale around the state)"""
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
    encoder: Literal["patch", "conv-spatial-softmax"] = "patch"
    """image encoder: patch (--image-patch-size, --image-grid-size) or conv-spatial-softmax (keypoint tokens)"""
    num_keypoints: int = 32
    """keypoint tokens of --encoder conv-spatial-softmax"""
    encoder_channels: int = 32
    """conv channels of --encoder conv-spatial-softmax"""
    normalize_state: bool = False
    """z-score the proprio state with the demos' mean and std (saved with the policy)"""
    label_sigma: float = 0.0
    """std in bins of Gaussian action targets (HL-Gauss; 0: one-hot cross-entropy)"""
    action_decode: Literal["argmax", "local-mean"] = "argmax"
    """greedy readout of the saved policy: argmax bin, or the probability-weighted mean of nearby bins"""
    number_embedding: bool = False
    """value-aware embeddings of the caption's number tokens (NumberEmbedding)"""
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
    prefetch: int = 0
    """1: sample the next batch in a background thread while training on this one (0: off); with --augment shift the shifts then draw from their own generator (other batches than without prefetching)"""
    overwrite: bool = False
    """start over: move an existing run in --out aside to <out>.old-<timestamp> (nothing is deleted)"""
    logger: Literal["csv", "tensorboard", "wandb", "none"] = "csv"
    """TorchRL logger (written under <out>/logs; tensorboard / wandb need their extras, wandb runs offline)"""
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
        if not self.call_coef >= 0:
            raise ValueError(f"call_coef must be >= 0 (0: no call head), got {self.call_coef}.")
        if not self.target_coef >= 0:
            raise ValueError(f"target_coef must be >= 0 (0: no target head), got {self.target_coef}.")
        if self.call_coef > 0 and (self.evidence != "demos" or self.scheme == "generate"):
            raise ValueError(
                f"--call-coef {self.call_coef} trains the tool-call head on the demos' captions (call where a "
                f"caption is stored), which needs --evidence demos and an injecting scheme, got --evidence "
                f"{self.evidence} --scheme {self.scheme}; use --scheme inject-action-only or inject-supervise-text."
            )
        if self.scheme != "inject-action-only" and self.evidence == "none":
            raise ValueError(
                f"scheme={self.scheme!r} supervises the evidence text but --evidence none blanks every caption; "
                "train it on annotated demos with --evidence demos."
            )
        if self.evidence not in ("demos", "none"):
            raise ValueError(f"Unknown evidence {self.evidence!r}. Available: ['demos', 'none'].")
        if self.augment not in ("none", "shift"):
            raise ValueError(f"Unknown augment {self.augment!r}. Available: ['none', 'shift'].")
        if self.encoder not in ("patch", "conv-spatial-softmax"):
            raise ValueError(f"Unknown encoder {self.encoder!r}. Available: ['patch', 'conv-spatial-softmax'].")
        if self.num_keypoints < 1 or self.encoder_channels < 1:
            raise ValueError(
                f"num_keypoints and encoder_channels must be >= 1, got {self.num_keypoints} and {self.encoder_channels}."
            )
        if not self.label_sigma >= 0:
            raise ValueError(f"label_sigma must be >= 0 bins, got {self.label_sigma}.")
        if self.action_decode not in ("argmax", "local-mean"):
            raise ValueError(f"Unknown action_decode {self.action_decode!r}. Available: ['argmax', 'local-mean'].")
        if self.prefetch not in (0, 1):
            raise ValueError(f"prefetch must be 0 or 1, got {self.prefetch} (one prefetch thread keeps the batches reproducible).")
        if self.augment_pad < 0:
            raise ValueError(f"augment_pad must be >= 0, got {self.augment_pad}.")
        if not 0.0 <= self.occlude_target <= 1.0:
            raise ValueError(
                f"occlude_target must be in [0, 1] (the fraction of samples whose object is hidden), got {self.occlude_target}."
            )
        if self.occlude_margin < 0:
            raise ValueError(f"occlude_margin must be >= 0 pixels, got {self.occlude_margin}.")
        if self.occlude_fill not in ("median", "interpolate"):
            raise ValueError(f"Unknown occlude_fill {self.occlude_fill!r}. Available: ['median', 'interpolate'].")
        if self.action_high <= self.action_low:
            raise ValueError(f"action_high ({self.action_high}) must be > action_low ({self.action_low}).")
        from talker_rl.modules import parse_dims

        dims = parse_dims(self.relative_action_dims)  # ValueError naming the entry
        if dims and not (self.relative_action_scale > 0 and math.isfinite(self.relative_action_scale)):
            raise ValueError(
                f"relative_action_scale must be a positive finite number, got {self.relative_action_scale}."
            )
        if dims and not self.use_state:
            raise ValueError(
                f"--relative-action-dims {self.relative_action_dims} tokenizes actions relative to the state, "
                "which --no-use-state removes; keep the state or drop --relative-action-dims."
            )
        if self.grad_accum_steps < 1:
            raise ValueError(f"grad_accum_steps must be >= 1, got {self.grad_accum_steps}.")
        if self.batch_size % self.grad_accum_steps:
            raise ValueError(
                f"batch_size={self.batch_size} is not a multiple of grad_accum_steps={self.grad_accum_steps} (the "
                "micro-batches must have equal sizes): pass a --batch-size that is a multiple of --grad-accum-steps."
            )
        from talker_rl._device import autocast_dtype, resolve_device

        device = resolve_device(self.device, argument="--device")  # ValueError naming the fix: no such device here
        try:
            autocast_dtype(device, self.precision)
        except ValueError as error:
            raise ValueError(f"--precision {self.precision} on --device {self.device}: {error}") from None
        if not self.out:
            name = Path(self.demos).resolve().name
            self.out = str(Path("runs") / f"sft-{name}-{self.scheme}-seed{self.seed}")


# -- model ----------------------------------------------------------------------------------
def _demo_facts(demos: str) -> dict:
    """Action and state sizes, env name and image size of the demos (read from one stored episode)."""
    from talker_rl import schema
    from talker_rl.data import load_episode, read_manifest

    manifest = read_manifest(demos)
    if not manifest.get("episodes"):
        raise ValueError(f"{demos!r} holds no episode; collect demos first.")
    episode = load_episode(demos, manifest["episodes"][0]["index"])
    state = episode.get(schema.STATE_KEY, None)
    image = episode.get(schema.IMAGE_KEY)
    return {
        "env": manifest.get("env"),
        "action_dim": int(episode.get(schema.ACTION_KEY).shape[-1]),
        "state_dim": None if state is None else int(state.shape[-1]),
        "image_size": [int(image.shape[-2]), int(image.shape[-1])],
        # what the oracle detector reads to locate the named object (the target head's labels)
        "oracle_detection": all(
            episode.get(key, None) is not None
            for key in (schema.SEGMENTATION_KEY, schema.OBJECT_IDS_KEY, schema.OBJECT_NAMES_KEY)
        ),
    }


def _state_statistics(demos: str) -> dict:
    """``{"state_mean", "state_std"}`` over every demo step (std floored at 1e-3: constant joints)."""
    from talker_rl import schema
    from talker_rl.data import load_demos
    from talker_rl.data._sft import storage_column

    states = storage_column(load_demos(demos), schema.STATE_KEY).float()
    return {"state_mean": states.mean(0).tolist(), "state_std": states.std(0).clamp_min(1e-3).tolist()}


def _build_policy(config: TrainSFTConfig, facts: dict):
    from talker_rl.modules import InContextVLA, make_vision_encoder, parse_dims

    vision = None
    if config.encoder == "conv-spatial-softmax":
        vision = make_vision_encoder(
            config.encoder, config.hidden_size, channels=config.encoder_channels, num_keypoints=config.num_keypoints
        )
    use_state = config.use_state and facts["state_dim"] is not None
    norm = _state_statistics(config.demos) if config.normalize_state and use_state else {}
    return InContextVLA(
        config.backbone or None,
        vision_encoder=vision,
        action_decode=config.action_decode,
        number_embedding=config.number_embedding,
        **norm,
        action_dim=facts["action_dim"],
        chunk_size=config.chunk_size,
        num_bins=config.num_bins,
        action_low=config.action_low,
        action_high=config.action_high,
        state_dim=facts["state_dim"] if config.use_state else None,
        max_length=config.max_length,
        evidence="generate" if config.scheme == "generate" else "inject",
        hidden_size=config.hidden_size,
        num_layers=config.num_layers,
        num_heads=config.num_heads,
        image_patch_size=config.image_patch_size,
        image_grid_size=config.image_grid_size,
        tool_calls=config.call_coef > 0,
        relative_action_dims=parse_dims(config.relative_action_dims) or None,
        relative_action_scale=config.relative_action_scale,
        target_head=config.target_coef > 0,
    )


def _target_transforms(config: TrainSFTConfig, generator: torch.Generator) -> list:
    """What each sampled row needs about the named object (``--target-coef``, ``--occlude-target``).

    The evidence transforms in their row mode (replay-buffer samples: each row
    from its own observation): the instruction's target query; with
    ``--target-coef``, the target head's label, the segmentation oracle's
    centroid of that object, ``("evidence", "objects", "uv")`` slot 0, on every
    row (the demos store no keyframe flag; NaN where it is not visible: the
    loss leaves the row out); with ``--occlude-target``, the object painted
    over in that fraction of the rows (:class:`~talker_rl.data.OccludeTarget`,
    drawing from ``generator``). The labels come from the segmentation, so an
    occluded row keeps its label.
    """
    if config.target_coef <= 0 and config.occlude_target <= 0:
        return []
    from talker_rl.data import OccludeTarget
    from talker_rl.tools import SegmentationOracle
    from talker_rl.transforms import InstructionParser, ObjectDetection

    out = [InstructionParser()]
    if config.target_coef > 0:
        out.append(ObjectDetection(SegmentationOracle()))
    if config.occlude_target > 0:
        out.append(OccludeTarget(config.occlude_target, margin=config.occlude_margin, fill=config.occlude_fill,
                                 generator=generator))
    return out


def _lr(config: TrainSFTConfig, step: int) -> float:
    """Learning rate of optimizer step ``step`` (0-based): warm-up, then cosine to 10 %."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(config.steps - config.warmup_steps, 1)
    progress = min((step - config.warmup_steps) / span, 1.0)
    return config.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


# -- checkpoints ------------------------------------------------------------------------------
def _normalised(config: dict) -> dict:
    """The arguments that must match to resume: ``_RESUMABLE`` and ``out`` left out, paths resolved."""
    current = {k: v for k, v in config.items() if k not in _RESUMABLE and k != "out"}
    for name in _PATH_ARGS:
        value = current.get(name)
        if value and (name == "demos" or Path(value).exists()):
            current[name] = str(Path(value).resolve())
    return current


def _holds_run(out: Path) -> bool:
    """Whether ``out`` holds results of a run: a checkpoint, the final policy or logged metrics."""
    checkpoints = out / _CHECKPOINTS
    has_checkpoint = checkpoints.is_dir() and any(p.name.startswith("step-") for p in checkpoints.iterdir())
    logs = out / "logs"
    return has_checkpoint or (out / _POLICY).exists() or (logs.is_dir() and any(p.is_file() for p in logs.rglob("*")))


def _check_resumable(out: Path, config: TrainSFTConfig) -> None:
    """Refuse resuming a run made with other arguments (only while ``out`` holds a checkpoint to resume).

    Raises:
        ValueError: naming the arguments that differ, or a corrupt ``train_config.json``.
    """
    path = out / _CONFIG
    if not path.exists() or latest_checkpoint(out) is None:
        return  # nothing to resume: a stored config of a failed start blocks nothing
    try:
        stored = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(
            f"{path} is corrupt ({error}); pass --overwrite to move the run aside and start over."
        ) from error
    # a run stored before an argument existed ran with its default (e.g. --precision auto)
    defaults = {f.name: f.default for f in fields(TrainSFTConfig) if f.default is not MISSING}
    previous, current = _normalised({**defaults, **stored}), _normalised(asdict(config))
    changed = sorted(k for k in current if previous.get(k) != current[k])
    if changed:
        raise ValueError(
            f"{out} holds a run with other arguments ({', '.join(f'{k}={stored.get(k)!r}' for k in changed)}); "
            "resume with the same arguments, or use another --out (or --overwrite to move it aside and start over)."
        )


def _write_config(out: Path, config: TrainSFTConfig) -> None:
    from talker_rl.scripts._safety import atomic_write_text

    record = asdict(config)
    record["demos"] = str(Path(config.demos).resolve())  # valid wherever the run folder goes
    atomic_write_text(out / _CONFIG, json.dumps(record, indent=1))


def _trim_csv_logs(out: Path, step: int) -> int:
    """Drop the CSV metric rows logged after ``step`` (a run killed between a log and its next checkpoint).

    Returns:
        The number of rows dropped.
    """
    from talker_rl.scripts._safety import atomic_write_text

    dropped = 0
    for csv in (out / "logs").rglob("*.csv") if (out / "logs").is_dir() else ():
        lines = csv.read_text().splitlines()
        kept = []
        for line in lines:
            head = line.split(",", 1)[0]
            try:
                if int(float(head)) > step:
                    continue
            except ValueError:
                pass  # a header or a foreign row: kept
            kept.append(line)
        if len(kept) != len(lines):
            dropped += len(lines) - len(kept)
            atomic_write_text(csv, "".join(f"{line}\n" for line in kept))
    return dropped


def _make_logger(kind: str, out: Path):
    """A TorchRL logger from ``get_logger`` (``None`` for ``"none"``); wandb runs offline."""
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger

    kwargs = {"wandb_kwargs": {"mode": "offline", "dir": str(out / "logs")}} if kind == "wandb" else {}
    return get_logger(kind, logger_name=str(out / "logs"), experiment_name="train_sft", **kwargs)


# -- the run --------------------------------------------------------------------------------------
def run(config: TrainSFTConfig, *, progress: bool = True, progress_position: int = 0) -> dict:
    """Train (or continue training) and save the policy under ``config.out``; return a summary.

    Returns:
        ``{"out", "policy", "checkpoint", "start_step", "steps", "metrics",
        "final_action_accuracy", "has_captions", "kind", "curves", "seconds"}``; ``metrics`` are
        those of the last step, ``final_action_accuracy`` the teacher-forced
        action-token accuracy over every demo step at the end.

    Raises:
        FileNotFoundError: when ``demos`` is not a demo directory.
        ValueError: when ``out`` holds a run with other arguments (or a run
            and ``--no-resume`` without ``--overwrite``), every checkpoint of
            ``out`` is corrupt, the demos have no captions under ``--evidence
            demos``, or a text scheme is combined with ``--evidence none``.
    """
    from talker_rl.distributed import init_distributed

    ctx = init_distributed(config.device)  # joins the torchrun process group when launched by torchrun
    try:
        return _run(config, ctx, progress=progress, progress_position=progress_position)
    finally:
        ctx.close()


def _run(config: TrainSFTConfig, ctx, *, progress: bool, progress_position: int) -> dict:
    """The body of :func:`run` on this rank of ``ctx`` (a :class:`~talker_rl.distributed.DistributedContext`)."""
    from contextlib import nullcontext

    from tqdm.auto import tqdm

    from talker_rl._device import autocast_dtype
    from talker_rl.data import RandomShift, make_sft_buffer, read_annotation, teacher_forced_accuracy
    from talker_rl.distributed import LossForDDP, token_counts, token_weights
    from talker_rl.evaluation import checkpoint_rotation, save_curves, save_policy, training_checkpoint
    from talker_rl.evaluation._checkpoint import load_latest_intact, write_checkpoint_digest
    from talker_rl.scripts._safety import move_aside
    from talker_rl import schema
    from talker_rl.modules import CallTargetFromCaption, PromptTransform
    from talker_rl.objectives import MaskedBCLoss

    start_time = time.perf_counter()
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: is a file, expected a folder.")
    if not config.overwrite and not config.resume and _holds_run(out):
        raise ValueError(
            f"--out {out} holds a run (checkpoints, policy/ or logs) and --no-resume would discard it; pass "
            f"--overwrite to move it aside to {out.name}.old-<timestamp> and start over, or another --out."
        )
    facts = _demo_facts(config.demos)  # raises FileNotFoundError for a missing demo directory
    if config.occlude_target > 0 and not facts["oracle_detection"]:
        raise ValueError(
            f"--occlude-target {config.occlude_target} finds the named object in the demos' "
            f"{schema.SEGMENTATION_KEY!r}, {schema.OBJECT_IDS_KEY!r} and {schema.OBJECT_NAMES_KEY!r}; the demos in "
            f"{config.demos!r} lack one of them. Collect them from a simulator env (talker-rl collect), or pass "
            "--occlude-target 0."
        )
    if config.target_coef > 0 and not facts["oracle_detection"]:
        raise ValueError(
            f"--target-coef {config.target_coef} labels the named object's pixel with the oracle detector, which reads "
            f"the demos' {schema.SEGMENTATION_KEY!r}, {schema.OBJECT_IDS_KEY!r} and {schema.OBJECT_NAMES_KEY!r}; the "
            f"demos in {config.demos!r} lack one of them. Collect them from a simulator env (talker-rl collect), or "
            "pass --target-coef 0."
        )
    if not config.overwrite:
        _check_resumable(out, config)
    pieces = ctx.world_size * config.grad_accum_steps
    if config.batch_size % pieces:
        raise ValueError(
            f"--batch-size {config.batch_size} is the global batch of a step: it must be a multiple of world size "
            f"{ctx.world_size} x --grad-accum-steps {config.grad_accum_steps} = {pieces}; pass e.g. --batch-size "
            f"{(config.batch_size // pieces + 1) * pieces}."
        )
    if ctx.enabled and config.prefetch:
        raise ValueError(
            f"--prefetch {config.prefetch} under torchrun (world size {ctx.world_size}): the prefetch thread samples "
            "whole batches, not a rank's shard; pass --prefetch 0."
        )
    dtype = autocast_dtype(ctx.device, config.precision)

    torch.manual_seed(config.seed)  # the same initial weights on every rank
    policy = _build_policy(config, facts).to(ctx.device)
    sampler = torch.Generator().manual_seed(config.seed)
    # with prefetching the index draws run in a thread, and under torchrun every rank shifts its own shard:
    # the shifts need their own generator to keep the batches reproducible
    shifts = torch.Generator().manual_seed(config.seed + 1) if config.prefetch or ctx.enabled else sampler
    dataset = make_sft_buffer(
        config.demos,
        chunk_size=config.chunk_size,
        action_tokenizer=policy.action_tokenizer,
        relative_actions=policy.relative_actions,
        batch_size=config.batch_size,
        generator=sampler,
        captions=config.evidence,
        # without prefetching the shifts draw from the sampler's generator: its saved state resumes both exactly
        augment=RandomShift(config.augment_pad, generator=shifts) if config.augment == "shift" else None,
        prefetch=config.prefetch,
        transforms=_target_transforms(config, shifts)
        + [PromptTransform(policy.prompt_builder, scheme=config.scheme)]
        + ([CallTargetFromCaption()] if config.call_coef > 0 else []),  # call label: caption != ""
        device=ctx.device,
    )
    if ctx.enabled:
        dataset.shard(ctx.rank, ctx.world_size)  # every rank draws the global batch, keeps its disjoint shard
    annotation = read_annotation(config.demos) if config.evidence == "demos" else None
    kind = "gen-cot" if config.scheme == "generate" else ("in-context" if config.evidence == "demos" else "bc")
    record = {
        "kind": kind,
        "evidence": None if annotation is None or kind == "gen-cot" else annotation.to_dict(),
        "env": facts["env"],
        "image_size": facts["image_size"],
        "demos": str(config.demos),
    }
    if kind == "in-context" and annotation is None:
        raise ValueError(
            f"the demos in {config.demos!r} have captions but no annotation.json (the evidence config the "
            "evaluation must reproduce); annotate them with `talker-rl data-engine --write-to` or "
            "talker_rl.data.annotate_demos."
        )
    if config.call_coef > 0 and annotation is not None and annotation.non_keyframe != "empty":
        raise ValueError(
            f"--call-coef reads the call labels as 'the step has a caption', but the demos in {config.demos!r} were "
            f"annotated with non_keyframe={annotation.non_keyframe!r} (captions carried over non-keyframes); "
            "annotate them with non_keyframe='empty' (the default), or pass --call-coef 0."
        )
    loss_fn = MaskedBCLoss(policy, scheme=config.scheme, text_coef=config.text_coef, label_sigma=config.label_sigma,
                           call_coef=config.call_coef, target_coef=config.target_coef)
    if config.call_coef > 0:
        loss_fn.set_keys(call_target=schema.TOOL_CALL_TARGET_KEY)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scaler = torch.amp.GradScaler(ctx.device.type, enabled=dtype is torch.float16)
    # everything is validated: from here on the run really starts, and only now is anything written (by rank 0)
    ctx.barrier()  # every rank has read the old run before rank 0 moves it aside
    moved = None
    if ctx.is_main:
        if config.overwrite and out.is_dir() and any(out.iterdir()):
            moved = move_aside(out)
        out.mkdir(parents=True, exist_ok=True)
        _write_config(out, config)
    ctx.barrier()
    start = 0
    saver = training_checkpoint(
        policy, optimizer, sampler, record, sampler_state=dataset.generator_state,
        # under torchrun the shifts are re-seeded from the sampler's stream every batch (nothing of theirs to save),
        # but not an --occlude-target without --augment shift: its generator is then saved too
        augment=shifts if config.prefetch or (shifts is not sampler and config.augment == "none"
                                              and config.occlude_target > 0) else None,
    )
    if scaler.is_enabled():
        saver.register("grad_scaler", scaler)
    rotation = checkpoint_rotation(out, config.keep_checkpoints)
    checkpoint = None
    if config.resume:
        # rank 0 first: it renames corrupt checkpoints aside; then the others load the same one
        if ctx.is_main:
            checkpoint = load_latest_intact(saver, out, map_location=ctx.device)
        ctx.barrier()
        if not ctx.is_main:
            checkpoint = load_latest_intact(saver, out, map_location=ctx.device)
        if checkpoint is not None:
            start = int(saver.manifest(checkpoint)["metadata"]["step"])
    logger = None
    if ctx.is_main:
        _trim_csv_logs(out, start)
        logger = _make_logger(config.logger, out)
        if logger is not None and start == 0:
            logger.log_hparams(asdict(config))
    model = loss_fn
    if ctx.enabled:
        # after the resume: DDP broadcasts rank 0's weights; a parameter some batch leaves without a
        # gradient must not stall the reduction
        model = torch.nn.parallel.DistributedDataParallel(
            LossForDDP(loss_fn), device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None,
            find_unused_parameters=True,
        )
    micro = config.batch_size // pieces
    autocast = (lambda: torch.autocast(ctx.device.type, dtype=dtype)) if dtype is not None else nullcontext

    metrics: dict[str, float] = {}
    policy.train()
    bar = tqdm(range(start, config.steps), initial=start, total=config.steps, desc="train-sft",
               disable=not progress or not ctx.is_main, position=progress_position)
    for step in bar:
        shard = dataset.sample()  # this rank's [batch_size / world_size] rows of the step's global batch
        parts = [shard[k * micro:(k + 1) * micro] for k in range(config.grad_accum_steps)] if pieces > 1 else [shard]
        # one piece: the plain token mean; several: each term weighted by its share of the global token count
        weights = token_weights([token_counts(loss_fn, part) for part in parts], ctx) if pieces > 1 else [None]
        optimizer.zero_grad(set_to_none=True)
        logged: dict[str, torch.Tensor] = {}
        for k, (part, weight) in enumerate(zip(parts, weights)):
            last = k == len(parts) - 1
            with model.no_sync() if ctx.enabled and not last else nullcontext():  # one all-reduce per step
                with autocast():
                    losses = model(part)
                if weight is None:
                    total = sum(v for name, v in losses.items() if name.startswith("loss_"))
                else:
                    total = sum(v * weight[name] for name, v in losses.items() if name.startswith("loss_"))
                scaler.scale(total).backward()
            for name, value in losses.items():
                if name.startswith("num_"):
                    continue
                if weight is None:
                    share = 1.0
                elif name.startswith("loss_"):  # this piece's part of the global token mean
                    share = weight[name] / ctx.world_size
                else:  # diagnostics: the mean over every piece of every rank
                    share = 1.0 / pieces
                logged[name] = logged.get(name, 0.0) + value.detach() * share  # no host sync before a log step
        scaler.unscale_(optimizer)
        clip = config.grad_clip if config.grad_clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        for group in optimizer.param_groups:
            group["lr"] = _lr(config, step)
        scaler.step(optimizer)
        scaler.update()
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            names = sorted(logged)
            summed = ctx.all_reduce_sum(torch.tensor([float(logged[name]) for name in names], dtype=torch.float64))
            metrics = {name: float(value) for name, value in zip(names, summed)}
            metrics.update(grad_norm=float(grad_norm), lr=_lr(config, step))
            if logger is not None:
                for name, value in metrics.items():
                    logger.log_scalar(name, value, step=done)
            loss_value = sum(v for name, v in metrics.items() if name.startswith("loss_"))
            bar.set_postfix(loss=f"{loss_value:.3f}", acc=f"{metrics['action_accuracy']:.2f}")
        if done % config.checkpoint_every == 0 or done == config.steps:
            if ctx.is_main:
                checkpoint = rotation.save(saver, step=done, metadata={
                    "step": done, "world_size": ctx.world_size, "grad_accum_steps": config.grad_accum_steps})
                write_checkpoint_digest(checkpoint)
            ctx.barrier()  # no rank runs ahead of a checkpoint being written
    bar.close()
    final = out / _POLICY
    evaluation = {"action_accuracy": None}
    curves = None
    if ctx.is_main:
        staged = out / f".{_POLICY}.partial"
        if staged.exists():
            shutil.rmtree(staged)
        save_policy(policy, staged, record)
        if final.exists():  # the policy of this run's previous end (same weights up to the resumed steps)
            shutil.rmtree(final)
        staged.rename(final)
        evaluation = teacher_forced_accuracy(policy, loss_fn, dataset, batch_size=micro)
        if logger is not None:
            logger.log_scalar("final_action_accuracy", evaluation["action_accuracy"], step=config.steps)
            if config.logger == "csv":
                curves = save_curves(out / "logs")
    ctx.barrier()
    return {
        "out": str(out),
        "policy": str(final),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "start_step": start,
        "steps": config.steps,
        "metrics": metrics,
        "final_action_accuracy": evaluation["action_accuracy"],
        "has_captions": dataset.has_captions,
        "kind": kind,
        "curves": None if curves is None else str(curves),
        "seconds": time.perf_counter() - start_time,
        "moved_aside": None if moved is None else str(moved),
        "rank": ctx.rank,
        "world_size": ctx.world_size,
        "device": str(ctx.device),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, TrainSFTConfig)
