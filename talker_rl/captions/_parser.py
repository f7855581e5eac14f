"""Rule-based parser of ``<spatial>`` captions and the round-trip filter.

The parser is the check of the data engine, not a learned model: it matches
the fixed slot grammar of :mod:`talker_rl.captions._realiser` and the phrase
tables of :mod:`talker_rl.captions._lexicon` (longest match first), so it
cannot hallucinate a claim. A caption is split into clauses at ``.``, ``;``
and ``", and"`` / ``", while"``; in each clause

* an entity mention right after a relation phrase ("left of", "nearer to the
  camera than", "the one closest to") is that relation's *reference*; the
  first other mention is the clause's *subject* (``it`` and a clause without
  a subject refer to the previous subject); ``I`` / ``me`` / ``my`` are the
  gripper (egocentric phrases such as "to my left" have the gripper as their
  implicit reference);
* coordinates ``(u, v)`` / ``x=U, y=V``, regions and absolute depths belong to
  the nearest preceding mention (else the next one);
* ``N px`` right before a direction is that direction's magnitude, a number
  right before "nearer" / "farther" the magnitude of the depth difference.

Anything the grammar cannot attribute (a number nobody owns, a bare negation,
a relation without a reference) makes the caption unparseable, and the filter
rejects it: for a training-data gate, false rejections are cheap and false
acceptances are not.

:class:`RoundTripFilter` checks every recovered claim against the evidence
tuple: positions and pixel offsets within ``tol_px`` (default 5 px), depths
and depth differences within ``tol_depth`` (0.02), qualitative relations by
sign outside the dead zones, coordinates and numbers only for entities whose
source allows them, no claim but "not located" for an abstained entity.
"""
from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

from talker_rl.captions import _lexicon as lx
from talker_rl.captions._lexicon import Lexicon, normalise_phrase
from talker_rl.captions._tuple import (
    DEPTH_DEAD_ZONE,
    PIXEL_DEAD_ZONE,
    VLM_COORDINATE_CONFIDENCE,
    EvidenceTuple,
)

__all__ = [
    "Claim",
    "ParsedCaption",
    "EntityTable",
    "parse_spatial_caption",
    "RoundTripFilter",
    "CheckResult",
    "OPEN_TAG",
    "CLOSE_TAG",
]

OPEN_TAG = "<spatial>"
CLOSE_TAG = "</spatial>"
GRIPPER = "gripper"
CENTRE = "image centre"
_CENTRE_NAMES = ["the centre point", "the image's centre", "the frame's centre", "the midpoint of the picture"]
_ORDINALS = ["first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth", "tenth"]
_NUMBER_WORDS = [
    "zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten",
    "eleven", "twelve", "thirteen", "fourteen", "fifteen", "sixteen", "seventeen", "eighteen",
    "nineteen", "twenty",
]


def spell_digits(name: str) -> str:
    """Digits in an entity name spelled out, so that they never read as measurements.

    Examples:
        >>> spell_digits("object 3")
        'object three'
    """

    def word(match: re.Match) -> str:
        value = int(match.group())
        return _NUMBER_WORDS[value] if value < len(_NUMBER_WORDS) else " ".join(_NUMBER_WORDS[int(c)] for c in match.group())

    return re.sub(r"\d+", word, name)


def gripper_id(arm: int, num_arms: int) -> str:
    """Entity id of an arm's gripper: ``"gripper"`` for one arm, else ``"gripper <n>"`` (1-based)."""
    return GRIPPER if num_arms == 1 else f"{GRIPPER} {arm + 1}"


# -- entities -------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class EntityTable:
    """Mentions of every entity of a scene, shared by the realiser and the parser.

    Attributes:
        forms: entity id -> display mentions ("the white mug", ...), for the realiser.
        aliases: normalised mention -> entity id, for the parser (mentions that
            two entities share are dropped, so a mention is never ambiguous).
        first_person: whether ``I`` / ``me`` / ``my`` name the (single) gripper.
    """

    forms: dict[str, list[str]]
    aliases: dict[str, str]
    first_person: bool

    @staticmethod
    def object_id(name: str, index: int, names: Sequence[str]) -> str:
        clean = normalise_phrase(spell_digits(name))
        same = [i for i, n in enumerate(names) if normalise_phrase(spell_digits(n)) == clean]
        return clean if len(same) == 1 else f"{clean} #{same.index(index) + 1}"

    @staticmethod
    def distractor_id(object_id: str) -> str:
        return f"other {object_id}"


