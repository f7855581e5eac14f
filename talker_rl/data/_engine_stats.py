"""Data-engine statistics: the table of the paper's appendix J, from annotated episodes.

Definitions (per annotated episode, a TensorDict ``[T]`` that went through the
evidence pipeline and :class:`~talker_rl.transforms._captions.CaptionRenderer`):

* ``episodes``: episodes annotated.
* ``annotated_keyframes``: keyframe steps that received a non-empty caption.
* ``detector_success_pct``: among the object localisations of those keyframes
  (one per used object slot), the share resolved by the detector
  (``source == SOURCE_DETECTOR``).
* ``vlm_fallback_pct``: the share the detector did not resolve, handed to the
  VLM locator (``100 - detector_success_pct``); of these,
  ``vlm_abstained_pct`` (of all localisations) ended without a position
  (``source == SOURCE_NONE``).
* ``avg_realizations_per_tuple``: mean number of distinct, round-trip-verified
  realisations in the pool of an annotated keyframe's tuple.
* ``avg_injections_per_episode``: non-empty captions per episode.
* ``roundtrip_rejection_pct``: candidates the round-trip filter rejected.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from tensordict import TensorDictBase

from talker_rl import schema
from talker_rl.captions import CAPTION_KEY, CaptionEngine, EvidenceTuple

__all__ = ["DataEngineStats", "format_table", "caption_list"]


def caption_list(value) -> list[str]:
    """The captions of a ``[T]`` NonTensorStack (or a str / list) as a list of str."""
    if isinstance(value, str):
        return [value]
    if hasattr(value, "tolist"):
        value = value.tolist()
    return [str(v) for v in value]


@dataclass
class DataEngineStats:
    """Running counts of the data engine; :meth:`summary` gives the table's rows.

    Examples:
        >>> stats = DataEngineStats()
        >>> stats.summary()["episodes"]
        0
    """

    episodes: int = 0
    steps: int = 0
    annotated_keyframes: int = 0
    localisations: int = 0
    detector: int = 0
    vlm: int = 0
    abstained: int = 0
    tuples: int = 0
    realizations: int = 0
    candidates_checked: int = 0
    candidates_rejected: int = 0

    def add_episode(
        self,
        episode: TensorDictBase,
        engine: CaptionEngine,
        *,
        caption_key=CAPTION_KEY,
        keyframe_key=schema.KEYFRAME_KEY,
        source_key=schema.OBJECTS_SOURCE_KEY,
        mask_key=schema.OBJECTS_MASK_KEY,
    ) -> None:
        """Count one annotated episode (batch size ``[T]``).

        Raises:
            KeyError: when the episode has no caption (run the CaptionRenderer first).
        """
        if caption_key not in episode.keys(True):
            raise KeyError(
                f"DataEngineStats.add_episode: the episode has no {caption_key!r}; annotate it with "
                "the evidence pipeline and CaptionRenderer first."
            )
        captions = caption_list(episode.get(caption_key))
        steps = len(captions)
        flag = episode.get(keyframe_key, None)
        keyframes = [True] * steps if flag is None else flag.reshape(steps, -1).any(-1).tolist()
        source = episode.get(source_key, None)
        mask = episode.get(mask_key, None)
        self.episodes += 1
        self.steps += steps
        for t in range(steps):
            if not (keyframes[t] and captions[t]):
                continue
            self.annotated_keyframes += 1
            if source is not None:
                codes = source[t].reshape(-1).tolist()
                used = mask[t].reshape(-1).tolist() if mask is not None else [True] * len(codes)
                for code, ok in zip(codes, used):
                    if ok:
                        self.localisations += 1
                        self.detector += code == schema.SOURCE_DETECTOR
                        self.vlm += code == schema.SOURCE_VLM
                        self.abstained += code == schema.SOURCE_NONE
            t_evidence = EvidenceTuple.from_tensordict(episode[t], keys=engine.keys, invalid=engine.invalid)
            self.tuples += 1
            self.realizations += len(engine.pool(t_evidence))

    def record_filter(self, engine: CaptionEngine) -> None:
        """Take the round-trip filter's counts (call once, after annotating)."""
        self.candidates_checked = engine.filter.checked
        self.candidates_rejected = engine.filter.rejected

    def summary(self) -> dict:
        """The table's rows (percentages in %) plus the raw counts."""

        def pct(a: int, b: int) -> float:
            return 100.0 * a / b if b else 0.0

        return {
            "episodes": self.episodes,
            "annotated_keyframes": self.annotated_keyframes,
            "detector_success_pct": pct(self.detector, self.localisations),
            "vlm_fallback_pct": pct(self.localisations - self.detector, self.localisations),
            "vlm_abstained_pct": pct(self.abstained, self.localisations),
            "avg_realizations_per_tuple": self.realizations / self.tuples if self.tuples else 0.0,
            "avg_injections_per_episode": self.annotated_keyframes / self.episodes if self.episodes else 0.0,
            "roundtrip_rejection_pct": pct(self.candidates_rejected, self.candidates_checked),
            "counts": asdict(self),
        }


_ROWS = [
    ("Training episodes", "episodes", "{:,}"),
    ("Annotated keyframes", "annotated_keyframes", "{:,}"),
    ("Detector success rate (%)", "detector_success_pct", "{:.1f}"),
    ("VLM fallback rate (%)", "vlm_fallback_pct", "{:.1f}"),
    ("Avg. realizations / tuple", "avg_realizations_per_tuple", "{:.1f}"),
    ("Avg. injections / episode", "avg_injections_per_episode", "{:.1f}"),
    ("Round-trip rejections (%)", "roundtrip_rejection_pct", "{:.1f}"),
]


def format_table(summary: dict, *, title: str = "") -> str:
    """The appendix-J table as aligned text.

    Examples:
        >>> print(format_table(DataEngineStats().summary(), title="demo").splitlines()[1].split())
        ['Training', 'episodes', '0']
    """
    width = max(len(label) for label, _, _ in _ROWS) + 4
    lines = [f"{'':<{width}}{title}"]
    for label, key, fmt in _ROWS:
        lines.append(f"{label:<{width}}{fmt.format(summary[key])}")
    return "\n".join(lines)
