"""The rule-based parser and the round-trip filter on hand-written captions."""
from __future__ import annotations

import pytest

from talker_rl import schema
from talker_rl.captions import (
    EvidenceTuple,
    GripperEvidence,
    ObjectEvidence,
    RoundTripFilter,
    parse_spatial_caption,
)


def claims(text, **kwargs):
    parsed = parse_spatial_caption(text, **kwargs)
    assert parsed.ok, parsed.errors
    return [(c.kind, c.subject, c.reference, c.axis, c.sign, c.value) for c in parsed.claims]


@pytest.fixture
def scene():
    return EvidenceTuple.build(
        grippers=[GripperEvidence((128.0, 96.0), depth=0.71, open=True)],
        objects=[ObjectEvidence("white mug", (170.0, 140.0), depth=0.79, distractors=((60.0, 150.0),)),
                 ObjectEvidence("plate", (40.0, 180.0), depth=0.9, source=schema.SOURCE_VLM, score=0.5),
                 ObjectEvidence("cube", None, source=schema.SOURCE_NONE, score=0.0)],
        image_size=224,
    )


def test_paper_realisation_a_parses_to_its_numbers():
    text = ("<spatial>The gripper is at (128, 96), depth 0.71; the white mug is at (170, 140), depth 0.79. "
            "The mug is 42 px right of and 44 px below the gripper, with a depth difference of +0.08 relative "
            "to the gripper.</spatial>")
    assert claims(text, names=["white mug"]) == [
        ("position", "gripper", None, None, None, (128.0, 96.0)),
        ("depth", "gripper", None, None, None, 0.71),
        ("position", "white mug", None, None, None, (170.0, 140.0)),
        ("depth", "white mug", None, None, None, 0.79),
        ("direction", "white mug", "gripper", "u", 1, 42.0),
        ("direction", "white mug", "gripper", "v", 1, 44.0),
        ("depth_diff", "white mug", "gripper", None, None, 0.08),
    ]


def test_egocentric_fronted_and_reversed():
    assert claims("<spatial>42 px to my left and 10 px below me sits the cup.</spatial>", names=["mug"]) == [
        ("direction", "mug", "gripper", "u", -1, 42.0),
        ("direction", "mug", "gripper", "v", 1, 10.0),
    ]
    assert claims("<spatial>I am 42 px right of the mug; the mug is slightly behind me.</spatial>", names=["mug"]) == [
        ("direction", "gripper", "mug", "u", 1, 42.0),
        ("depth_order", "mug", "gripper", "d", -1, None),
    ]


def test_pronoun_refers_to_the_previous_subject():
    got = claims("<spatial>The mug lies left of the gripper; it is also above the gripper.</spatial>", names=["mug"])
    assert got == [("direction", "mug", "gripper", "u", -1, None), ("direction", "mug", "gripper", "v", -1, None)]


def test_regions_coordinates_styles_and_grip():
    got = claims("<spatial>The bowl sits in the lower-right of the image; my gripper is at column 12, row 30; "
                 "row 5, column 7 is not used</spatial>".replace("; row 5, column 7 is not used", ""), names=["bowl"])
    assert got == [("region", "bowl", None, None, None, (1, 1)), ("position", "gripper", None, None, None, (12.0, 30.0))]
    assert claims("<spatial>gripper: (x=3, y=4, depth=0.50, state=closed)</spatial>") == [
        ("position", "gripper", None, None, None, (3.0, 4.0)),
        ("depth", "gripper", None, None, None, 0.5),
        ("grip", "gripper", None, None, None, False),
    ]


def test_multi_match_selection_and_quotes():
    got = claims("<spatial>The target mug is the one closest to the gripper, not the other mug.</spatial>",
                 names=["mug"], distractors=[True])
    assert got == [("proximity", "mug", "gripper", None, None, None)]
    parsed = parse_spatial_caption('<spatial>The bowl is not visible; it is described as "left half, near the edge".</spatial>',
                                   names=["bowl"])
    assert [(c.kind, c.subject, c.value) for c in parsed.claims] == [("unlocated", "bowl", None), ("quote", "bowl", "left half, near the edge")]


@pytest.mark.parametrize(
    "text, error",
    [
        ("The mug is left of the gripper.", "wrapped in exactly one"),
        ("<spatial>The mug is left of the gripper.", "wrapped in exactly one"),
        ("<spatial><spatial>The mug is left of the gripper.</spatial>", "wrapped in exactly one"),
        ("<spatial>The mug is not left of the gripper.</spatial>", "unparsed negation"),
        ("<spatial>The mug is 42 px away.</spatial>", "not attributed"),
        ("<spatial>The mug is left of the table.</spatial>", "relation without a reference"),
        ("<spatial>It is left of the gripper.</spatial>", "'it' without an antecedent"),
        ("<spatial>The mug is slightly above the gripper.</spatial>", "depth adverb on an image direction"),
    ],
)
def test_malformed_captions_are_errors(text, error):
    parsed = parse_spatial_caption(text, names=["mug"])
    assert not parsed.ok
    assert any(error in e for e in parsed.errors), parsed.errors


