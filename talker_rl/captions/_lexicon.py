"""Paraphrase tables of the caption data engine (hand-curated, extendable).

Every phrase here has one fixed meaning that :mod:`talker_rl.captions._parser`
recovers, so a realisation built from these tables can always be checked
against its evidence tuple (the round-trip filter). The tables are:

* :data:`RELATION_PHRASES`: 6-10 synonyms per spatial relation (``left``,
  ``right``, ``above``, ``below``, ``nearer``, ``farther``), each followed in a
  sentence by its reference ("the mug is *to the left of* the plate").
  ``left`` / ``right`` / ``above`` / ``below`` are image axes (u = column grows
  to the right, v = row grows downwards); ``nearer`` / ``farther`` compare the
  normalised relative depth (1 = near the camera).
* :data:`EGOCENTRIC_PHRASES`: the same relations with the gripper as the
  speaker ("to my left"), whose reference is implicit.
* :data:`CATEGORY_SYNONYMS`: 3-5 names per common object category.
* alignment, same-depth, actionable depth hints, grip state, "not located",
  region (allocentric image / table) and connector phrases.

A :class:`Lexicon` holds a copy of the tables; :meth:`Lexicon.extend` adds
entries (e.g. from the offline paraphrase pass of
:mod:`talker_rl.captions._paraphrase`, which only adds entries that pass the
round-trip filter).
"""
from __future__ import annotations

import copy
import re
from collections.abc import Iterable

__all__ = [
    "RELATIONS",
    "RELATION_PHRASES",
    "EGOCENTRIC_PHRASES",
    "ALIGN_PHRASES",
    "SAME_DEPTH_PHRASES",
    "DEPTH_HINTS",
    "DEPTH_HINT_CLAUSES",
    "DEPTH_ADVERBS",
    "GRIP_PHRASES",
    "UNLOCATED_PHRASES",
    "PROXIMITY_PHRASES",
    "CATEGORY_SYNONYMS",
    "GRIPPER_NAMES",
    "Lexicon",
    "normalise_phrase",
]

#: The six spatial relations, as ``relation: (axis, sign)``: axis ``"u"`` (column),
#: ``"v"`` (row) or ``"d"`` (normalised depth, 1 = near); ``sign`` is the sign of
#: ``subject - reference`` the relation states.
RELATIONS: dict[str, tuple[str, int]] = {
    "left": ("u", -1),
    "right": ("u", 1),
    "above": ("v", -1),
    "below": ("v", 1),
    "nearer": ("d", 1),
    "farther": ("d", -1),
}

#: Relation phrases, each followed by the reference mention.
RELATION_PHRASES: dict[str, list[str]] = {
    "left": [
        "to the left of",
        "left of",
        "on the left side of",
        "on the left-hand side of",
        "off to the left of",
        "leftward of",
        "further left than",
        "more to the left than",
    ],
    "right": [
        "to the right of",
        "right of",
        "on the right side of",
        "on the right-hand side of",
        "off to the right of",
        "rightward of",
        "further right than",
        "more to the right than",
    ],
    "above": [
        "above",
        "higher than",
        "over",
        "higher up than",
        "up from",
        "further up than",
        "higher in the image than",
        "upward of",
    ],
    "below": [
        "below",
        "lower than",
        "under",
        "beneath",
        "underneath",
        "further down than",
        "down from",
        "lower in the image than",
    ],
    "nearer": [
        "nearer to the camera than",
        "closer to the camera than",
        "in front of",
        "nearer than",
        "more in the foreground than",
        "less deep than",
        "shallower than",
        "closer to the lens than",
    ],
    "farther": [
        "farther from the camera than",
        "further from the camera than",
        "behind",
        "farther back than",
        "further away than",
        "deeper than",
        "more in the background than",
        "farther from the lens than",
    ],
}

#: Egocentric relation phrases: the gripper speaks, the reference is implicit.
EGOCENTRIC_PHRASES: dict[str, list[str]] = {
    "left": ["to my left", "on my left", "off to my left", "on my left-hand side"],
    "right": ["to my right", "on my right", "off to my right", "on my right-hand side"],
    "above": ["above me", "higher than me", "up from me", "over me"],
    "below": ["below me", "beneath me", "lower than me", "down from me"],
    "nearer": ["in front of me", "nearer to the camera than me", "closer to the camera than me"],
    "farther": ["behind me", "farther from the camera than me", "deeper than me"],
}