@lru_cache(maxsize=512)
def _entity_table(
    names: tuple[str, ...], num_arms: int, distractors: tuple[bool, ...], lexicon: Lexicon, version: int
) -> EntityTable:
    forms: dict[str, list[str]] = {}
    if num_arms == 1:
        forms[GRIPPER] = list(lx.GRIPPER_NAMES)
    else:
        for a in range(num_arms):
            ordinal = _ORDINALS[a] if a < len(_ORDINALS) else spell_digits(str(a + 1))
            word = spell_digits(str(a + 1))
            forms[gripper_id(a, num_arms)] = [
                f"gripper {word}",
                f"the {ordinal} gripper",
                f"the gripper of arm {word}",
                f"arm {word}'s gripper",
            ]
    forms[CENTRE] = list(_CENTRE_NAMES)
    heads: Counter = Counter()
    parsed = []
    for name in names:
        words = normalise_phrase(spell_digits(name)).split()
        synonyms = lexicon.category_synonyms(" ".join(words)) if words else ["object"]
        head_len = len(normalise_phrase(synonyms[0]).split()) if words else 1
        canonical_head = words[-head_len:] if words else ["object"]
        modifiers = words[: len(words) - head_len]
        if " ".join(canonical_head) != normalise_phrase(synonyms[0]):
            synonyms = [" ".join(canonical_head)] + [s for s in synonyms if s != " ".join(canonical_head)]
        parsed.append((modifiers, synonyms))
        for s in synonyms:
            heads[normalise_phrase(s)] += 1
    for k, name in enumerate(names):
        oid = EntityTable.object_id(name, k, names)
        modifiers, synonyms = parsed[k]
        mod = " ".join(modifiers)
        full = [f"the {mod} {s}" if mod else f"the {s}" for s in synonyms]
        bare = [f"the {s}" for s in synonyms if mod and heads[normalise_phrase(s)] == 1]
        object_forms = list(dict.fromkeys(full + bare))
        if k == 0 and len(names) > 1:
            object_forms.append("the target object")
        if distractors[k]:
            object_forms.extend(f"the target {mod} {s}".replace("  ", " ") for s in synonyms[:2])
            forms[EntityTable.distractor_id(oid)] = list(
                dict.fromkeys(
                    [f"the other {mod} {s}".replace("  ", " ") for s in synonyms]
                    + [f"the other {s}" for s in synonyms]
                    + ["the other one"]
                )
            )
        forms[oid] = object_forms
    aliases: dict[str, str] = {}
    clashes: set[str] = set()
    for eid, mentions in forms.items():
        for mention in mentions:
            norm = normalise_phrase(mention)
            variants = {norm}
            if norm.startswith("the "):
                variants.add(norm[4:])
            for variant in variants:
                if variant in aliases and aliases[variant] != eid:
                    clashes.add(variant)
                aliases[variant] = eid
    for clash in clashes:
        aliases.pop(clash, None)
    forms = {eid: [m for m in ms if normalise_phrase(m) in aliases] for eid, ms in forms.items()}
    if num_arms == 1:
        for pronoun in lx.FIRST_PERSON:
            aliases[pronoun] = GRIPPER
    return EntityTable(forms=forms, aliases=aliases, first_person=num_arms == 1)


def entity_table(
    names: Sequence[str],
    *,
    num_arms: int = 1,
    distractors: Sequence[bool] | None = None,
    lexicon: Lexicon | None = None,
) -> EntityTable:
    """The :class:`EntityTable` of a scene (cached on its arguments).

    Args:
        names: object names, target first.

    Keyword Args:
        num_arms: number of grippers.
        distractors: per object, whether several matches were found.
        lexicon: paraphrase tables (default: the built-in ones).
    """
    lexicon = lexicon or _DEFAULT_LEXICON
    flags = tuple(bool(x) for x in (distractors or [False] * len(names)))
    return _entity_table(tuple(names), int(num_arms), flags, lexicon, lexicon.version)


# -- claims ---------------------------------------------------------------------
@dataclass(frozen=True)
class Claim:
    """One recovered statement of a caption.

    Attributes:
        kind: ``"position"`` (value ``(u, v)``), ``"region"`` (value
            ``(h, v)``, each in ``{-1, 0, 1}`` or None), ``"depth"`` (value),
            ``"depth_diff"`` (signed value, subject - reference),
            ``"direction"`` (axis ``"u"``/``"v"``, sign, optional magnitude
            value in px), ``"align"`` (axis), ``"depth_order"`` (sign,
            optional magnitude value, optional adverb range ``extra``),
            ``"same_depth"``, ``"hint"`` (sign of target - gripper depth),
            ``"grip"`` (value True = open), ``"unlocated"``, ``"proximity"``
            (subject closer to ``reference`` in the image than ``extra``),
            ``"quote"`` (value: the quoted text).
        subject: entity id.
        reference: entity id of the reference, when the claim is relative.
    """

    kind: str
    subject: str
    reference: str | None = None
    axis: str | None = None
    sign: int | None = None
    value: object = None
    extra: object = None


@dataclass
class ParsedCaption:
    """What :func:`parse_spatial_caption` recovered.

    Attributes:
        claims: the claims, in caption order.
        tags_ok: exactly one ``<spatial>`` at the start and one ``</spatial>`` at the end.
        errors: what could not be attributed (empty for a well-formed caption).
    """

    claims: list[Claim] = field(default_factory=list)
    tags_ok: bool = False
    errors: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.tags_ok and not self.errors


