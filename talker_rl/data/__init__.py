"""Demonstrations on disk and data-engine statistics."""
from talker_rl.data._demos import (
    DecodeStrings,
    EPISODE_KEY,
    DemoWriter,
    EpisodeRecord,
    iter_episodes,
    load_demos,
    load_episode,
    read_manifest,
)

__all__ = [
    "DecodeStrings",
    "EPISODE_KEY",
    "DemoWriter",
    "EpisodeRecord",
    "iter_episodes",
    "load_demos",
    "load_episode",
    "read_manifest",
]
