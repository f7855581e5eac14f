"""``talker-rl collect``: scripted demonstrations on disk, resumable.

Reads top to bottom: the arguments, then :func:`collect`, which plays episode
``i`` with seed ``seed + i`` using the env's scripted expert, stores it
atomically, logs its success and length, and finally consolidates every episode
into a TorchRL replay-buffer storage that :func:`talker_rl.data.load_demos`
loads in one call. Started again on the same ``--out``, it plays only the
episodes that are missing.

The env renders RGB, metric depth and instance segmentation by default: the
stored demos feed the simulator-oracle evidence pipeline (the oracle detector
reads the segmentation, the depth oracle the depth). ``--no-segmentation`` /
``--no-depth`` store demos for model backends only: smaller on disk, and
``--no-segmentation`` saves a render pass per step (depth comes with the RGB
pass at the ``fast`` preset).

Metrics (logged per episode through a TorchRL logger, step = episode index):
    ``success``: 1.0 when the episode reached the task's success condition.
    ``steps``: env steps played (up to the env's ``max_episode_steps``).

The returned summary also gives ``bytes`` (the demo directory on disk, logs
excluded) and ``bytes_per_step``.

Workers: ``--collector local`` (the default, ``--workers 1``) plays the
episodes one by one in this process. ``--collector multi --workers W``
plays them in ``W`` worker processes on torchrl's ``MultiSyncCollector``,
``--collector ray`` on ``RayCollector`` (one Ray actor per worker, on this
machine or on the Ray cluster of ``--ray-address``; needs ``pip install
talker_rl[distributed]``). Worker ``w`` plays the seeds ``seed + w``,
``seed + w + W``, ...; the scripted expert runs inside each worker's env
(:class:`~talker_rl.collectors.ExpertAction`), so every episode is the one
the local path plays for its seed, whatever ``W`` (see
:mod:`talker_rl.collectors`). Each episode is written once, as it completes.
``--render-threads`` / ``--torch-threads`` cap llvmpipe's and torch's
threads per worker. A worker that dies stops the run with an error naming
the fix (run the same command again: it plays only the missing episodes),
after ``--worker-restarts`` automatic restarts of the workers.

Data safety: an existing ``--out`` is resumed (same ``--env`` and ``--seed``),
never overwritten; a non-empty folder that is not a demo directory is
refused; ``--overwrite`` moves the old folder aside to
``<out>.old-<timestamp>`` and starts over. The env is built before anything is
written, so a command that fails on its env (or before its first episode)
leaves nothing that refuses its corrected form. Killed at any point
(``SIGKILL`` included) and started again, the run ends with every episode
exactly once (see :class:`~talker_rl.data.DemoWriter`).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import torch

from talker_rl.envs._registry import DEFAULT_ENV

__all__ = ["CollectConfig", "collect", "run", "add_arguments"]


@dataclass
class CollectConfig:
    """Arguments of ``talker-rl collect``."""

    env: str = DEFAULT_ENV
    """env name as family:task (see `talker-rl envs`)"""
    episodes: int = 10
    """number of episodes the output directory must hold"""
    out: str = ""
    """output directory (default: demos/<env name>)"""
    seed: int = 0
    """base seed: episode i is played with seed + i"""
    image_size: int = 96
    """height and width of the evidence camera images"""
    depth: bool = True
    """store metric depth (the simulator depth oracle reads it)"""
    segmentation: bool = True
    """store instance segmentation (the oracle detector reads it; one render pass per step)"""
    render_preset: Literal["fast", "quality"] = "fast"
    """render preset: fast (no multisampling, reflections or skybox) or quality (MuJoCo's defaults)"""
    max_steps: int = 0
    """episode step limit (0: the env's default)"""
    videos: int = 1
    """how many episodes (the first ones) to also save as MP4 under <out>/videos"""
    logger: Literal["csv", "tensorboard", "none"] = "csv"
    """TorchRL logger for per-episode metrics (written under <out>/logs)"""
    expert_yaw: Literal["align", "nearest", "none"] = "align"
    """robosuite expert: turn the hand to the object's yaw (align), the smaller turn (nearest) or not at all (none)"""
    expert_grasp_steps: int = 12
    """robosuite expert: steps the gripper closes before lifting (5 keeps every grasp step visible in the finger state)"""
    expert_descend_tol: float = 0.006
    """robosuite expert: the grasp starts within this distance (m) of the grasp point"""
    expert_noise: float = 0.0
    """DART noise injection: the env executes the expert's action plus Gaussian noise of this standard deviation (action units, every dimension but the gripper); the stored action is the expert's own (0: no noise)"""
    expert_noise_correlation: float = 0.0
    """AR(1) correlation of --expert-noise from one step to the next, in [0, 1) (0.9: a drift over about 10 steps)"""
    overwrite: bool = False
    """start over: move an existing --out aside to <out>.old-<timestamp> (default: resume it)"""
    workers: int = 1
    """worker envs playing the episodes (each episode is the same whatever the number)"""
    collector: Literal["local", "multi", "ray"] = "local"
    """local: in this process (1 worker); multi: one process per worker (torchrl MultiSyncCollector); ray: Ray actors (RayCollector)"""
    device: str = "cpu"
    """device of the collector policy: auto, cpu, cuda, cuda:N or mps (the scripted expert itself reads the simulator on the CPU)"""
    render_threads: int = 1
    """llvmpipe rendering threads per worker (LP_NUM_THREADS; 0: leave Mesa's default, one per core)"""
    torch_threads: int = 1
    """torch intra-op threads per worker (0: leave torch's default)"""
    frames_per_worker: int = 16
    """--collector multi/ray: env steps each worker plays per collector batch"""
    worker_restarts: int = 0
    """restart the workers this many times after one died (0: stop with an error; rerunning resumes)"""
    ray_address: str = ""
    """--collector ray: address of a running Ray cluster (auto or HOST:PORT; empty: start Ray on this machine)"""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}.")
        if self.image_size < 16:
            raise ValueError(f"image_size must be >= 16 pixels, got {self.image_size}.")
        if self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0 (0 = env default), got {self.max_steps}.")
        if self.videos < 0:
            raise ValueError(f"videos must be >= 0, got {self.videos}.")
        if self.expert_grasp_steps < 1 or self.expert_descend_tol <= 0:
            raise ValueError(
                f"expert_grasp_steps must be >= 1 and expert_descend_tol > 0, got "
                f"{self.expert_grasp_steps} and {self.expert_descend_tol}."
            )
        if not self.env.startswith("robosuite:") and self.expert_options():
            raise ValueError(
                f"--expert-yaw/--expert-grasp-steps/--expert-descend-tol drive the robosuite expert only, "
                f"got env={self.env!r}; drop them for this env."
            )
        if not self.expert_noise >= 0:
            raise ValueError(f"expert_noise must be >= 0 (action units), got {self.expert_noise}.")
        if not 0 <= self.expert_noise_correlation < 1:
            raise ValueError(f"expert_noise_correlation must be in [0, 1), got {self.expert_noise_correlation}.")
        if self.expert_noise and self.collector != "local":
            raise ValueError(
                f"--expert-noise perturbs the expert of the local path only, got --collector {self.collector}; "
                "pass --collector local."
            )
        if self.frames_per_worker < 1:
            raise ValueError(f"frames_per_worker must be >= 1, got {self.frames_per_worker}.")
        for name in ("render_threads", "torch_threads", "worker_restarts"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}.")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}.")
        if self.collector not in ("local", "multi", "ray"):
            raise ValueError(f"Unknown collector {self.collector!r}. Available: ['local', 'multi', 'ray'].")
        if self.collector == "local" and self.workers > 1:
            raise ValueError(
                f"--collector local plays the episodes in this process (1 worker), got --workers {self.workers}; "
                "pass --collector multi (worker processes) or --collector ray."
            )
        if self.ray_address and self.collector != "ray":
            raise ValueError(f"--ray-address needs --collector ray, got --collector {self.collector}.")
        if self.collector == "ray":
            from talker_rl.collectors import check_ray

            try:
                check_ray()
            except ImportError as error:
                raise ValueError(str(error).replace("backend='ray'", "--collector ray")) from None
        from talker_rl._device import resolve_device

        resolve_device(self.device, argument="--device")
        if not self.out:
            self.out = str(Path("demos") / self.env.replace(":", "-").replace("/", "-"))

    def expert_record(self) -> dict:
        """How the expert plays, as the demo manifest records it: its non-default options and its noise."""
        noise = {"noise": self.expert_noise, "noise_correlation": self.expert_noise_correlation} if self.expert_noise else {}
        return {**self.expert_options(), **noise}

    def expert_options(self) -> dict:
        """The robosuite expert options that differ from :class:`RobosuiteExpert`'s defaults."""
        options = {"yaw": self.expert_yaw, "grasp_steps": self.expert_grasp_steps, "descend_tol": self.expert_descend_tol}
        defaults = {"yaw": "align", "grasp_steps": 12, "descend_tol": 0.006}
        return {k: v for k, v in options.items() if v != defaults[k]}