# -- the phrase matcher -----------------------------------------------------------
# item kinds
_ENT, _DIR, _REG, _ALIGN, _SAME, _HINT, _GRIP, _UNLOC, _PROX, _CONTRAST, _CONN = range(11)
_DEPTHW, _DIFFW, _ADV, _COORD, _PX, _NUM, _QUOTE, _NEG, _AND, _PRON = range(11, 21)
_CONNECTING = {_DIR, _ALIGN, _SAME, _PROX, _CONTRAST, _CONN}
_SKIPPABLE = {_DIR, _PX, _NUM, _ADV, _AND}
_PASSIVE = {_ENT, _AND, _CONN, _ADV, _PX, _NUM}  # items that state nothing by themselves


class _Matcher:
    """Longest-match phrase scanner over a token trie (one per lexicon and scene)."""

    _ITEM = "\x00item"

    def __init__(self, lexicon_trie: dict, aliases: dict[str, str]) -> None:
        self.tries = (lexicon_trie, _build_trie({alias: (_ENT, eid) for alias, eid in aliases.items()}))

    @staticmethod
    def lexicon_trie(lexicon: Lexicon) -> dict:
        entries: dict[str, tuple] = {}

        def add(phrase: str, item: tuple) -> None:
            entries[normalise_phrase(phrase)] = item

        for relation, phrase, ego in lexicon.all_relation_phrases():
            axis, sign = lx.RELATIONS[relation]
            add(phrase, (_DIR, axis, sign, ego))
        for axis, phrases in lx.ALIGN_PHRASES.items():
            for phrase in phrases:
                add(phrase, (_ALIGN, axis))
        for phrase in lx.SAME_DEPTH_PHRASES:
            add(phrase, (_SAME,))
        for sign, phrases in lx.DEPTH_HINTS.items():
            for phrase in phrases:
                add(phrase, (_HINT, sign))
        for state, phrases in lx.GRIP_PHRASES.items():
            for phrase in phrases:
                add(phrase, (_GRIP, state))
        for phrase in lx.UNLOCATED_PHRASES:
            add(phrase, (_UNLOC,))
        add("no reliable location for", (_UNLOC,))
        add("no position is known for", (_UNLOC,))
        for phrase in lx.PROXIMITY_PHRASES:
            add(phrase, (_PROX,))
        for neg in ("not", "no", "never", "isn't", "aren't", "wasn't", "cannot", "can't", "nor", "without"):
            add(neg, (_NEG,))
        for phrase in lx.CONTRAST_PHRASES:
            add(phrase, (_CONTRAST,))
        for phrase in lx.CONNECTOR_PHRASES:
            add(phrase, (_CONN,))
        for phrase in lx.DEPTH_WORDS:
            add(phrase, (_DEPTHW,))
        for phrase in lx.DEPTH_DIFF_WORDS:
            add(phrase, (_DIFFW,))
        for phrase, span in lx.DEPTH_ADVERBS.items():
            add(phrase, (_ADV, span))
        for code, phrases in lexicon.regions.items():
            for phrase in phrases:
                add(phrase, (_REG, code))
        for code, phrases in lexicon.compound_regions.items():
            for phrase in phrases:
                add(phrase, (_REG, code))
        add("and", (_AND,))
        for pronoun in ("it", "it's"):
            add(pronoun, (_PRON,))
        return _build_trie(entries)

    def _longest(self, tokens: list[str], i: int) -> tuple[tuple | None, int]:
        """The longest phrase of either trie starting at ``tokens[i]`` (entities win ties)."""
        best, best_end = None, i
        n = len(tokens)
        key = self._ITEM
        for trie in self.tries:
            node, j = trie, i
            while j < n:
                node = node.get(tokens[j])
                if node is None:
                    break
                j += 1
                item = node.get(key)
                if item is not None and j >= best_end:
                    best, best_end = item, j
        return best, best_end

    def scan(self, tokens: list[str], values: dict[str, tuple]) -> list[tuple]:
        items: list[tuple] = []
        i, n = 0, len(tokens)
        while i < n:
            tok = tokens[i]
            if tok in values:
                items.append(values[tok])
                i += 1
                continue
            item, end = self._longest(tokens, i)
            if item is None:
                i += 1
                continue
            if item[0] == _CONTRAST and end == i + 1 and tok == "not":
                # "not" is a contrast only right before a mention
                nxt = values.get(tokens[end]) if end < n else None
                if nxt is None and end < n:
                    nxt, _ = self._longest(tokens, end)
                if nxt is None or nxt[0] != _ENT:
                    item = (_NEG,)
            items.append(item)
            i = end
        return items


def _build_trie(phrases: dict[str, tuple]) -> dict:
    trie: dict = {}
    for phrase, item in phrases.items():
        node = trie
        for word in normalise_phrase(phrase).split():
            node = node.setdefault(word, {})
        node[_Matcher._ITEM] = item
    return trie


_LEXICON_TRIES: dict[tuple[int, int], tuple[Lexicon, dict]] = {}
_MATCHERS: dict[tuple[int, int, int], tuple[EntityTable, _Matcher]] = {}


