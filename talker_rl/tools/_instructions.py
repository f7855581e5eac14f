"""Rule-based parsing of manipulation instructions into object queries.

:func:`parse_instruction` returns the noun phrases an instruction asks the
robot to act on, with their modifiers, in evidence order: the **target(s)**
(objects acted on), then the **destination(s)** (where a transported object
goes), then the **landmarks** (objects that only locate another one: "the bowl
*next to the plate*", "the mug *from the shelf*"). It covers the phrasing of
robosuite, Meta-World and LIBERO task instructions and their paraphrases; it is
offline and deterministic.

The grammar, in short: an instruction is one or more clauses ("pick up X and
place it on Y", "open the drawer, then put the bowl inside"), each a verb
phrase (``put``, ``pick up``, ``turn on``, ... or any word followed by an
article) followed by its object and a chain of prepositional phrases (``on``,
``into``, ``on top of``, ``next to``, ``between X and Y``, ``in front of``,
``to the left of``, ...). In a transport clause (put, place, move, stack,
push ... to) the first such phrase is the destination and later ones are
landmarks; in a pick or operate clause (pick up, open, turn on, ...) they are
all landmarks. ``X of Y`` is split when ``X`` is a part ("the top drawer of the
cabinet" -> "top drawer", "cabinet") and kept whole otherwise ("bottle of
wine"). Pronouns ("it", "them") refer back to earlier objects; bare directions
("to the left", "back", "up") and body parts ("with both arms") are not
objects.
"""
from __future__ import annotations

import re
from functools import lru_cache

__all__ = ["parse_instruction"]

_PICK_VERBS = (
    "pick up", "pick", "lift up", "lift", "grasp", "grab", "take", "hold", "raise",
    "get", "fetch", "retrieve", "collect", "reach for", "go to", "reach",
)
_TRANSPORT_VERBS = (
    "pick and place", "pick-and-place", "put down", "put", "place", "move", "drop",
    "stack", "set", "transfer", "bring", "carry", "insert", "slide", "push", "pull",
    "sweep", "drag", "hang", "fit", "position", "relocate", "shift", "lay", "deposit",
    "load", "pour", "throw", "toss", "dunk", "give", "return", "store", "stow",
    "pack", "plug", "mount", "attach", "assemble", "hand over", "hand", "serve",
    "arrange", "align", "nudge", "knock", "roll", "rotate", "turn",
)
_OPERATE_VERBS = (
    "turn on", "turn off", "switch on", "switch off", "open", "close", "shut",
    "press", "push down", "flip", "twist", "wipe", "clean", "touch", "hammer",
    "unplug", "tilt", "unlock", "lock", "lower", "poke", "hit", "tap", "unscrew",
    "screw", "empty", "fill", "stir", "fold", "unfold", "cover", "uncover",
)
# Longest first, so that "pick up" wins over "pick" and "turn on" over "turn".
_VERBS = sorted(
    {**{v: "pick" for v in _PICK_VERBS}, **{v: "transport" for v in _TRANSPORT_VERBS},
     **{v: "operate" for v in _OPERATE_VERBS}}.items(),
    key=lambda item: -len(item[0]),
)

