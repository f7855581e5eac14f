"""Data safety of the commands' outputs: nothing existing is overwritten or deleted without ``--overwrite``.

The rule every command follows: an output that already holds something is
either resumed (same arguments, see each command) or refused with a
``ValueError`` naming the path and the fix; with ``--overwrite`` the old
output is *moved aside* to ``<path>.old-<timestamp>`` (never deleted) and a
warning says where it went. Outputs are written under a temporary name and
renamed into place (:func:`atomic_write_text`), so a command that fails or
is killed leaves either the old file or the new one, never half of one.
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

__all__ = ["move_aside", "atomic_write_text", "is_inside"]

_log = logging.getLogger("talker_rl")


def move_aside(path: str | Path) -> Path:
    """Rename ``path`` to ``<path>.old-<YYYYmmdd-HHMMSS>`` (a free name) and log a warning; return the new path.

    Raises:
        FileNotFoundError: when ``path`` does not exist.

    Examples:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "run").mkdir()
        >>> moved = move_aside(root / "run")
        >>> moved.name.startswith("run.old-"), (root / "run").exists()
        (True, False)
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: nothing to move aside.")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = path.with_name(f"{path.name}.old-{stamp}")
    counter = 1
    while target.exists():
        target = path.with_name(f"{path.name}.old-{stamp}-{counter}")
        counter += 1
    path.rename(target)
    _log.warning("--overwrite: moved the existing %s aside to %s", path, target)
    return target


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def is_inside(path: str | Path, folder: str | Path) -> bool:
    """Whether ``path`` is ``folder`` or lies under it (both resolved, symlinks followed)."""
    path, folder = Path(path).resolve(), Path(folder).resolve()
    return path == folder or folder in path.parents
