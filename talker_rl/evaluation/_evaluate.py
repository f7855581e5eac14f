"""Evaluate a checkpoint over seeded episodes: the protocol of ``talker-rl eval`` as a library function.

Protocol (every option is an argument of :func:`evaluate`):
    * Episode ``i`` of a task is played with env seed ``seed + i``; the
      default ``seed`` (10000) is held out from the demo seeds ``0 .. N-1``
      of ``talker-rl collect``. ``num_envs`` workers play the episodes in
      waves (:func:`~talker_rl.evaluation.run_episodes`), in one process
      (``backend="serial"``, a torchrl ``SerialEnv``) or one process per
      worker (``backend="parallel"``, a ``ParallelEnv``); the episodes and
      their outcomes do not depend on ``num_envs`` nor on the backend.
    * ``episodes`` per task (``env`` may list several tasks, comma-separated);
      ``max_steps`` policy steps per episode (0: the env's horizon), after
      ``wait_steps`` no-op steps (zero actions clamped to the action bounds,
      not counted, as in the LIBERO protocol of OpenVLA-OFT) during which the
      tools still run; the keyframe gate starts its decision timeline after
      them, so the first decision reads fresh evidence.
    * The policy decides every ``replan_every`` steps (0: its whole chunk);
      the chunk is executed open loop by :class:`~talker_rl.transforms.ChunkExecution`.
    * Actions are greedy, so the same checkpoint, env and seeds give the same episodes.
    * Evidence (``evidence="auto"``) comes from the checkpoint's evidence
      record (``evidence.json``, written by train-sft): an In-Context policy
      sees the pipeline, keyframe gate and caption renderer of its training
      annotation online; a BC policy sees empty captions; a Gen-CoT policy
      writes its own evidence and no tool runs. A checkpoint without the
      record raises unless ``evidence="none"`` (empty captions).
    * ``instructions="heldout"`` replaces the env's instruction at reset (and
      every step) with a seeded draw from the stored held-out paraphrases of
      the same form and objects (:class:`~talker_rl.captions.HeldoutInstructions`,
      never used in training); the object phrases, and so the evidence, stay.
    * ``occlude_target`` hides the instruction's named object in every frame
      the policy sees (:class:`~talker_rl.data.OccludeTarget` with
      probability 1, after the tools ran on the unoccluded frame): the caption
      still says where the object is, the image no longer shows it. A policy
      that reads its caption keeps finding the object; one that does not
      (BC) must guess: the gap between them measures the reading.
    * ``evidence_overrides`` changes test-time settings of that record
      (:data:`EVIDENCE_OVERRIDABLE`: tool failures, noise, cascade, gate),
      never what the policy was trained to read; the training annotation is
      left as it is and ``protocol`` records both.

Results (returned, and ``<out>/results.json``): per episode ``task``,
``episode``, ``seed``, ``success``, ``steps`` (policy steps), ``decisions``,
``decisions_with_evidence`` (decisions whose prompt held a non-empty caption,
or whose policy wrote evidence), ``tool_calls`` (per tool, wait steps
included) and ``timing`` (``decision_ms``: mean policy forward per decision,
warm-up excluded; ``step_ms``: mean env step including the tools), and
``first_grasp_slot`` / ``first_grasp_distance`` (the object slot nearest to the
grip site when the gripper first closed, 0 the named target, and how far in
metres: :func:`~talker_rl.evaluation.first_grasp`, read from the observation
after each decision); per task the statistics of
:func:`~talker_rl.evaluation.summarize_task` (with ``first_grasp_target``, the
episodes whose first grasp went for the named object), and ``"table"``, the
Markdown summary table.
"""
from __future__ import annotations

import functools
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

__all__ = ["evaluate", "caption_mode", "EVIDENCE_OVERRIDABLE", "override_evidence"]

