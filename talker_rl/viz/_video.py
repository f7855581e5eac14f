"""Writing rollouts as video files (opencv, no ffmpeg binary needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["write_video", "read_video"]

_FOURCC = {".mp4": "mp4v", ".avi": "MJPG"}


def _frames_hwc(frames) -> np.ndarray:
    if isinstance(frames, torch.Tensor):
        frames = frames.detach().cpu().numpy()
    frames = np.asarray(frames)
    if frames.ndim != 4:
        raise ValueError(
            f"frames must be [T, 3, H, W] or [T, H, W, 3], got shape {frames.shape}."
        )
    if frames.shape[1] == 3 and frames.shape[-1] != 3:
        frames = frames.transpose(0, 2, 3, 1)
    if frames.shape[-1] != 3:
        raise ValueError(f"frames must have 3 colour channels, got shape {frames.shape}.")
    if frames.dtype != np.uint8:
        raise TypeError(f"frames must be uint8 RGB, got dtype {frames.dtype}.")
    return np.ascontiguousarray(frames)


def write_video(frames, path: str | Path, *, fps: float = 20.0, scale: int = 1) -> Path:
    """Write RGB frames to ``path`` (``.mp4`` with the mp4v codec, or ``.avi``).

    Args:
        frames: uint8 ``[T, 3, H, W]`` (TensorDict layout) or ``[T, H, W, 3]``.
        path: output file; its parent is created.

    Keyword Args:
        fps (float): frames per second. Default 20 (robosuite's control rate).
        scale (int): integer upscaling (nearest neighbour) for small renders.

    Raises:
        ValueError: for a bad frame shape, an unknown suffix or a non-positive scale.
        TypeError: for frames that are not uint8.
        RuntimeError: when opencv cannot open a writer for ``path``.
    """
    import cv2

    path = Path(path)
    if path.suffix not in _FOURCC:
        raise ValueError(f"path must end in one of {sorted(_FOURCC)}, got {path.name!r}.")
    if int(scale) < 1:
        raise ValueError(f"scale must be >= 1, got {scale}.")
    frames = _frames_hwc(frames)
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    height, width = frames.shape[1:3]
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*_FOURCC[path.suffix]), float(fps), (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"opencv could not open a video writer for {path}.")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def read_video(path: str | Path) -> np.ndarray:
    """Read a video back as uint8 ``[T, H, W, 3]`` RGB (for tests and reports)."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise ValueError(f"no frame could be read from {path}.")
    return np.stack(frames)
