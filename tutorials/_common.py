"""Shared helpers of the tutorials (not a tutorial): smoke mode and the output folder."""
from __future__ import annotations

import os
from pathlib import Path

#: ``TALKER_RL_SMOKE=1`` shrinks every size so that each tutorial runs in well under a minute.
SMOKE = os.environ.get("TALKER_RL_SMOKE", "0") not in ("", "0")


def out_dir(name: str) -> Path:
    """``tutorials/_out/<name>`` (gitignored), or ``$TALKER_RL_TUTORIAL_OUT/<name>``."""
    root = Path(os.environ.get("TALKER_RL_TUTORIAL_OUT", Path(__file__).resolve().parent / "_out"))
    path = root / name
    path.mkdir(parents=True, exist_ok=True)
    return path
