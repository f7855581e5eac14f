"""The controlled realiser: evidence tuple -> pool of diverse ``<spatial>`` captions.

Rendering is generation from a meaning representation over a fixed slot
grammar, never free continuation. For each candidate the realiser samples,
in this order (evidence-conditioned content first, since it constrains the
others):

1. **evidence-conditioned content**: per entity, whether numbers may be stated
   (the analytic gripper projection and the detector: yes; a VLM only at
   confidence ``>= vlm_confidence``; an abstained object: no position at all);
2. **reference modality**: absolute coordinates / relative pixel offsets /
   qualitative (regions and directions), falling back to qualitative for an
   entity whose source allows no numbers;
3. **referential frame**: egocentric (the gripper speaks: "to my left"),
   allocentric (image / table regions, coordinates, offsets from the image
   centre) or object-relative (a second located object is the landmark);
4. **lexical and syntactic paraphrase**: mentions, relation phrases and verbs
   from :class:`~talker_rl.captions._lexicon.Lexicon`; active, fronted
   ("42 px to the right of the gripper lies the mug") or reversed ("the
   gripper is 42 px left of the mug") voice; sentence order; ``.`` / ``;``
   joins;
5. **depth verbalisation**: numeric / comparative / actionable hint (weights
   ``depth_weights``, the actionable hint up-weighted by default);
6. **verbosity**: 1 (the core relation only) to 4 (positions of every
   object, landmarks, distractors and the grip state).

When a query matched several objects, every realisation describes the
target relative to the distractor ("the target mug is the one closest to the
gripper, not the other mug"). Each candidate goes through the
:class:`~talker_rl.captions._parser.RoundTripFilter`; the pool keeps the
distinct candidates that pass.
"""
from __future__ import annotations

import itertools
import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from tensordict import TensorDictBase

from talker_rl.captions import _lexicon as lx
from talker_rl.captions._lexicon import Lexicon
from talker_rl.captions._parser import (
    CENTRE,
    CLOSE_TAG,
    GRIPPER,
    OPEN_TAG,
    EntityTable,
    _DEFAULT_LEXICON,
    RoundTripFilter,
    gripper_id,
)
from talker_rl.captions._tuple import (
    DEPTH_DEAD_ZONE,
    PIXEL_DEAD_ZONE,
    VLM_COORDINATE_CONFIDENCE,
    EvidenceKeys,
    EvidenceTuple,
)

__all__ = ["CaptionEngine", "DEFAULT_DEPTH_WEIGHTS"]

#: Depth verbalisation weights: the actionable hint is up-weighted (paper, appendix A).
DEFAULT_DEPTH_WEIGHTS: Mapping[str, float] = {"numeric": 1.0, "comparative": 1.0, "actionable": 2.0}
_MODALITIES = ("absolute", "relative", "qualitative")
_FRAMES = ("egocentric", "allocentric", "object")
_INVERSE = {"left": "right", "right": "left", "above": "below", "below": "above", "nearer": "farther", "farther": "nearer"}

_BE = ["is", "sits", "lies", "is located", "is positioned", "appears", "rests"]
_BE_AT = ["is at", "sits at", "is located at", "lies at pixel", "appears at", "is positioned at", "can be found at"]
_FRONTED = ["lies", "sits", "is", "you will find", "appears"]
_ALSO = ["it is also", "it is", "it also sits", "it also lies"]


@dataclass
class _Entity:
    eid: str
    uv: tuple[float, float] | None
    depth: float | None
    numeric: bool
    forms: list[str]


