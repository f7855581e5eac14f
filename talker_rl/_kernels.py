"""Which CPU float kernels this process runs: what a seeded run's numbers depend on besides its seed and threads.

A seeded CPU run repeats bit for bit on one machine, but torch picks its vectorised
ATen kernels by the CPU's instruction set (AVX2, AVX-512, ...) and MKL its GEMM code
path by CPU and vendor, so another machine can sum in another order and a long
training run ends with other weights (docs/experiments.md, "Reproducing a cell on
another machine"). The experiment runner records :func:`cpu_kernels` in each cell's
``cell.json`` and ``done.json``; the variables below, set before torch loads, pin the
kernels to one instruction set on every x86 machine that has it.
"""
from __future__ import annotations

import os
import platform

__all__ = ["cpu_kernels", "KERNEL_PIN_VARIABLES", "PORTABLE_KERNELS"]

#: the environment variables that choose the kernels (read once, when torch / MKL / oneDNN load)
KERNEL_PIN_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA")

#: one setting every x86-64 machine with AVX2 runs the same way (MKL's conditional numerical
#: reproducibility branch, ATen's AVX2 kernels, oneDNN capped at AVX2)
PORTABLE_KERNELS = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_kernels() -> dict:
    """The CPU, torch's kernel level and the pinning variables of this process.

    Returns:
        ``{"cpu" (model name), "machine" (e.g. x86_64), "torch" (version),
        "aten_capability" (the level torch dispatches to: "AVX2", "AVX512", "DEFAULT", ...),
        "mkl" (MKL's version, or None), "pins" ({variable: value} of :data:`KERNEL_PIN_VARIABLES` that are set)}``.

    Examples:
        >>> record = cpu_kernels()
        >>> sorted(record)
        ['aten_capability', 'cpu', 'machine', 'mkl', 'pins', 'torch']
        >>> record["aten_capability"] in ("DEFAULT", "AVX2", "AVX512", "AVX512_BF16", "NEON", "SVE256", "VSX", "ZVECTOR")
        True
    """
    import torch

    mkl = None
    if torch.backends.mkl.is_available():
        config = torch.__config__.show()
        marker = "Math Kernel Library Version "
        if marker in config:
            mkl = config.split(marker, 1)[1].split()[0]
    return {
        "cpu": _cpu_model(),
        "machine": platform.machine(),
        "torch": torch.__version__,
        "aten_capability": torch.backends.cpu.get_cpu_capability(),
        "mkl": mkl,
        "pins": {name: os.environ[name] for name in KERNEL_PIN_VARIABLES if name in os.environ},
    }
