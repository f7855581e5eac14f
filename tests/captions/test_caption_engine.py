"""Property tests of the realiser: every pooled caption is faithful to its tuple."""
from __future__ import annotations

import math
import random
import re

import pytest
from _caption_strategies import DESCRIPTION, random_tuple, tuples
from hypothesis import HealthCheck, given, settings

from talker_rl import schema
from talker_rl.captions import (
    CLOSE_TAG,
    OPEN_TAG,
    CaptionEngine,
    EntityTable,
    EvidenceTuple,
    GripperEvidence,
    ObjectEvidence,
    RoundTripFilter,
    parse_spatial_caption,
)
from talker_rl.captions._lexicon import RELATION_PHRASES

ENGINE = CaptionEngine(seed=0)
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DZ_PX, DZ_D, TOL_PX, TOL_D = 5.0, 0.05, 5.0, 0.02


def parse(t: EvidenceTuple, text: str):
    return parse_spatial_caption(
        text,
        names=[o.name for o in t.objects],
        num_arms=len(t.grippers),
        distractors=[bool(o.distractors) for o in t.objects],
    )


def reference_geometry(t: EvidenceTuple) -> dict:
    """What each entity id may be said to be, computed from the raw tuple (independent of the filter)."""
    geo = {}
    for a, g in enumerate(t.grippers):
        geo["gripper" if len(t.grippers) == 1 else f"gripper {a + 1}"] = (g.uv, g.depth, True)
    geo["image centre"] = (((t.image_size[1] - 1) / 2, (t.image_size[0] - 1) / 2), None, True)
    names = [o.name for o in t.objects]
    for k, o in enumerate(t.objects):
        oid = EntityTable.object_id(o.name, k, names)
        numeric = o.source == schema.SOURCE_DETECTOR or (o.source == schema.SOURCE_VLM and o.score >= 0.8)
        geo[oid] = (o.uv, o.depth, numeric and o.uv is not None)
        if o.distractors:
            geo[f"other {oid}"] = (o.distractors[0], None, numeric)
    return geo


def assert_faithful(t: EvidenceTuple, text: str) -> None:
    """Independent re-check of every claim of ``text`` against ``t``."""
    assert text.startswith(OPEN_TAG) and text.endswith(CLOSE_TAG)
    assert text.count(OPEN_TAG) == 1 and text.count(CLOSE_TAG) == 1
    parsed = parse(t, text)
    assert parsed.ok, (text, parsed.errors)
    assert parsed.claims, text
    geo = reference_geometry(t)
    for c in parsed.claims:
        uv, depth, numeric = geo[c.subject]
        if c.kind in ("unlocated", "quote"):
            assert uv is None, (text, c)
            continue
        if c.kind == "grip":
            arm = 0 if c.subject == "gripper" else int(c.subject.split()[-1]) - 1
            assert t.grippers[arm].open is c.value, (text, c)
            continue
        assert uv is not None, f"position-bearing claim for an abstained entity: {c} in {text}"
        ref = geo[c.reference] if c.reference else None
        if ref is not None:
            assert ref[0] is not None, (text, c)
        if c.kind == "position":
            assert numeric, f"coordinates for a qualitative-only source: {c} in {text}"
            assert abs(c.value[0] - uv[0]) <= TOL_PX and abs(c.value[1] - uv[1]) <= TOL_PX, (text, c)
        elif c.kind == "direction":
            offset = uv[0 if c.axis == "u" else 1] - ref[0][0 if c.axis == "u" else 1]
            assert offset * c.sign > DZ_PX, f"{c} contradicts offset {offset:.1f} in {text}"
            if c.value is not None:
                assert numeric and ref[2], (text, c)
                assert abs(c.value - abs(offset)) <= TOL_PX, (text, c)
        elif c.kind == "align":
            offset = uv[0 if c.axis == "u" else 1] - ref[0][0 if c.axis == "u" else 1]
            assert abs(offset) <= DZ_PX, (text, c)
        elif c.kind == "region":
            h, w = t.image_size
            third = lambda x, n: -1 if x < n / 3 - 0.5 else (1 if x >= 2 * n / 3 - 0.5 else 0)  # noqa: E731
            if c.value[0] is not None:
                assert third(uv[0], w) == c.value[0], (text, c)
            if c.value[1] is not None:
                assert third(uv[1], h) == c.value[1], (text, c)
        elif c.kind == "proximity":
            other = geo[c.extra][0]
            assert math.dist(uv, ref[0]) + DZ_PX < math.dist(other, ref[0]), (text, c)
        elif c.kind == "depth":
            assert numeric and depth is not None and abs(c.value - depth) <= TOL_D, (text, c)
        else:
            diff = depth - ref[1]
            if c.kind == "depth_diff":
                assert numeric and ref[2] and abs(c.value - diff) <= TOL_D, (text, c)
            elif c.kind == "same_depth" or (c.kind == "hint" and c.sign == 0):
                assert abs(diff) <= DZ_D, (text, c)
            else:
                assert diff * c.sign > DZ_D, f"{c} contradicts depth difference {diff:+.3f} in {text}"
                if c.kind == "depth_order" and c.value is not None:
                    assert abs(c.value - abs(diff)) <= TOL_D, (text, c)