#: Alignment within the pixel dead zone, per image axis; followed by the reference.
ALIGN_PHRASES: dict[str, list[str]] = {
    "u": [
        "horizontally aligned with",
        "in the same column as",
        "at the same horizontal position as",
        "lined up left to right with",
    ],
    "v": [
        "vertically level with",
        "in the same row as",
        "at the same height in the image as",
        "level in the image with",
    ],
}

#: Same relative depth (within the depth dead zone); followed by the reference.
SAME_DEPTH_PHRASES: list[str] = [
    "at about the same depth as",
    "at a similar depth to",
    "about as far from the camera as",
    "level in depth with",
    "roughly as deep as",
]

#: Actionable depth hints for the gripper, keyed by the sign of
#: ``depth(target) - depth(gripper)`` (+1: the target is nearer the camera, so
#: the gripper must come toward the camera; -1: move away; 0: within the dead zone).
DEPTH_HINTS: dict[int, list[str]] = {
    1: [
        "move toward the camera",
        "pull back toward the camera",
        "come closer to the camera",
        "back up toward the camera",
        "bring the gripper toward the camera",
    ],
    -1: [
        "move away from the camera",
        "push deeper into the scene",
        "reach farther from the camera",
        "extend away from the camera",
        "advance deeper into the scene",
    ],
    0: [
        "no depth change is needed",
        "hold the current depth",
        "stay at this depth",
        "keep the gripper at its depth",
    ],
}
#: The hints of :data:`DEPTH_HINTS` that are whole clauses, not verb phrases: they cannot follow
#: "I should" / "the left gripper should".
DEPTH_HINT_CLAUSES: frozenset[str] = frozenset({"no depth change is needed"})

#: Depth-difference adverbs and the ``|depth difference|`` range they state.
DEPTH_ADVERBS: dict[str, tuple[float, float]] = {
    "slightly": (0.0, 0.1),
    "a little": (0.0, 0.1),
    "marginally": (0.0, 0.1),
    "much": (0.2, float("inf")),
    "considerably": (0.2, float("inf")),
    "far": (0.2, float("inf")),
}

#: Grip state phrases.
GRIP_PHRASES: dict[bool, list[str]] = {
    True: ["open", "opened", "wide open", "spread open"],
    False: ["closed", "shut", "clamped shut", "closed tight"],
}

#: "Not located" phrases: the entity has no position (abstention, occlusion).
UNLOCATED_PHRASES: list[str] = [
    "could not be located",
    "was not found",
    "is not visible",
    "is currently occluded",
    "has no reliable location",
    "is out of view",
    "could not be found in the image",
]

#: Superlatives that pick the target among several matches; followed by the
#: anchor, then "not" + the distractor.
PROXIMITY_PHRASES: list[str] = [
    "the one closest to",
    "the one nearest to",
    "the one nearest",
    "whichever is closest to",
]

#: Contrast connectors that introduce the distractor after a proximity phrase.
CONTRAST_PHRASES: list[str] = ["not", "rather than", "instead of", "and not"]

#: Connectors introducing the reference of a depth difference.
CONNECTOR_PHRASES: list[str] = [
    "relative to",
    "compared with",
    "compared to",
    "with respect to",
    "from",
    "than",
]

#: Words that introduce an absolute depth value (followed by a number).
DEPTH_WORDS: list[str] = ["depth", "relative depth", "depth of", "relative depth of", "at depth", "depth value"]
#: Words that introduce a signed depth difference.
DEPTH_DIFF_WORDS: list[str] = [
    "depth difference",
    "depth difference of",
    "depth offset",
    "depth offset of",
    "depth gap",
    "depth gap of",
    "difference in depth of",
]

#: Allocentric regions: image thirds. ``(horizontal, vertical)`` codes in
#: ``{-1, 0, 1}`` (left / centre / right, top / middle / bottom) or ``None``.
REGION_WORDS_H: dict[int, list[str]] = {-1: ["left"], 0: ["centre", "center", "middle"], 1: ["right"]}
REGION_WORDS_V: dict[int, list[str]] = {-1: ["upper", "top"], 0: ["middle", "centre", "center"], 1: ["lower", "bottom"]}
REGION_FRAMES: list[str] = ["image", "frame", "view", "scene", "picture"]
REGION_PARTS: list[str] = ["part", "area", "region", "portion"]
REGION_PREPS: list[str] = ["in the", "on the", "at the", "toward the", "near the"]
#: Table-frame regions (a front camera: the back of the table is the top of the image).
TABLE_REGIONS: dict[tuple[int | None, int | None], list[str]] = {
    (None, -1): ["near the back of the table", "toward the far edge of the table", "at the back of the table"],
    (None, 1): ["near the front edge of the table", "toward the front of the table", "at the front of the table"],
    (-1, None): ["on the left side of the table", "on the left half of the table", "toward the left edge of the table"],
    (1, None): ["on the right side of the table", "on the right half of the table", "toward the right edge of the table"],
    (0, 0): ["in the middle of the table", "around the centre of the table"],
}

