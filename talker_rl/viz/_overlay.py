"""Evidence drawn on rollout frames with opencv: markers, caption, keyframes, outcome.

Each frame of a rollout becomes an upscaled copy of the evidence camera image
with, on top of it,

* one filled disc per visible gripper (``GRIPPER_UV_KEY``) in :data:`GRIPPER_COLOUR`;
* one filled disc per located object (``OBJECTS_UV_KEY``, slots of
  ``OBJECTS_MASK_KEY``), coloured by ``OBJECTS_SOURCE_KEY``:
  :data:`SOURCE_COLOURS` (detector green, VLM fallback orange, abstained grey);
* a yellow border on keyframes (``KEYFRAME_KEY``: the tools ran this step),

and below the image a text panel: step counter, ``KEYFRAME``, the caption the
policy read (or generated) wrapped over as many lines as it needs (never cut;
:func:`overlay_rollout` gives every frame the panel of its longest caption), a legend of the objects
that were not located, and on the last frame ``SUCCESS`` or ``FAILURE``.

Marker pixels follow the key contract (u = column, v = row of the upright
image, pixel centres at integer coordinates); after nearest-neighbour
upscaling by ``scale`` a pixel centre ``u`` lies at ``(u + 0.5) * scale - 0.5``
(:func:`marker_position`), which is where the disc is centred.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from talker_rl import schema
from talker_rl.schema import OBJECT_QUERIES_KEY

__all__ = [
    "GRIPPER_COLOUR",
    "SOURCE_COLOURS",
    "KEYFRAME_COLOUR",
    "marker_position",
    "wrap_caption",
    "overlay_frame",
    "overlay_rollout",
    "write_overlay_video",
]

#: RGB of the gripper markers.
GRIPPER_COLOUR: tuple[int, int, int] = (255, 0, 255)
#: RGB of the object markers per ``OBJECTS_SOURCE_KEY`` code.
SOURCE_COLOURS: dict[int, tuple[int, int, int]] = {
    schema.SOURCE_NONE: (160, 160, 160),
    schema.SOURCE_DETECTOR: (0, 255, 0),
    schema.SOURCE_VLM: (255, 160, 0),
}
_SOURCE_NAMES = {schema.SOURCE_NONE: "abstained", schema.SOURCE_DETECTOR: "detector", schema.SOURCE_VLM: "VLM"}
#: RGB of the keyframe border.
KEYFRAME_COLOUR: tuple[int, int, int] = (255, 255, 0)
_SUCCESS_COLOUR = (0, 200, 0)
_FAILURE_COLOUR = (230, 40, 40)
_TEXT_COLOUR = (255, 255, 255)
# the text panel: opencv Hershey font, line height and left margin in pixels
_FONT, _FONT_SCALE, _LINE_H, _MARGIN = 0, 0.35, 12, 3  # 0 = cv2.FONT_HERSHEY_SIMPLEX
_MIN_CAPTION_LINES = 4


def marker_position(uv, scale: int) -> tuple[int, int]:
    """Pixel ``(column, row)`` of the marker of evidence pixel ``uv`` in a frame upscaled by ``scale``.

    Args:
        uv: ``(u, v)`` in the original image (u = column, v = row).
        scale (int): the integer upscaling factor.

    Examples:
        >>> marker_position((10.0, 3.0), 2)
        (20, 6)
    """
    u, v = (float(x) for x in uv)
    return int(round((u + 0.5) * scale - 0.5)), int(round((v + 0.5) * scale - 0.5))


def _image_hwc(image) -> np.ndarray:
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.ndim != 3:
        raise ValueError(f"image must be [3, H, W] or [H, W, 3], got shape {image.shape}.")
    if image.shape[0] == 3 and image.shape[-1] != 3:
        image = image.transpose(1, 2, 0)
    if image.shape[-1] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB [3, H, W] or [H, W, 3], got {image.dtype} {image.shape}.")
    return np.ascontiguousarray(image)


def _get(td: TensorDictBase | None, key):
    if td is None:
        return None
    value = td.get(key, None)
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    return value


def _strings(value) -> list[str]:
    if value is None:
        return []
    if hasattr(value, "tolist"):
        value = value.tolist()
    elif hasattr(value, "data"):
        value = value.data
    if isinstance(value, str):
        return [value]
    return [str(v) for v in value]


def overlay_frame(
    image,
    evidence: TensorDictBase | None = None,
    *,
    caption: str = "",
    keyframe: bool | None = None,
    step: int | None = None,
    outcome: bool | None = None,
    scale: int = 3,
    caption_lines: int | None = None,
) -> np.ndarray:
    """One frame with the evidence of ``evidence`` drawn on it.

    Args:
        image: uint8 RGB ``[3, H, W]`` (TensorDict layout) or ``[H, W, 3]``.
        evidence (TensorDictBase, optional): one step (no batch dims) holding
            the evidence keys of :mod:`talker_rl.schema`; missing keys are
            not drawn (a BC rollout has none).

    Keyword Args:
        caption (str): the caption the policy read at this step ("" for none).
        keyframe (bool, optional): draw the keyframe border; default: read
            ``KEYFRAME_KEY`` from ``evidence``.
        step (int, optional): step counter printed in the panel.
        outcome (bool, optional): ``True``/``False`` prints SUCCESS/FAILURE
            (the last frame of a rollout); None prints nothing.
        scale (int): integer nearest-neighbour upscaling of the image. Default 3.
        caption_lines (int, optional): text lines reserved for the caption
            (the panel height depends on it). Default: as many as the wrapped
            caption needs, at least 4. A caption longer than an explicit
            ``caption_lines`` ends with " ..." on its last line.

    Returns:
        uint8 ``[H * scale + panel, W * scale, 3]`` RGB.

    Raises:
        ValueError: for an image that is not uint8 RGB or a scale below 1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from talker_rl import schema
        >>> td = TensorDict({schema.GRIPPER_UV_KEY: torch.tensor([[8.0, 4.0]]),
        ...                  schema.GRIPPER_VISIBLE_KEY: torch.tensor([True])}, batch_size=[])
        >>> frame = overlay_frame(torch.zeros(3, 16, 16, dtype=torch.uint8), td, scale=2)
        >>> frame.shape[1], tuple(frame[8, 16])
        (32, (255, 0, 255))
    """
    import cv2

    if int(scale) < 1:
        raise ValueError(f"scale must be >= 1, got {scale}.")
    scale = int(scale)
    base = _image_hwc(image)
    height, width = base.shape[:2]
    canvas_img = base.repeat(scale, axis=0).repeat(scale, axis=1).copy()
    radius = max(3, 2 * scale)

    def disc(uv, colour) -> bool:
        if not all(math.isfinite(float(x)) for x in uv):
            return False
        col, row = marker_position(uv, scale)
        if not (0 <= col < width * scale and 0 <= row < height * scale):
            return False
        cv2.circle(canvas_img, (col, row), radius + 1, (0, 0, 0), thickness=1, lineType=cv2.LINE_8)
        cv2.circle(canvas_img, (col, row), radius, colour, thickness=-1, lineType=cv2.LINE_8)
        return True

    legend: list[str] = []
    objects_uv = _get(evidence, schema.OBJECTS_UV_KEY)
    if objects_uv is not None:
        objects_uv = objects_uv.reshape(-1, 2)
        count = objects_uv.shape[0]
        mask = _get(evidence, schema.OBJECTS_MASK_KEY)
        mask = torch.ones(count, dtype=torch.bool) if mask is None else mask.reshape(-1).bool()
        source = _get(evidence, schema.OBJECTS_SOURCE_KEY)
        source = torch.zeros(count, dtype=torch.int64) if source is None else source.reshape(-1)
        names = _strings(_get(evidence, OBJECT_QUERIES_KEY)) or _strings(_get(evidence, schema.OBJECT_NAMES_KEY))
        for slot in range(count):
            if not bool(mask[slot]):
                continue
            code = int(source[slot])
            drawn = disc(objects_uv[slot].tolist(), SOURCE_COLOURS.get(code, SOURCE_COLOURS[schema.SOURCE_NONE]))
            if code == schema.SOURCE_NONE or not drawn:
                name = names[slot] if slot < len(names) else f"object {slot}"
                legend.append(f"{name}: {_SOURCE_NAMES.get(code, 'abstained') if drawn else 'not located'}")
    gripper_uv = _get(evidence, schema.GRIPPER_UV_KEY)
    if gripper_uv is not None:
        gripper_uv = gripper_uv.reshape(-1, 2)
        visible = _get(evidence, schema.GRIPPER_VISIBLE_KEY)
        visible = torch.ones(gripper_uv.shape[0], dtype=torch.bool) if visible is None else visible.reshape(-1).bool()
        for arm in range(gripper_uv.shape[0]):
            if bool(visible[arm]):
                disc(gripper_uv[arm].tolist(), GRIPPER_COLOUR)

    if keyframe is None:
        flag = _get(evidence, schema.KEYFRAME_KEY)
        keyframe = bool(flag.any()) if flag is not None else False
    if keyframe:
        cv2.rectangle(canvas_img, (0, 0), (width * scale - 1, height * scale - 1), KEYFRAME_COLOUR, thickness=2)

    # -- the text panel ---------------------------------------------------------------
    header = [f"t={step}" if step is not None else ""]
    if keyframe:
        header.append("KEYFRAME")
    wrapped = wrap_caption(caption, width * scale) if caption else ["(no caption)"]
    reserved = max(len(wrapped), _MIN_CAPTION_LINES) if caption_lines is None else max(int(caption_lines), 1)
    if len(wrapped) > reserved:  # only when the caller asked for fewer lines: say that text is missing
        wrapped = wrapped[: reserved - 1] + [wrapped[reserved - 1].rstrip(".") + " ..."]
    lines = [("  ".join(h for h in header if h), _TEXT_COLOUR), *[(w, _TEXT_COLOUR) for w in wrapped]]
    lines += [(entry, SOURCE_COLOURS[schema.SOURCE_NONE]) for entry in legend]
    if outcome is not None:
        lines.append(("SUCCESS" if outcome else "FAILURE", _SUCCESS_COLOUR if outcome else _FAILURE_COLOUR))
    # fixed panel height for a given caption_lines, so that every frame of a video has one size
    rows = 2 + reserved + 2
    panel = np.zeros((rows * _LINE_H + 4, width * scale, 3), dtype=np.uint8)
    for index, (text, colour) in enumerate(lines[:rows]):
        cv2.putText(panel, text, (_MARGIN, (index + 1) * _LINE_H), _FONT, _FONT_SCALE, colour, 1, cv2.LINE_AA)
    return np.concatenate([canvas_img, panel], axis=0)


def wrap_caption(text: str, width_px: int) -> list[str]:
    """``text`` wrapped on word boundaries into lines that fit ``width_px`` pixels of the panel font.

    Words wider than a line are split; nothing is dropped.

    Examples:
        >>> lines = wrap_caption("<spatial>The mug is 42 px to the right of the gripper.</spatial>", 120)
        >>> " ".join(lines) == "<spatial>The mug is 42 px to the right of the gripper.</spatial>"
        True
        >>> len(lines) > 1
        True
    """
    import cv2

    room = max(int(width_px) - 2 * _MARGIN, 1)

    def fits(line: str) -> bool:
        return cv2.getTextSize(line, _FONT, _FONT_SCALE, 1)[0][0] <= room

    lines: list[str] = []
    current = ""
    for word in str(text).split():
        candidate = f"{current} {word}" if current else word
        if fits(candidate):
            current = candidate
            continue
        if current:
            lines.append(current)
        while not fits(word) and len(word) > 1:  # a word wider than a line: split it
            cut = max(k for k in range(1, len(word) + 1) if k == 1 or fits(word[:k]))
            lines.append(word[:cut])
            word = word[cut:]
        current = word
    if current:
        lines.append(current)
    return lines


def overlay_rollout(
    trajectory: TensorDictBase,
    *,
    captions: Sequence[str] | None = None,
    success: bool | None = None,
    final_image=None,
    scale: int = 3,
    hold: int = 10,
) -> np.ndarray:
    """Every step of a rollout ``[T]`` as an overlay frame, the outcome on the last ones.

    Args:
        trajectory (TensorDictBase): ``[T]`` steps holding ``IMAGE_KEY`` and,
            where available, the evidence keys and ``CAPTION_KEY``.

    Keyword Args:
        captions (Sequence[str], optional): the caption of each step (default:
            ``CAPTION_KEY`` of the trajectory, else none).
        success (bool, optional): outcome printed on the final frame(s).
        final_image (optional): the observation after the last step,
            appended as one more frame (with the last step's evidence).
        scale (int): upscaling. Default 3.
        hold (int): repeats of the final frame, so the outcome stays readable. Default 10.

    Returns:
        uint8 ``[T', H', W', 3]`` frames for :func:`~talker_rl.viz.write_video`.

    Raises:
        ValueError: for a trajectory without batch dim or image.
    """
    if trajectory.batch_dims != 1:
        raise ValueError(f"trajectory must be [T], got batch_size={tuple(trajectory.batch_size)}.")
    images = trajectory.get(schema.IMAGE_KEY, None)
    if images is None:
        raise ValueError(f"trajectory has no image at {schema.IMAGE_KEY!r}.")
    steps = trajectory.shape[0]
    if captions is None:
        stored = trajectory.get(schema.CAPTION_KEY, None)
        captions = _strings(stored) if stored is not None else [""] * steps
    if len(captions) != steps:
        raise ValueError(f"captions holds {len(captions)} entries for a trajectory of {steps} steps.")
    # one panel height for the whole video: that of the longest wrapped caption
    panel_width = int(images.shape[-1] if images.shape[-3] == 3 else images.shape[-2]) * int(scale)
    lines = max([_MIN_CAPTION_LINES] + [len(wrap_caption(c, panel_width)) for c in captions if c])
    frames = []
    for t in range(steps):
        last = t == steps - 1 and final_image is None
        frames.append(
            overlay_frame(images[t], trajectory[t], caption=captions[t], step=t, outcome=success if last else None,
                          scale=scale, caption_lines=lines)
        )
    if final_image is not None:
        frames.append(
            overlay_frame(final_image, trajectory[steps - 1], caption=captions[-1], keyframe=False, step=steps,
                          outcome=success, scale=scale, caption_lines=lines)
        )
    frames += [frames[-1]] * max(int(hold), 0)
    return np.stack(frames)


def write_overlay_video(
    trajectory: TensorDictBase,
    path: str | Path,
    *,
    fps: float = 10.0,
    **kwargs,
) -> Path:
    """:func:`overlay_rollout` written to ``path`` (``.mp4`` H.264, ``.gif`` or ``.avi``) with :func:`~talker_rl.viz.write_video`.

    Args:
        trajectory (TensorDictBase): see :func:`overlay_rollout`.
        path: the video file.

    Keyword Args:
        fps (float): frames per second. Default 10.
        **kwargs: :func:`overlay_rollout` options (``captions``, ``success``,
            ``final_image``, ``scale``, ``hold``).

    Returns:
        The path written.

    Raises:
        ValueError, RuntimeError: from :func:`overlay_rollout` and :func:`~talker_rl.viz.write_video`.
    """
    from talker_rl.viz._video import write_video

    return write_video(overlay_rollout(trajectory, **kwargs), path, fps=fps)