class _Scene:
    """Per-tuple context shared by the candidates of one pool."""

    def __init__(self, t: EvidenceTuple, table: EntityTable, engine: CaptionEngine) -> None:
        self.t = t
        self.table = table
        self.first_person = table.first_person
        num_arms = len(t.grippers)
        primary = next((a for a, g in enumerate(t.grippers) if g.visible), 0)
        self.grippers = []
        for a, g in enumerate(t.grippers):
            gid = gripper_id(a, num_arms)
            self.grippers.append(_Entity(gid, g.uv, g.depth, g.visible, table.forms[gid]))
        self.g = self.grippers[primary]
        self.g_open = t.grippers[primary].open
        self.others = [e for i, e in enumerate(self.grippers) if i != primary]
        self.centre = _Entity(CENTRE, t.centre, None, True, table.forms[CENTRE])
        names = [o.name for o in t.objects]
        self.objects: list[_Entity] = []
        self.descriptions: list[str | None] = []
        self.distractor: _Entity | None = None
        for k, o in enumerate(t.objects):
            oid = EntityTable.object_id(o.name, k, names)
            numeric = t.numeric_allowed(o, vlm_confidence=engine.vlm_confidence)
            self.objects.append(_Entity(oid, o.uv, o.depth, numeric, table.forms[oid]))
            self.descriptions.append(o.description)
            # a look-alike only the parser could not tell from another object's (every mention of
            # it clashes, e.g. "the other mug" with a "white mug" in the scene) is not named at all
            did = EntityTable.distractor_id(oid) if k == 0 else None
            if k == 0 and o.distractors and o.uv is not None and table.forms.get(did):
                self.distractor = _Entity(did, o.distractors[0], None, numeric, table.forms[did])
        self.target = self.objects[0] if self.objects else None
        # an object every mention of which also names another (two objects of one name) cannot be named
        located = [o for o in self.objects[1:] if o.uv is not None and o.forms]
        self.landmark = located[0] if located else None


