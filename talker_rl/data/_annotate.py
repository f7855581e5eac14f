"""Annotation: the evidence pipeline and the caption renderer run over stored demos (the data engine).

:class:`EvidenceConfig` is the complete evidence configuration of a run: the
tools, the keyframe gate and the caption engine. The same object builds the
transforms that annotate demos offline (:func:`annotate_demos`) and that wrap
the env online at evaluation (:func:`build_evidence`), so a policy sees at
test time the evidence it was trained on.

On disk: ``<demos>/annotation.json`` holds every field of the
:class:`EvidenceConfig` a demo directory was annotated with (written by
:func:`annotate_demos`, read by :func:`read_annotation`); train-sft copies it
into each checkpoint it writes.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

__all__ = ["ANNOTATION_FILE", "EvidenceConfig", "build_evidence", "annotate_demos", "read_annotation"]

#: File that records how a demo directory was annotated (every :class:`EvidenceConfig` field, JSON).
ANNOTATION_FILE = "annotation.json"


@dataclass
class EvidenceConfig:
    """The evidence configuration: tools, keyframe gate and caption engine (validated on creation).

    Records written before a field existed load with its default
    (:meth:`from_dict`), which is what those runs used.

    Raises:
        ValueError: for an out-of-range number, an unknown ``backend``,
            ``cascade``, ``non_keyframe``, ``invalid`` or ``schedule``, or
            ``schedule="periodic"`` with ``period=0``.

    Examples:
        >>> config = EvidenceConfig(schedule="initial", centroid_noise_px=10.0)
        >>> config.schedule, config.centroid_noise_px, EvidenceConfig.from_dict({"period": 3}).schedule
        ('initial', 10.0, None)
        >>> EvidenceConfig(centroid_noise_px=-1.0)  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ValueError: centroid_noise_px must be a number of pixels >= 0 (0: no noise), got -1.0.
    """

    seed: int = 0
    """seed of the caption engine and the evidence pipeline"""
    pool_size: int = 24
    """realisations materialised per evidence tuple"""
    single_template: bool = False
    """render the naive fixed template instead (the ablation)"""
    caption_modality: Literal["any", "absolute", "relative", "qualitative"] = "any"
    """the renderer's reference modality: sampled among all three, or only absolute coordinates, offsets (e.g. from the gripper) or qualitative regions"""
    caption_frame: Literal["any", "egocentric", "allocentric", "object"] = "any"
    """the renderer's referential frame: sampled among all three, or only one (egocentric: positions from the gripper)"""
    caption_max_verbosity: int = 4
    """the renderer's longest caption level, 1 (the gripper-target relation only) .. 4 (every object and the grip state)"""
    backend: Literal["oracle", "hf"] = "oracle"
    """perception tools: simulator oracles or transformers models"""
    period: int = 10
    """periodic keyframe trigger in decisions (0: initial and gripper changes only)"""
    decision_every: int = 1
    """the policy's chunk length H: decisions (and so keyframes) at steps 0, H, 2H, ... of an episode"""
    cascade: Literal["cascade", "detector", "vlm"] = "cascade"
    """object localisation: detector then VLM fallback, detector only, or VLM only"""
    detector_threshold: float = 0.3
    """detector score below which the VLM fallback is asked"""
    detector_dropout: float = 0.0
    """probability that a detection is dropped (robustness studies; drives the fallback rate)"""
    vlm_describe_prob: float = 0.0
    """probability that the scripted VLM answers with a description instead of coordinates"""
    non_keyframe: Literal["empty", "carry"] = "empty"
    """caption of non-keyframe steps: empty, or the last keyframe's"""
    invalid: Literal["raise", "abstain"] = "abstain"
    """invalid evidence (NaN / out-of-image pixels): raise, or describe the object as not located"""
    schedule: Literal["initial", "gripper_change", "periodic", "every_decision"] | None = None
    """a row of the gating sweep (overrides period except for periodic, and the gripper-change trigger); empty: period + gripper changes"""
    centroid_noise_px: float = 0.0
    """Gaussian noise (sigma, pixels) on the located objects' centroids (robustness studies)"""
    noise_score_decay_px: float | None = None
    """with centroid noise: multiply the score by exp(-abs(noise) / this), so that the cascade's VLM fallback can fire; empty: scores unchanged"""
    redirect_target: int = 0
    """a test-time counterfactual: K >= 1 points the tools at the scene's object slot K instead of the named object (RedirectTarget), so the caption describes another object as the target; 0: off"""

    def __post_init__(self) -> None:
        from talker_rl.transforms import GATING_SCHEDULES

        if self.schedule == "":  # an empty command-line value: no schedule
            self.schedule = None
        if self.schedule is not None and self.schedule not in GATING_SCHEDULES:
            raise ValueError(
                f"Unknown schedule {self.schedule!r}. Available: {list(GATING_SCHEDULES)}, or None for period "
                "and gripper changes."
            )
        if self.schedule == "periodic" and self.period < 1:
            raise ValueError(
                f"schedule 'periodic' needs period >= 1 (keyframes every period decisions), got period={self.period}; "
                "pass --period N, or schedule 'gripper_change' for no periodic keyframes."
            )
        if isinstance(self.centroid_noise_px, bool) or not isinstance(self.centroid_noise_px, (int, float)) \
                or not self.centroid_noise_px >= 0:
            raise ValueError(
                f"centroid_noise_px must be a number of pixels >= 0 (0: no noise), got {self.centroid_noise_px!r}."
            )
        if self.noise_score_decay_px is not None and (
            isinstance(self.noise_score_decay_px, bool) or not isinstance(self.noise_score_decay_px, (int, float))
            or not self.noise_score_decay_px > 0
        ):
            raise ValueError(
                f"noise_score_decay_px must be a number of pixels > 0, or None (scores unchanged), got "
                f"{self.noise_score_decay_px!r}."
            )
        if self.pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {self.pool_size}.")
        if isinstance(self.caption_max_verbosity, bool) or not isinstance(self.caption_max_verbosity, int) \
                or not 1 <= self.caption_max_verbosity <= 4:
            raise ValueError(
                f"caption_max_verbosity must be an integer in 1..4 (1: the gripper-target relation only), got "
                f"{self.caption_max_verbosity!r}."
            )
        if self.decision_every < 1:
            raise ValueError(f"decision_every must be >= 1 (the policy's chunk length), got {self.decision_every}.")
        if self.period < 0:
            raise ValueError(f"period must be >= 0 (0 = no periodic keyframes), got {self.period}.")
        if isinstance(self.redirect_target, bool) or not isinstance(self.redirect_target, int) or self.redirect_target < 0:
            raise ValueError(
                f"redirect_target must be an int >= 0 (0: off; K: the tools look for the scene's object slot K), got "
                f"{self.redirect_target!r}."
            )
        if not 0.0 <= self.detector_dropout <= 1.0:
            raise ValueError(f"detector_dropout must be in [0, 1], got {self.detector_dropout}.")
        if not 0.0 <= self.vlm_describe_prob <= 1.0:
            raise ValueError(f"vlm_describe_prob must be in [0, 1], got {self.vlm_describe_prob}.")
        for name, allowed in (
            ("backend", ("oracle", "hf")),
            ("cascade", ("cascade", "detector", "vlm")),
            ("non_keyframe", ("empty", "carry")),
            ("invalid", ("raise", "abstain")),
            ("caption_modality", ("any", "absolute", "relative", "qualitative")),
            ("caption_frame", ("any", "egocentric", "allocentric", "object")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"Unknown {name} {getattr(self, name)!r}. Available: {list(allowed)}.")

    def to_dict(self) -> dict:
        """Every field, JSON-serialisable."""
        return {f.name: getattr(self, f.name) for f in fields(EvidenceConfig)}

    @classmethod
    def from_dict(cls, data: dict) -> EvidenceConfig:
        """Rebuild from :meth:`to_dict` (missing fields take their defaults).

        Raises:
            ValueError: on an unknown field or an invalid value.

        Examples:
            >>> EvidenceConfig.from_dict({"period": 5}).period
            5
            >>> EvidenceConfig.from_dict({"periods": 5})  # doctest: +IGNORE_EXCEPTION_DETAIL
            Traceback (most recent call last):
            ValueError: unknown evidence config fields ['periods']. Available: [...]
        """
        if isinstance(data, EvidenceConfig):
            return data
        names = [f.name for f in fields(EvidenceConfig)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"unknown evidence config fields {unknown}. Available: {names}.")
        return cls(**{k: data[k] for k in names if k in data})


def build_evidence(config: EvidenceConfig | dict, *, time_dim: int | None = None, traj_key=None, device=None):
    """The evidence pipeline followed by the caption renderer, as one :class:`~torchrl.envs.Compose`.

    Wrap an env with it (``TransformedEnv(env, build_evidence(config))``) or
    call it on stored data: with ``time_dim=-1`` on a trajectory ``[T]`` (or
    ``[*B, T]``), gating and carrying evidence along time as online; without a
    time mode every row is gated on its own observation.

    Args:
        config (EvidenceConfig or dict): the evidence configuration.

    Keyword Args:
        time_dim (int, optional), traj_key (NestedKey, optional): the time
            mode of the transforms' ``forward`` on stored data (see
            :func:`~talker_rl.transforms.make_evidence_pipeline`).
        device (torch.device or str, optional): where the transformers
            models of ``backend="hf"`` run (they move their inputs there);
            ignored by the oracle tools. Default: each backend's default (CPU).

    Raises:
        ValueError: for an invalid config.

    Examples:
        >>> transforms = build_evidence(EvidenceConfig(period=5))
        >>> type(transforms[0]).__name__, type(transforms[-1]).__name__
        ('KeyframeGate', 'CaptionRenderer')
    """
    from talker_rl.captions import CaptionEngine
    from talker_rl.transforms import make_evidence_pipeline
    from talker_rl.transforms import CaptionRenderer

    config = EvidenceConfig.from_dict(config)
    hf_models = None
    if device is not None and config.backend == "hf":
        hf_models = {role: {"device": str(device)} for role in ("depth", "detector", "vlm")}
    pipeline = make_evidence_pipeline(
        backend=config.backend,
        hf_models=hf_models,
        period=config.period or None,
        decision_every=config.decision_every,
        cascade=config.cascade,
        detector_threshold=config.detector_threshold,
        detector_dropout=config.detector_dropout,
        vlm_describe_prob=config.vlm_describe_prob,
        schedule=config.schedule,
        centroid_noise_px=config.centroid_noise_px,
        noise_score_decay_px=config.noise_score_decay_px,
        seed=config.seed,
        time_dim=time_dim,
        traj_key=traj_key,
    )
    if config.redirect_target:
        from talker_rl.transforms import InstructionParser, RedirectTarget

        parser = next(i for i, t in enumerate(pipeline) if isinstance(t, InstructionParser))
        pipeline.insert(parser + 1, RedirectTarget(config.redirect_target))  # before the tools read the queries
    engine = CaptionEngine(
        seed=config.seed,
        pool_size=config.pool_size,
        single_template=config.single_template,
        invalid=config.invalid,
        modality_weights=None if config.caption_modality == "any" else {config.caption_modality: 1.0},
        frame_weights=None if config.caption_frame == "any" else {config.caption_frame: 1.0},
        max_verbosity=config.caption_max_verbosity,
    )
    pipeline.append(CaptionRenderer(engine, non_keyframe=config.non_keyframe, time_dim=time_dim, traj_key=traj_key))
    return pipeline


def read_annotation(demos: str | Path) -> EvidenceConfig | None:
    """The :class:`EvidenceConfig` a demo directory was annotated with, or ``None`` (plain demos).

    Raises:
        ValueError: when ``annotation.json`` is corrupt or not an evidence config.
    """
    path = Path(demos) / ANNOTATION_FILE
    if not path.is_file():
        return None
    try:
        return EvidenceConfig.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError) as error:
        raise ValueError(f"{str(path)!r} is corrupt ({error}); annotate the demos again.") from error


