"""Training curves: the scalar CSV files of a TorchRL CSV logger plotted into one PNG."""
from __future__ import annotations

from pathlib import Path

__all__ = ["save_curves"]


def save_curves(log_dir: str | Path, path: str | Path | None = None) -> Path | None:
    """Plot every scalar CSV of a TorchRL CSV logger under ``log_dir`` into one PNG.

    Returns:
        The PNG path (``<log_dir>/curves.png`` by default), or ``None`` when
        matplotlib is not installed or there is no CSV file.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> _ = (root / "loss.csv").write_text("1,2.0\\n2,1.5\\n")
        >>> save_curves(root).name
        'curves.png'
    """
    import importlib.util

    files = sorted(Path(log_dir).rglob("*.csv"))
    if not files or importlib.util.find_spec("matplotlib") is None:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 3
    rows = (len(files) + columns - 1) // columns
    figure, axes = plt.subplots(rows, columns, figsize=(4 * columns, 2.6 * rows), squeeze=False)
    for ax, file in zip(axes.flat, files):
        points = [line.split(",") for line in file.read_text().splitlines() if line.strip()]
        steps, values = [float(p[0]) for p in points], [float(p[1]) for p in points]
        ax.plot(steps, values)
        ax.set_title(file.stem, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
    for ax in list(axes.flat)[len(files):]:
        ax.axis("off")
    figure.tight_layout()
    target = Path(path) if path is not None else Path(log_dir) / "curves.png"
    figure.savefig(target, dpi=80)
    plt.close(figure)
    return target