@pytest.mark.parametrize(
    "text, reason",
    [
        ("<spatial>The white mug is at (180, 140).</spatial>", "position white mug"),
        ("<spatial>The white mug is 47 px right of the gripper.</spatial>", None),  # within 5 px: accepted
        ("<spatial>The white mug is 48 px right of the gripper.</spatial>", "magnitude 48.0 px"),
        ("<spatial>The white mug is left of the gripper.</spatial>", "stated sign -1 on u"),
        ("<spatial>The white mug is farther from the camera than the gripper.</spatial>", "stated sign -1"),
        ("<spatial>The white mug has a depth difference of +0.11 relative to the gripper.</spatial>", "depth_diff"),
        ("<spatial>The white mug has a depth difference of +0.10 relative to the gripper.</spatial>", None),
        ("<spatial>The plate is at (40, 180).</spatial>", "precision plate"),
        ("<spatial>The plate is 88 px left of the gripper.</spatial>", "precision plate/gripper"),
        ("<spatial>The plate is left of and below the gripper.</spatial>", None),  # qualitative VLM: fine
        ("<spatial>The cube is at (10, 10).</spatial>", "abstained cube"),
        ("<spatial>The cube is left of the gripper.</spatial>", "abstained cube"),
        ("<spatial>The cube could not be located.</spatial>", None),
        ("<spatial>The white mug could not be located.</spatial>", "unlocated white mug"),
        ("<spatial>The gripper is closed.</spatial>", "grip gripper"),
        ("<spatial>The white mug is the one closest to the gripper, not the other mug.</spatial>", None),
        ("<spatial>The white mug is the one closest to the plate, not the other mug.</spatial>", "proximity white mug"),
        ("<spatial>To reach the white mug, move away from the camera.</spatial>", "hint white mug/gripper: stated sign -1"),
        ("<spatial>To reach the white mug, move toward the camera.</spatial>", None),
        ("<spatial>The white mug is in the upper-left of the image.</spatial>", "region white mug"),
    ],
)
def test_filter_accepts_faithful_and_rejects_unfaithful_claims(scene, text, reason):
    result = RoundTripFilter().check(scene, text)
    if reason is None:
        assert result.ok, result.reasons
    else:
        assert not result.ok and any(reason in r for r in result.reasons), result.reasons


def test_rejection_counts_and_configurable_tolerance(scene):
    f = RoundTripFilter(tol_px=1.0)
    assert not f.check(scene, "<spatial>The white mug is 44 px right of the gripper.</spatial>").ok
    assert f.check(scene, "<spatial>The white mug is 42 px right of the gripper.</spatial>").ok
    assert not f.check(scene, "<spatial></spatial>").ok
    assert (f.checked, f.rejected, round(f.rejection_rate, 3)) == (3, 2, 0.667)
    assert f.reasons["direction"] == 1 and f.reasons["no"] == 1
    f.reset_counts()
    assert (f.checked, f.rejected) == (0, 0)
    with pytest.raises(ValueError, match="tol_px must be >= 0, got -1"):
        RoundTripFilter(tol_px=-1)


def test_dead_zone_makes_small_offsets_aligned(scene):
    t = EvidenceTuple.build(grippers=[GripperEvidence((50.0, 50.0), depth=0.5)],
                            objects=[ObjectEvidence("mug", (54.0, 80.0), depth=0.53)], image_size=96)
    f = RoundTripFilter()
    assert not f.check(t, "<spatial>The mug is right of the gripper.</spatial>").ok
    assert f.check(t, "<spatial>The mug is horizontally aligned with the gripper.</spatial>").ok
    assert not f.check(t, "<spatial>The mug is nearer to the camera than the gripper.</spatial>").ok
    assert f.check(t, "<spatial>The mug is at about the same depth as the gripper.</spatial>").ok
    assert f.check(t, "<spatial>To reach the mug, hold the current depth.</spatial>").ok


def test_two_arms_are_named_and_first_person_is_not_used():
    t = EvidenceTuple.build(grippers=[GripperEvidence((10.0, 10.0)), GripperEvidence((80.0, 10.0), open=False)],
                            objects=[ObjectEvidence("mug", (40.0, 50.0))], image_size=96)
    f = RoundTripFilter()
    assert f.check(t, "<spatial>The mug is right of gripper one and left of the second gripper.</spatial>").ok
    assert f.check(t, "<spatial>Gripper two is closed.</spatial>").ok
    assert not f.check(t, "<spatial>The mug is to my right.</spatial>").ok