def annotate_demos(
    source: str | Path,
    target: str | Path | None = None,
    config: EvidenceConfig | dict | None = None,
    *,
    episodes: int = 0,
    examples: int = 3,
    device=None,
) -> dict:
    """Run the evidence pipeline and the caption renderer over stored demos; optionally write them captioned.

    Each stored episode ``[T]`` of ``source`` goes through
    :func:`build_evidence` (the last dim read as time). With ``target``, the
    episodes are written again under ``target`` with one caption per step at
    ``schema.CAPTION_KEY`` (``""`` on non-keyframes with
    ``non_keyframe="empty"``), the storage is consolidated, and every field of
    ``config`` is recorded in ``<target>/annotation.json``. Without ``target``
    only the statistics are computed.

    Args:
        source: a demo directory written by ``talker-rl collect``.
        target: the annotated copy (replaced if it exists), or ``None``.
        config (EvidenceConfig or dict, optional): the evidence configuration
            (a dict of :class:`EvidenceConfig` fields). Defaults to ``EvidenceConfig()``.

    Keyword Args:
        episodes (int): annotate only the first ``episodes`` episodes (0: all).
        examples (int): example captions to return.
        device (torch.device or str, optional): where the transformers models
            of ``backend="hf"`` run (see :func:`build_evidence`).

    Returns:
        The data-engine statistics (:meth:`~talker_rl.data.DataEngineStats.summary`)
        plus ``"env"``, ``"table"`` (formatted), ``"examples"``, ``"rejections"``
        (round-trip rejection reasons), ``"evidence"`` (the complete config)
        and ``"target"`` (or ``None``).

    Raises:
        FileNotFoundError: when ``source`` is not a demo directory.
        ValueError: for an invalid config, or ``target`` equal to ``source``.

    Examples:
        >>> import tempfile
        >>> from talker_rl.scripts.collect import CollectConfig, collect
        >>> root = tempfile.mkdtemp()
        >>> _ = collect(CollectConfig(env="testing:point", episodes=1, out=f"{root}/d", image_size=32,
        ...                           logger="none", videos=0), progress=False)
        >>> stats = annotate_demos(f"{root}/d", f"{root}/a", {"period": 4})
        >>> stats["episodes"], stats["examples"][0].startswith("<spatial>")
        (1, True)
        >>> read_annotation(f"{root}/a").period
        4
    """
    import torch
    from tensordict import NonTensorStack

    from talker_rl import schema
    from talker_rl.data._demos import EPISODE_KEY, DemoWriter, iter_episodes, read_manifest
    from talker_rl.data._engine_stats import DataEngineStats, caption_list, format_table

    config = EvidenceConfig.from_dict(config if config is not None else {})
    manifest = read_manifest(source)
    if target is not None and Path(target).resolve() == Path(source).resolve():
        raise ValueError(f"target must differ from source ({str(source)!r}): the annotated demos are a new directory.")
    transforms = build_evidence(config, time_dim=-1, device=device)  # each stored episode is one trajectory [T]
    renderer = transforms[-1]
    writer = None
    if target is not None:
        target = Path(target)
        if target.exists():
            shutil.rmtree(target)
        writer = DemoWriter(target, env_name=manifest["env"], seed=manifest["seed"], expert=manifest.get("expert"))
    stats = DataEngineStats()
    found: list[str] = []
    for index, (record, episode) in enumerate(zip(manifest["episodes"], iter_episodes(source))):
        if episodes and index >= episodes:
            break
        episode = episode.to_tensordict()
        with torch.no_grad():
            annotated = transforms(episode.clone())
        stats.add_episode(annotated, renderer.engine)
        captions = caption_list(annotated.get(schema.CAPTION_KEY))
        found += [c for c in captions if c][: max(0, examples - len(found))]
        if writer is not None:
            stored = episode.exclude(EPISODE_KEY)
            stored.set(schema.CAPTION_KEY, NonTensorStack(*captions))
            writer.write_episode(record["index"], stored)
    if writer is not None:
        writer.consolidate()
        (target / ANNOTATION_FILE).write_text(json.dumps(config.to_dict(), indent=1))
    stats.record_filter(renderer.engine)
    summary = stats.summary()
    summary.update(
        env=manifest.get("env", ""),
        table=format_table(summary, title=manifest.get("env", "")),
        examples=found,
        rejections=dict(renderer.engine.filter.reasons),
        evidence=config.to_dict(),
        target=None if target is None else str(target),
    )
    return summary
