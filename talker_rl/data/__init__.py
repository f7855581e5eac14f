"""Demonstrations on disk, annotation (the data engine over demos), SFT replay buffers, statistics."""
from talker_rl.data._augment import OccludeTarget, RandomShift
from talker_rl.data._annotate import ANNOTATION_FILE, EvidenceConfig, annotate_demos, build_evidence, read_annotation
from talker_rl.data._sft import BlankCaptions, GatherActionChunks, SFTDataset, make_sft_buffer, teacher_forced_accuracy
from talker_rl.data._demos import (
    DecodeStrings,
    DemoStorage,
    EPISODE_KEY,
    DemoWriter,
    EpisodeRecord,
    iter_episodes,
    load_demos,
    load_episode,
    read_manifest,
)

__all__ = [
    "RandomShift",
    "OccludeTarget",
    "ANNOTATION_FILE",
    "EvidenceConfig",
    "annotate_demos",
    "build_evidence",
    "read_annotation",
    "make_sft_buffer",
    "SFTDataset",
    "teacher_forced_accuracy",
    "GatherActionChunks",
    "BlankCaptions",
    "DecodeStrings",
    "DemoStorage",
    "EPISODE_KEY",
    "DemoWriter",
    "EpisodeRecord",
    "iter_episodes",
    "load_demos",
    "load_episode",
    "read_manifest",
]