def _make_logger(kind: str, out: Path):
    if kind == "none":
        return None
    if kind == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="collect", log_dir=str(out / "logs"))
    from torchrl.record.loggers.csv import CSVLogger

    return CSVLogger(exp_name="collect", log_dir=str(out / "logs"))


# What a demo directory written by collect may hold (anything else: a foreign folder).
_DEMO_ENTRIES = {"manifest.json", "episodes", "storage", "storage.new", "storage.old", "logs", "videos",
                 "annotation.json", "manifest.tmp"}


def check_output(config: CollectConfig) -> Path | None:
    """Refuse an ``--out`` that is a file or a non-empty folder other than a demo directory.

    Returns:
        The folder's new place when ``--overwrite`` moved an existing one aside, else ``None``.

    Raises:
        NotADirectoryError: when ``--out`` is a file.
        ValueError: when ``--out`` is a non-empty folder that is not a demo
            directory (without ``--overwrite``).
    """
    from talker_rl.scripts._safety import move_aside

    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: is a file, expected a folder.")
    if not out.is_dir() or not any(out.iterdir()):
        return None
    if config.overwrite:
        return move_aside(out)
    foreign = sorted(p.name for p in out.iterdir() if p.name not in _DEMO_ENTRIES and not p.name.startswith("."))
    if foreign:
        raise ValueError(
            f"--out {out} is a non-empty folder that is not a demo directory (it holds {', '.join(foreign[:5])}); "
            "pass an empty or new folder, or --overwrite to move it aside and start there."
        )
    return None