def _matcher(lexicon: Lexicon, table: EntityTable) -> _Matcher:
    """The scanner of a scene: the lexicon's trie (built once per lexicon version) + the scene's mentions."""
    key = (id(lexicon), lexicon.version, id(table))
    hit = _MATCHERS.get(key)
    if hit is not None and hit[0] is table:
        return hit[1]
    lexicon_key = (id(lexicon), lexicon.version)
    cached = _LEXICON_TRIES.get(lexicon_key)
    if cached is None or cached[0] is not lexicon:
        if len(_LEXICON_TRIES) > 16:
            _LEXICON_TRIES.clear()
        cached = _LEXICON_TRIES[lexicon_key] = (lexicon, _Matcher.lexicon_trie(lexicon))
    if len(_MATCHERS) > 1024:
        _MATCHERS.clear()
    matcher = _Matcher(cached[1], table.aliases)
    _MATCHERS[key] = (table, matcher)
    return matcher


_DEFAULT_LEXICON = Lexicon()

_SPLIT = re.compile(r"[.;!?](?:\s+|$)|,\s+(?:and|while|whereas|but)\s+|\s+(?:—|--)\s+")
_QUOTE_RE = re.compile(r'"([^"]*)"')
_NUM_PAT = r"[+-]?\d+(?:\.\d+)?"
_COORD_RES = [  # (pattern, v before u, a substring every match contains)
    (re.compile(rf"\(\s*({_NUM_PAT})\s*,\s*({_NUM_PAT})\s*\)"), False, "("),
    (re.compile(rf"\b[xu]\s*=\s*({_NUM_PAT})\s*,\s*[yv]\s*=\s*({_NUM_PAT})"), False, "="),
    (re.compile(rf"\bcolumn\s+({_NUM_PAT})\s*,?\s*(?:and\s+)?row\s+({_NUM_PAT})"), False, "column"),
    (re.compile(rf"\brow\s+({_NUM_PAT})\s*,?\s*(?:and\s+)?column\s+({_NUM_PAT})"), True, "row"),
]
_PX_RE = re.compile(rf"(?<![\w.§])({_NUM_PAT})\s*(?:px|pixels?)\b")
_NUMBER_RE = re.compile(rf"(?<![\w.§])({_NUM_PAT})(?!\w|\.\d)")
_KEYVAL_RE = re.compile(r"\b(depth|state|region|description)\s*=\s*")
_PUNCT_RE = re.compile(r"[,:()=\[\]{}!?\"]")


def _substitute(body: str, quotes: list[str]) -> tuple[str, dict[str, tuple]]:
    """Lower-case ``body`` and replace numbers, coordinates and quotes by ``§n`` slots."""
    values: dict[str, tuple] = {}

    def slot(item: tuple) -> str:
        name = f"§{len(values)}"
        values[name] = item
        return f" {name} "

    text = body.lower()
    if "§q" in text:
        text = re.sub(r"§q(\d+)", lambda m: slot((_QUOTE, quotes[int(m.group(1))])), text)
    for regex, swapped, marker in _COORD_RES:
        if marker not in text:
            continue
        text = regex.sub(
            lambda m: slot(
                (_COORD, (float(m.group(2)), float(m.group(1))) if swapped else (float(m.group(1)), float(m.group(2))))
            ),
            text,
        )
    if "=" in text:
        text = _KEYVAL_RE.sub(lambda m: f" {m.group(1)} ", text)
    text = _PX_RE.sub(lambda m: slot((_PX, float(m.group(1)))), text)
    text = _NUMBER_RE.sub(lambda m: slot((_NUM, float(m.group(1)), m.group(1)[0] in "+-")), text)
    return text, values


def _tokens(clause: str) -> list[str]:
    return _PUNCT_RE.sub(" ", clause.replace("-", " ")).split()