#: Names of the gripper (one arm) and first-person pronouns.
GRIPPER_NAMES: list[str] = ["the gripper", "my gripper", "the end effector", "the robot's gripper", "the gripper tip"]
FIRST_PERSON: list[str] = ["i", "me", "my", "myself"]

#: 3-5 names per common object category (first = canonical).
CATEGORY_SYNONYMS: dict[str, list[str]] = {
    "mug": ["mug", "cup", "coffee mug", "coffee cup"],
    "cup": ["cup", "mug", "drinking cup"],
    "plate": ["plate", "dish", "dinner plate", "saucer"],
    "bowl": ["bowl", "basin", "dish bowl"],
    "cube": ["cube", "block", "box", "brick"],
    "block": ["block", "cube", "brick"],
    "box": ["box", "container", "crate", "carton"],
    "can": ["can", "tin", "soda can", "canister"],
    "bottle": ["bottle", "flask", "jar"],
    "drawer": ["drawer", "sliding drawer", "cabinet drawer"],
    "door": ["door", "hatch", "panel door"],
    "button": ["button", "switch", "push button"],
    "puck": ["puck", "disc", "disk"],
    "peg": ["peg", "pin", "rod"],
    "basket": ["basket", "bin", "hamper"],
    "stove": ["stove", "cooktop", "burner", "hob"],
    "cabinet": ["cabinet", "cupboard", "closet"],
    "faucet": ["faucet", "tap", "spout"],
    "ball": ["ball", "sphere", "orb"],
    "pan": ["pan", "frying pan", "skillet"],
    "pot": ["pot", "saucepan", "cooking pot"],
    "book": ["book", "volume", "notebook"],
    "pen": ["pen", "marker", "ballpoint"],
    "stapler": ["stapler", "staple gun", "desk stapler"],
    "eraser": ["eraser", "rubber", "erasing block"],
    "charger": ["charger", "power adapter", "charging brick"],
    "trash": ["trash", "rubbish", "waste", "litter"],
    "shelf": ["shelf", "rack", "ledge"],
    "handle": ["handle", "grip handle", "knob"],
    "lid": ["lid", "cover", "cap"],
    "tray": ["tray", "platter", "serving tray"],
    "knife": ["knife", "blade", "kitchen knife"],
    "spoon": ["spoon", "ladle", "teaspoon"],
    "sauce": ["sauce", "sauce bottle", "condiment"],
    "soup": ["soup", "soup can", "soup tin"],
    "cheese": ["cheese", "cheese box", "cheese pack"],
    "window": ["window", "pane", "window pane"],
    "nut": ["nut", "ring nut", "hex nut"],
    "lever": ["lever", "handle bar", "switch lever"],
}


def normalise_phrase(text: str) -> str:
    """Lower-case, hyphens to spaces, single spaces: the form the parser matches.

    Examples:
        >>> normalise_phrase("On the Left-Hand  side of")
        'on the left hand side of'
    """
    return " ".join(re.sub(r"[-,()]", " ", text.lower()).split())


def _region_phrases() -> dict[tuple[int | None, int | None], list[str]]:
    """All allocentric region phrases, keyed by ``(horizontal, vertical)`` code."""
    out: dict[tuple[int | None, int | None], list[str]] = {}
    for h, h_words in REGION_WORDS_H.items():
        for v, v_words in REGION_WORDS_V.items():
            for vw in v_words:
                for hw in h_words:
                    if h == 0 and v == 0:
                        base = ["centre", "center", "middle"]
                    else:
                        base = [f"{vw}-{hw}"]
                    for b in base:
                        for frame in REGION_FRAMES:
                            for prep in REGION_PREPS:
                                out.setdefault((h, v), []).append(f"{prep} {b} of the {frame}")
                                for part in REGION_PARTS:
                                    out.setdefault((h, v), []).append(f"{prep} {b} {part} of the {frame}")
    for h, h_words in REGION_WORDS_H.items():
        if h == 0:
            continue
        for hw in h_words:
            for frame in REGION_FRAMES:
                for prep in REGION_PREPS:
                    for side in ("side", "third", "part"):
                        out.setdefault((h, None), []).append(f"{prep} {hw} {side} of the {frame}")
    for v, v_words in REGION_WORDS_V.items():
        if v == 0:
            continue
        for vw in v_words:
            for frame in REGION_FRAMES:
                for prep in REGION_PREPS:
                    for side in ("part", "third", "half") if vw in ("upper", "lower") else ("part", "third", "edge"):
                        out.setdefault((None, v), []).append(f"{prep} {vw} {side} of the {frame}")
    for code, phrases in TABLE_REGIONS.items():
        out.setdefault(code, []).extend(phrases)
    # de-duplicate, keep order
    return {code: list(dict.fromkeys(phrases)) for code, phrases in out.items()}


