"""``talker-rl eval``: success rate of a trained policy over seeded episodes.

Reads top to bottom: the arguments, then :func:`run`, which calls
:func:`talker_rl.evaluation.evaluate` (the protocol is documented there:
seeds ``seed + i``, ``--num-envs`` workers of a torchrl ``SerialEnv``
(``--env-backend serial``) or ``ParallelEnv`` (``--env-backend parallel``, one
process per worker) that give the same episodes for any number of workers and
either backend, ``--device`` for the policy, chunk execution through
:class:`~talker_rl.transforms.ChunkExecution`, evidence from the checkpoint's
``evidence.json``, warm-up excluded from the decision latency), writes
``<out>/results.json`` (per episode: ``success``, ``steps``, ``decisions``,
``decisions_with_evidence``, ``tool_calls``, ``timing``) and prints the
summary table before the JSON summary. ``--videos K``: the first K episodes
of each task as MP4 with the evidence drawn on the frames
(:mod:`talker_rl.viz._overlay`). ``--evidence-override KEY=VALUE``
(repeatable) changes a test-time setting of the policy's evidence record for
this evaluation (e.g. ``detector_dropout=0.3``, ``cascade=detector``; the
fields of :data:`~talker_rl.evaluation._evaluate.EVIDENCE_OVERRIDABLE`);
each value is read as JSON, else as a string. ``--instructions heldout``
replaces the env's instruction with a seeded draw from the stored held-out
paraphrases (:mod:`talker_rl.captions._heldout`, never used in training).
"""
from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch

from talker_rl.data import build_evidence
from talker_rl.evaluation import evaluate, find_policy_dir, load_policy, wilson_interval

# evaluate, load_policy, wilson_interval and build_evidence live in the library; re-exported for old imports.
__all__ = ["EvalConfig", "evaluate", "load_policy", "wilson_interval", "build_evidence", "run", "add_arguments",
           "parse_evidence_overrides"]


def parse_evidence_overrides(items: list[str]) -> dict:
    """``["KEY=VALUE", ...]`` (the ``--evidence-override`` flags) as a dict; each value JSON, else a string.

    Args:
        items (list[str]): ``KEY=VALUE`` strings.

    Returns:
        ``{KEY: value}`` in the order given.

    Raises:
        ValueError: for an item without ``=``, an empty key, or a key given twice.

    Examples:
        >>> parse_evidence_overrides(["detector_dropout=0.3", "cascade=detector", "single_template=true"])
        {'detector_dropout': 0.3, 'cascade': 'detector', 'single_template': True}
        >>> parse_evidence_overrides(["detector_dropout"])  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ValueError: --evidence-override 'detector_dropout' is not KEY=VALUE ...
    """
    overrides: dict = {}
    for item in items:
        key, sep, text = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(
                f"--evidence-override {item!r} is not KEY=VALUE; pass e.g. --evidence-override detector_dropout=0.3."
            )
        if key in overrides:
            raise ValueError(f"--evidence-override sets {key!r} twice ({items!r}); pass each field once.")
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError:
            overrides[key] = text  # a bare word: cascade=detector
    return overrides