#: Fields of :class:`~talker_rl.data.EvidenceConfig` an evaluation may change at test time: tool failures and
#: noise, the cascade, the keyframe gate and the renderer's realisations. The others (seed, backend,
#: decision_every, non_keyframe) define what the policy was trained to read.
EVIDENCE_OVERRIDABLE = ("detector_dropout", "centroid_noise_px", "noise_score_decay_px", "cascade",
                        "detector_threshold", "vlm_describe_prob", "single_template", "caption_modality",
                        "caption_frame", "caption_max_verbosity", "pool_size", "invalid", "schedule", "period",
                        "redirect_target")


def override_evidence(record: Mapping[str, Any], overrides: Mapping[str, Any] | None) -> dict:
    """The evidence record ``record`` with the test-time ``overrides`` applied (validated).

    Args:
        record (Mapping): the policy's evidence config (fields of
            :class:`~talker_rl.data.EvidenceConfig`; missing ones take their defaults).
        overrides (Mapping, optional): field -> value, fields of :data:`EVIDENCE_OVERRIDABLE`.

    Returns:
        Every field of the changed config (:meth:`~talker_rl.data.EvidenceConfig.to_dict`).

    Raises:
        TypeError: when ``overrides`` is not a mapping.
        ValueError: for a field outside :data:`EVIDENCE_OVERRIDABLE` (named,
            with the allowed list) or an invalid value.

    Examples:
        >>> changed = override_evidence({"period": 5}, {"detector_dropout": 1.0, "cascade": "detector"})
        >>> changed["period"], changed["detector_dropout"], changed["cascade"]
        (5, 1.0, 'detector')
        >>> override_evidence({}, {"seed": 3})  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        ValueError: evidence_overrides cannot change ['seed'] ...
    """
    from talker_rl.data._annotate import EvidenceConfig

    overrides = {} if overrides is None else overrides
    if not isinstance(overrides, Mapping):
        raise TypeError(
            f"evidence_overrides must be a mapping of evidence field -> value (e.g. {{'detector_dropout': 0.3}}), "
            f"got {type(overrides).__name__}: {overrides!r}."
        )
    refused = sorted(set(overrides) - set(EVIDENCE_OVERRIDABLE))
    if refused:
        raise ValueError(
            f"evidence_overrides cannot change {refused}: only test-time settings that leave what the policy was "
            f"trained to read unchanged can be overridden: {list(EVIDENCE_OVERRIDABLE)}."
        )
    try:
        return EvidenceConfig.from_dict({**dict(record), **dict(overrides)}).to_dict()
    except (ValueError, TypeError) as error:
        raise type(error)(f"evidence_overrides {dict(overrides)}: {error}") from error


class _TaskEnv:
    """Picklable base-env factory of one task: ``make_env(name, image_size=size)`` with the evaluation horizon."""

    def __init__(self, name: str, size, horizon: int) -> None:
        self.name, self.size, self.horizon = name, size, int(horizon)

    def __call__(self):
        from talker_rl.envs import make_env

        base = make_env(self.name, **({"image_size": self.size} if self.size else {}))
        base.max_episode_steps = self.horizon
        return base


def _worker_transforms(evidence_config: dict | None, instructions: str, occlude: Mapping | None = None) -> list:
    """A worker's transforms: the evidence pipeline (or none), with the held-out instructions before its parser,
    then the target's occlusion (``{"margin", "fill"}`` of :class:`~talker_rl.data.OccludeTarget`; None: none)."""
    from talker_rl.data import OccludeTarget, build_evidence
    from talker_rl.transforms import EpisodeSeed, InstructionParser

    parts = list(build_evidence(evidence_config)) if evidence_config is not None else []
    if instructions == "heldout":
        from talker_rl.captions._heldout import HeldoutInstructions

        where = next((i for i, t in enumerate(parts) if isinstance(t, InstructionParser)), None)
        if where is None:  # no pipeline: an episode seed of its own for the draw
            parts = [EpisodeSeed(), HeldoutInstructions(), *parts]
        else:  # after the pipeline's EpisodeSeed, before its parser
            parts.insert(where, HeldoutInstructions())
    if occlude is not None:
        if not any(isinstance(t, InstructionParser) for t in parts):
            parts.append(InstructionParser())  # no pipeline (BC, Gen-CoT): the queries name the object to hide
        # after the tools: the evidence is measured on the frame as rendered, the policy sees it occluded
        parts.append(OccludeTarget(1.0, margin=int(occlude["margin"]), fill=occlude["fill"]))
    return parts