def collect(config: CollectConfig, *, progress: bool = True) -> dict:
    """Play and store the missing episodes of ``config.out``; return a summary.

    Returns:
        ``{"out", "episodes", "new_episodes", "success_rate", "steps", "videos",
        "seconds", "bytes", "bytes_per_step", "moved_aside"}``; ``bytes`` counts every file
        under ``out`` except the logs (videos included); ``moved_aside`` is
        where ``--overwrite`` moved the old folder (or ``None``).

    Raises:
        ValueError: for an unknown env, or an ``--out`` holding demos of
            another env / seed or foreign files (see :func:`check_output`).
        talker_rl.collectors.WorkerDiedError: a worker process died (``--collector
            multi`` / ``ray``) and ``--worker-restarts`` are spent; the episodes
            written before are kept, the same command plays the missing ones.
    """
    from tqdm.auto import tqdm

    from talker_rl.data import DemoWriter
    from talker_rl.envs import make_env
    from talker_rl.envs.experts import make_expert
    from talker_rl.viz import write_video
    from talker_rl import schema

    out = Path(config.out)
    if not config.overwrite and (out / "manifest.json").is_file():
        # refuse another env / seed before the (slow) env is built; DemoWriter checks it again
        from talker_rl.data._demos import _read_json

        previous = _read_json(out / "manifest.json")
        if previous.get("episodes") and (previous.get("env"), previous.get("seed")) != (config.env, config.seed):
            raise ValueError(
                f"{out} holds demos of env={previous.get('env')!r} seed={previous.get('seed')!r}, not "
                f"env={config.env!r} seed={config.seed!r}. Use another --out, the same --env/--seed to resume, "
                "or --overwrite to move them aside and start over."
            )
    env_kwargs = {
        "image_size": config.image_size,
        "depth": config.depth,
        "segmentation": config.segmentation,
        "render_preset": config.render_preset,
    }
    if config.max_steps:
        env_kwargs["max_episode_steps"] = config.max_steps
    # the env first: an unknown or broken env fails before anything is written
    env = make_env(config.env, **env_kwargs)
    try:
        expert = make_expert(env, **config.expert_options())
        if config.expert_noise:
            from talker_rl.envs.experts import PerturbedExpert

            expert = PerturbedExpert(expert, sigma=config.expert_noise, correlation=config.expert_noise_correlation)
        moved = check_output(config)
        writer = DemoWriter(out, env_name=config.env, seed=config.seed, expert=config.expert_record())
    except BaseException:
        env.close()
        raise
    logger = _make_logger(config.logger, out)
    if logger is not None:
        logger.log_hparams(asdict(config))
    done = set(writer.completed())
    todo = [i for i in range(config.episodes) if i not in done]
    start = time.perf_counter()
    videos = []

    def store(index: int, trajectory) -> None:
        record = writer.write_episode(index, trajectory)
        if logger is not None:
            logger.log_scalar("success", float(record.success), step=index)
            logger.log_scalar("steps", float(record.steps), step=index)
        if index < config.videos:
            frames = torch.cat(
                [
                    trajectory.get(schema.IMAGE_KEY),
                    trajectory.get(("next", *schema.IMAGE_KEY))[-1:],
                ]
            )
            videos.append(str(write_video(frames, out / "videos" / f"ep_{index:06d}.mp4", scale=2)))

    bar = tqdm(total=len(todo), desc=f"collect {config.env}", unit="episode", disable=not progress)
    try:
        if config.collector == "local":
            for index in todo:
                env.set_seed(writer.episode_seed(index))
                if config.expert_noise:
                    expert.start_episode(writer.episode_seed(index))
                with torch.no_grad():
                    trajectory = env.rollout(
                        env.max_episode_steps, policy=expert, break_when_any_done=True
                    )
                if config.expert_noise:
                    from talker_rl.envs.experts import relabel

                    trajectory = relabel(trajectory)  # imitate the expert, not the noise
                store(index, trajectory)
                successes = [r.success for r in writer.records()]
                bar.set_postfix(success=f"{sum(successes)}/{len(successes)}")
                bar.update(1)
        else:
            env.close()  # the workers build their own envs
            if todo:
                _collect_workers(config, env_kwargs, [writer.episode_seed(i) for i in todo], store, writer, bar)
    finally:
        bar.close()
        if not env.is_closed:
            env.close()
    writer.consolidate()
    records = [r for r in writer.records() if r.index < config.episodes]
    steps = sum(r.steps for r in records)
    size = sum(
        path.stat().st_size
        for path in out.rglob("*")
        if path.is_file() and "logs" not in path.relative_to(out).parts
    )
    return {
        "out": str(out),
        "episodes": len(records),
        "new_episodes": len(todo),
        "success_rate": sum(r.success for r in records) / max(len(records), 1),
        "steps": steps,
        "videos": videos,
        "seconds": time.perf_counter() - start,
        "bytes": size,
        "bytes_per_step": size / max(steps, 1),
        "moved_aside": None if moved is None else str(moved),
    }


def _collect_workers(config: CollectConfig, env_kwargs: dict, seeds: list[int], store, writer, bar) -> None:
    """Play ``seeds`` on ``config.workers`` workers (:class:`~talker_rl.collectors.SeededCollector`), storing each."""
    import functools

    from talker_rl.collectors import SeededCollector
    from talker_rl.envs import make_env

    collector = SeededCollector(
        functools.partial(make_env, config.env, **env_kwargs),
        seeds,
        workers=config.workers,
        backend=config.collector,
        expert=config.expert_options(),
        render_threads=config.render_threads,
        torch_threads=config.torch_threads,
        device=config.device,
        restarts=config.worker_restarts,
        frames_per_worker=config.frames_per_worker,
        ray_address=config.ray_address or None,
    )
    with collector:
        for seed, trajectory in collector:
            store(seed - config.seed, trajectory)
            successes = [r.success for r in writer.records()]
            bar.set_postfix(success=f"{sum(successes)}/{len(successes)}")
            bar.update(1)


def run(config: CollectConfig) -> dict:
    """The command-line entry: :func:`collect` with a progress bar."""
    return collect(config, progress=True)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from talker_rl.scripts._args import add_dataclass_arguments

    add_dataclass_arguments(parser, CollectConfig)