@SETTINGS
@given(tuples())
def test_every_pooled_realisation_round_trips(t):
    pool = ENGINE.pool(t)
    assert pool, t
    assert len(set(pool)) == len(pool)
    for text in pool:
        assert_faithful(t, text)


@SETTINGS
@given(tuples())
def test_tighter_tolerance_is_configurable_and_still_met(t):
    engine = CaptionEngine(seed=1, tol_px=0.6, tol_depth=0.006)
    for text in engine.pool(t):
        result = RoundTripFilter(tol_px=0.6, tol_depth=0.006).check(t, text)
        assert result.ok, (text, result.reasons)


@SETTINGS
@given(tuples(max_objects=2))
def test_no_digits_when_no_source_allows_numbers(t):
    # hide the grippers and make every object VLM-low-confidence or abstained: nothing may carry a number
    hidden = EvidenceTuple.build(
        grippers=[GripperEvidence(None, open=g.open) for g in t.grippers],
        objects=[
            ObjectEvidence(o.name, o.uv, depth=o.depth, source=schema.SOURCE_VLM if o.uv else schema.SOURCE_NONE,
                           score=0.5, description=o.description)
            for o in t.objects
        ],
        image_size=t.image_size,
    )
    for text in ENGINE.pool(hidden):
        assert not re.search(r"\d", text), text


def test_abstained_objects_get_no_position():
    t = EvidenceTuple.build(
        grippers=[GripperEvidence((40.0, 30.0), depth=0.6, open=True)],
        objects=[ObjectEvidence("white mug", None, source=schema.SOURCE_NONE, score=0.0),
                 ObjectEvidence("plate", (10.0, 50.0), depth=0.3)],
        image_size=96,
    )
    pool = ENGINE.pool(t)
    assert len(pool) == 24
    for text in pool:
        claims = [c for c in parse(t, text).claims if c.subject == "white mug"]
        assert claims and {c.kind for c in claims} == {"unlocated"}, text
        assert all(c.reference != "white mug" for c in parse(t, text).claims)


def test_vlm_description_is_quoted_verbatim_and_never_positioned():
    t = EvidenceTuple.build(
        grippers=[GripperEvidence((40.0, 30.0), depth=0.6)],
        objects=[ObjectEvidence("bowl", None, source=schema.SOURCE_VLM, score=0.4, description=DESCRIPTION)],
        image_size=96,
    )
    quoted = [text for text in ENGINE.pool(t) if f'"{DESCRIPTION}"' in text]
    assert quoted
    for text in ENGINE.pool(t):
        assert {c.kind for c in parse(t, text).claims if c.subject == "bowl"} <= {"unlocated", "quote"}


def test_high_confidence_vlm_may_carry_coordinates_low_confidence_not():
    def pool(score):
        t = EvidenceTuple.build(
            grippers=[GripperEvidence((40.0, 30.0), depth=0.6)],
            objects=[ObjectEvidence("bowl", (70.0, 60.0), depth=0.3, source=schema.SOURCE_VLM, score=score)],
            image_size=96,
        )
        return t, CaptionEngine(seed=0, pool_size=24).pool(t)

    t, high = pool(0.95)
    assert any(c.kind == "position" and c.subject == "bowl" for text in high for c in parse(t, text).claims)
    t, low = pool(0.5)
    for text in low:
        for c in parse(t, text).claims:
            assert not (c.subject == "bowl" and (c.kind in ("position", "depth", "depth_diff") or c.value is not None and c.kind == "direction")), text