def caption_mode(kind: str | None, evidence: str, record_evidence: dict | None, *, path: str = "") -> str:
    """Where the captions come from: ``"pipeline"``, ``"empty"`` or ``"generate"``.

    Raises:
        ValueError: for a checkpoint without evidence record under ``"auto"``
            / ``"pipeline"``, or ``"pipeline"`` for a policy trained without evidence.

    Examples:
        >>> caption_mode("in-context", "auto", {"period": 10}), caption_mode("bc", "auto", None)
        ('pipeline', 'empty')
    """
    if evidence not in ("auto", "pipeline", "none"):
        raise ValueError(f"Unknown evidence {evidence!r}. Available: ['auto', 'pipeline', 'none'].")
    if kind == "gen-cot":
        return "generate"
    if evidence == "none":
        return "empty"
    if kind is None:
        raise ValueError(
            f"checkpoint {path!r} has no evidence config (evidence.json, written by `talker-rl train-sft`), so the "
            "evaluation cannot know which evidence it was trained with. Re-train it with train-sft, or pass "
            "--evidence none to evaluate it with empty captions."
        )
    if kind == "bc":
        if evidence == "pipeline":
            raise ValueError(
                "evidence='pipeline' needs the evidence config of an In-Context policy, but this checkpoint was "
                "trained without evidence (BC); use --evidence none or auto."
            )
        return "empty"
    if record_evidence is None:
        raise ValueError(f"the evidence record of {path!r} holds no evidence config; re-run train-sft.")
    return "pipeline"


def _check_compatible(loaded: dict, env, env_name: str) -> None:
    from talker_rl import schema

    policy = loaded["policy"]
    action_dim = int(env.action_spec.shape[-1])
    if policy.action_dim != action_dim:
        raise ValueError(
            f"the policy's action_dim={policy.action_dim} does not match env {env_name!r} (action dim {action_dim}). "
            f"Evaluate a checkpoint trained on demos of {env_name!r}"
            + (f" (this one was trained on {loaded['env']!r})." if loaded.get("env") else ".")
        )
    if policy.state_dim is not None:
        state_dim = int(env.observation_spec[schema.STATE_KEY].shape[-1])
        if state_dim != policy.state_dim:
            raise ValueError(
                f"the policy's state_dim={policy.state_dim} does not match env {env_name!r} (state dim {state_dim}). "
                "Evaluate a checkpoint trained on this env's demos."
            )
    trained = loaded.get("image_size")
    actual = [int(s) for s in env.observation_spec[schema.IMAGE_KEY].shape[-2:]]
    if trained is not None and list(trained) != actual:
        raise ValueError(
            f"the policy was trained on {trained[0]}x{trained[1]} images but env {env_name!r} renders "
            f"{actual[0]}x{actual[1]}; pass --image-size {trained[0]} (or 0 to use the training size)."
        )