#: Compound region words usable without a frame noun ("the mug lies lower-right").
COMPOUND_REGIONS: dict[tuple[int, int], list[str]] = {
    (-1, -1): ["upper-left", "top-left"],
    (1, -1): ["upper-right", "top-right"],
    (-1, 1): ["lower-left", "bottom-left"],
    (1, 1): ["lower-right", "bottom-right"],
    (0, -1): ["upper-centre", "top-centre", "upper-center"],
    (0, 1): ["lower-centre", "bottom-centre", "lower-center"],
    (-1, 0): ["centre-left", "middle-left"],
    (1, 0): ["centre-right", "middle-right"],
}


class Lexicon:
    """A mutable copy of the paraphrase tables, shared by the realiser and the parser.

    Keyword Args:
        base (Lexicon | None): copy this lexicon instead of the built-in tables.

    Examples:
        >>> lexicon = Lexicon()
        >>> len(lexicon.relations["left"]) >= 6
        True
        >>> lexicon.extend("left", "leftwards of")
        True
        >>> "leftwards of" in lexicon.relations["left"]
        True
    """

    def __init__(self, *, base: Lexicon | None = None) -> None:
        if base is not None:
            self.relations = copy.deepcopy(base.relations)
            self.egocentric = copy.deepcopy(base.egocentric)
            self.categories = copy.deepcopy(base.categories)
            self.regions = copy.deepcopy(base.regions)
        else:
            self.relations = copy.deepcopy(RELATION_PHRASES)
            self.egocentric = copy.deepcopy(EGOCENTRIC_PHRASES)
            self.categories = copy.deepcopy(CATEGORY_SYNONYMS)
            self.regions = _region_phrases()
        self.compound_regions = copy.deepcopy(COMPOUND_REGIONS)
        self.version = 0

    def extend(self, relation: str, phrase: str) -> bool:
        """Add a relation phrase (followed by its reference in a sentence).

        Args:
            relation: one of :data:`RELATIONS`.
            phrase: the new phrase; ``"my"`` / ``"me"`` in it makes it egocentric.

        Returns:
            True when the phrase was new.

        Raises:
            ValueError: for an unknown relation or an empty phrase.
        """
        if relation not in RELATIONS:
            raise ValueError(f"Unknown relation {relation!r}. Available: {sorted(RELATIONS)}.")
        phrase = " ".join(str(phrase).split())
        if not phrase:
            raise ValueError("phrase must be a non-empty string, got ''.")
        words = normalise_phrase(phrase).split()
        table = self.egocentric if ("my" in words or "me" in words) else self.relations
        known = {normalise_phrase(p) for p in table[relation]}
        if normalise_phrase(phrase) in known:
            return False
        table[relation].append(phrase)
        self.version += 1
        return True

    def category_synonyms(self, name: str) -> list[str]:
        """Synonyms of an object name's category (the name's last word, or the whole name).

        Examples:
            >>> Lexicon().category_synonyms("white mug")[:2]
            ['mug', 'cup']
        """
        words = normalise_phrase(name).split()
        for size in range(len(words), 0, -1):
            key = " ".join(words[-size:])
            if key in self.categories:
                return self.categories[key]
        return [words[-1]] if words else []

    def counts(self) -> dict[str, int]:
        """Synonyms per relation and per category (what the paper's counts refer to)."""
        out = {f"relation:{r}": len(p) for r, p in self.relations.items()}
        out.update({f"category:{c}": len(s) for c, s in self.categories.items()})
        return out

    def all_relation_phrases(self) -> Iterable[tuple[str, str, bool]]:
        """``(relation, phrase, egocentric)`` for every relation phrase."""
        for relation, phrases in self.relations.items():
            for phrase in phrases:
                yield relation, phrase, False
        for relation, phrases in self.egocentric.items():
            for phrase in phrases:
                yield relation, phrase, True
