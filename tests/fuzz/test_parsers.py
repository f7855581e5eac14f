"""Fuzzing the text parsers we own: only the documented exceptions escape, and a malformed VLM answer never
yields coordinates (hypothesis strategies plus seeded mutations of real examples; benchmarks/reliability.py
runs 100,000 cases per parser)."""
from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _inputs import (
    CAPTION_NAMES,
    INSTRUCTIONS,
    VLM_ANSWERS,
    captions,
    caption_texts,
    check_caption,
    check_instruction,
    check_vlm,
    fuzz_inputs,
    instruction_texts,
    locator_objects,
    vlm_texts,
)
from talker_rl.captions import parse_spatial_caption
from talker_rl.tools import parse_instruction, parse_locator_answer

FUZZ = settings(max_examples=1000, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
NOT_STR = st.one_of(st.none(), st.integers(), st.floats(), st.binary(max_size=8), st.lists(st.text(max_size=3)))


# -- the VLM locator answer -----------------------------------------------------------------------
@settings(FUZZ, max_examples=700)
@given(vlm_texts(), st.integers(1, 300), st.integers(1, 300))
def test_vlm_answer_any_text(text, width, height):
    check_vlm(text, width, height)


def _valid(value, high):
    return (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
            and 0 <= value <= high)


@settings(FUZZ, max_examples=500)
@given(locator_objects(), st.sampled_from(["", "```json\n", "Answer: "]))
def test_vlm_coordinates_only_from_a_valid_answer(obj, before):
    """Against the dict itself: coordinates iff x, y in the image and confidence in [0, 1]."""
    answer = parse_locator_answer(before + json.dumps(obj), 96, 64)
    confidence_ok = _valid(obj.get("confidence"), 1.0)
    if confidence_ok and _valid(obj.get("x"), 95) and _valid(obj.get("y"), 63):
        assert answer.uv == (float(obj["x"]), float(obj["y"]))
        assert answer.confidence == float(obj["confidence"])
    else:
        assert answer.uv is None, (obj, answer)
        description = obj.get("description")
        if confidence_ok and isinstance(description, str) and description.strip():
            assert answer.description == description.strip()
        else:
            assert answer.abstained and answer.confidence == 0.0


def test_truncated_answers_never_yield_coordinates():
    valid = [a for a in VLM_ANSWERS if parse_locator_answer(a, 96, 64).uv is not None]
    assert len(valid) >= 5
    cases = 0
    for text in valid:
        end = text.index("}")
        for cut in range(end):  # every prefix that loses the closing brace
            assert parse_locator_answer(text[:cut], 96, 64).uv is None, text[:cut]
            cases += 1
    assert cases > 150


@settings(FUZZ, max_examples=100)
@given(NOT_STR)
def test_vlm_answer_not_a_str_is_a_type_error(value):
    with pytest.raises(TypeError, match="text must be a str"):
        parse_locator_answer(value, 96, 64)


@pytest.mark.parametrize("width", [0, -3, True, 1.5, "96", None])
def test_vlm_answer_bad_size_is_a_value_error(width):
    with pytest.raises(ValueError, match="width must be a positive integer"):
        parse_locator_answer('{"x": 1, "y": 1, "confidence": 1}', width, 64)


# -- parse_instruction --------------------------------------------------------------------------------
@settings(FUZZ, max_examples=1000)
@given(instruction_texts())
def test_instruction_any_text(text):
    check_instruction(text)


@settings(FUZZ, max_examples=100)
@given(NOT_STR)
def test_instruction_not_a_str_is_a_type_error(value):
    with pytest.raises(TypeError, match="text must be a str"):
        parse_instruction(value)


# -- parse_spatial_caption -------------------------------------------------------------------------------
@settings(FUZZ, max_examples=800)
@given(caption_texts(), st.lists(st.sampled_from(CAPTION_NAMES), max_size=3, unique=True), st.integers(1, 2))
def test_caption_any_text(text, names, arms):
    parsed = parse_spatial_caption(text, names=names, num_arms=arms)
    assert parsed.ok == (parsed.tags_ok and not parsed.errors)
    check_caption(text)


def test_caption_regressions_found_by_fuzzing():
    # a digit right after a closing quote was read as part of the quote's slot number: IndexError
    text = '<spatial>The mug is "near the edge"7 px; the gripper is at x="7"cated.</spatial>'
    parsed = parse_spatial_caption(text, names=["mug"])
    assert not parsed.ok
    # our slot marker typed in the caption itself
    assert parse_spatial_caption("<spatial>The mug §q3 is at (3, 4).</spatial>", names=["mug"]).claims[0].value == (
        3.0, 4.0)
    # a claim with no subject is not a well-formed caption (the paraphrase expander relies on .ok)
    parsed = parse_spatial_caption("<spatial>At x=69, y=5 with a relative depth of 0.97.</spatial>", names=["mug"])
    assert parsed.claims and not parsed.ok
    assert "position claim without a subject" in parsed.errors


def test_real_captions_still_parse_cleanly():
    pool = captions()
    assert len(pool) > 100
    clean = [text for text in pool if text.startswith("<spatial>") and text not in ("<spatial></spatial>",)]
    ok = sum(parse_spatial_caption(text, names=CAPTION_NAMES[:3]).ok for text in clean)
    assert ok / len(clean) > 0.8, ok


# -- seeded mutations of the real examples (fast: the benchmark's generator) -----------------------------
@pytest.mark.parametrize(
    ("pool", "check", "count"),
    [(VLM_ANSWERS, check_vlm, 3000), (INSTRUCTIONS, check_instruction, 2000), (None, check_caption, 2000)],
    ids=["vlm", "instruction", "caption"],
)
def test_seeded_mutations(pool, check, count):
    pool = captions() if pool is None else pool
    seen = 0
    for text in fuzz_inputs(pool, count, seed=12345):
        check(text)
        seen += 1
    assert seen == count