@dataclass
class _Setup:
    """What both evaluation paths derive from their arguments and the checkpoint (see :func:`_prepare`)."""

    device: Any
    loaded: dict
    names: list
    mode: str
    overrides: dict
    policy: Any
    size: Any
    execute: int
    evidence_config: dict | None
    occlude: dict | None

    def protocol(self, *, episodes: int, seed: int, max_steps: int, wait_steps: int, temporal_ensemble,
                 instructions: str) -> dict:
        """The fields of ``results["protocol"]`` that both paths share (in this order)."""
        return {
            "episodes_per_task": int(episodes),
            "seeds": f"{int(seed)} + i, i < {int(episodes)}",
            "max_steps": int(max_steps),
            "wait_steps": int(wait_steps),
            "replan_every": self.execute,
            "temporal_ensemble": None if temporal_ensemble is None else float(temporal_ensemble),
            "chunk_size": self.policy.chunk_size,
            "caption_mode": self.mode,
            "annotation": self.loaded.get("evidence") if self.mode == "pipeline" else None,
            "evidence_overrides": self.overrides,
            "instructions": instructions,
            # the target hidden in every frame the policy sees: {"margin", "fill"}; None: the frames as rendered
            "occlude_target": self.occlude,
            "evidence": self.evidence_config,
            "decision_every": self.execute if self.mode == "pipeline" else None,
            "image_size": list(self.size) if isinstance(self.size, tuple) else (self.size or None),
            # the policy dirs of an ensemble (the mean of their action distributions acts); None: one policy
            "ensemble": self.loaded.get("members"),
        }


def _prepare(checkpoint, *, env: str, episodes: int, wait_steps: int, max_steps: int, replan_every: int,
             temporal_ensemble, evidence: str, evidence_overrides, instructions: str, image_size: int,
             device, occlude_target: bool = False, occlude_margin: int = 2,
             occlude_fill: str = "median") -> _Setup:
    """The argument checks, the checkpoint and the evidence config shared by :func:`evaluate` and
    :func:`~talker_rl.evaluation.evaluate_on_collector` (every ValueError their docstrings list for these)."""
    from talker_rl._device import resolve_device
    from talker_rl.envs import available_envs
    from talker_rl.evaluation._checkpoint import load_policy

    for name, value, low in (("episodes", episodes, 1), ("wait_steps", wait_steps, 0), ("max_steps", max_steps, 0),
                             ("replan_every", replan_every, 0)):
        if int(value) < low:
            raise ValueError(f"{name} must be >= {low}, got {value}.")
    if instructions not in ("env", "heldout"):
        raise ValueError(
            f"Unknown instructions {instructions!r}. Available: ['env', 'heldout'] (the env's own, or the stored "
            "held-out paraphrases)."
        )
    override_evidence({}, evidence_overrides)  # unknown fields and bad values fail before the checkpoint is read
    occlude = _occlusion(occlude_target, occlude_margin, occlude_fill)
    overrides = dict(evidence_overrides or {})
    device = resolve_device(device, argument="device")
    loaded = load_policy(checkpoint)
    names = [n.strip() for n in (env or loaded.get("env") or "").split(",") if n.strip()]
    if not names:
        raise ValueError(
            "env must be set: the checkpoint does not record its training env; pass --env NAME (see `talker-rl envs`)."
        )
    known = available_envs()
    for name in names:
        if name not in known:
            raise ValueError(f"Unknown env name {name!r}. Available: {known}.")
    mode = caption_mode(loaded["kind"], evidence, loaded.get("evidence"), path=loaded["path"])
    if overrides and mode != "pipeline":
        raise ValueError(
            f"evidence_overrides {overrides} change the evidence pipeline, but the {loaded['kind']} policy "
            f"{loaded['path']!r} is evaluated with caption mode {mode!r} (no pipeline runs); pass no overrides, or "
            "evaluate an In-Context policy (trained on annotated demos)."
        )
    policy = loaded["policy"]
    if int(replan_every) > policy.chunk_size:
        raise ValueError(
            f"replan_every={replan_every} exceeds the policy's chunk_size={policy.chunk_size}: a chunk holds only "
            f"{policy.chunk_size} actions; use --replan-every between 1 and {policy.chunk_size} (0: the whole chunk)."
        )
    if temporal_ensemble is not None:
        if not float(temporal_ensemble) >= 0:
            raise ValueError(f"temporal_ensemble must be >= 0 (ACT's m, e.g. 0.01) or None, got {temporal_ensemble}.")
        if int(replan_every) > 1:
            raise ValueError(
                f"temporal_ensemble decides every env step, but replan_every={replan_every}; pass replan_every 0 or 1."
            )
        if int(wait_steps) > 0:
            raise ValueError(
                f"temporal_ensemble starts deciding at the reset, but wait_steps={wait_steps}; pass wait_steps=0."
            )
    trained_size = loaded.get("image_size")
    size = int(image_size) or (tuple(trained_size) if trained_size else 0)
    # with the ensemble the policy decides every step and hands its whole chunk to the transform
    execute = 1 if temporal_ensemble is not None else (int(replan_every) or policy.chunk_size)
    evidence_config = None
    if mode == "pipeline":
        recorded = loaded["evidence"]
        recorded = recorded.to_dict() if hasattr(recorded, "to_dict") else dict(recorded)
        # keyframes fall on this run's decisions: the gate counts the actions executed per decision
        evidence_config = {**override_evidence(recorded, overrides), "decision_every": execute}
    return _Setup(device, loaded, names, mode, overrides, policy, size, execute, evidence_config, occlude)