# Prepositions that start a phrase, longest first. "between" takes two objects.
_PREPOSITIONS = sorted(
    [
        "on top of", "in front of", "to the left of", "to the right of", "on the left of",
        "on the right of", "at the left of", "at the right of", "to the front of",
        "to the back of", "in the middle of", "in the center of", "next to", "close to",
        "in between", "out of", "away from", "inside of", "on to", "in to", "toward",
        "towards", "into", "onto", "on", "in", "inside", "to", "at", "under",
        "underneath", "beneath", "below", "above", "over", "behind", "beside", "besides",
        "near", "by", "between", "from", "off", "against", "along", "across", "around",
        "with", "using", "within",
    ],
    key=lambda p: -len(p),
)
# Phrases that never name a destination (a source, an instrument).
_LANDMARK_ONLY = {"from", "off", "out of", "away from", "with", "using"}
_DETERMINERS = {
    "the", "a", "an", "both", "its", "their", "his", "her", "your", "my", "our", "this",
    "that", "these", "those", "some", "one", "each", "all", "any", "another", "other",
}
_PRONOUNS = {"it", "them", "itself", "there", "one"}
_DIRECTIONS = {
    "left", "right", "up", "down", "back", "forward", "forwards", "backward",
    "backwards", "away", "front", "side", "sides", "middle", "center", "centre",
    "top", "bottom", "clockwise", "counterclockwise", "anticlockwise", "around",
    "over", "off", "on", "open", "closed", "shut", "aside", "upright", "out", "in",
    "inside", "outside", "together", "apart", "place", "position", "halfway",
    "slightly", "further", "farther", "closer", "more", "there", "here", "way",
    "edge", "corner", "upward", "downward", "upwards", "downwards", "again",
}
# Words that can be coordinated inside one noun phrase ("the yellow and white mug").
_ADJECTIVES = {
    "red", "green", "blue", "yellow", "white", "black", "orange", "purple", "pink",
    "brown", "gray", "grey", "silver", "gold", "golden", "wooden", "metal", "plastic",
    "glass", "big", "small", "large", "little", "tall", "short", "round", "square",
    "dark", "light", "striped", "empty", "full", "clean", "dirty",
}
# Words that end a verb phrase after its object ("pick the cube up").
_PARTICLES = {
    "up", "down", "back", "forward", "forwards", "backward", "backwards", "away", "on",
    "off", "over", "open", "closed", "shut", "aside", "upright", "out", "in", "around",
    "clockwise", "counterclockwise", "anticlockwise", "left", "right", "together",
    "apart", "again", "upward", "downward", "upwards", "downwards", "further",
    "farther", "closer", "slightly", "halfway", "here", "there",
}
_BODY_PARTS = {"arm", "arms", "hand", "hands", "gripper", "grippers", "finger", "fingers"}
_PARTS = {
    "drawer", "door", "handle", "lid", "knob", "button", "shelf", "compartment", "cap",
    "rack", "region", "burner", "tray", "slot", "basket", "cabinet", "top", "side",
    "front", "back", "part", "panel", "switch", "dial", "lever", "spout", "edge",
    "corner", "surface", "base", "half", "end", "section",
}
_POLITE = ("please", "can you", "could you", "would you", "now", "kindly", "try to", "go and", "then")
_CLAUSE_BREAK = re.compile(r"\s*(?:,\s*(?:and\s+)?then\s+|,\s*and\s+|\s+and\s+then\s+|\s+then\s+|;\s*|\.\s+|,\s*)")


def _normalise(text: str) -> str:
    text = text.lower().replace("’", "'").replace("-", " ")
    text = re.sub(r"[^a-z0-9',;. ]+", " ", text)
    text = re.sub(r"\s+", " ", text).strip(" .,;!")
    text = text.replace("pick and place", "pickandplace")
    return text


def _starts_with_verb(words: list[str]) -> tuple[str, str, int] | None:
    """(verb, kind, number of words) of a clause's leading verb, if it has one."""
    for verb, kind in _VERBS:
        vw = verb.replace("pick and place", "pickandplace").replace("-", " ").split()
        if words[: len(vw)] == vw:
            return verb, kind, len(vw)
    return None


def _split_clauses(text: str) -> list[str]:
    """Split on clause breaks and on ' and ' followed by a verb."""
    clauses = []
    for part in _CLAUSE_BREAK.split(text):
        part = part.strip()
        if not part:
            continue
        words = part.split()
        start = 0
        for i, word in enumerate(words):
            if word == "and" and i > start and _starts_with_verb(words[i + 1 :]):
                clauses.append(" ".join(words[start:i]))
                start = i + 1
        clauses.append(" ".join(words[start:]))
    return [c for c in clauses if c]