def test_flipped_relations_are_caught():
    """Replacing any relation phrase by one of its inverse must be rejected by the filter."""
    inverse = {"left": "right", "right": "left", "above": "below", "below": "above", "nearer": "farther", "farther": "nearer"}
    t = EvidenceTuple.build(
        grippers=[GripperEvidence((30.0, 20.0), depth=0.3, open=True)],
        objects=[ObjectEvidence("mug", (80.0, 70.0), depth=0.8), ObjectEvidence("plate", (10.0, 85.0), depth=0.1)],
        image_size=96,
    )
    checker = RoundTripFilter()
    flipped = 0
    for text in CaptionEngine(seed=3, pool_size=24).pool(t):
        for relation, phrases in RELATION_PHRASES.items():
            for phrase in sorted(phrases, key=len, reverse=True):
                pattern = rf"(?<![\w-]){re.escape(phrase)} (the (?:gripper|mug|plate|end effector|robot's gripper|gripper tip|cup|dish|coffee|dinner|saucer|target)|my gripper|me)\b"
                if re.search(pattern, text, flags=re.I):
                    bad = re.sub(pattern, lambda m: f"{RELATION_PHRASES[inverse[relation]][0]} {m.group(1)}", text, count=1, flags=re.I)
                    assert not checker.check(t, bad).ok, bad
                    flipped += 1
                    break
    assert flipped >= 10


def test_diversity_at_least_20_of_24_for_95_percent_of_tuples():
    rng = random.Random(0)
    engine = CaptionEngine(seed=0)
    distinct = [len(set(engine.pool(random_tuple(rng)))) for _ in range(200)]
    share = sum(d >= 20 for d in distinct) / len(distinct)
    assert share >= 0.95, sorted(distinct)[:10]


def test_multiple_matches_describe_the_target_relative_to_the_distractor():
    t = EvidenceTuple.build(
        grippers=[GripperEvidence((30.0, 30.0), depth=0.5, open=True)],
        objects=[ObjectEvidence("mug", (40.0, 35.0), depth=0.5, distractors=((85.0, 80.0),)),
                 ObjectEvidence("plate", (90.0, 85.0), depth=0.2)],
        image_size=96,
    )
    pool = ENGINE.pool(t)
    assert len(pool) == 24
    selections = 0
    for text in pool:
        claims = parse(t, text).claims
        about = [c for c in claims if "other mug" in (c.subject, c.reference, c.extra)]
        assert about, text
        selections += any(c.kind == "proximity" for c in about)
    assert selections >= 6
    assert any("not the other" in text or "rather than the other" in text or "instead of the other" in text for text in pool)


def test_frames_modalities_and_depth_styles_all_occur():
    t = EvidenceTuple.build(
        grippers=[GripperEvidence((30.0, 20.0), depth=0.3, open=True)],
        objects=[ObjectEvidence("mug", (80.0, 70.0), depth=0.8), ObjectEvidence("plate", (10.0, 85.0), depth=0.1)],
        image_size=96,
    )
    engine = CaptionEngine(seed=0, pool_size=24)
    texts = [c for seed in range(4) for c in CaptionEngine(seed=seed).pool(t)]
    kinds = [c.kind for text in texts for c in parse(t, text).claims]
    assert {"position", "direction", "region", "depth_order", "hint", "depth_diff", "grip"} <= set(kinds)
    assert any(re.search(r"\b(to my|I am|me)\b", text) for text in texts)          # egocentric
    assert any("of the image" in text or "of the frame" in text or "of the table" in text or "of the view" in text
               or "of the scene" in text or "of the picture" in text for text in texts)  # allocentric
    assert any(c.reference == "plate" or c.subject == "plate" and c.reference == "mug"
               for text in texts for c in parse(t, text).claims if c.kind == "direction")  # object-relative
    lengths = [text.count(". ") + text.count("; ") + 1 for text in texts]
    assert min(lengths) == 1 or min(lengths) <= 2 and max(lengths) >= 5  # verbosity varies
    assert engine.pool(t) == CaptionEngine(seed=0, pool_size=24).pool(t)    # seeded
    assert engine.pool(t) != CaptionEngine(seed=1, pool_size=24).pool(t)


def test_actionable_depth_is_up_weighted_and_configurable():
    rng = random.Random(2)
    base = [random_tuple(rng) for _ in range(40)]

    def count(weights):
        engine = CaptionEngine(seed=0, depth_weights=weights)
        kinds = [c.kind for t in base for text in engine.pool(t) for c in parse(t, text).claims]
        return kinds.count("hint"), kinds.count("depth_diff")

    hints, numeric = count({"numeric": 1.0, "comparative": 1.0, "actionable": 2.0})
    assert hints > numeric > 0
    hints, _ = count({"numeric": 1.0, "comparative": 1.0, "actionable": 0.0})
    assert hints == 0


def test_single_template_is_the_naive_fixed_format():
    t = EvidenceTuple.build(
        grippers=[GripperEvidence((128.0, 96.0), depth=0.71, open=True)],
        objects=[ObjectEvidence("white mug", (170.0, 140.0), depth=0.79),
                 ObjectEvidence("plate", (20.0, 200.0), source=schema.SOURCE_VLM, score=0.3),
                 ObjectEvidence("cube", None, source=schema.SOURCE_NONE)],
        image_size=224,
    )
    assert CaptionEngine(single_template=True).pool(t) == [
        "<spatial>gripper: (x=128, y=96, depth=0.71, state=open); white mug: (x=170, y=140, depth=0.79); "
        "plate: (region=lower-left); cube could not be located</spatial>"
    ]