def _occlusion(occlude_target: bool, margin: int, fill: str) -> dict | None:
    """The checked ``{"margin", "fill"}`` of the test-time occlusion, None without it."""
    if not isinstance(occlude_target, bool):
        raise TypeError(
            f"occlude_target must be a bool (hide the named object in every frame or not), got "
            f"{type(occlude_target).__name__} ({occlude_target!r})."
        )
    if isinstance(margin, bool) or not isinstance(margin, int) or margin < 0:
        raise ValueError(f"occlude_margin must be an int >= 0 (pixels around the mask), got {margin!r}.")
    if fill not in ("median", "interpolate"):
        raise ValueError(f"Unknown occlude_fill {fill!r}. Available: ['median', 'interpolate'].")
    return {"margin": margin, "fill": fill} if occlude_target else None



def evaluate(
    checkpoint: str | Path | Sequence[str | Path],
    *,
    env: str = "",
    episodes: int = 10,
    seed: int = 10000,
    max_steps: int = 0,
    wait_steps: int = 0,
    replan_every: int = 0,
    temporal_ensemble: float | None = None,
    evidence: Literal["auto", "pipeline", "none"] = "auto",
    evidence_overrides: Mapping[str, Any] | None = None,
    instructions: Literal["env", "heldout"] = "env",
    occlude_target: bool = False,
    occlude_margin: int = 2,
    occlude_fill: Literal["median", "interpolate"] = "median",
    image_size: int = 0,
    num_envs: int = 1,
    backend: Literal["serial", "parallel"] = "serial",
    mp_start_method: str = "forkserver",
    device: str = "cpu",
    videos: int = 0,
    video_scale: int = 3,
    out: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate a checkpoint over seeded episodes of one or more tasks (see the module docstring).

    Args:
        checkpoint: see :func:`~talker_rl.evaluation.load_policy` (a list: an ensemble of its policies).

    Keyword Args:
        env (str): env name(s), comma-separated (default: the training env of the evidence record).
        episodes (int): episodes per task. Default 10.
        seed (int): base seed; episode ``i`` uses ``seed + i``. Default 10000.
        max_steps (int): policy steps per episode (0: the env's horizon).
        wait_steps (int): no-op steps first, not counted.
        replan_every (int): steps between decisions (0: the whole chunk).
        temporal_ensemble (float, optional): ACT's temporal ensemble with
            coefficient ``m >= 0``: the policy decides every env step and the
            env executes the weighted mean of every chunk that predicted the
            step (:class:`~talker_rl.transforms.TemporalEnsembling`; needs
            ``replan_every`` 0 or 1). ``None`` (default): open-loop chunks.
        evidence (str): ``"auto"``, ``"pipeline"`` or ``"none"`` (see the protocol).
        evidence_overrides (Mapping, optional): test-time changes of the
            policy's evidence record, field -> value, fields of
            :data:`EVIDENCE_OVERRIDABLE` (e.g. ``{"detector_dropout": 0.3}``);
            recorded in ``protocol["evidence_overrides"]``, the config the
            pipeline ran with in ``protocol["evidence"]``. Default None.
        instructions (str): ``"env"`` (default) or ``"heldout"``: replace the
            env's instruction with a seeded held-out paraphrase (see the protocol).
        occlude_target (bool): hide the named object in every frame the
            policy sees (see the protocol; the env must render the
            segmentation). Default False.
        occlude_margin (int): pixels added around its mask. Default 2.
        occlude_fill (str): ``"median"`` (default) or ``"interpolate"``, as
            :class:`~talker_rl.data.OccludeTarget`.
        image_size (int): camera size (0: the training size).
        num_envs (int): env workers; results do not depend on it.
        backend (str): ``"serial"`` (a torchrl ``SerialEnv``, one process) or
            ``"parallel"`` (a ``ParallelEnv``, one process per worker); results
            do not depend on it (see :func:`~talker_rl.evaluation.make_eval_env`).
        device (str): the policy's device (``auto``, ``cpu``, ``cuda``,
            ``cuda:N``, ``mps``; :func:`talker_rl._device.resolve_device`):
            its forwards run there, the envs stay on the CPU.
        mp_start_method (str): start method of the ``ParallelEnv`` workers
            (``"forkserver"`` or ``"spawn"``).
        videos (int): episodes per task saved as overlay MP4s (needs ``out``;
            ``backend="serial"`` only).
        video_scale (int): frame upscaling of the videos.
        out (str | Path, optional): write ``results.json`` and ``videos/`` here.
        progress (bool): tqdm bar per task.

    Returns:
        ``{"checkpoint", "kind", "protocol", "tasks", "episodes", "table", "videos", "seconds"}``.

    Raises:
        FileNotFoundError: for a missing checkpoint.
        ValueError: for a corrupt checkpoint, a checkpoint without evidence
            config (unless ``evidence="none"``), an unknown env name, a policy
            whose action dim, state dim or image size does not match the env,
            ``replan_every`` above the policy's ``chunk_size``, ``num_envs < 1``, ``episodes < 1``,
            negative ``wait_steps``, ``max_steps`` or ``replan_every``,
            ``evidence_overrides`` naming a field outside :data:`EVIDENCE_OVERRIDABLE`,
            holding an invalid value or given for a policy that runs no evidence
            pipeline (BC, Gen-CoT, ``evidence="none"``), an unknown
            ``instructions``, an instruction the held-out set has no form for,
            a negative ``occlude_margin``, an unknown ``occlude_fill``,
            an unknown ``backend`` or device, or ``videos`` with ``backend="parallel"``.
        TypeError: for an ``occlude_target`` that is not a bool.

    Examples:
        >>> results = evaluate("runs/quickstart/in-context", env="robosuite:Lift", episodes=2)  # doctest: +SKIP
        >>> results["tasks"]["robosuite:Lift"]["ci95"]  # doctest: +SKIP
        [0.342, 1.0]
    """
    from tqdm.auto import tqdm

    from talker_rl.envs import make_env
    from talker_rl.evaluation._rollout import EvalPolicy, make_eval_env, run_episodes
    from talker_rl.evaluation._stats import format_summary_table, summarize_task

    start_time = time.perf_counter()
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
    if backend not in ("serial", "parallel"):
        raise ValueError(f"Unknown backend {backend!r}. Available: ['serial', 'parallel'].")
    if backend == "parallel" and int(videos) > 0 and out is not None:
        raise ValueError(
            f"videos={videos} needs backend='serial': the frames are recorded in the worker envs, which a "
            "ParallelEnv keeps in other processes. Pass videos=0, or backend='serial' (--env-backend serial)."
        )
    setup = _prepare(checkpoint, env=env, episodes=episodes, wait_steps=wait_steps, max_steps=max_steps,
                     replan_every=replan_every, temporal_ensemble=temporal_ensemble, evidence=evidence,
                     evidence_overrides=evidence_overrides, instructions=instructions, image_size=image_size,
                     device=device, occlude_target=occlude_target, occlude_margin=occlude_margin,
                     occlude_fill=occlude_fill)
    device, loaded, names, mode, policy = setup.device, setup.loaded, setup.names, setup.mode, setup.policy
    size, execute, evidence_config = setup.size, setup.execute, setup.evidence_config
    out = None if out is None else Path(out)
    protocol = {
        **setup.protocol(episodes=episodes, seed=seed, max_steps=max_steps, wait_steps=wait_steps,
                         temporal_ensemble=temporal_ensemble, instructions=instructions),
        "num_envs": int(num_envs),
        "env_backend": backend,
        "device": str(device),
        "greedy": True,
    }
    policy.to(device)
    wrapped = EvalPolicy(policy, caption_mode=mode, execute=None if temporal_ensemble is not None else execute,
                         decision_steps=1 if temporal_ensemble is not None else None, device=device)
    tasks: dict[str, dict] = {}
    records: list[dict] = []
    video_paths: list[str] = []
    for name in names:
        # one env in this process checks the policy against the env and fixes the horizon; the workers are built
        # by a picklable factory (a ParallelEnv sends it to the worker processes)
        probe = make_env(name, **({"image_size": size} if size else {}))
        try:
            _check_compatible(loaded, probe, name)
            horizon = int(max_steps) or probe.max_episode_steps
        finally:
            probe.close()
        make_base = _TaskEnv(name, size, horizon + int(wait_steps))

        want_videos = out is not None and int(videos) > 0
        batched, workers = make_eval_env(
            make_base, num_envs=min(int(num_envs), int(episodes)),
            evidence=functools.partial(_worker_transforms, evidence_config, instructions, setup.occlude)
            if mode == "pipeline" or instructions == "heldout" or setup.occlude is not None else None,
            record=want_videos, backend=backend, mp_start_method=mp_start_method,
            temporal_ensemble=None if temporal_ensemble is None else (policy.chunk_size, float(temporal_ensemble)),
            wait_steps=int(wait_steps),
        )
        bar = tqdm(total=int(episodes), desc=f"eval {name}", unit="episode", disable=not progress)

        def save_video(index, worker, name=name):
            if not want_videos or index >= min(int(videos), int(episodes)):
                return
            from tensordict import LazyStackedTensorDict

            from talker_rl import schema
            from talker_rl.evaluation._rollout import StepRecorder
            from talker_rl.viz._overlay import write_overlay_video

            recorder = next(t for t in worker.transform if isinstance(t, StepRecorder))
            steps = recorder.steps[int(wait_steps):]
            if not steps:
                return
            captions = [str(getattr(s.get(schema.CAPTION_KEY, ""), "data", s.get(schema.CAPTION_KEY, "")))
                        if mode == "pipeline" else "" for s in steps]
            success = bool(recorder.final.get(schema.SUCCESS_KEY).any()) or any(
                bool(s.get(schema.SUCCESS_KEY).any()) for s in steps[1:])
            path = out / "videos" / f"{name.replace(':', '-')}_ep{index:03d}_seed{int(seed) + index}.mp4"
            write_overlay_video(
                LazyStackedTensorDict.lazy_stack(steps), path, captions=captions, success=success,
                final_image=recorder.final.get(schema.IMAGE_KEY).clone(), scale=video_scale,
            )
            video_paths.append(str(path))

        try:
            rows = run_episodes(
                batched, workers, wrapped, seeds=[int(seed) + i for i in range(int(episodes))],
                max_steps=horizon, progress=lambda row: bar.update(1), on_episode=save_video,
            )
        finally:
            bar.close()
            batched.close()
        rows = [{"task": name, "episode": i, **row} for i, row in enumerate(rows)]
        tasks[name] = summarize_task(rows)
        records += rows
    results = {
        "checkpoint": loaded["path"],
        "kind": loaded["kind"],
        "protocol": protocol,
        "tasks": tasks,
        "episodes": records,
        "table": format_summary_table(tasks),
        "videos": video_paths,
        "seconds": time.perf_counter() - start_time,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(results, indent=1))
    return results