def _strip_np(words: list[str]) -> list[str]:
    while words and words[0] in _DETERMINERS:
        words = words[1:]
    # trailing particles: "pick the cube up", "turn the faucet left", "push the mug back"
    while len(words) > 1 and words[-1] in _PARTICLES:
        words = words[:-1]
    return words


def _noun_phrases(words: list[str]) -> list[str]:
    """Objects of a noun-phrase chunk: split coordinations and part-of phrases."""
    out: list[str] = []
    chunk: list[str] = []
    for word in [*words, "and"]:
        if word in ("and", "or", "&") and not (
            len(_strip_np(chunk)) == 1 and _strip_np(chunk)[0] in _ADJECTIVES
        ):
            phrase = _strip_np(chunk)
            chunk = []
            if not phrase:
                continue
            # "the top drawer of the cabinet" -> two objects when the head is a part
            if "of" in phrase:
                i = phrase.index("of")
                head, rest = phrase[:i], _strip_np(phrase[i + 1 :])
                if head and head[-1] in _PARTS and rest:
                    out.append(" ".join(head))
                    out.append(" ".join(rest))
                    continue
            out.append(" ".join(phrase))
        else:
            chunk.append(word)
    return [p for p in out if not _is_non_object(p)]


def _is_non_object(phrase: str) -> bool:
    words = phrase.split()
    return all(w in _DIRECTIONS or w in _BODY_PARTS or w.isdigit() for w in words) or (
        bool(words) and words[-1] in _BODY_PARTS
    )


def _split_prepositions(words: list[str]) -> list[tuple[str | None, list[str]]]:
    """[(None, object words), (prep, words), ...] in order of appearance."""
    segments: list[tuple[str | None, list[str]]] = [(None, [])]
    i = 0
    while i < len(words):
        for prep in _PREPOSITIONS:
            pw = prep.split()
            if words[i : i + len(pw)] == pw:
                segments.append((prep, []))
                i += len(pw)
                break
        else:
            segments[-1][1].append(words[i])
            i += 1
    return segments


def _qualifier(prep: str, words: list[str]) -> str | None:
    """``"at the front"``: a prepositional phrase naming only a place, which can tell
    apart two objects of the same name ("the bowl at the front", "... in the middle")."""
    rest = [w for w in words if w not in _DETERMINERS]
    if rest and all(w in _DIRECTIONS for w in rest):
        return " ".join([prep, *words])
    return None


def _parse_clause(clause: str):
    """``(kind, targets, destinations, landmarks, pronoun_destination)`` of one clause,
    each phrase a ``(phrase, qualifier)`` pair, or None."""
    words = clause.split()
    while words and " ".join(words[:2]) in _POLITE:
        words = words[2:]
    while words and words[0] in _POLITE:
        words = words[1:]
    if not words:
        return None
    found = _starts_with_verb(words)
    if found is not None:
        _, kind, length = found
        words = words[length:]
    elif len(words) > 1 and words[1] in ("the", "a", "an"):
        kind, words = "transport", words[1:]  # an unknown verb followed by an article
    else:
        return None
    # a verb particle right after the verb: "turn the stove on" is handled in _strip_np;
    # "pick up" / "put down" are verbs; drop a leading particle of an unknown phrasal verb
    while words and words[0] in ("up", "down", "over", "away", "out", "back") and len(words) > 1:
        words = words[1:]
    segments = _split_prepositions(words)
    targets = [[p, None] for p in _noun_phrases(segments[0][1])]
    destinations: list[list] = []
    landmarks: list[list] = []
    last = targets[-1] if targets else None
    pronoun_destination = False
    for prep, seg in segments[1:]:
        phrases = _noun_phrases(seg)
        if not phrases:
            qualifier = _qualifier(prep, seg)
            if qualifier is not None and last is not None and last[1] is None:
                last[1] = qualifier
            continue
        entries = [[p, None] for p in phrases]
        if kind == "transport" and not destinations and prep not in _LANDMARK_ONLY:
            destinations.extend(entries[:1])
            landmarks.extend(entries[1:])
            pronoun_destination = phrases[0] in _PRONOUNS
        else:
            landmarks.extend(entries)
        last = entries[-1]
    if not targets and not destinations and not landmarks:
        return None
    return kind, targets, destinations, landmarks, pronoun_destination


