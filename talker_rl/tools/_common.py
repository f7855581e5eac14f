"""Helpers shared by the perception backends of :mod:`talker_rl.tools`.

The optional-import guard for transformers, the ``from_pretrained`` keyword set
(with ``trust_remote_code`` off unless asked for) and the RGB image check.
"""
from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

__all__ = ["check_image"]

_has_transformers = importlib.util.find_spec("transformers") is not None

_INSTALL_HINT = "The transformers backends need the [hf] extra: pip install talker_rl[hf]"


def _import_transformers():
    """Import transformers, keeping the original ``ModuleNotFoundError`` visible with an install hint."""
    try:
        import transformers
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(f"{err}. {_INSTALL_HINT}", name=err.name) from err
    return transformers


def _pretrained_kwargs(
    *,
    local_files_only: bool | None,
    revision: str | None,
    trust_remote_code: bool,
) -> dict[str, Any]:
    """The keywords every ``from_pretrained`` call of a backend receives.

    ``trust_remote_code`` is always passed explicitly (``False`` unless the user
    opted in), so no checkpoint can run its own code behind the user's back.
    ``local_files_only=None`` leaves the decision to transformers (which honours
    ``HF_HUB_OFFLINE``); a local directory never touches the network.
    """
    if not isinstance(trust_remote_code, bool):
        raise TypeError(
            f"trust_remote_code must be a bool, got {trust_remote_code!r}. "
            "Pass trust_remote_code=True only for checkpoints whose code you have read."
        )
    kwargs: dict[str, Any] = {"trust_remote_code": trust_remote_code}
    if local_files_only is not None:
        kwargs["local_files_only"] = bool(local_files_only)
    if revision is not None:
        kwargs["revision"] = revision
    return kwargs


def _check_image(image: Any, *, name: str = "image") -> np.ndarray:
    """Validate an upright RGB image: numpy ``uint8 [H, W, 3]`` with ``H, W >= 1``.

    Raises:
        TypeError: ``image`` is not a numpy array or not ``uint8``.
        ValueError: ``image`` is not ``[H, W, 3]`` or is empty.
    """
    if not isinstance(image, np.ndarray):
        raise TypeError(
            f"{name} must be a numpy uint8 array [H, W, 3], got {type(image).__name__}. "
            "Convert a torch tensor with tensor.cpu().numpy()."
        )
    if image.dtype != np.uint8:
        raise TypeError(
            f"{name} must have dtype uint8, got {image.dtype}. "
            "Convert a float image in [0, 1] with (image * 255).round().astype(np.uint8)."
        )
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(
            f"{name} must have shape [H, W, 3] (upright RGB), got {tuple(image.shape)}. "
            "Batched images are called one at a time; drop an alpha channel with image[..., :3]."
        )
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"{name} must be at least 1x1 pixels, got shape {tuple(image.shape)}.")
    return np.ascontiguousarray(image)


def _to_pil(image: np.ndarray):
    """A validated ``uint8 [H, W, 3]`` array as an RGB ``PIL.Image`` (what the processors take)."""
    from PIL import Image

    return Image.fromarray(image)


check_image = _check_image
