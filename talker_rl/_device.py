"""Device selection shared by every command and module: one parser, one error message.

``--device`` takes ``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda``,
``cuda:N`` or ``mps``. :func:`resolve_device` turns it into a
:class:`torch.device` and refuses, with the fix, a device this machine does not
have, so a script never fails halfway with a CUDA runtime error.
"""
from __future__ import annotations

import torch

__all__ = ["DEVICE_CHOICES_HELP", "resolve_device", "autocast_dtype"]

#: the help text of every ``--device`` flag
DEVICE_CHOICES_HELP = "auto (CUDA when available, else CPU), cpu, cuda, cuda:N or mps"


def resolve_device(device: str | torch.device | None = "auto", *, argument: str = "device") -> torch.device:
    """Parses a device spec and checks that this machine has the device.

    Args:
        device (str, torch.device or None): ``"auto"`` / ``None`` (CUDA when
            available, else CPU), ``"cpu"``, ``"cuda"``, ``"cuda:N"``, ``"mps"``
            or a :class:`torch.device`.

    Keyword Args:
        argument (str): the argument's name in error messages (``"--device"`` for a CLI flag).

    Returns:
        torch.device: the device.

    Raises:
        TypeError: if ``device`` is not a string, a torch.device or None.
        ValueError: if the spec is not a device name, or names a device this
            machine does not have (no CUDA, a CUDA index past the device count, no MPS).

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("auto").type in ("cpu", "cuda")
        True
        >>> resolve_device("tpu")
        Traceback (most recent call last):
        ...
        ValueError: device='tpu' is not a device: pass auto (CUDA when available, else CPU), cpu, cuda, cuda:N or mps
    """
    if device is None:
        device = "auto"
    if isinstance(device, torch.device):
        spec = str(device)
    elif isinstance(device, str):
        spec = device.strip().lower()
    else:
        raise TypeError(f"{argument} must be a string or a torch.device, got {type(device).__name__} ({device!r})")
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        parsed = torch.device(spec)
    except (RuntimeError, ValueError):
        raise ValueError(f"{argument}={device!r} is not a device: pass {DEVICE_CHOICES_HELP}") from None
    if parsed.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{argument}={device!r} is not a device: pass {DEVICE_CHOICES_HELP}")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{argument}={device!r} but this machine has no CUDA device: pass {argument}=cpu (or auto)")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise ValueError(
                f"{argument}={device!r} but this machine has {count} CUDA device(s) (cuda:0..cuda:{count - 1}): "
                f"pass an index below {count}"
            )
    if parsed.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"{argument}={device!r} but MPS is not available on this machine: pass {argument}=cpu (or auto)")
    return parsed


def autocast_dtype(device: torch.device, precision: str) -> torch.dtype | None:
    """The autocast dtype of a ``--precision`` choice on ``device`` (None: full precision).

    ``"fp32"`` never autocasts; ``"bf16"`` autocasts to bfloat16 on CPU and on
    CUDA devices that support it; ``"fp16"`` only on CUDA; ``"auto"`` is bf16 on
    a CUDA device that supports it and fp32 everywhere else (CPU autocast is
    slower than fp32 for the small models trained here).

    Raises:
        ValueError: for an unknown precision, or one the device cannot run.

    Examples:
        >>> autocast_dtype(torch.device("cpu"), "fp32") is None
        True
        >>> autocast_dtype(torch.device("cpu"), "bf16")
        torch.bfloat16
        >>> autocast_dtype(torch.device("cpu"), "auto") is None
        True
    """
    if precision not in ("auto", "fp32", "bf16", "fp16"):
        raise ValueError(f"precision={precision!r} is not one of auto, fp32, bf16, fp16")
    cuda = device.type == "cuda"
    bf16_ok = (not cuda) or torch.cuda.is_bf16_supported()
    if precision == "fp32":
        return None
    if precision == "auto":
        return torch.bfloat16 if cuda and bf16_ok else None
    if precision == "bf16":
        if not bf16_ok:
            raise ValueError(f"precision='bf16' but {device} does not support bfloat16: pass fp16 or fp32")
        return torch.bfloat16
    if not cuda:
        raise ValueError(f"precision='fp16' needs a CUDA device, got {device}: pass bf16 or fp32")
    return torch.float16
