"""``talker-rl eval``: success rate of a trained policy over seeded episodes.

Reads top to bottom: the arguments, :func:`load_policy` (checkpoint -> policy
plus the training run's config, evidence annotation and image size),
:func:`build_evidence` (the evidence pipeline + keyframe gate + caption
renderer the training demos were annotated with), :func:`run_episode` (one
seeded episode, the loop in plain sight) and :func:`evaluate`.

Protocol (every option is an argument):
    * Episode ``i`` of a task is played with env seed ``seed + i`` (and torch
      seed ``seed + i``); the default ``seed`` (10000) is held out from the
      demo seeds ``0 .. N-1`` of ``talker-rl collect``.
    * ``--episodes`` episodes per task (``--env`` may list several tasks,
      comma-separated); ``--max-steps`` policy steps per episode (0: the env's
      horizon), after ``--wait-steps`` no-op steps (zero actions clamped to the
      action bounds, not counted, as in the LIBERO protocol of OpenVLA-OFT)
      during which the tools still run.
    * The policy decides every ``--replan-every`` steps (0: when its whole
      chunk of ``chunk_size`` actions has been executed); in between the
      remaining actions of the last chunk are executed open loop.
    * Actions are greedy (argmax of the action tokens), so the same
      checkpoint, env and seeds give the same episodes.
    * Evidence (``--evidence auto``): a policy trained on annotated demos
      (``<demos>/annotation.json``, written by
      :func:`talker_rl.scripts.quickstart.annotate_demos`) sees the same
      pipeline, keyframe gate and caption renderer online; a policy trained
      on plain demos (BC) sees empty captions; a Gen-CoT policy
      (``evidence="generate"``) writes its own evidence and no tool runs.
      The pipeline is built once per task; with the default settings (no
      dropout, no noise) it draws no random numbers, so each episode depends
      only on its seed.

Results (``<out>/results.json``, also returned):
    per episode: ``task``, ``episode``, ``seed``, ``success``, ``steps``
    (policy steps), ``decisions``, ``tool_calls`` (per tool, wait steps
    included), ``keyframes`` (indices ``t`` of the observations where the
    tools ran: ``0`` is the one the first policy step sees, ``steps`` the
    final one; wait steps excluded) and
    ``timing`` (``decision_ms``: mean policy forward per decision, Gen-CoT
    generation included; ``step_ms``: mean env step including the tools);
    per task: ``success_rate``, ``ci95`` (Wilson score interval),
    ``mean_steps``, ``mean_tool_calls``, ``decision_ms``, ``step_ms``.
    ``--videos K``: the first K episodes of each task as MP4 with the evidence
    drawn on the frames (:mod:`talker_rl.viz._overlay`).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch

__all__ = [
    "EvalConfig",
    "ANNOTATION_FILE",
    "wilson_interval",
    "load_policy",
    "build_evidence",
    "run_episode",
    "evaluate",
    "run",
    "add_arguments",
]

#: Name of the file that records how a demo directory was annotated (the
#: :class:`~talker_rl.scripts.data_engine.DataEngineConfig` fields as JSON).
ANNOTATION_FILE = "annotation.json"
_TRAIN_CONFIG = "train_config.json"
_POLICY = "policy"
_POLICY_CONFIG = "config.json"
_Z95 = 1.959963984540054


@dataclass
class EvalConfig:
    """Arguments of ``talker-rl eval``."""

    policy: str = ""
    """checkpoint: a train-sft output dir, its policy/ dir, or a checkpoints/step_N dir (required)"""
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
    evidence: Literal["auto", "pipeline", "none"] = "auto"
    """auto: as at training; pipeline: force the training annotation's tools; none: empty captions"""
    image_size: int = 0
    """evidence camera size (0: that of the training demos); must match training"""
    videos: int = 0
    """episodes per task (the first ones) saved as MP4 with evidence overlays"""
    video_scale: int = 3
    """upscaling of the video frames"""
    out: str = ""
    """output directory for results.json and videos/ (default: <run dir>/eval-<env>-seed<seed>)"""
    threads: int = 0
    """torch intra-op threads (0: leave torch's default)"""

    def __post_init__(self) -> None:
        if not self.policy:
            raise ValueError("policy must be set: pass --policy DIR (the --out directory of `talker-rl train-sft`).")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}.")
        for name in ("max_steps", "wait_steps", "replan_every", "image_size", "videos", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.video_scale < 1:
            raise ValueError(f"video_scale must be >= 1, got {self.video_scale}.")
        if self.evidence not in ("auto", "pipeline", "none"):
            raise ValueError(f"Unknown evidence {self.evidence!r}. Available: ['auto', 'pipeline', 'none'].")


# -- statistics -------------------------------------------------------------------------
def wilson_interval(successes: int, trials: int, *, z: float = _Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % for the default ``z``).

    Args:
        successes (int): successful episodes.
        trials (int): episodes.

    Keyword Args:
        z (float): normal quantile. Default 1.96 (95 %).

    Raises:
        ValueError: unless ``0 <= successes <= trials`` and ``trials >= 1``.

    Examples:
        >>> [round(x, 3) for x in wilson_interval(5, 10)]
        [0.237, 0.763]
        >>> [round(x, 3) for x in wilson_interval(0, 10)]
        [0.0, 0.278]
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need trials >= 1 and 0 <= successes <= trials, got successes={successes}, trials={trials}.")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # the bounds are exactly 0 and 1 at the extremes (rounding would give 1 - 1e-16)
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


# -- the checkpoint --------------------------------------------------------------------------
def _policy_dir(path: Path) -> Path:
    if not path.exists():
        raise FileNotFoundError(
            f"checkpoint {str(path)!r} does not exist. Pass --policy <the --out dir of `talker-rl train-sft`> "
            "(or its policy/ or checkpoints/step_N/ sub-directory)."
        )
    for candidate in (path, path / _POLICY):
        if (candidate / _POLICY_CONFIG).is_file():
            return candidate
    raise FileNotFoundError(
        f"{str(path)!r} is not a policy checkpoint: neither it nor {str(path / _POLICY)!r} holds {_POLICY_CONFIG}. "
        "Pass the --out directory of `talker-rl train-sft` or a directory written by InContextVLA.save_pretrained."
    )


def _find_train_config(policy_dir: Path) -> dict | None:
    """``train_config.json`` of the run that wrote ``policy_dir`` (``<out>/policy`` or ``<out>/checkpoints/step_N/policy``)."""
    for parent in list(policy_dir.parents)[:3]:
        path = parent / _TRAIN_CONFIG
        if path.is_file():
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError as error:
                raise ValueError(f"{str(path)!r} is corrupt ({error}); re-run train-sft or remove it.") from error
    return None


def _demo_facts(demos: str | None) -> dict:
    """Env name, image size and annotation of the training demos (whatever is still on disk)."""
    from talker_rl import schema
    from talker_rl.data import load_episode, read_manifest

    facts: dict = {"env": None, "image_size": None, "annotation": None}
    if not demos or not Path(demos).is_dir():
        return facts
    try:
        manifest = read_manifest(demos)
    except FileNotFoundError:
        return facts
    facts["env"] = manifest.get("env")
    if manifest.get("episodes"):
        image = load_episode(demos, manifest["episodes"][0]["index"]).get(schema.IMAGE_KEY)
        facts["image_size"] = [int(image.shape[-2]), int(image.shape[-1])]
    annotation = Path(demos) / ANNOTATION_FILE
    if annotation.is_file():
        facts["annotation"] = json.loads(annotation.read_text())
    return facts


def load_policy(checkpoint: str | Path) -> dict:
    """Load a checkpoint and what its training run recorded.

    Args:
        checkpoint: a ``train-sft`` output dir, its ``policy/`` dir, a
            ``checkpoints/step_N`` dir, or any :meth:`InContextVLA.save_pretrained` dir.

    Returns:
        ``{"policy": InContextVLA (eval mode), "path", "train_config" (dict or None),
        "kind" ("in-context" | "bc" | "gen-cot"), "env" (training env name or None),
        "image_size" ([H, W] of the training images or None), "annotation"
        (the evidence config of the training demos or None)}``.

    Raises:
        FileNotFoundError: when the path does not exist or holds no checkpoint.
        ValueError: when the checkpoint is corrupt (unreadable config or weights).

    Examples:
        >>> load_policy("runs/nothing")  # doctest: +IGNORE_EXCEPTION_DETAIL
        Traceback (most recent call last):
        FileNotFoundError: checkpoint 'runs/nothing' does not exist. ...
    """
    from safetensors import SafetensorError

    from talker_rl.modules import InContextVLA

    policy_dir = _policy_dir(Path(checkpoint))
    try:
        policy = InContextVLA.from_pretrained(policy_dir)
    except FileNotFoundError:
        raise
    except (ValueError, KeyError, TypeError, OSError, RuntimeError, SafetensorError) as error:
        raise ValueError(
            f"checkpoint {str(policy_dir)!r} is corrupt or incomplete ({type(error).__name__}: {error}). "
            "Re-run `talker-rl train-sft` or pass another checkpoint."
        ) from error
    policy.eval()
    train_config = _find_train_config(policy_dir)
    facts = _demo_facts(None if train_config is None else train_config.get("demos"))
    if policy.evidence == "generate":
        kind = "gen-cot"
    elif facts["annotation"] is None:
        kind = "bc"
    else:
        kind = "in-context"
    return {"policy": policy, "path": str(policy_dir), "train_config": train_config, "kind": kind, **facts}


# -- evidence -----------------------------------------------------------------------------------
def build_evidence(annotation: dict):
    """The evidence pipeline and caption renderer of a demo annotation, as at training.

    Mirrors :func:`talker_rl.scripts.data_engine.run`: the same
    :func:`~talker_rl.transforms.make_evidence_pipeline` options and the same
    :class:`~talker_rl.captions.CaptionEngine` / ``CaptionRenderer``.

    Args:
        annotation (dict): the :class:`~talker_rl.scripts.data_engine.DataEngineConfig`
            fields recorded in ``<demos>/annotation.json``.

    Returns:
        A :class:`~torchrl.envs.Compose` (pipeline, then the renderer) to wrap the env with.

    Raises:
        ValueError: for an annotation that is not a data-engine config.
    """
    from talker_rl.captions import CaptionEngine
    from talker_rl.scripts.data_engine import DataEngineConfig
    from talker_rl.transforms import make_evidence_pipeline
    from talker_rl.transforms._captions import CaptionRenderer

    try:
        config = DataEngineConfig(**{**annotation, "demos": annotation.get("demos") or "-"})
    except TypeError as error:
        raise ValueError(f"annotation {annotation!r} is not a data-engine config ({error}).") from error
    pipeline = make_evidence_pipeline(
        backend=config.backend,
        period=config.period or None,
        cascade=config.cascade,
        detector_threshold=config.detector_threshold,
        detector_dropout=config.detector_dropout,
        vlm_describe_prob=config.vlm_describe_prob,
        seed=config.seed,
    )
    engine = CaptionEngine(
        seed=config.seed, pool_size=config.pool_size, single_template=config.single_template, invalid=config.invalid
    )
    pipeline.append(CaptionRenderer(engine, non_keyframe=config.non_keyframe))
    return pipeline


# -- one episode ----------------------------------------------------------------------------------
def _chunk(policy, td) -> tuple[torch.Tensor, str | None]:
    from talker_rl import schema
    from talker_rl.modules import GENERATED_CAPTION_KEY

    keys = [k for k in policy.in_keys if k in td.keys(include_nested=True)]
    with torch.no_grad():
        out = policy(td.select(*keys).clone())
    generated = out.get(GENERATED_CAPTION_KEY, None)
    if generated is not None and not isinstance(generated, str):
        generated = generated.data if hasattr(generated, "data") else str(generated)
    return out.get(schema.ACTION_CHUNK_KEY), generated


def run_episode(
    env,
    policy,
    *,
    seed: int,
    max_steps: int,
    wait_steps: int = 0,
    replan_every: int = 0,
    caption_mode: Literal["pipeline", "empty", "generate"] = "pipeline",
    record: bool = False,
) -> dict:
    """Play one seeded episode: reset, ``wait_steps`` no-ops, then policy chunks until done.

    Args:
        env: the env (wrapped in the evidence transforms when ``caption_mode="pipeline"``).
        policy: an :class:`~talker_rl.modules.InContextVLA` in eval mode.

    Keyword Args:
        seed (int): env and torch seed of the episode.
        max_steps (int): policy steps at most.
        wait_steps (int): no-op steps first (zero actions clamped to the bounds).
        replan_every (int): steps between decisions (0: the policy's ``chunk_size``).
        caption_mode (str): where the caption comes from: the evidence
            pipeline, always ``""`` (BC), or the policy itself (Gen-CoT).
        record (bool): also return the steps (for videos).

    Returns:
        ``{"seed", "success", "steps", "decisions", "tool_calls", "keyframes",
        "timing"}`` and, with ``record``, ``"trajectory"``, ``"captions"``, ``"final_image"``.
    """
    from tensordict import NonTensorData
    from torchrl.envs.utils import step_mdp

    from talker_rl import schema
    from talker_rl.transforms import TOOL_NAMES

    horizon = min(int(replan_every) or policy.chunk_size, policy.chunk_size)
    torch.manual_seed(seed)
    env.set_seed(seed)
    td = env.reset()
    noop = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    noop = noop.clamp(low, high)
    steps = decisions = 0
    success = False
    keyframes: list[int] = []
    steps_record, captions = [], []
    decision_time = step_time = 0.0
    chunk, cursor, generated = None, horizon, ""
    done = False
    for t in range(wait_steps + max_steps):
        waiting = t < wait_steps
        if caption_mode != "pipeline":
            td.set(schema.CAPTION_KEY, NonTensorData(""))
        if waiting:
            action = noop
        else:
            if cursor >= horizon:
                start = time.perf_counter()
                chunk, text = _chunk(policy, td)
                decision_time += time.perf_counter() - start
                decisions += 1
                cursor = 0
                generated = text if text is not None else ""
            action = chunk[cursor].to(noop.dtype)
            cursor += 1
            flag = td.get(schema.KEYFRAME_KEY, None)
            if flag is not None and bool(flag.any()):
                keyframes.append(steps)
            steps += 1
        if record:
            caption = generated if caption_mode == "generate" else td.get(schema.CAPTION_KEY, "")
            captions.append(caption if isinstance(caption, str) else str(getattr(caption, "data", caption)))
            steps_record.append(td.exclude("next").clone())
        td.set(schema.ACTION_KEY, action)
        start = time.perf_counter()
        td = env.step(td)
        step_time += time.perf_counter() - start
        nxt = td.get("next")
        success = success or bool(nxt.get(schema.SUCCESS_KEY).any())
        done = bool(nxt.get(schema.DONE_KEY).any())
        td = step_mdp(td)
        if done:
            break
    flag = td.get(schema.KEYFRAME_KEY, None)
    if steps and flag is not None and bool(flag.any()):
        keyframes.append(steps)  # the final observation (after the last action)
    calls = td.get(schema.TOOL_CALLS_KEY, None)
    tool_calls = {name: 0 for name in TOOL_NAMES}
    if calls is not None and caption_mode == "pipeline":
        tool_calls = {name: int(v) for name, v in zip(TOOL_NAMES, calls.reshape(-1).tolist())}
    result = {
        "seed": int(seed),
        "success": success,
        "steps": steps,
        "decisions": decisions,
        "tool_calls": tool_calls,
        "keyframes": keyframes,
        "timing": {
            "decision_ms": 1000.0 * decision_time / max(decisions, 1),
            "step_ms": 1000.0 * step_time / max(t + 1, 1),
        },
    }
    if record:
        from tensordict import LazyStackedTensorDict

        result["trajectory"] = LazyStackedTensorDict.lazy_stack(steps_record) if steps_record else None
        result["captions"] = captions
        result["final_image"] = td.get(schema.IMAGE_KEY).clone()
    return result


# -- the whole evaluation ------------------------------------------------------------------------------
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


def _caption_mode(kind: str, evidence: str, annotation: dict | None) -> str:
    if kind == "gen-cot":
        return "generate"
    if evidence == "none" or (evidence == "auto" and kind == "bc"):
        return "empty"
    if annotation is None:
        raise ValueError(
            "evidence='pipeline' needs the annotation of the training demos (<demos>/annotation.json), "
            "which this checkpoint's run does not record; use --evidence none or auto."
        )
    return "pipeline"


def evaluate(
    checkpoint: str | Path,
    *,
    env: str = "",
    episodes: int = 10,
    seed: int = 10000,
    max_steps: int = 0,
    wait_steps: int = 0,
    replan_every: int = 0,
    evidence: Literal["auto", "pipeline", "none"] = "auto",
    image_size: int = 0,
    videos: int = 0,
    video_scale: int = 3,
    out: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Evaluate a checkpoint over seeded episodes of one or more tasks (see the module docstring).

    Args:
        checkpoint: see :func:`load_policy`.

    Keyword Args:
        env (str): env name(s), comma-separated (default: the training demos' env).
        episodes (int): episodes per task. Default 10.
        seed (int): base seed; episode ``i`` uses ``seed + i``. Default 10000.
        max_steps (int): policy steps per episode (0: the env's horizon).
        wait_steps (int): no-op steps first, not counted.
        replan_every (int): steps between decisions (0: the whole chunk).
        evidence (str): ``"auto"``, ``"pipeline"`` or ``"none"`` (see the protocol).
        image_size (int): camera size (0: the training size).
        videos (int): episodes per task saved as overlay MP4s (needs ``out``).
        video_scale (int): frame upscaling of the videos.
        out (str | Path, optional): write ``results.json`` and ``videos/`` here.
        progress (bool): tqdm bar per task.

    Returns:
        ``{"checkpoint", "kind", "protocol", "tasks", "episodes", "videos", "seconds"}``.

    Raises:
        FileNotFoundError: for a missing checkpoint.
        ValueError: for a corrupt checkpoint, an unknown env name, a policy
            whose action dim, state dim or image size does not match the env,
            or ``replan_every`` above the policy's ``chunk_size``.

    Examples:
        >>> results = evaluate("runs/quickstart/in-context", env="robosuite:Lift", episodes=2)  # doctest: +SKIP
        >>> results["tasks"]["robosuite:Lift"]["ci95"]  # doctest: +SKIP
        [0.342, 1.0]
    """
    from torchrl.envs import TransformedEnv
    from tqdm.auto import tqdm

    from talker_rl.envs import available_envs, make_env

    start_time = time.perf_counter()
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}.")
    loaded = load_policy(checkpoint)
    names = [n.strip() for n in (env or loaded.get("env") or "").split(",") if n.strip()]
    if not names:
        raise ValueError(
            "env must be set: the checkpoint does not record its training env; pass --env NAME "
            "(see `talker-rl envs`)."
        )
    known = available_envs()
    for name in names:
        if name not in known:
            raise ValueError(f"Unknown env name {name!r}. Available: {known}.")
    mode = _caption_mode(loaded["kind"], evidence, loaded.get("annotation"))
    policy = loaded["policy"]
    if int(replan_every) > policy.chunk_size:
        raise ValueError(
            f"replan_every={replan_every} exceeds the policy's chunk_size={policy.chunk_size}: a chunk holds only "
            f"{policy.chunk_size} actions; use --replan-every between 1 and {policy.chunk_size} (0: the whole chunk)."
        )
    trained_size = loaded.get("image_size")
    size = int(image_size) or (tuple(trained_size) if trained_size else 0)  # (H, W) of the training images
    out = None if out is None else Path(out)
    protocol = {
        "episodes_per_task": int(episodes),
        "seeds": f"{int(seed)} + i, i < {int(episodes)}",
        "max_steps": int(max_steps),
        "wait_steps": int(wait_steps),
        "replan_every": int(replan_every) or policy.chunk_size,
        "chunk_size": policy.chunk_size,
        "caption_mode": mode,
        "annotation": loaded.get("annotation") if mode == "pipeline" else None,
        "image_size": list(size) if isinstance(size, tuple) else (size or None),
        "greedy": True,
    }
    tasks: dict[str, dict] = {}
    records: list[dict] = []
    video_paths: list[str] = []
    for name in names:
        base = make_env(name, **({"image_size": size} if size else {}))
        try:
            _check_compatible(loaded, base, name)
            horizon = int(max_steps) or base.max_episode_steps
            base.max_episode_steps = horizon + int(wait_steps)
            task_env = TransformedEnv(base, build_evidence(loaded["annotation"])) if mode == "pipeline" else base
            rows = []
            bar = tqdm(range(int(episodes)), desc=f"eval {name}", unit="episode", disable=not progress)
            for index in bar:
                want_video = out is not None and index < int(videos)
                result = run_episode(
                    task_env, policy, seed=int(seed) + index, max_steps=horizon, wait_steps=int(wait_steps),
                    replan_every=int(replan_every), caption_mode=mode, record=want_video,
                )
                if want_video and result.get("trajectory") is not None:
                    from talker_rl.viz._overlay import write_overlay_video

                    path = out / "videos" / f"{name.replace(':', '-')}_ep{index:03d}_seed{result['seed']}.mp4"
                    write_overlay_video(
                        result.pop("trajectory"), path, captions=result.pop("captions"), success=result["success"],
                        final_image=result.pop("final_image"), scale=video_scale,
                    )
                    video_paths.append(str(path))
                for key in ("trajectory", "captions", "final_image"):
                    result.pop(key, None)
                row = {"task": name, "episode": index, **result}
                rows.append(row)
                bar.set_postfix(success=f"{sum(r['success'] for r in rows)}/{len(rows)}")
            bar.close()
        finally:
            base.close()
        successes = sum(r["success"] for r in rows)
        low, high = wilson_interval(successes, len(rows))
        tasks[name] = {
            "episodes": len(rows),
            "successes": successes,
            "success_rate": successes / len(rows),
            "ci95": [low, high],
            "mean_steps": sum(r["steps"] for r in rows) / len(rows),
            "mean_tool_calls": sum(sum(r["tool_calls"].values()) for r in rows) / len(rows),
            "decision_ms": sum(r["timing"]["decision_ms"] for r in rows) / len(rows),
            "step_ms": sum(r["timing"]["step_ms"] for r in rows) / len(rows),
        }
        records += rows
    results = {
        "checkpoint": loaded["path"],
        "kind": loaded["kind"],
        "protocol": protocol,
        "tasks": tasks,
        "episodes": records,
        "videos": video_paths,
        "seconds": time.perf_counter() - start_time,
    }
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(results, indent=1))
    return results


def run(config: EvalConfig) -> dict:
    """The command-line entry: :func:`evaluate` with the arguments of ``config``; writes ``<out>/results.json``.

    Returns:
        The results of :func:`evaluate` without the per-episode rows (they are
        in ``results.json``) plus ``"results"`` (its path).
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    out = config.out
    if not out:
        policy_dir = _policy_dir(Path(config.policy))
        run_dir = policy_dir.parent if policy_dir.name == _POLICY else policy_dir
        label = (config.env or "default").replace(":", "-").replace(",", "+")
        out = str(run_dir / f"eval-{label}-seed{config.seed}")
    options = {k: v for k, v in asdict(config).items() if k not in ("policy", "out", "threads")}
    results = evaluate(config.policy, out=out, progress=True, **options)
    summary = {k: v for k, v in results.items() if k != "episodes"}
    summary["results"] = str(Path(out) / "results.json")
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, EvalConfig)