def _interpret(items: list[tuple], last_subject: str | None, claims: list[Claim], errors: list[str], clause: str):
    n = len(items)
    kinds = {it[0] for it in items}
    if _PRON in kinds:
        if last_subject is None:
            errors.append(f"'it' without an antecedent in {clause!r}")
            return last_subject
        items = [(_ENT, last_subject) if it[0] == _PRON else it for it in items]
    refs: dict[int, str] = {}  # connector item index -> reference entity id
    is_ref: set[int] = set()
    for i, it in enumerate(items):
        if it[0] == _DIR and it[3]:
            refs[i] = GRIPPER  # egocentric: the speaker is the reference
            continue
        if it[0] in _CONNECTING:
            j = i + 1
            while j < n and items[j][0] in _SKIPPABLE and not (items[j][0] == _DIR and items[j][3]):
                j += 1
            if j < n and items[j][0] == _DIR and items[j][3]:
                refs[i] = GRIPPER
            elif j < n and items[j][0] == _ENT:
                refs[i] = items[j][1]
                is_ref.add(j)
    subject = None
    for i, it in enumerate(items):
        if it[0] == _ENT and i not in is_ref:
            subject = it[1]
            break
    if subject is None:
        subject = last_subject
    entities = [(i, it[1]) for i, it in enumerate(items) if it[0] == _ENT]

    def owner(i: int) -> str | None:
        found = None
        for j, e in entities:
            if j < i:
                found = e
            elif found is None:
                return e
            else:
                break
        return found if found is not None else subject

    consumed: set[int] = set()
    has_prox = _PROX in kinds
    for i, it in enumerate(items):
        kind = it[0]
        if kind in _PASSIVE:
            continue
        if kind == _NEG:
            errors.append(f"unparsed negation in {clause!r}")
        elif kind == _COORD:
            claims.append(Claim("position", owner(i), value=it[1]))
            consumed.add(i)
        elif kind == _REG:
            claims.append(Claim("region", owner(i), value=it[1]))
        elif kind == _QUOTE:
            claims.append(Claim("quote", owner(i), value=it[1]))
        elif kind == _DEPTHW:
            j = i + 1
            if j < n and items[j][0] == _NUM and not items[j][2]:
                claims.append(Claim("depth", owner(i), value=items[j][1]))
                consumed.add(j)
            else:
                errors.append(f"depth word without a value in {clause!r}")
        elif kind == _DIFFW:
            value_at = i + 1 if i + 1 < n and items[i + 1][0] == _NUM else (i - 1 if i > 0 and items[i - 1][0] == _NUM else None)
            ref = None
            for c, e in refs.items():
                if items[c][0] in (_CONN, _DIR, _SAME) and c > i:
                    ref = e
                    break
            if value_at is None or ref is None or subject is None:
                errors.append(f"depth difference without a value or a reference in {clause!r}")
                continue
            consumed.add(value_at)
            claims.append(Claim("depth_diff", subject, ref, value=items[value_at][1]))
        elif kind == _DIR:
            _, axis, sign, ego = it
            ref = refs.get(i)
            if ref is None or subject is None or ref == subject:
                errors.append(f"relation without a reference or a subject in {clause!r}")
                continue
            magnitude = None
            if i > 0 and items[i - 1][0] == (_NUM if axis == "d" else _PX):
                magnitude = items[i - 1][1]
                consumed.add(i - 1)
            adverb = items[i - 1][1] if i > 0 and items[i - 1][0] == _ADV else None
            if adverb is not None and axis != "d":
                errors.append(f"depth adverb on an image direction in {clause!r}")
                continue
            if axis == "d":
                claims.append(Claim("depth_order", subject, ref, axis="d", sign=sign, value=magnitude, extra=adverb))
            else:
                claims.append(Claim("direction", subject, ref, axis=axis, sign=sign, value=magnitude))
        elif kind in (_ALIGN, _SAME):
            if i not in refs or subject is None:
                errors.append(f"alignment without a reference in {clause!r}")
                continue
            ref = refs[i]
            if kind == _ALIGN:
                claims.append(Claim("align", subject, ref, axis=it[1]))
            else:
                claims.append(Claim("same_depth", subject, ref))
        elif kind == _HINT:
            targets = [e for _, e in entities if not e.startswith(GRIPPER)]
            target = targets[0] if targets else (subject if subject and not subject.startswith(GRIPPER) else None)
            grippers = [e for _, e in entities if e.startswith(GRIPPER)]
            if target is None:
                errors.append(f"depth hint without a target in {clause!r}")
                continue
            claims.append(Claim("hint", target, grippers[0] if grippers else GRIPPER, sign=it[1]))
        elif kind == _GRIP:
            grippers = [e for _, e in entities if e.startswith(GRIPPER)]
            if not grippers and subject and subject.startswith(GRIPPER):
                grippers = [subject]
            if not grippers:
                errors.append(f"grip state without a gripper in {clause!r}")
                continue
            claims.append(Claim("grip", grippers[0], value=it[1]))
        elif kind == _UNLOC:
            target = owner(i)
            if target is None:
                errors.append(f"'not located' without an entity in {clause!r}")
                continue
            claims.append(Claim("unlocated", target))
        elif kind == _PROX:
            contrast = [e for c, e in refs.items() if items[c][0] == _CONTRAST]
            if i not in refs or not contrast or subject is None:
                errors.append(f"selection without an anchor or a distractor in {clause!r}")
                continue
            claims.append(Claim("proximity", subject, refs[i], extra=contrast[0]))
        elif kind == _CONTRAST and not has_prox:
            errors.append(f"contrast without a selection in {clause!r}")
    for i, it in enumerate(items):
        if (it[0] == _NUM or it[0] == _PX) and i not in consumed:
            errors.append(f"number {it[1]} not attributed in {clause!r}")
    return subject


