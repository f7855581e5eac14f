"""Re-export of the keys of :mod:`talker_rl.schema` used here (kept for imports)."""
from talker_rl.schema import (  # noqa: F401
    PROMPT_KEY,
    INPUT_IDS_KEY,
    ATTENTION_MASK_KEY,
    LABELS_KEY,
    LABEL_MASK_KEY,
    SEGMENT_IDS_KEY,
    PROMPT_TRUNCATED_KEY,
    GENERATED_CAPTION_KEY,
)

__all__ = [
    "PROMPT_KEY",
    "INPUT_IDS_KEY",
    "ATTENTION_MASK_KEY",
    "LABELS_KEY",
    "LABEL_MASK_KEY",
    "SEGMENT_IDS_KEY",
    "PROMPT_TRUNCATED_KEY",
    "GENERATED_CAPTION_KEY",
]
