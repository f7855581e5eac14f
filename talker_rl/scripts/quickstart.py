"""``talker-rl quickstart``: the first end-to-end run, env -> evidence -> captions -> policy -> evaluation.

Reads top to bottom: the arguments, then :func:`run`, six stages under
``--out`` (default ``runs/quickstart``), each reusing what a previous run of
the same command left there:

1. **collect**: ``--demos`` scripted-expert episodes of ``--env``
   (:func:`talker_rl.scripts.collect.collect`) -> ``<out>/demos``.
2. **annotate**: the evidence pipeline (simulator oracles, keyframe gate)
   and the caption renderer on every demo step (:func:`talker_rl.data.annotate_demos`)
   -> ``<out>/demos-annotated`` (the same episodes with ``"caption"``) and
   its ``annotation.json``, plus the data-engine statistics.
3. **train-sft**: two policies of the same size and steps
   (:func:`talker_rl.scripts.train_sft.run`): *BC* on the plain demos
   (``--evidence none``: empty captions) -> ``<out>/bc``, and *In-Context* on the annotated demos
   (scheme ``inject-action-only``) -> ``<out>/in-context``; with
   ``--gen-cot`` also *Gen-CoT* (scheme ``generate``) -> ``<out>/gen-cot``.
4. **eval**: each policy on ``--eval-episodes`` seeded episodes in the same
   harness (:func:`talker_rl.evaluation.evaluate`), one overlay video
   of the In-Context policy; both evaluations at the same time in two
   processes of one thread each (``--parallel-eval``, 2+ cores), the same
   episodes as one after the other.
5. **probe**: the counterfactual-evidence probe of the In-Context policy at
   step 0 of every annotated demo (:func:`talker_rl.evaluation.counterfactual_probe`)
   -> ``<out>/probe.json``.
6. **report**: ``<out>/report.md``: the result table (success rate with its
   95 % Wilson interval, steps, tool calls, decision latency), the probe, the
   overlay video, the data-engine table, and the exact settings.

The defaults (robosuite Lift, 50 demos at 84 px from the expert that never
turns the hand and lifts while its fingers still close, collected in up to 4
worker processes; In-Context captions that state the cube's pixel offset from
the gripper and its depth, docs/recipe.md round 9; a width-64 2-layer policy
reading the 10 x 10 image patches unpooled, trained for 2000 steps of batch 32
with the recipe of docs/recipe.md (Gaussian action targets, local-mean readout,
normalised state, value-aware number embeddings), both policies trained at the
same time in two processes, 10 evaluation episodes of at most 120 steps per
policy, replanning every 4 steps, both evaluations at the same time) took
12 min 44 s on 2 otherwise idle CPU cores (collect 75 s, annotate 9, train 617,
evaluation 44); on cores shared with other work it takes about twice that.
Measured on that run: BC 10/10 and In-Context 9/10 successes,
counterfactual-probe follow 0.17: the run shows the pipeline working end to
end and policies that succeed, not the paper's numbers
(docs/results/quickstart_report.md).
``--tiny`` shrinks the model and the steps for tests and smoke runs.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from talker_rl.envs._registry import DEFAULT_ENV

__all__ = ["QuickstartConfig", "format_report", "run", "add_arguments"]

_TINY_MODEL = {"hidden_size": 32, "num_layers": 1, "num_heads": 2, "image_patch_size": 4, "image_grid_size": 2}


@dataclass
class QuickstartConfig:
    """Arguments of ``talker-rl quickstart``."""

    env: str = DEFAULT_ENV
    """env name as family:task (see `talker-rl envs`)"""
    out: str = "runs/quickstart"
    """output directory (demos, policies, evaluations, report.md)"""
    demos: int = 50
    """scripted demonstrations to collect"""
    image_size: int = 84
    """evidence camera size in pixels (demos, training and evaluation)"""
    steps: int = 2000
    """train-sft optimizer steps per policy"""
    batch_size: int = 32
    """train-sft batch size"""
    chunk_size: int = 8
    """actions per decision"""
    eval_episodes: int = 10
    """evaluation episodes per policy (seeds eval_seed + i)"""
    eval_seed: int = 10000
    """base seed of the evaluation episodes (held out from the demo seeds)"""
    max_steps: int = 120
    """policy steps per evaluation episode (0: the env's horizon; the Lift expert needs about 45)"""
    replan_every: int = 4
    """env steps between policy decisions at evaluation (0: execute the whole chunk)"""
    markov_expert: bool = True
    """robosuite: the expert that never turns the hand and lifts while the fingers still close, so every grasp step is visible to the policy (docs/recipe.md)"""
    normalize_state: bool = True
    """z-score the proprio state with the demos' statistics (train-sft --normalize-state)"""
    label_sigma: float = 2.0
    """std in bins of the Gaussian action targets (train-sft --label-sigma; 0: one-hot)"""
    action_decode: str = "local-mean"
    """greedy readout of the action bins (train-sft --action-decode)"""
    number_embedding: bool = True
    """value-aware embeddings of the caption's numbers (train-sft --number-embedding), both policies"""
    parallel_collect: bool = True
    """collect the demos in up to 4 worker processes on torchrl's MultiSyncCollector (2+ cores; the same episodes, stored in seed order)"""
    parallel_train: bool = True
    """train the policies at the same time, one process and one thread each (2+ cores)"""
    parallel_eval: bool = True
    """evaluate the policies at the same time, one process and one thread each (2+ cores; the same episodes)"""
    image_grid_size: int = 10
    """image tokens per side: 10 = the 10 x 10 patches of 8 px at 84 px, unpooled (docs/recipe.md round 7); 4 = averaged into 4 x 4 cells (train-sft --image-grid-size)"""
    caption_modality: Literal["any", "absolute", "relative", "qualitative"] = "relative"
    """In-Context captions' reference modality (EvidenceConfig; relative: pixel offsets, docs/recipe.md round 9; any: the full renderer)"""
    caption_frame: Literal["any", "egocentric", "allocentric", "object"] = "egocentric"
    """In-Context captions' referential frame (EvidenceConfig; egocentric: from the gripper)"""
    caption_max_verbosity: int = 1
    """In-Context captions' longest level, 1 (the gripper-target relation only) .. 4 (EvidenceConfig)"""
    hidden_size: int = 64
    """width of the policy's language model (train-sft --hidden-size)"""
    num_layers: int = 2
    """layers of the policy's language model (train-sft --num-layers)"""
    period: int = 10
    """keyframe period of the evidence pipeline in steps"""
    gen_cot: bool = False
    """also train and evaluate the Gen-CoT baseline (scheme generate)"""
    tiny: bool = False
    """tiny model (width 32, 1 layer, 4 image tokens) for tests and smoke runs; overrides hidden_size/num_layers"""
    seed: int = 0
    """seed of the demos (episode i: seed + i), the annotation and the weights"""
    threads: int = 0
    """torch intra-op threads (0: leave torch's default)"""

    def __post_init__(self) -> None:
        for name in ("demos", "steps", "batch_size", "chunk_size", "eval_episodes", "hidden_size", "num_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}.")
        from talker_rl.data import EvidenceConfig

        # the caption fields' own checks (named, with the allowed values), before any work
        EvidenceConfig(caption_modality=self.caption_modality, caption_frame=self.caption_frame,
                       caption_max_verbosity=self.caption_max_verbosity)
        if self.image_grid_size < 1:
            raise ValueError(f"image_grid_size must be >= 1 image tokens per side, got {self.image_grid_size}.")
        for name in ("max_steps", "period", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.hidden_size % 2:
            raise ValueError(f"hidden_size must be even (2 attention heads), got {self.hidden_size}.")
        if self.image_size < 16:
            raise ValueError(f"image_size must be >= 16 pixels, got {self.image_size}.")
        if self.action_decode not in ("argmax", "local-mean"):
            raise ValueError(f"Unknown action_decode {self.action_decode!r}. Available: ['argmax', 'local-mean'].")
        if not self.label_sigma >= 0:
            raise ValueError(f"label_sigma must be >= 0 bins, got {self.label_sigma}.")


def _interval(task: dict) -> str:
    low, high = task["ci95"]
    return f"{100 * task['success_rate']:.0f} % [{100 * low:.0f}, {100 * high:.0f}]"


def format_report(config: QuickstartConfig, results: dict[str, dict], engine: dict, *, video: str | None,
                  seconds: dict[str, float], probe: dict | None = None) -> str:
    """The Markdown of ``report.md``: result table, video, data-engine table, settings.

    Args:
        config (QuickstartConfig): the run's arguments.
        results (dict[str, dict]): policy label -> :func:`~talker_rl.scripts.evaluate.evaluate` results.
        engine (dict): the data-engine statistics (with ``"table"``).

    Keyword Args:
        video (str, optional): path of the overlay video, relative to the report.
        seconds (dict[str, float]): wall time per stage.
        probe (dict, optional): the In-Context policy's counterfactual-evidence probe
            (:func:`~talker_rl.evaluation.counterfactual_probe`).

    Examples:
        >>> task = {"episodes": 10, "successes": 5, "success_rate": 0.5, "ci95": [0.237, 0.763], "mean_steps": 90.0,
        ...         "mean_decisions": 12.0, "mean_decisions_with_evidence": 3.0, "mean_tool_calls": 12.0,
        ...         "decision_ms": 20.0, "step_ms": 50.0}
        >>> text = format_report(QuickstartConfig(), {"BC": {"tasks": {"robosuite:Lift": task}}},
        ...                      {"table": "..."}, video=None, seconds={})
        >>> [line for line in text.splitlines() if line.startswith("| BC")]
        ['| BC | robosuite:Lift | 5/10 | 50 % [24, 76] | 90.0 | 12.0 | 3.0 | 12.0 | 20.0 | 50.0 |']
    """
    lines = [
        "# talker-rl quickstart",
        "",
        f"Env `{config.env}`, {config.demos} scripted demos at {config.image_size} px, "
        f"{config.steps} train-sft steps per policy, {config.eval_episodes} evaluation episodes per policy "
        f"(seeds {config.eval_seed} + i, greedy actions).",
        "",
        "## Results",
        "",
        "| policy | task | successes | success rate [95 % CI] | mean steps | decisions / episode "
        "| decisions with evidence / episode | tool calls / episode | decision latency (ms) "
        "| env step incl. tools (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, result in results.items():
        for task_name, task in result["tasks"].items():
            lines.append(
                f"| {label} | {task_name} | {task['successes']}/{task['episodes']} | {_interval(task)} | "
                f"{task['mean_steps']:.1f} | {task['mean_decisions']:.1f} | "
                f"{task['mean_decisions_with_evidence']:.1f} | {task['mean_tool_calls']:.1f} | {task['decision_ms']:.1f} | "
                f"{task['step_ms']:.1f} |"
            )
    lines += [
        "",
        "Success-rate intervals are Wilson score intervals. Decision latency: mean wall time of one policy "
        "forward (one action chunk; Gen-CoT includes writing its evidence). Env step: mean wall time of one "
        "env step including the evidence tools on keyframes. Decisions with evidence: decisions whose prompt "
        "held a non-empty caption (keyframes fall on decisions, so each keyframe's caption is read once).",
        "",
    ]
    if probe:
        lines += [
            "## Does In-Context read its evidence? (counterfactual probe)",
            "",
            f"At step 0 of each of the {probe['pairs']} demos, the target object was moved in the evidence to where "
            "the next demo had it (the gripper and the image unchanged) and the caption re-rendered. Follow "
            "(least-squares slope of the policy's first-chunk translation change on the expert's): "
            f"**{probe['follow']:.2f}** (1 = moves as the expert would, 0 = ignores the caption); moved toward the "
            f"described location in {100 * probe['toward']:.0f} % of pairs; mean response {probe['response']:.3f} "
            f"vs expert shift {probe['expert_shift']:.3f} (action units). BC reads no caption: 0 by construction.",
            "",
        ]
    if video:
        lines += [
            "## Overlay video",
            "",
            f"![In-Context rollout]({Path(video).with_suffix('.gif').as_posix()})",
            "",
            f"[{video}]({video}): magenta = gripper, green = object located by the detector, orange = VLM "
            "fallback, grey = abstained; a yellow border marks keyframes (the tools ran); the caption the policy "
            "read is printed below the image; SUCCESS / FAILURE on the last frame.",
            "",
        ]
    lines += ["## Data engine", "", "```", str(engine.get("table", "")).rstrip(), "```", ""]
    if engine.get("examples"):
        lines += ["Example captions:", ""] + [f"- `{c}`" for c in engine["examples"]] + [""]
    if seconds:
        lines += ["## Time per stage (s)", "", "| " + " | ".join(seconds) + " |",
                  "|" + "---|" * len(seconds), "| " + " | ".join(f"{v:.0f}" for v in seconds.values()) + " |", ""]
    lines += ["## Settings", "", "```json", json.dumps(asdict(config), indent=1), "```", ""]
    return "\n".join(lines)


def _train_job(config, progress: bool, position: int) -> dict:
    from talker_rl.scripts.train_sft import run as train

    return train(config, progress=progress, progress_position=position)


def _train_all(jobs: dict, *, parallel: bool, progress: bool) -> dict[str, dict]:
    """Run the train-sft jobs, at the same time in one process each (one thread each) when asked and possible."""
    import dataclasses
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    workers = min(len(jobs), os.cpu_count() or 1)
    if not parallel or workers < 2:
        return {label: _train_job(job, progress, 0) for label, job in jobs.items()}
    # forkserver: no fork of a process that may hold an EGL context (ENVIRONMENT.md)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver")) as pool:
        futures = {
            label: pool.submit(_train_job, dataclasses.replace(job, threads=1), progress, position % workers)
            for position, (label, job) in enumerate(jobs.items())
        }
        return {label: future.result() for label, future in futures.items()}


def _eval_job(checkpoint: str, options: dict, threads: int) -> dict:
    import torch

    from talker_rl.evaluation import evaluate

    if threads:
        torch.set_num_threads(threads)
    return evaluate(checkpoint, **options)


def _eval_all(jobs: dict, *, parallel: bool, threads: int) -> dict[str, dict]:
    """Evaluate ``{label: (checkpoint, evaluate options)}``, at the same time in one process each (one thread
    each) when asked and possible: ``{label: evaluate's result}``. The episodes are the same either way."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    workers = min(len(jobs), os.cpu_count() or 1)
    if not parallel or workers < 2:
        return {label: _eval_job(*job, threads) for label, job in jobs.items()}
    # forkserver: no fork of a process that may hold an EGL context (ENVIRONMENT.md)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("forkserver")) as pool:
        futures = {label: pool.submit(_eval_job, *job, 1) for label, job in jobs.items()}
        return {label: future.result() for label, future in futures.items()}


def _gif_of(video: Path) -> Path:
    """A GIF beside an MP4 (half the frames), so that the report shows the rollout in any Markdown viewer."""
    from talker_rl.viz import read_video, video_info, write_video

    return write_video(read_video(video)[::2], video.with_suffix(".gif"), fps=video_info(video)["fps"] / 2)


def _probe(policy_dir: str, demos: Path, annotation) -> dict:
    """The counterfactual-evidence probe of a trained In-Context policy at step 0 of every annotated demo."""
    from talker_rl.data import make_sft_buffer
    from talker_rl.evaluation import counterfactual_probe, episode_steps, load_policy

    policy = load_policy(policy_dir)["policy"]
    data = make_sft_buffer(demos, chunk_size=policy.chunk_size, action_tokenizer=policy.action_tokenizer,
                           batch_size=1, captions="demos")
    return counterfactual_probe(policy, episode_steps(data), annotation)


def run(config: QuickstartConfig, *, progress: bool = True) -> dict:
    """Collect, annotate, train BC and In-Context (and Gen-CoT), evaluate, write ``report.md``.

    Returns:
        ``{"report", "results" (label -> task table), "video", "data_engine", "seconds"}``.

    Raises:
        ValueError: for an unknown env name (from :func:`~talker_rl.envs.make_env`).
    """
    import os

    import torch

    from talker_rl.data import EvidenceConfig, annotate_demos
    from talker_rl.scripts.collect import CollectConfig, collect
    from talker_rl.scripts.train_sft import TrainSFTConfig

    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}

    tick = time.perf_counter()
    demos = out / "demos"
    expert = {}
    if config.markov_expert and config.env.startswith("robosuite:"):
        expert = {"expert_yaw": "none", "expert_grasp_steps": 5, "expert_descend_tol": 0.012}
    # worker processes play the seeds seed + w, seed + w + W, ...; the demo directory stores them by index, so
    # the demos (and the policies trained on them) are those of one process
    workers = min(4, os.cpu_count() or 1, config.demos) if config.parallel_collect else 1
    collectors = {"collector": "multi", "workers": workers} if workers > 1 else {}
    collected = collect(
        CollectConfig(env=config.env, episodes=config.demos, out=str(demos), seed=config.seed,
                      image_size=config.image_size, videos=0, logger="none", **expert, **collectors),
        progress=progress,
    )
    seconds["collect"] = time.perf_counter() - tick

    tick = time.perf_counter()
    # keyframes on decisions (every chunk_size steps, the period counted in decisions), so that every
    # keyframe's caption is read by a decision at evaluation; captions stay empty between keyframes
    # (short prompts: carrying them to every row makes In-Context training 2.5x slower)
    annotation = EvidenceConfig(
        backend="oracle", period=max(1, config.period // config.chunk_size), decision_every=config.chunk_size,
        seed=config.seed, invalid="abstain", caption_modality=config.caption_modality,
        caption_frame=config.caption_frame, caption_max_verbosity=config.caption_max_verbosity,
    )
    engine = annotate_demos(demos, out / "demos-annotated", annotation)
    (out / "data_engine.json").write_text(json.dumps(engine, indent=1, default=str))
    seconds["annotate"] = time.perf_counter() - tick

    model = _TINY_MODEL if config.tiny else {"hidden_size": config.hidden_size, "num_layers": config.num_layers,
                                              "num_heads": 2, "image_grid_size": config.image_grid_size}
    recipe = {"normalize_state": config.normalize_state, "label_sigma": config.label_sigma,
              "action_decode": config.action_decode, "number_embedding": config.number_embedding}
    runs = {"BC": (demos, "inject-action-only", "bc", "none"),
            "In-Context": (out / "demos-annotated", "inject-action-only", "in-context", "demos")}
    if config.gen_cot:
        runs["Gen-CoT"] = (out / "demos-annotated", "generate", "gen-cot", "demos")
    jobs = {
        label: TrainSFTConfig(demos=str(data), scheme=scheme, evidence=evidence, out=str(out / name),
                              steps=config.steps, batch_size=config.batch_size, chunk_size=config.chunk_size,
                              seed=config.seed, warmup_steps=min(50, config.steps // 10),
                              checkpoint_every=max(config.steps, 1), keep_checkpoints=1, logger="csv",
                              threads=config.threads, **model, **recipe)
        for label, (data, scheme, name, evidence) in runs.items()
    }
    tick = time.perf_counter()
    trained = _train_all(jobs, parallel=config.parallel_train, progress=progress)
    seconds["train"] = time.perf_counter() - tick
    evals = {
        label: (trained[label]["policy"], {
            "env": config.env, "episodes": config.eval_episodes, "seed": config.eval_seed,
            "max_steps": config.max_steps, "replan_every": config.replan_every,
            "videos": 1 if label == "In-Context" else 0, "out": out / f"eval-{name}", "progress": progress,
        })
        for label, (_, _, name, _) in runs.items()
    }
    tick = time.perf_counter()
    results = _eval_all(evals, parallel=config.parallel_eval, threads=config.threads)
    for label, result in results.items():
        seconds[f"eval {label}"] = result["seconds"]  # each evaluation's own time (side by side when parallel)
    seconds["eval (wall)"] = time.perf_counter() - tick
    video = None
    if results["In-Context"]["videos"]:
        video = str(Path(results["In-Context"]["videos"][0]).relative_to(out))
        _gif_of(out / video)
    tick = time.perf_counter()
    probe = _probe(trained["In-Context"]["policy"], out / "demos-annotated", annotation)
    (out / "probe.json").write_text(json.dumps(probe, indent=1))
    seconds["probe"] = time.perf_counter() - tick
    report = format_report(config, results, engine, video=video, seconds=seconds, probe=probe)
    (out / "report.md").write_text(report)
    return {
        "report": str(out / "report.md"),
        "results": {label: r["tasks"] for label, r in results.items()},
        "video": None if video is None else str(out / video),
        "data_engine": {k: v for k, v in engine.items() if k not in ("table", "examples")},
        "demo_success_rate": collected["success_rate"],
        "probe": probe,
        "seconds": seconds,
        "table": report.split("## Results", 1)[1].split("Success-rate intervals", 1)[0].strip(),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, QuickstartConfig)