@dataclass
class EvalConfig:
    """Arguments of ``talker-rl eval``."""

    policy: str = ""
    """checkpoint: a train-sft output dir, its policy/ dir, or a checkpoints/step_N dir (required)"""
    ensemble: list[str] = field(default_factory=list)
    """more checkpoints acting with --policy as one ensemble: the mean of their action-bin distributions decides (e.g. the other training seeds of one recipe; their records must agree)"""
    env: str = ""
    """env name(s), comma-separated, one task each (default: the env of the training demos)"""
    episodes: int = 10
    """episodes per task"""
    seed: int = 10000
    """base seed: episode i uses seed + i (held out from the demo seeds 0..N-1)"""
    max_steps: int = 0
    """policy steps per episode (0: the env's horizon)"""
    wait_steps: int = 0
    """no-op steps at the start of each episode (not counted in max_steps)"""
    replan_every: int = 0
    """env steps between policy decisions (0: execute the whole action chunk)"""
    temporal_ensemble: float = -1.0
    """ACT's temporal ensemble: decide every env step and execute the weighted mean of every chunk predicting it, weight exp(M * age); M >= 0 (ACT: 0.01); -1: off"""
    evidence: Literal["auto", "pipeline", "none"] = "auto"
    """auto: as recorded in the checkpoint; pipeline: force its evidence config; none: empty captions"""
    evidence_override: list[str] = field(default_factory=list)
    """KEY=VALUE: change a test-time field of the policy's evidence record (detector_dropout, centroid_noise_px, noise_score_decay_px, cascade, detector_threshold, vlm_describe_prob, single_template, caption_modality, caption_frame, caption_max_verbosity, pool_size, invalid, schedule, period); VALUE is JSON, else a string"""
    instructions: Literal["env", "heldout"] = "env"
    """env: the env's instructions; heldout: a seeded paraphrase of each from the stored held-out set (same objects, verbs never seen in training)"""
    occlude_target: bool = False
    """hide the instruction's named object in every frame the policy sees (OccludeTarget, after the tools ran on the frame as rendered): the caption still says where it is, the image does not; compare In-Context with BC on the same episodes (needs an env rendering the segmentation)"""
    occlude_margin: int = 2
    """with --occlude-target: pixels added around the object's mask"""
    occlude_fill: Literal["median", "interpolate"] = "median"
    """with --occlude-target: median (the image's median colour) or interpolate (each row between the pixels left and right of the mask)"""
    image_size: int = 0
    """evidence camera size (0: that of the training demos); must match training"""
    num_envs: int = 1
    """env workers playing the episodes in waves; results do not depend on it"""
    env_backend: Literal["serial", "parallel"] = "serial"
    """serial: the workers in one process (torchrl SerialEnv); parallel: one process each (ParallelEnv, forkserver)"""
    device: str = "auto"
    """device of the policy: auto (CUDA when available, else CPU), cpu, cuda, cuda:N or mps"""
    videos: int = 0
    """episodes per task (the first ones) saved as MP4 with evidence overlays"""
    video_scale: int = 3
    """upscaling of the video frames"""
    out: str = ""
    """output directory for results.json and videos/ (default: <run dir>/eval-<env>-seed<seed>)"""
    threads: int = 0
    """torch intra-op threads (0: leave torch's default)"""
    collector: str = ""
    """play the episodes on torchrl's collectors, the policy loaded in each worker: multi (MultiSyncCollector, one process per worker), ray (RayCollector actors), local (one Collector here); empty: --num-envs / --env-backend; the same episodes either way"""
    workers: int = 1
    """collector workers (with --collector); results do not depend on it"""
    ray_address: str = ""
    """with --collector ray: an existing Ray cluster (auto or HOST:PORT); empty: start Ray on this machine"""

    def __post_init__(self) -> None:
        if not self.policy:
            raise ValueError("policy must be set: pass --policy DIR (the --out directory of `talker-rl train-sft`).")
        for name in ("episodes", "num_envs", "video_scale"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        for name in ("max_steps", "wait_steps", "replan_every", "image_size", "videos", "threads", "occlude_margin"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.temporal_ensemble != -1.0 and not self.temporal_ensemble >= 0:
            raise ValueError(
                f"temporal_ensemble must be >= 0 (ACT's m, e.g. 0.01) or -1 (off), got {self.temporal_ensemble}."
            )
        if self.temporal_ensemble >= 0 and self.replan_every > 1:
            raise ValueError(
                f"--temporal-ensemble decides every env step, but --replan-every {self.replan_every} was given; "
                "pass --replan-every 0 or 1 with it."
            )
        if self.evidence not in ("auto", "pipeline", "none"):
            raise ValueError(f"Unknown evidence {self.evidence!r}. Available: ['auto', 'pipeline', 'none'].")
        if self.instructions not in ("env", "heldout"):
            raise ValueError(f"Unknown instructions {self.instructions!r}. Available: ['env', 'heldout'].")
        if self.occlude_fill not in ("median", "interpolate"):
            raise ValueError(f"Unknown occlude_fill {self.occlude_fill!r}. Available: ['median', 'interpolate'].")
        if self.env_backend not in ("serial", "parallel"):
            raise ValueError(f"Unknown env_backend {self.env_backend!r}. Available: ['serial', 'parallel'].")
        if self.env_backend == "parallel" and self.videos:
            raise ValueError(
                f"videos={self.videos} needs --env-backend serial (the frames are recorded in the worker envs, which "
                "ParallelEnv keeps in other processes); pass --videos 0 or --env-backend serial."
            )
        if self.collector not in ("", "multi", "ray", "local"):
            raise ValueError(f"Unknown collector {self.collector!r}. Available: ['multi', 'ray', 'local'] (or empty).")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}.")
        if self.collector and (self.videos or self.num_envs != 1):
            raise ValueError(
                f"--collector {self.collector} plays the episodes in its workers (--workers); it takes neither "
                f"--videos ({self.videos}) nor --num-envs ({self.num_envs}): drop them, or drop --collector."
            )
        from talker_rl._device import resolve_device
        from talker_rl.evaluation._evaluate import override_evidence

        resolve_device(self.device, argument="--device")
        if isinstance(self.ensemble, str):
            self.ensemble = [self.ensemble]
        if isinstance(self.evidence_override, str):
            self.evidence_override = [self.evidence_override]
        override_evidence({}, parse_evidence_overrides(self.evidence_override))  # fields and values, early


def run(config: EvalConfig) -> dict:
    """The command-line entry: :func:`~talker_rl.evaluation.evaluate` with the arguments of ``config``.

    Returns:
        The results without the per-episode rows (they are in
        ``results.json``) plus ``"results"`` (its path); ``"table"`` (the
        summary table) is printed first by the CLI.
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    out = config.out
    if not out:
        policy_dir = find_policy_dir(config.policy)
        run_dir = policy_dir.parent if policy_dir.name == "policy" else policy_dir
        label = (config.env or "default").replace(":", "-").replace(",", "+")
        out = str(run_dir / f"eval-{label}-seed{config.seed}")
    skip = ("policy", "ensemble", "out", "threads", "env_backend", "temporal_ensemble", "evidence_override",
            "collector", "workers", "ray_address")
    checkpoint = [config.policy, *config.ensemble] if config.ensemble else config.policy
    options = {k: v for k, v in asdict(config).items() if k not in skip}
    ensemble = config.temporal_ensemble if config.temporal_ensemble >= 0 else None
    if config.collector:
        from talker_rl.evaluation import evaluate_on_collector

        options = {k: v for k, v in options.items() if k not in ("num_envs", "videos", "video_scale")}
        results = evaluate_on_collector(
            checkpoint, out=out, progress=True, backend=config.collector, workers=config.workers,
            ray_address=config.ray_address or None, temporal_ensemble=ensemble,
            evidence_overrides=parse_evidence_overrides(config.evidence_override), **options)
        return {**{k: v for k, v in results.items() if k != "episodes"}, "results": str(Path(out) / "results.json")}
    results = evaluate(checkpoint, out=out, progress=True, backend=config.env_backend, temporal_ensemble=ensemble,
                       evidence_overrides=parse_evidence_overrides(config.evidence_override), **options)
    summary = {k: v for k, v in results.items() if k != "episodes"}
    summary["results"] = str(Path(out) / "results.json")
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, EvalConfig)
