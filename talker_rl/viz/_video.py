"""Writing rollouts as video files that play everywhere.

``.mp4`` is H.264 (``libx264``, ``yuv420p``, ``+faststart``) through PyAV
(the ``av`` wheel bundles FFmpeg and libx264: no system ffmpeg needed), which
browsers, VS Code, GitHub previews, TensorBoard and W&B play. When PyAV or its
H.264 encoder is missing, the file is written as MPEG-4 Part 2 (``mp4v``) with
opencv and a :class:`RuntimeWarning` says so (many players cannot show it).
``.avi`` is Motion-JPEG (opencv); ``.gif`` an animated GIF (pillow), for
Markdown viewers that show no video.
"""
from __future__ import annotations

import warnings
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch

__all__ = ["write_video", "read_video", "video_info", "h264_available", "VIDEO_SUFFIXES"]

#: Suffixes :func:`write_video` accepts.
VIDEO_SUFFIXES = (".mp4", ".avi", ".gif")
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
    if frames.shape[0] == 0:
        raise ValueError("frames is empty: a video needs at least one frame.")
    return np.ascontiguousarray(frames)


def h264_available() -> bool:
    """Whether PyAV and its H.264 encoder (``libx264``) can be used here."""
    try:
        import av

        av.codec.Codec("libx264", "w")
    except Exception:  # ImportError, or an FFmpeg build without libx264
        return False
    return True


def _even(frames: np.ndarray) -> np.ndarray:
    """yuv420p needs even sizes: repeat the last row / column once where a size is odd."""
    height, width = frames.shape[1:3]
    if height % 2:
        frames = np.concatenate([frames, frames[:, -1:]], axis=1)
    if width % 2:
        frames = np.concatenate([frames, frames[:, :, -1:]], axis=2)
    return np.ascontiguousarray(frames)


def _write_h264(frames: np.ndarray, path: Path, fps: float) -> None:
    import av

    frames = _even(frames)
    height, width = frames.shape[1:3]
    with av.open(str(path), mode="w", options={"movflags": "+faststart"}) as container:
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        # crf 18: visually lossless for the flat colours of the overlays; baseline-compatible settings
        stream.options = {"crf": "18", "preset": "veryfast"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _write_opencv(frames: np.ndarray, path: Path, fps: float) -> None:
    import cv2

    height, width = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*_FOURCC[path.suffix]), float(fps), (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"opencv could not open a video writer for {path}.")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def _write_gif(frames: np.ndarray, path: Path, fps: float) -> None:
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    duration = max(int(round(1000.0 / fps)), 20)  # most viewers clamp faster GIFs
    images[0].save(path, save_all=True, append_images=images[1:], duration=duration, loop=0, optimize=False)


def write_video(frames, path: str | Path, *, fps: float = 20.0, scale: int = 1) -> Path:
    """Write RGB frames to ``path``: ``.mp4`` (H.264), ``.avi`` (MJPG) or ``.gif``.

    An ``.mp4`` is H.264 in ``yuv420p`` through PyAV; odd frame sizes are
    padded to even ones by repeating the last row / column (the encoder needs
    even sizes). Without PyAV or libx264 it falls back to opencv's ``mp4v``
    with a :class:`RuntimeWarning`.

    Args:
        frames: uint8 ``[T, 3, H, W]`` (TensorDict layout) or ``[T, H, W, 3]``.
        path: output file; its parent is created.

    Keyword Args:
        fps (float): frames per second. Default 20 (robosuite's control rate).
        scale (int): integer upscaling (nearest neighbour) for small renders.

    Returns:
        The path written.

    Raises:
        ValueError: for a bad frame shape, no frame, an unknown suffix, a
            non-positive scale or fps.
        TypeError: for frames that are not uint8.
        RuntimeError: when opencv cannot open a writer for ``path``.

    Examples:
        >>> from talker_rl.viz import video_info
        >>> path = write_video(np.zeros((5, 16, 24, 3), np.uint8), "v.mp4")  # doctest: +SKIP
        >>> info = video_info(path)  # doctest: +SKIP
        >>> info["codec"], info["frames"], info["width"], info["height"]  # doctest: +SKIP
        ('h264', 5, 24, 16)
    """
    path = Path(path)
    if path.suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"path must end in one of {list(VIDEO_SUFFIXES)}, got {path.name!r}.")
    if int(scale) < 1:
        raise ValueError(f"scale must be >= 1, got {scale}.")
    if not float(fps) > 0:
        raise ValueError(f"fps must be > 0, got {fps}.")
    frames = _frames_hwc(frames)
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        _write_gif(frames, path, float(fps))
    elif path.suffix == ".mp4" and h264_available():
        _write_h264(frames, path, float(fps))
    else:
        if path.suffix == ".mp4":
            warnings.warn(
                f"{path}: PyAV with the libx264 encoder is not available (pip install av), so the video is "
                "written as MPEG-4 Part 2 (mp4v), which browsers, VS Code and GitHub do not play.",
                RuntimeWarning,
                stacklevel=2,
            )
        _write_opencv(frames, path, float(fps))
    return path


def video_info(path: str | Path) -> dict:
    """Codec, frame count, size and frame rate of a video file (read with PyAV).

    Returns:
        ``{"codec", "frames", "width", "height", "fps", "pix_fmt"}``; ``codec``
        is FFmpeg's name (``"h264"``, ``"mpeg4"``, ``"mjpeg"``, ``"gif"``) and
        ``frames`` the number of decoded frames.

    Raises:
        ImportError: without PyAV.
        FileNotFoundError: when ``path`` does not exist.
    """
    import av

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no video at {path}.")
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {
            "codec": stream.codec_context.name,
            "width": stream.codec_context.width,
            "height": stream.codec_context.height,
            "fps": float(stream.average_rate) if stream.average_rate else None,
            "pix_fmt": stream.codec_context.pix_fmt,
        }
        info["frames"] = sum(1 for _ in container.decode(stream))
    return info


def read_video(path: str | Path) -> np.ndarray:
    """Read a video back as uint8 ``[T, H, W, 3]`` RGB (for tests and reports).

    Uses PyAV when installed (every format :func:`write_video` writes), else opencv.

    Raises:
        ValueError: when no frame can be read from ``path``.
    """
    frames = []
    try:
        import av
    except ImportError:
        av = None
    if av is not None:
        try:
            with av.open(str(path)) as container:
                frames = [f.to_ndarray(format="rgb24") for f in container.decode(container.streams.video[0])]
        except (OSError, av.FFmpegError, IndexError):
            frames = []
    else:
        import cv2

        capture = cv2.VideoCapture(str(path))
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