def parse_spatial_caption(
    text: str,
    *,
    names: Sequence[str] = (),
    num_arms: int = 1,
    distractors: Sequence[bool] | None = None,
    lexicon: Lexicon | None = None,
) -> ParsedCaption:
    """Recover the spatial claims of a ``<spatial>...</spatial>`` caption.

    Args:
        text: the caption, tags included.

    Keyword Args:
        names: the scene's object names, target first (mentions are resolved
            with the same :class:`EntityTable` the realiser used).
        num_arms: number of grippers ("gripper" for one, "gripper two" ...).
        distractors: per object, whether the scene has several matches of it
            (enables "the other mug").
        lexicon: paraphrase tables (default: the built-in ones).

    Returns:
        :class:`ParsedCaption` with the claims, the tag check and any
        attribution errors.

    Examples:
        >>> from talker_rl.captions import parse_spatial_caption
        >>> parsed = parse_spatial_caption(
        ...     "<spatial>The mug is 42 px to the right of and 44 px below the gripper; "
        ...     "it is slightly nearer to the camera than the gripper.</spatial>", names=["mug"])
        >>> [(c.kind, c.subject, c.reference, c.axis, c.sign, c.value) for c in parsed.claims]
        [('direction', 'mug', 'gripper', 'u', 1, 42.0), ('direction', 'mug', 'gripper', 'v', 1, 44.0), ('depth_order', 'mug', 'gripper', 'd', 1, None)]
    """
    lexicon = lexicon or _DEFAULT_LEXICON
    table = entity_table(names, num_arms=num_arms, distractors=distractors, lexicon=lexicon)
    return _parse(text, table, lexicon)


def _parse(text: str, table: EntityTable, lexicon: Lexicon) -> ParsedCaption:
    result = ParsedCaption()
    stripped = text.strip()
    result.tags_ok = (
        stripped.startswith(OPEN_TAG)
        and stripped.endswith(CLOSE_TAG)
        and stripped.count(OPEN_TAG) == 1
        and stripped.count(CLOSE_TAG) == 1
    )
    if not result.tags_ok:
        result.errors.append("the caption must be wrapped in exactly one <spatial>...</spatial>")
        if OPEN_TAG not in stripped or CLOSE_TAG not in stripped:
            return result
    body = stripped[stripped.find(OPEN_TAG) + len(OPEN_TAG) : stripped.rfind(CLOSE_TAG)]
    if "<" in body or ">" in body:
        result.errors.append("markup inside the <spatial> block")
    quotes: list[str] = []

    def keep(m: re.Match) -> str:
        quotes.append(m.group(1))
        # the trailing space ends the slot number: a digit after the closing quote is not part of it
        return f"§q{len(quotes) - 1} "

    # "§" marks our slots: one in the caption itself would be read as a slot (fuzz-found IndexError)
    body = _QUOTE_RE.sub(keep, body.replace("§", " "))
    if '"' in body:
        result.errors.append("unbalanced quotes")
    matcher = _matcher(lexicon, table)
    text, values = _substitute(body, quotes)
    last_subject = None
    for clause in _SPLIT.split(text):
        tokens = _tokens(clause)
        if not tokens:
            continue
        items = matcher.scan(tokens, values)
        last_subject = _interpret(items, last_subject, result.claims, result.errors, clause)
    # a claim nobody can be its subject of ("At x=69, y=5.") is not attributed: not a well-formed caption
    result.errors.extend(f"{c.kind} claim without a subject" for c in result.claims if c.subject is None)
    return result


# -- the round-trip filter ---------------------------------------------------------
@dataclass(frozen=True)
class _Geo:
    uv: tuple[float, float] | None
    depth: float | None
    numeric: bool
    description: str | None = None
    open: bool | None = None


@dataclass
class CheckResult:
    """Outcome of :meth:`RoundTripFilter.check`: ``ok`` and the reasons of a rejection."""

    ok: bool
    reasons: list[str]
    claims: list[Claim]