def test_gripper_only_and_empty_scene_captions():
    only = EvidenceTuple.build(grippers=[GripperEvidence((10.0, 10.0), depth=0.5, open=False)], objects=[], image_size=64)
    pool = ENGINE.pool(only)
    assert len(pool) >= 20
    for text in pool:
        assert_faithful(only, text)
    nothing = EvidenceTuple.build(grippers=[GripperEvidence(None)], objects=[], image_size=64)
    pool = ENGINE.pool(nothing)
    assert pool and all({c.kind for c in parse(nothing, text).claims} == {"unlocated"} for text in pool)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pool_size": 0}, "pool_size must be >= 1"),
        ({"max_verbosity": 5}, "max_verbosity must be in 1..4"),
        ({"depth_weights": {"poetic": 1.0}}, r"unknown entries \['poetic'\]"),
        ({"frame_weights": {"egocentric": -1.0}}, "non-negative"),
        ({"invalid": "ignore"}, "invalid must be 'raise' or 'abstain'"),
    ],
)
def test_engine_option_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CaptionEngine(**kwargs)


@SETTINGS
@given(tuples())
def test_naive_template_always_passes_its_own_filter(t):
    pool = CaptionEngine(single_template=True).pool(t)
    assert len(pool) == 1
    assert_faithful(t, pool[0])
    assert pool[0].startswith("<spatial>") and pool[0].endswith("</spatial>")


def test_a_distractor_without_an_unambiguous_mention_is_left_unnamed():
    # found by hypothesis: with a "white mug" beside it, every mention of the mug's look-alike
    # ("the other mug", "the other one") also names the white mug's, so the table has none for it
    from talker_rl.captions import EvidenceTuple, GripperEvidence, ObjectEvidence

    t = EvidenceTuple(
        grippers=(GripperEvidence(uv=(0.0, 0.0), depth=None, open=None),),
        objects=(
            ObjectEvidence(name="mug", uv=(0.0, 0.0), depth=None, source=1, score=0.0, description=None,
                           distractors=((0.0, 0.0),)),
            ObjectEvidence(name="white mug", uv=(0.0, 0.0), depth=None, source=1, score=0.0, description=None,
                           distractors=((0.0, 0.0),)),
        ),
        image_size=(64, 64),
    )
    pool = ENGINE.pool(t)
    assert pool and len(set(pool)) == len(pool)
    for text in pool:
        assert_faithful(t, text)
        assert "other" not in text


def test_an_object_sharing_its_name_with_the_target_is_left_unnamed():
    # every mention of the second "mug" also names the first; the target keeps "the target object"
    from talker_rl.captions import EvidenceTuple, GripperEvidence, ObjectEvidence

    t = EvidenceTuple(
        grippers=(GripperEvidence(uv=(10.0, 10.0), depth=0.5, open=True),),
        objects=tuple(
            ObjectEvidence(name="mug", uv=uv, depth=depth, source=1, score=0.9, description=None, distractors=())
            for uv, depth in (((20.0, 30.0), 0.6), ((50.0, 40.0), 0.4))
        ),
        image_size=(64, 64),
    )
    pool = ENGINE.pool(t)
    assert pool and len(set(pool)) == len(pool)
    for text in pool:
        assert_faithful(t, text)


def test_the_gripper_is_never_told_it_should_a_whole_clause():
    """'I should' / '<gripper> should' take a verb phrase: never 'I should no depth change is needed'."""
    from talker_rl.captions._lexicon import DEPTH_HINT_CLAUSES, DEPTH_HINTS

    assert DEPTH_HINT_CLAUSES <= set(DEPTH_HINTS[0])
    # the cube at the gripper's depth (sign 0), actionable hints only, from the gripper's point of view
    t = EvidenceTuple.build(grippers=[GripperEvidence((40.0, 30.0), depth=0.60, open=True)],
                            objects=[ObjectEvidence("cube", (46.0, 52.0), depth=0.61)], image_size=84)
    options = {"frame_weights": {"egocentric": 1}, "depth_weights": {"actionable": 1},
               "modality_weights": {"relative": 1}, "max_verbosity": 1}
    captions = [c for seed in range(12) for c in CaptionEngine(seed=seed, **options).pool(t)]
    assert any("I should" in c for c in captions)
    assert not [c for c in captions if re.search("should (" + "|".join(DEPTH_HINT_CLAUSES) + ")", c)]
    assert any("no depth change is needed" in c for c in captions)  # where it reads well, the clause stays
