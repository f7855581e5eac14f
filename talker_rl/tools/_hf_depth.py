"""Monocular depth from a transformers ``AutoModelForDepthEstimation`` checkpoint."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

__all__ = ["TransformersDepth"]

from talker_rl.tools._common import (  # noqa: F401  (re-exported for the other backends)
    _check_image,
    _has_transformers,
    _import_transformers,
    _pretrained_kwargs,
    _to_pil,
)


def _normalise_near_one(prediction: np.ndarray, *, kind: Literal["disparity", "depth"]) -> np.ndarray:
    """Per-image min-max normalisation to ``[0, 1]`` with 1 = nearest.

    ``kind="disparity"`` (larger = nearer, the relative output of Depth-Anything
    and DPT): ``(p - min) / (max - min)``. ``kind="depth"`` (larger = farther,
    metric checkpoints): ``(max - p) / (max - min)``. A constant prediction holds
    no ordering information and maps to ``0.5`` everywhere.
    """
    if not np.isfinite(prediction).all():
        raise RuntimeError(
            "The depth model returned non-finite values (NaN or inf); check the checkpoint and dtype "
            "(fp16 on CPU is a common cause)."
        )
    lo = float(prediction.min())
    hi = float(prediction.max())
    if not hi > lo:
        return np.full(prediction.shape, 0.5, dtype=np.float32)
    scaled = (prediction.astype(np.float64) - lo) / (hi - lo)
    if kind == "depth":
        scaled = 1.0 - scaled
    return np.clip(scaled, 0.0, 1.0).astype(np.float32)


class TransformersDepth:
    """Relative depth from any transformers depth-estimation checkpoint, in ``[0, 1]``, 1 = near.

    The model's prediction is resized to the input image with the image
    processor's ``post_process_depth_estimation`` and normalised per image by
    min-max: the nearest pixel of each image is 1 and the farthest 0. The
    numbers are therefore relative to the image (not comparable across frames
    in absolute terms), the same convention as :class:`~talker_rl.tools.SimDepth`.

    Depth-Anything's relative checkpoints (the default) output a disparity-like
    quantity, larger = nearer; metric checkpoints (``depth_estimation_type=
    "metric"`` in their config) output metres, larger = farther, and are flipped
    so that 1 stays near. ``output_kind`` overrides the guess.

    Args:
        model: a hub id or a local directory saved with ``save_pretrained``
            (loads offline). Defaults to Depth-Anything V2 Small.

    Keyword Args:
        device: torch device the model runs on.
        dtype: model dtype (e.g. ``"bfloat16"``); ``None`` keeps the checkpoint's.
        output_kind: ``"auto"`` (from the config), ``"disparity"`` (larger =
            nearer) or ``"depth"`` (larger = farther).
        local_files_only: passed to ``from_pretrained``; ``None`` defers to
            transformers (``HF_HUB_OFFLINE`` is honoured).
        revision: a hub revision (branch, tag or commit).
        trust_remote_code: allow a checkpoint's own modelling code. Off by
            default; never needed for the supported architectures.

    Raises:
        ModuleNotFoundError: transformers is not installed (``pip install talker_rl[hf]``).
        ValueError: ``output_kind`` is not one of the options.

    Examples:
        >>> import numpy as np, tempfile
        >>> from talker_rl.testing import make_tiny_depth_anything
        >>> depth = TransformersDepth(make_tiny_depth_anything(tempfile.mkdtemp()))
        >>> d = depth(np.zeros((48, 64, 3), dtype=np.uint8))
        >>> d.shape, d.dtype, bool(0.0 <= d.min() and d.max() <= 1.0)
        ((48, 64), dtype('float32'), True)
    """

    def __init__(
        self,
        model: str = "depth-anything/Depth-Anything-V2-Small-hf",
        *,
        device: str = "cpu",
        dtype: Any = None,
        output_kind: Literal["auto", "disparity", "depth"] = "auto",
        local_files_only: bool | None = None,
        revision: str | None = None,
        trust_remote_code: bool = False,
    ) -> None:
        if output_kind not in ("auto", "disparity", "depth"):
            raise ValueError(
                f"output_kind must be 'auto', 'disparity' or 'depth', got {output_kind!r}."
            )
        transformers = _import_transformers()
        kwargs = _pretrained_kwargs(
            local_files_only=local_files_only, revision=revision, trust_remote_code=trust_remote_code
        )
        model_kwargs = dict(kwargs)
        if dtype is not None:
            model_kwargs["dtype"] = dtype
        self.model_name = str(model)
        self.device = device
        self.processor = transformers.AutoImageProcessor.from_pretrained(self.model_name, **kwargs)
        self.model = transformers.AutoModelForDepthEstimation.from_pretrained(
            self.model_name, **model_kwargs
        )
        self.model.to(device).eval()
        if output_kind == "auto":
            metric = getattr(self.model.config, "depth_estimation_type", None) == "metric"
            output_kind = "depth" if metric else "disparity"
        self.output_kind = output_kind

    def __call__(self, image: np.ndarray, context: Mapping[str, Any] | None = None) -> np.ndarray:
        """Estimate the relative depth of one image.

        Args:
            image: numpy ``uint8 [H, W, 3]`` upright RGB.
            context: ignored (the protocol's simulator context).

        Returns:
            ``float32 [H, W]`` in ``[0, 1]``, 1 = near.

        Raises:
            TypeError: ``image`` is not a ``uint8`` numpy array.
            ValueError: ``image`` is not ``[H, W, 3]``.
            RuntimeError: the model predicted non-finite values.
        """
        import torch

        image = _check_image(image)
        height, width = image.shape[:2]
        inputs = self.processor(images=_to_pil(image), return_tensors="pt")
        pixel_values = inputs["pixel_values"].to(self.device, dtype=self.model.dtype)
        with torch.inference_mode():
            outputs = self.model(pixel_values=pixel_values)
        outputs.predicted_depth = outputs.predicted_depth.float()
        post = getattr(self.processor, "post_process_depth_estimation", None)
        if post is not None:
            prediction = post(outputs, target_sizes=[(height, width)])[0]["predicted_depth"]
        else:
            # Processors without a post-processor: bicubic resize of the raw map.
            prediction = torch.nn.functional.interpolate(
                outputs.predicted_depth[:, None], size=(height, width), mode="bicubic", align_corners=False
            )[0, 0]
        prediction = prediction.detach().float().cpu().numpy().reshape(height, width)
        return _normalise_near_one(prediction, kind=self.output_kind)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(model={self.model_name!r}, device={self.device!r}, output_kind={self.output_kind!r})"