class RoundTripFilter:
    """Parses a realisation back and checks it against its evidence tuple.

    A realisation passes when it is well formed (balanced tags, every claim
    attributed), states at least one claim, and every claim agrees with the
    tuple:

    * ``position``: ``|u - u*|, |v - v*| <= tol_px``, and the entity's source
      allows coordinates (detector, analytic gripper projection, or a VLM at
      ``>= vlm_confidence``);
    * ``direction`` (left/right/above/below): the offset is beyond the pixel
      dead zone with the stated sign; a stated magnitude within ``tol_px`` of
      ``|offset|`` (numbers need numeric sources on both sides);
    * ``align``: ``|offset| <= pixel_dead_zone``; ``region``: the image third;
    * ``depth`` / ``depth_diff``: within ``tol_depth`` (numeric sources only);
      ``depth_order`` / ``hint`` (nearer/farther): the depth difference beyond
      the depth dead zone with the stated sign (``hint`` 0: within it),
      adverbs within their range (:data:`talker_rl.captions._lexicon.DEPTH_ADVERBS`);
      ``same_depth``: within the dead zone;
    * ``grip``: the gripper's open state; ``unlocated``: the entity has no
      position; ``quote``: exactly the VLM's description of that entity;
      ``proximity``: the subject is closer (image distance, by more than the
      dead zone) to the anchor than the distractor;
    * an entity without a position gets no claim but ``unlocated`` / ``quote``.

    Counters: :attr:`checked`, :attr:`rejected` and :attr:`reasons` (a
    :class:`~collections.Counter` of rejection reasons).

    Keyword Args:
        tol_px (float): pixel tolerance. Default 5.
        tol_depth (float): normalised-depth tolerance. Default 0.02.
        pixel_dead_zone (float): offsets up to this are "aligned". Default 5.
        depth_dead_zone (float): depth differences up to this are "the same depth". Default 0.05.
        vlm_confidence (float): VLM confidence from which coordinates may be stated. Default 0.8.
        lexicon (Lexicon | None): paraphrase tables. Default: built-in.

    Raises:
        ValueError: for a negative tolerance or dead zone.

    Examples:
        >>> from talker_rl.captions import EvidenceTuple, GripperEvidence, ObjectEvidence, RoundTripFilter
        >>> t = EvidenceTuple.build(grippers=[GripperEvidence((128.0, 96.0), depth=0.71)],
        ...                         objects=[ObjectEvidence("mug", (170.0, 140.0), depth=0.79)],
        ...                         image_size=224)
        >>> f = RoundTripFilter()
        >>> f.check(t, "<spatial>The mug is 42 px right of the gripper.</spatial>").ok
        True
        >>> f.check(t, "<spatial>The mug is 60 px right of the gripper.</spatial>").reasons
        ['direction mug/gripper: magnitude 60.0 px vs 42.0 px']
        >>> (f.checked, f.rejected)
        (2, 1)
    """

    def __init__(
        self,
        *,
        tol_px: float = 5.0,
        tol_depth: float = 0.02,
        pixel_dead_zone: float = PIXEL_DEAD_ZONE,
        depth_dead_zone: float = DEPTH_DEAD_ZONE,
        vlm_confidence: float = VLM_COORDINATE_CONFIDENCE,
        lexicon: Lexicon | None = None,
    ) -> None:
        for arg, value in (
            ("tol_px", tol_px),
            ("tol_depth", tol_depth),
            ("pixel_dead_zone", pixel_dead_zone),
            ("depth_dead_zone", depth_dead_zone),
        ):
            if not (value >= 0):
                raise ValueError(f"{arg} must be >= 0, got {value!r}.")
        self.tol_px = float(tol_px)
        self.tol_depth = float(tol_depth)
        self.pixel_dead_zone = float(pixel_dead_zone)
        self.depth_dead_zone = float(depth_dead_zone)
        self.vlm_confidence = float(vlm_confidence)
        self.lexicon = lexicon or _DEFAULT_LEXICON
        self.checked = 0
        self.rejected = 0
        self.reasons: Counter = Counter()

    @property
    def rejection_rate(self) -> float:
        return self.rejected / self.checked if self.checked else 0.0

    def reset_counts(self) -> None:
        self.checked = 0
        self.rejected = 0
        self.reasons = Counter()

    # -- scene ------------------------------------------------------------------
    def table(self, t: EvidenceTuple) -> EntityTable:
        return entity_table(
            [o.name for o in t.objects],
            num_arms=len(t.grippers),
            distractors=[bool(o.distractors) for o in t.objects],
            lexicon=self.lexicon,
        )

    def geometry(self, t: EvidenceTuple) -> dict[str, _Geo]:
        """Entity id -> what the tuple knows of it."""
        geo: dict[str, _Geo] = {}
        for a, g in enumerate(t.grippers):
            geo[gripper_id(a, len(t.grippers))] = _Geo(g.uv, g.depth, g.uv is not None, open=g.open)
        geo[CENTRE] = _Geo(t.centre, None, True)
        names = [o.name for o in t.objects]
        for k, o in enumerate(t.objects):
            oid = EntityTable.object_id(o.name, k, names)
            numeric = t.numeric_allowed(o, vlm_confidence=self.vlm_confidence)
            geo[oid] = _Geo(o.uv, o.depth, numeric, description=o.description)
            if o.distractors:
                geo[EntityTable.distractor_id(oid)] = _Geo(o.distractors[0], None, numeric)
        return geo

    # -- check ------------------------------------------------------------------
    def check(
        self,
        t: EvidenceTuple,
        text: str,
        *,
        table: EntityTable | None = None,
        geometry: dict[str, _Geo] | None = None,
    ) -> CheckResult:
        """Parse ``text`` and check it against ``t`` (counts the outcome).

        Args:
            t: the evidence tuple the caption was rendered from.
            text: the caption.

        Keyword Args:
            table, geometry: precomputed :meth:`table` / :meth:`geometry` of ``t``
                (speed only).
        """
        table = table or self.table(t)
        geometry = geometry or self.geometry(t)
        parsed = _parse(text, table, self.lexicon)
        reasons = list(parsed.errors)
        if parsed.ok and not parsed.claims:
            reasons.append("no claim recovered")
        for claim in parsed.claims:
            reason = self._check_claim(claim, geometry, t)
            if reason:
                reasons.append(reason)
        self.checked += 1
        if reasons:
            self.rejected += 1
            for reason in reasons:
                self.reasons[reason.split(" ", 1)[0]] += 1
        return CheckResult(ok=not reasons, reasons=reasons, claims=parsed.claims)

    def _check_claim(self, c: Claim, geo: dict[str, _Geo], t: EvidenceTuple) -> str | None:
        s = geo.get(c.subject)
        if s is None:
            return f"{c.kind} about an unknown entity {c.subject!r}"
        r = geo.get(c.reference) if c.reference is not None else None
        if c.reference is not None and r is None:
            return f"{c.kind} relative to an unknown entity {c.reference!r}"
        kind = c.kind
        if kind == "unlocated":
            return None if s.uv is None else f"unlocated {c.subject}: it has a position"
        if kind == "quote":
            return None if s.description == c.value else f"quote {c.subject}: {c.value!r} is not its description"
        if kind == "grip":
            if s.open is None:
                return f"grip {c.subject}: grip state unknown"
            return None if s.open == c.value else f"grip {c.subject}: stated open={c.value}, is open={s.open}"
        if s.uv is None:
            return f"abstained {c.subject}: {kind} stated for an entity without a position"
        if r is not None and r.uv is None:
            return f"abstained {c.reference}: used as the reference of a {kind}"
        if kind == "position":
            if not s.numeric:
                return f"precision {c.subject}: coordinates for a qualitative-only source"
            du, dv = abs(c.value[0] - s.uv[0]), abs(c.value[1] - s.uv[1])
            if du > self.tol_px or dv > self.tol_px:
                return f"position {c.subject}: {c.value} vs ({s.uv[0]:.1f}, {s.uv[1]:.1f})"
            return None
        if kind == "region":
            h, v = t.region(s.uv)
            ch, cv = c.value
            if (ch is not None and ch != h) or (cv is not None and cv != v):
                return f"region {c.subject}: stated {c.value}, is {(h, v)}"
            return None
        if kind in ("direction", "align", "proximity"):
            axis = 0 if c.axis == "u" else 1
            if kind == "proximity":
                d = geo.get(c.extra)
                if d is None or d.uv is None:
                    return f"proximity {c.subject}: no distractor {c.extra!r} with a position"
                mine = math.dist(s.uv, r.uv)
                theirs = math.dist(d.uv, r.uv)
                if not mine + self.pixel_dead_zone < theirs:
                    return f"proximity {c.subject}: {mine:.1f} px vs {theirs:.1f} px for {c.extra}"
                return None
            offset = s.uv[axis] - r.uv[axis]
            if kind == "align":
                if abs(offset) > self.pixel_dead_zone:
                    return f"align {c.subject}/{c.reference}: offset {offset:.1f} px on {c.axis}"
                return None
            if not (offset * c.sign > self.pixel_dead_zone):
                return f"direction {c.subject}/{c.reference}: stated sign {c.sign} on {c.axis}, offset {offset:.1f} px"
            if c.value is not None:
                if not (s.numeric and r.numeric):
                    return f"precision {c.subject}/{c.reference}: pixel offset for a qualitative-only source"
                if abs(c.value - abs(offset)) > self.tol_px:
                    return f"direction {c.subject}/{c.reference}: magnitude {c.value} px vs {abs(offset):.1f} px"
            return None
        # depth claims
        if kind == "depth":
            if s.depth is None:
                return f"depth {c.subject}: depth unknown"
            if not s.numeric:
                return f"precision {c.subject}: numeric depth for a qualitative-only source"
            if abs(c.value - s.depth) > self.tol_depth:
                return f"depth {c.subject}: {c.value} vs {s.depth:.3f}"
            return None
        if kind == "hint":
            r = geo.get(c.reference)
            if r is None or r.uv is None:
                return f"hint {c.subject}: the gripper is not located"
        if s.depth is None or r.depth is None:
            return f"{kind} {c.subject}/{c.reference}: depth unknown"
        diff = s.depth - r.depth
        if kind == "depth_diff":
            if not (s.numeric and r.numeric):
                return f"precision {c.subject}/{c.reference}: numeric depth difference for a qualitative-only source"
            if abs(c.value - diff) > self.tol_depth:
                return f"depth_diff {c.subject}/{c.reference}: {c.value:+.2f} vs {diff:+.3f}"
            return None
        if kind == "same_depth" or (kind == "hint" and c.sign == 0):
            if abs(diff) > self.depth_dead_zone:
                return f"{kind} {c.subject}/{c.reference}: depth difference {diff:+.3f}"
            return None
        # depth_order or signed hint
        if not (diff * c.sign > self.depth_dead_zone):
            return f"{kind} {c.subject}/{c.reference}: stated sign {c.sign}, depth difference {diff:+.3f}"
        if kind == "depth_order":
            if c.value is not None:
                if not (s.numeric and r.numeric):
                    return f"precision {c.subject}/{c.reference}: numeric depth difference for a qualitative-only source"
                if abs(c.value - abs(diff)) > self.tol_depth:
                    return f"depth_order {c.subject}/{c.reference}: magnitude {c.value} vs {abs(diff):.3f}"
            if c.extra is not None:
                low, high = c.extra
                if not (low - self.tol_depth <= abs(diff) <= high + self.tol_depth):
                    return f"depth_order {c.subject}/{c.reference}: adverb range {c.extra} vs {abs(diff):.3f}"
        return None

