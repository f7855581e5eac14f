"""Order of the tutorials in the gallery: the learning path of issue 17, then any other script by name."""
from __future__ import annotations

ORDER = ["evidence_pipeline", "foreign_env", "custom_detector", "sft_trainer", "grpo", "robustness"]


class TutorialOrder:
    """A sphinx-gallery ``within_subsection_order`` key: (position in :data:`ORDER`, file name)."""

    def __init__(self, src_dir: str) -> None:
        self.src_dir = src_dir

    def __call__(self, filename: str) -> tuple[int, str]:
        stem = filename.rsplit("/", 1)[-1].removesuffix(".py")
        return (ORDER.index(stem) if stem in ORDER else len(ORDER), stem)

    def __repr__(self) -> str:  # sphinx-gallery caches the config by its repr
        return f"<{type(self).__name__}>"