@lru_cache(maxsize=4096)
def _parse(text: str) -> tuple[str, ...]:
    normal = _normalise(text)
    if not normal:
        raise ValueError(
            f"parse_instruction: the instruction {text!r} is empty; give a task such as "
            f"'put the white mug on the left plate'."
        )
    clauses = [c for c in (_parse_clause(clause) for clause in _split_clauses(normal)) if c is not None]

    def real(entries):
        return [e for e in entries if e[0] not in _PRONOUNS]

    # "turn on the stove and put the moka pot on it", "open the drawer and put the bowl inside":
    # the operated object is where a later clause's object goes, not the object manipulated
    for i, (kind, targets, destinations, landmarks, _) in enumerate(clauses):
        if kind != "operate" or not real(targets):
            continue
        later = next((c for c in clauses[i + 1 :] if c[0] in ("transport", "pick") and real(c[1])), None)
        if later is None:
            continue
        moved = real(targets)
        targets[:] = []
        if later[0] == "transport" and not real(later[2]):
            later[2][:] = moved
        else:
            later[3][:0] = moved
    targets, destinations, landmarks = [], [], []
    for _, clause_targets, clause_destinations, clause_landmarks, _ in clauses:
        targets.extend(real(clause_targets))
        destinations.extend(real(clause_destinations))
        landmarks.extend(real(clause_landmarks))
    entries = targets + destinations + landmarks
    # the same name twice, told apart by place ("the black bowl at the front ... the black
    # bowl in the middle"): keep the place in the query
    qualifiers: dict[str, set] = {}
    for phrase, qualifier in entries:
        qualifiers.setdefault(phrase, set()).add(qualifier)
    ordered: list[str] = []
    for phrase, qualifier in entries:
        if qualifier is not None and len(qualifiers[phrase]) > 1:
            phrase = f"{phrase} {qualifier}"
        phrase = phrase.replace("pickandplace", "pick and place")
        if phrase not in ordered:
            ordered.append(phrase)
    if not clauses or not ordered:
        raise ValueError(
            f"parse_instruction: found no object in the instruction {text!r}: it needs a verb "
            f"phrase with an object, e.g. 'pick up the red cube' or 'put the bowl on the plate'."
        )
    return tuple(ordered)


def parse_instruction(text: str) -> list[str]:
    """The object queries of a manipulation instruction, in evidence order.

    Target(s) first, then destination(s), then landmarks, each with its
    modifiers and without articles; duplicates are removed (first mention
    wins). The object operated on in an earlier clause is where a later
    clause's object goes ("turn on the stove and put the moka pot on it":
    target "moka pot", destination "stove"). A name mentioned twice with
    different places keeps the place ("black bowl at the front", "black bowl
    in the middle"). See the module docstring for the grammar.

    Args:
        text: the instruction (any case and punctuation).

    Returns:
        A non-empty list of object queries.

    Raises:
        TypeError: when ``text`` is not a str.
        ValueError: when the instruction is empty, or no object can be found
            in it (e.g. ``"stop"``, ``"go left"``); the message names the text.

    Examples:
        >>> parse_instruction("put the white mug on the left plate")
        ['white mug', 'left plate']
        >>> parse_instruction("pick up the black bowl next to the cookie box and place it on the plate")
        ['black bowl', 'plate', 'cookie box']
        >>> parse_instruction("open the top drawer of the cabinet")
        ['top drawer', 'cabinet']
        >>> parse_instruction("turn on the stove and put the moka pot on it")
        ['moka pot', 'stove']
        >>> parse_instruction("pick up the black bowl at the front and place it on the black bowl in the middle")
        ['black bowl at the front', 'black bowl in the middle']
    """
    if not isinstance(text, str):
        raise TypeError(f"parse_instruction: text must be a str, got {type(text).__name__}.")
    return list(_parse(text))