class CaptionEngine:
    """Renders evidence tuples into pools of round-trip-filtered ``<spatial>`` captions.

    Keyword Args:
        pool_size (int): realisations materialised per tuple (the paper uses 24).
            Default 24.
        seed (int): the pool of a tuple depends only on ``(seed, tuple)``.
            Default 0.
        single_template (bool): the naive fixed template of the ablation
            (``"gripper: (x=U, y=V, depth=D, state=open); mug: (x=.., y=.., depth=..)"``),
            a pool of one. Default False.
        lexicon (Lexicon | None): paraphrase tables. Default: the built-in
            tables (shared; pass ``Lexicon()`` for a private copy to extend).
        depth_weights (Mapping[str, float]): sampling weights of the depth
            verbalisations ``numeric`` / ``comparative`` / ``actionable``.
            Default :data:`DEFAULT_DEPTH_WEIGHTS` (actionable x2).
        modality_weights (Mapping[str, float] | None): weights of ``absolute`` /
            ``relative`` / ``qualitative``. Default uniform.
        frame_weights (Mapping[str, float] | None): weights of ``egocentric`` /
            ``allocentric`` / ``object``. Default uniform.
        max_verbosity (int): longest caption level, 1..4. Default 4.
        attempts_per_slot (int): candidates tried per pool slot before giving
            up on distinctness. Default 3.
        tol_px, tol_depth (float): round-trip tolerances. Defaults 5 px, 0.02.
        pixel_dead_zone, depth_dead_zone (float): relation dead zones.
            Defaults 5 px, 0.05 (those of :class:`talker_rl.transforms.SpatialRelations`).
        vlm_confidence (float): VLM confidence from which coordinates may be
            stated. Default 0.8.
        invalid (str): ``"raise"`` or ``"abstain"`` for invalid evidence (see
            :class:`~talker_rl.captions.EvidenceTuple`). Default ``"raise"``.
        keys (EvidenceKeys | None): where a TensorDict's evidence lives.

    Raises:
        ValueError: for a pool size below 1, unknown or negative weights, or a
            verbosity outside 1..4.

    Examples:
        >>> from talker_rl.captions import CaptionEngine, EvidenceTuple, GripperEvidence, ObjectEvidence
        >>> t = EvidenceTuple.build(
        ...     grippers=[GripperEvidence((128.0, 96.0), depth=0.71, open=True)],
        ...     objects=[ObjectEvidence("white mug", (170.0, 140.0), depth=0.79)],
        ...     image_size=224)
        >>> pool = CaptionEngine(seed=0).pool(t)
        >>> len(pool), len(set(pool)), all(c.startswith("<spatial>") for c in pool)
        (24, 24, True)
        >>> CaptionEngine(single_template=True).pool(t)
        ['<spatial>gripper: (x=128, y=96, depth=0.71, state=open); white mug: (x=170, y=140, depth=0.79)</spatial>']
    """

    def __init__(
        self,
        *,
        pool_size: int = 24,
        seed: int = 0,
        single_template: bool = False,
        lexicon: Lexicon | None = None,
        depth_weights: Mapping[str, float] = DEFAULT_DEPTH_WEIGHTS,
        modality_weights: Mapping[str, float] | None = None,
        frame_weights: Mapping[str, float] | None = None,
        max_verbosity: int = 4,
        attempts_per_slot: int = 3,
        tol_px: float = 5.0,
        tol_depth: float = 0.02,
        pixel_dead_zone: float = PIXEL_DEAD_ZONE,
        depth_dead_zone: float = DEPTH_DEAD_ZONE,
        vlm_confidence: float = VLM_COORDINATE_CONFIDENCE,
        invalid: Literal["raise", "abstain"] = "raise",
        keys: EvidenceKeys | None = None,
    ) -> None:
        if int(pool_size) < 1:
            raise ValueError(f"pool_size must be >= 1, got {pool_size}.")
        if not 1 <= int(max_verbosity) <= 4:
            raise ValueError(f"max_verbosity must be in 1..4, got {max_verbosity}.")
        if int(attempts_per_slot) < 1:
            raise ValueError(f"attempts_per_slot must be >= 1, got {attempts_per_slot}.")
        if invalid not in ("raise", "abstain"):
            raise ValueError(f"invalid must be 'raise' or 'abstain', got {invalid!r}.")
        self.pool_size = int(pool_size)
        self.seed = int(seed)
        self.single_template = bool(single_template)
        self.lexicon = lexicon or _DEFAULT_LEXICON
        self.depth_weights = self._weights("depth_weights", depth_weights, ("numeric", "comparative", "actionable"))
        self.modality_weights = self._weights("modality_weights", modality_weights, _MODALITIES)
        self.frame_weights = self._weights("frame_weights", frame_weights, _FRAMES)
        self.max_verbosity = int(max_verbosity)
        self.attempts_per_slot = int(attempts_per_slot)
        self.pixel_dead_zone = float(pixel_dead_zone)
        self.depth_dead_zone = float(depth_dead_zone)
        self.vlm_confidence = float(vlm_confidence)
        self.invalid = invalid
        self.keys = keys or EvidenceKeys()
        self._memo: dict = {}
        self.filter = RoundTripFilter(
            tol_px=tol_px,
            tol_depth=tol_depth,
            pixel_dead_zone=pixel_dead_zone,
            depth_dead_zone=depth_dead_zone,
            vlm_confidence=vlm_confidence,
            lexicon=self.lexicon,
        )

    @staticmethod
    def _weights(arg: str, weights: Mapping[str, float] | None, names: Sequence[str]) -> tuple[list[str], list[float]]:
        if weights is None:
            return list(names), list(itertools.accumulate([1.0] * len(names)))
        unknown = sorted(set(weights) - set(names))
        if unknown:
            raise ValueError(f"{arg} has unknown entries {unknown}. Available: {list(names)}.")
        values = [float(weights.get(n, 0.0)) for n in names]
        if any(not (v >= 0) for v in values) or sum(values) <= 0:
            raise ValueError(f"{arg} must be non-negative with a positive sum, got {dict(weights)}.")
        return list(names), list(itertools.accumulate(values))

    # -- public API -------------------------------------------------------------------
    def tuple_of(self, evidence: EvidenceTuple | TensorDictBase) -> EvidenceTuple:
        """The :class:`EvidenceTuple` of a step (a tuple is returned unchanged)."""
        if isinstance(evidence, EvidenceTuple):
            return evidence
        return EvidenceTuple.from_tensordict(evidence, keys=self.keys, invalid=self.invalid)

    def pool(self, evidence: EvidenceTuple | TensorDictBase) -> list[str]:
        """The filtered, distinct realisations of one step's evidence.

        Args:
            evidence: an :class:`EvidenceTuple` or one step's TensorDict (batch size ``[]``).

        Returns:
            Up to ``pool_size`` distinct captions, each of which passed the
            round-trip filter (fewer only when the tuple admits fewer distinct
            realisations, e.g. nothing located).

        Raises:
            ValueError, KeyError: see :meth:`EvidenceTuple.from_tensordict`.
        """
        t = self.tuple_of(evidence)
        memo_key = (self.seed, self.pool_size, self.single_template, self.lexicon.version, t)
        hit = self._memo.get(memo_key)
        if hit is not None:
            return list(hit)
        pool = self._pool(t)
        if len(self._memo) >= 1024:
            self._memo.clear()
        self._memo[memo_key] = tuple(pool)
        return pool

    def _pool(self, t: EvidenceTuple) -> list[str]:
        table = self.filter.table(t)
        geometry = self.filter.geometry(t)
        if self.single_template:
            text = self.naive(t)
            return [text] if self.filter.check(t, text, table=table, geometry=geometry).ok else []
        scene = _Scene(t, table, self)
        rng = random.Random((self.seed * 0x9E3779B1) ^ t.fingerprint)
        seen: set[str] = set()
        pool: list[str] = []
        for _ in range(self.pool_size * self.attempts_per_slot):
            text = self._candidate(scene, rng)
            if text in seen:
                continue
            seen.add(text)
            if self.filter.check(t, text, table=table, geometry=geometry).ok:
                pool.append(text)
                if len(pool) == self.pool_size:
                    break
        return pool

    def sample(self, evidence: EvidenceTuple | TensorDictBase, *, draw: int = 0) -> str:
        """One realisation drawn uniformly from the pool (``""`` for an empty pool).

        Keyword Args:
            draw (int): which draw; the pick depends only on ``(seed, tuple, draw)``.
        """
        t = self.tuple_of(evidence)
        pool = self.pool(t)
        if not pool:
            return ""
        return pool[random.Random(hash((self.seed, t.fingerprint, int(draw)))).randrange(len(pool))]

    def naive(self, t: EvidenceTuple) -> str:
        """The single fixed template of the ablation (same evidence conditioning)."""
        parts = []
        table = self.filter.table(t)
        for a, g in enumerate(t.grippers):
            gid = gripper_id(a, len(t.grippers))
            name = table.forms[gid][0].removeprefix("the ")
            fields = []
            if g.uv is not None:
                fields.append(f"x={round(g.uv[0])}, y={round(g.uv[1])}")
                if g.depth is not None:
                    fields.append(f"depth={g.depth:.2f}")
            if g.open is not None:
                fields.append(f"state={'open' if g.open else 'closed'}")
            parts.append(f"{name}: ({', '.join(fields)})" if g.uv is not None else f"{name} is out of view")
        names = [o.name for o in t.objects]
        for k, o in enumerate(t.objects):
            oid = EntityTable.object_id(o.name, k, names)
            name = table.forms[oid][0].removeprefix("the ")
            if o.uv is None:
                parts.append(
                    f'{name} could not be located (description="{o.description}")'
                    if o.description
                    else f"{name} could not be located"
                )
            elif t.numeric_allowed(o, vlm_confidence=self.vlm_confidence):
                depth = f", depth={o.depth:.2f}" if o.depth is not None else ""
                parts.append(f"{name}: (x={round(o.uv[0])}, y={round(o.uv[1])}{depth})")
            else:
                h, v = t.region(o.uv)
                region = lx.COMPOUND_REGIONS.get((h, v), ["centre"])[0] if (h, v) != (0, 0) else "centre"
                parts.append(f"{name}: (region={region})" if (h, v) != (0, 0) else f"{name}: (in the centre of the image)")
        return f"{OPEN_TAG}{'; '.join(parts)}{CLOSE_TAG}"

    # -- the grammar ---------------------------------------------------------------------
    def _candidate(self, s: _Scene, rng: random.Random) -> str:
        modality = rng.choices(self.modality_weights[0], cum_weights=self.modality_weights[1])[0]
        frame = rng.choices(self.frame_weights[0], cum_weights=self.frame_weights[1])[0]
        depth_style = rng.choices(self.depth_weights[0], cum_weights=self.depth_weights[1])[0]
        verbosity = rng.randint(1, self.max_verbosity)
        ego_ok = s.g.uv is not None
        if frame == "object" and (s.landmark is None or s.target is None or s.target.uv is None):
            frame = "egocentric" if ego_ok and rng.random() < 0.5 else "allocentric"
        if frame == "egocentric" and not ego_ok:
            frame = "allocentric"
        first_person = s.first_person and frame == "egocentric" and rng.random() < 0.7
        g_mention = (lambda: "I") if first_person else (lambda: rng.choice(s.g.forms))
        core: list[str] = []
        extra: list[str] = []
        described: set[str] = set()
        T = s.target
        if T is not None and T.uv is not None:
            numeric = modality != "qualitative" and T.numeric
            if frame == "egocentric":
                R = s.g
            elif frame == "object":
                R = s.landmark
            else:
                R = None
            if modality == "absolute" and T.numeric:
                core.append(self._position(s, T, rng, numeric=True, depth=depth_style == "numeric"))
                described.add(T.eid)
                anchor = R if R is not None else (s.g if s.g.uv is not None else None)
                if anchor is not None:
                    core.append(self._position(s, anchor, rng, numeric=anchor.numeric, depth=depth_style == "numeric",
                                               first_person=first_person and anchor is s.g))
                    described.add(anchor.eid)
            elif R is None:
                if numeric:
                    core.append(self._relation(T, s.centre, rng, numeric=True, ego=False))
                else:
                    core.append(self._position(s, T, rng, numeric=False, depth=False))
                described.add(T.eid)
                if s.g.uv is not None and rng.random() < 0.5:
                    core.append(self._position(s, s.g, rng, numeric=False, depth=False))
                    described.add(s.g.eid)
            else:
                ego = first_person and R is s.g
                core.append(self._relation(T, R, rng, numeric=numeric and R.numeric, ego=ego))
                described.add(T.eid)
            # depth verbalisation of the core relation
            depth_ref = R if R is not None else (s.g if s.g.uv is not None else None)
            if depth_ref is not None and T.depth is not None and depth_ref.depth is not None:
                if depth_style == "numeric" and not (T.numeric and depth_ref.numeric):
                    depth_style = "comparative"
                if depth_style == "actionable" and depth_ref is not s.g:
                    core.append(self._depth(T, depth_ref, rng, "comparative", ego=False))
                    if s.g.uv is not None and s.g.depth is not None:
                        core.append(self._depth(T, s.g, rng, "actionable", ego=first_person))
                elif not (modality == "absolute" and depth_style == "numeric"):
                    core.append(self._depth(T, depth_ref, rng, depth_style, ego=first_person and depth_ref is s.g))
            if s.distractor is not None:
                core.append(self._disambiguate(s, rng, modality))
        elif T is not None:
            core.append(self._unlocated(T, s.descriptions[0], rng))
            if s.g.uv is not None:
                core.append(self._position(s, s.g, rng, numeric=modality != "qualitative",
                                           depth=depth_style == "numeric", first_person=first_person))
            else:
                core.append(self._unlocated(s.g, None, rng))
            described.update({T.eid, s.g.eid})
        else:
            if s.g.uv is not None:
                core.append(self._position(s, s.g, rng, numeric=modality != "qualitative",
                                           depth=s.g.depth is not None, first_person=first_person))
            else:
                core.append(self._unlocated(s.g, None, rng))
            described.add(s.g.eid)
            if s.g_open is not None:
                core.append(self._grip(s, rng, g_mention()))
        # verbosity: more entities, then the grip state
        if verbosity >= 2:
            for ent in ([s.g] if s.g.uv is not None else []) + ([T] if T is not None and T.uv is not None else []):
                if ent.eid not in described:
                    extra.append(self._position(s, ent, rng, numeric=modality != "qualitative" and ent.numeric,
                                                depth=False, first_person=first_person and ent is s.g))
                    described.add(ent.eid)
        if verbosity >= 3:
            for k, ent in enumerate(s.objects[1:], start=1):
                if not ent.forms:
                    continue  # no unambiguous mention (see _Scene)
                if ent.uv is None:
                    extra.append(self._unlocated(ent, s.descriptions[k], rng))
                elif T is not None and T.uv is not None and rng.random() < 0.5 and ent is not s.landmark:
                    extra.append(self._relation(ent, T, rng, numeric=modality == "relative" and ent.numeric and T.numeric, ego=False))
                elif ent.eid not in described:
                    extra.append(self._position(s, ent, rng, numeric=modality != "qualitative" and ent.numeric, depth=False))
                described.add(ent.eid)
            for other in s.others:
                extra.append(
                    self._position(s, other, rng, numeric=modality != "qualitative", depth=False)
                    if other.uv is not None
                    else self._unlocated(other, None, rng)
                )
        if verbosity >= 4 and s.g_open is not None and not (T is None):
            extra.append(self._grip(s, rng, g_mention()))
        parts = [p for p in core + extra if p]
        if len(parts) > 1 and rng.random() < 0.4:
            head, tail = parts[0], parts[1:]
            rng.shuffle(tail)
            parts = [head] + tail if rng.random() < 0.5 else tail + [head]
        return self._join(parts, rng)

    @staticmethod
    def _join(parts: list[str], rng: random.Random) -> str:
        out = []
        sentence_start = True
        for i, part in enumerate(parts):
            if sentence_start:
                part = part[0].upper() + part[1:]
            out.append(part)
            if i < len(parts) - 1:
                joiner = ". " if rng.random() < 0.6 else "; "
                out.append(joiner)
                sentence_start = joiner == ". "
        return f"{OPEN_TAG}{''.join(out)}.{CLOSE_TAG}"

    # -- clause builders (each returns one self-contained part, lower-case first) ------
    def _position(self, s: _Scene, e: _Entity, rng: random.Random, *, numeric: bool, depth: bool, first_person: bool = False) -> str:
        mention = "I" if first_person else rng.choice(e.forms)
        be_at = "am at" if first_person else rng.choice(_BE_AT)
        if numeric and e.numeric:
            u, v = round(e.uv[0]), round(e.uv[1])
            style = rng.randrange(4)
            coords = f"({u}, {v})" if style < 2 else (f"column {u}, row {v}" if style == 2 else f"x={u}, y={v}")
            depth_text = ""
            if depth and e.depth is not None:
                depth_text = rng.choice([f", depth {e.depth:.2f}", f" with a relative depth of {e.depth:.2f}", f" (depth {e.depth:.2f})"])
            if not first_person and rng.random() < 0.3:
                return f"at {coords}{depth_text} {rng.choice(_FRONTED)} {mention}"
            return f"{mention} {be_at} {coords}{depth_text}"
        h, v = s.t.region(e.uv)
        options = list(self.lexicon.regions.get((h, v), []))
        if h != 0:
            options += self.lexicon.regions.get((h, None), [])
        if v != 0:
            options += self.lexicon.regions.get((None, v), [])
        compound = self.lexicon.compound_regions.get((h, v), [])
        be = "am" if first_person else rng.choice(_BE)
        if compound and rng.random() < 0.25:
            return f"{mention} {be} {rng.choice(compound)}"
        phrase = rng.choice(options)
        if not first_person and rng.random() < 0.3:
            return f"{phrase} {rng.choice(_FRONTED)} {mention}"
        return f"{mention} {be} {phrase}"

    def _relation(self, S: _Entity, R: _Entity, rng: random.Random, *, numeric: bool, ego: bool) -> str:
        du, dv = S.uv[0] - R.uv[0], S.uv[1] - R.uv[1]
        dz = self.pixel_dead_zone
        dirs = []
        aligned = []
        for axis, d, neg, pos in (("u", du, "left", "right"), ("v", dv, "above", "below")):
            if abs(d) > dz:
                dirs.append((axis, pos if d > 0 else neg, abs(d)))
            else:
                aligned.append(axis)
        rng.shuffle(dirs)
        reverse = not ego and R.eid != CENTRE and rng.random() < 0.25
        if reverse:
            S, R = R, S
            dirs = [(axis, _INVERSE[rel], m) for axis, rel, m in dirs]

        def mag(m: float) -> str:
            if not numeric:
                return ""
            return rng.choice([f"{round(m)} px ", f"{round(m)} pixels ", f"about {round(m)} px "])

        s_mention = rng.choice(S.forms)
        r_mention = rng.choice(R.forms)
        clauses = []
        if dirs:
            if ego:
                phrases = [f"{mag(m)}{rng.choice(self.lexicon.egocentric[rel])}" for _, rel, m in dirs]
                if rng.random() < 0.3:
                    first = f"{' and '.join(phrases)} {rng.choice(_FRONTED)} {s_mention}"
                else:
                    first = f"{s_mention} {rng.choice(_BE)} {' and '.join(phrases)}"
            else:
                phrases = [f"{mag(m)}{rng.choice(self.lexicon.relations[rel])}" for _, rel, m in dirs]
                style = rng.random()
                if style < 0.25 and len(phrases) == 2:
                    first = f"{s_mention} {rng.choice(_BE)} {phrases[0]} {r_mention}; {rng.choice(_ALSO)} {phrases[1]} {r_mention}"
                elif style < 0.5 and R.eid != CENTRE:
                    first = f"{' and '.join(phrases)} {r_mention} {rng.choice(_FRONTED)} {s_mention}"
                else:
                    first = f"{s_mention} {rng.choice(_BE)} {' and '.join(phrases)} {r_mention}"
            clauses.append(first)
            for axis in aligned:
                clauses.append(f"{rng.choice(_ALSO)} {rng.choice(lx.ALIGN_PHRASES[axis])} {'me' if ego else r_mention}")
            return ", and ".join(clauses) if len(clauses) > 1 and rng.random() < 0.5 else "; ".join(clauses)
        # both axes within the dead zone
        return (
            f"{s_mention} {rng.choice(_BE)} {rng.choice(lx.ALIGN_PHRASES['u'])} {'me' if ego else r_mention}; "
            f"{rng.choice(_ALSO)} {rng.choice(lx.ALIGN_PHRASES['v'])} {'me' if ego else r_mention}"
        )

    def _depth(self, S: _Entity, R: _Entity, rng: random.Random, style: str, *, ego: bool) -> str:
        diff = S.depth - R.depth
        dz = self.depth_dead_zone
        sign = 1 if diff > dz else (-1 if diff < -dz else 0)
        s_mention = rng.choice(S.forms)
        r_mention = "me" if ego else rng.choice(R.forms)
        if style == "numeric" and S.numeric and R.numeric:
            choice = rng.randrange(3)
            if choice == 0:
                return f"{s_mention} has a {rng.choice(['depth difference', 'depth offset', 'depth gap'])} of {diff:+.2f} relative to {r_mention}"
            if choice == 1 and sign != 0:
                rel = "nearer" if sign > 0 else "farther"
                return f"{s_mention} is {abs(diff):.2f} {rng.choice(self.lexicon.relations[rel][:2])} {r_mention}"
            if ego:
                return f"{s_mention} sits at depth {S.depth:.2f}, while I am at depth {R.depth:.2f}"
            return f"{s_mention} sits at depth {S.depth:.2f}, {r_mention} at depth {R.depth:.2f}"
        if style == "actionable":  # R is the gripper that should move
            hint = rng.choice(lx.DEPTH_HINTS[sign])
            if sign != 0 and rng.random() < 0.4:
                rel = "nearer" if sign > 0 else "farther"
                comparative = f"{s_mention} is {self._adverb(abs(diff), rng)}{rng.choice(self.lexicon.relations[rel])} {r_mention}"
                return f"{comparative}, so {hint}"
            if (ego or R.eid != GRIPPER) and hint in lx.DEPTH_HINT_CLAUSES:
                # "I should" / "<gripper> should" take a verb phrase ("I should no depth change is needed")
                hint = rng.choice([h for h in lx.DEPTH_HINTS[sign] if h not in lx.DEPTH_HINT_CLAUSES])
            if ego:
                return rng.choice([f"to reach {s_mention}, I should {hint}", f"I should {hint} to reach {s_mention}"])
            if R.eid != GRIPPER:  # several arms: name the gripper that should move
                return f"{rng.choice(R.forms)} should {hint} to reach {s_mention}"
            return rng.choice([f"to reach {s_mention}, {hint}", f"{hint} to reach {s_mention}"])
        # comparative
        if sign == 0:
            return f"{s_mention} is {rng.choice(lx.SAME_DEPTH_PHRASES)} {r_mention}"
        rel = "nearer" if sign > 0 else "farther"
        if ego:
            if rng.random() < 0.5:
                return f"{s_mention} is {self._adverb(abs(diff), rng)}{rng.choice(self.lexicon.egocentric[rel])}"
            return f"{s_mention} is {self._adverb(abs(diff), rng)}{rng.choice(self.lexicon.relations[rel])} me"
        if rng.random() < 0.25:
            return f"{r_mention} is {self._adverb(abs(diff), rng)}{rng.choice(self.lexicon.relations[_INVERSE[rel]])} {s_mention}"
        return f"{s_mention} is {self._adverb(abs(diff), rng)}{rng.choice(self.lexicon.relations[rel])} {r_mention}"

    def _adverb(self, magnitude: float, rng: random.Random) -> str:
        if rng.random() < 0.5:
            return ""
        tol = self.filter.tol_depth
        options = [a for a, (low, high) in lx.DEPTH_ADVERBS.items() if low + tol <= magnitude <= high - tol]
        return f"{rng.choice(options)} " if options else ""

    def _unlocated(self, e: _Entity, description: str | None, rng: random.Random) -> str:
        mention = rng.choice(e.forms)
        if rng.random() < 0.25:
            base = f"{rng.choice(['no reliable location for', 'no position is known for'])} {mention}"
        else:
            base = f"{mention} {rng.choice(lx.UNLOCATED_PHRASES)}"
        if description:
            quote = rng.choice(
                [
                    f'the locator describes it as "{description}"',
                    f'it is described as "{description}"',
                    f'according to the locator, it is "{description}"',
                ]
            )
            return f"{base}; {quote}"
        return base

    def _grip(self, s: _Scene, rng: random.Random, mention: str) -> str:
        state = rng.choice(lx.GRIP_PHRASES[bool(s.g_open)])
        if mention == "I":
            return rng.choice([f"my gripper is {state}", f"I am holding my gripper {state}"])
        return f"{mention} is {state}"

    def _disambiguate(self, s: _Scene, rng: random.Random, modality: str) -> str:
        T, D = s.target, s.distractor
        t_mention = rng.choice(T.forms)
        d_mention = rng.choice(D.forms)
        options = []
        for anchor in (s.g, s.landmark):
            if anchor is None or anchor.uv is None:
                continue
            if math.dist(T.uv, anchor.uv) + self.pixel_dead_zone < math.dist(D.uv, anchor.uv):
                options.append(anchor)
        if options and rng.random() < 0.6:
            anchor = rng.choice(options)
            contrast = rng.choice(["not", "rather than", "instead of"])
            lead = rng.choice(["", "of the two, "])
            return f"{lead}{t_mention} is {rng.choice(lx.PROXIMITY_PHRASES)} {rng.choice(anchor.forms)}, {contrast} {d_mention}"
        if max(abs(T.uv[0] - D.uv[0]), abs(T.uv[1] - D.uv[1])) > self.pixel_dead_zone:
            return self._relation(T, D, rng, numeric=modality == "relative" and T.numeric, ego=False)
        if T.numeric:
            return self._position(s, D, rng, numeric=True, depth=False)
        return ""
