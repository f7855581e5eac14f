"""Fuzz inputs for the text parsers we own: real examples, seeded mutators, hypothesis strategies, and
the property each parser must keep.

Shared by ``tests/fuzz`` (hypothesis, a few thousand cases per parser) and
``benchmarks/reliability.py`` (the seeded mutators, 100,000 cases per parser):

* the VLM locator answer parser (:func:`talker_rl.tools.parse_locator_answer`):
  never raises for a str, and yields coordinates only for a well-formed answer
  (checked against an independent oracle);
* :func:`talker_rl.tools.parse_instruction`: only ``ValueError`` for a str; a
  non-empty list of non-empty queries made of the instruction's words;
* :func:`talker_rl.captions.parse_spatial_caption`: never raises for a str;
  claims of the documented kinds, finite numbers.
"""
from __future__ import annotations

import json
import math
import random
import re

from hypothesis import strategies as st

from talker_rl.captions import parse_spatial_caption
from talker_rl.tools import parse_instruction, parse_locator_answer

# -- real examples -------------------------------------------------------------------------------
WIDTH, HEIGHT = 96, 64

VLM_ANSWERS = [
    '{"x": 12, "y": 30, "confidence": 0.8}',
    '{"x": 95, "y": 63, "confidence": 1}',
    '{"x": 0, "y": 0, "confidence": 0}',
    '{"x": 47.5, "y": 20.25, "confidence": 0.55}',
    '```json\n{"x": 40, "y": 22, "confidence": 0.9}\n```',
    'Sure! The red cube is here: {"x": 61, "y": 18, "confidence": 0.72}. Let me know if you need more.',
    '{"description": "left half of the table, near the edge", "confidence": 0.4}',
    '{"description": "behind the plate", "confidence": 0.3, "x": 400, "y": 10}',
    '```\n{"description": "not visible", "confidence": 0.1}\n```',
    '{"x": 12, "y": 300, "confidence": 0.8}',
    '{"x": "12", "y": "30", "confidence": 0.8}',
    '{"x": 12, "y": 30}',
    '{"x": 12, "y": 30, "confidence": 1.5}',
    '{"x": NaN, "y": 30, "confidence": 0.5}',
    '{"x": 12, "y": Infinity, "confidence": 0.5}',
    '{"x": true, "y": 1, "confidence": 0.5}',
    '[{"x": 12, "y": 30, "confidence": 0.8}]',
    '{"x": 12, "y": 30, "confidence": 0.8',
    "I cannot see the object.",
    "",
    '{"point": [12, 30], "confidence": 0.9}',
    '{"x": -1, "y": 5, "confidence": 0.9}',
    '{"x": 12, "y": 30, "confidence": null}',
    '{"a": {"x": 12, "y": 30, "confidence": 0.8}}',
]

INSTRUCTIONS = [
    "put the white mug on the left plate",
    "Place the white mug onto the left plate.",
    "pick up the white mug and place it on the left plate",
    "pick the white mug up, then put it on the left plate",
    "lift the red cube off the table",
    "stack the red block on top of the green block",
    "pick up the can and place it in the bin",
    "fit the square nut onto the square peg",
    "open the door",
    "wipe the table with the sponge",
    "lift the pot with both arms",
    "push the puck to the goal",
    "pick-and-place the puck onto the goal",
    "turn the faucet to the left",
    "unplug the peg from the socket",
    "place the mug under the coffee machine",
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate",
    "open the top drawer and put the bowl inside",
    "put both the alphabet soup and the tomato sauce in the basket",
    "turn on the stove and put the moka pot on it",
    "put the black bowl in the bottom drawer of the cabinet and close it",
    "put the white mug on the left plate and put the yellow and white mug on the right plate",
    "pick up the black bowl at the front and place it on the black bowl in the middle",
    "move the cup from the table to the shelf",
    "take the mug out of the microwave",
    "put the bottle of wine in the fridge",
    "Could you place the green apple beside the red bowl?",
    "frobnicate the widget",
    "stop",
    "go left",
    "",
]

CAPTIONS_FIXED = [
    "<spatial>The mug is 42 px to the right of and 44 px below the gripper; it is slightly nearer to the "
    "camera than the gripper.</spatial>",
    "<spatial>The gripper is at (128, 96), depth 0.71; the white mug is at (170, 140), depth 0.79.</spatial>",
    "<spatial>gripper: (x=128, y=96, depth=0.71, state=open); white mug: (x=170, y=140, depth=0.79)</spatial>",
    '<spatial>The white mug is "left half of the table, near the edge"; the gripper is open.</spatial>',
    "<spatial>The red cube could not be located.</spatial>",
    "<spatial></spatial>",
    "no tags at all",
]
CAPTION_NAMES = ["white mug", "left plate", "red cube", "mug"]

_CAPTIONS: list[str] | None = None


def captions() -> list[str]:
    """Real realiser output (the caption engine on seeded evidence tuples) plus hand-written captions."""
    global _CAPTIONS
    if _CAPTIONS is None:
        from talker_rl.captions import CaptionEngine, EvidenceTuple, GripperEvidence, ObjectEvidence

        rng = random.Random(0)
        engine = CaptionEngine(seed=0, pool_size=6)
        texts = list(CAPTIONS_FIXED)
        for _ in range(24):
            height, width = rng.choice([64, 96, 224]), rng.choice([64, 96, 224])

            def pixel():
                return (rng.uniform(0, width - 1), rng.uniform(0, height - 1))

            grippers = [GripperEvidence(pixel() if rng.random() < 0.85 else None, depth=rng.choice([None, rng.random()]),
                                        open=rng.choice([None, True, False])) for _ in range(rng.choice([1, 1, 2]))]
            objects = []
            for name in rng.sample(CAPTION_NAMES[:3], rng.randint(1, 3)):
                source = rng.choice([0, 1, 1, 2])
                uv, description = pixel(), None
                if source == 2 and rng.random() < 0.3:
                    uv, description = None, "left half of the table, near the edge"
                objects.append(ObjectEvidence(name, uv if source else None, depth=rng.choice([None, rng.random()]),
                                              source=source, score=rng.random(), description=description))
            t = EvidenceTuple.build(grippers=grippers, objects=objects, image_size=(height, width))
            texts.extend(engine.pool(t))
        _CAPTIONS = list(dict.fromkeys(texts))
    return _CAPTIONS


# -- seeded mutators (fast; the benchmark's 100,000 cases) -----------------------------------------
_PIECES = [
    "{", "}", "[", "]", '"', "'", ":", ",", ";", ".", " ", "\n", "\t", "\\", "\\u0000", "\x00", "é", "你", "\ufeff",
    "NaN", "-Infinity", "Infinity", "null", "true", "1e309", "-0", "1e-400", "99999999999999999999", "0x1F",
    "```", "```json", "<spatial>", "</spatial>", "<", ">", "§q0", "§", "px", "(", ")", "=", "x", "y", "depth",
    "confidence", "description", "the", "and", "it", "of", "between", "next to", "on top of", "gripper",
    "mug", "left", "right", "above", "below", "nearer", "farther", "42", "3.5", "-7", "1/2", "two",
]
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")
_WEIRD_NUMBERS = ["NaN", "Infinity", "-Infinity", "1e309", "-1", "-0.0", "1e-400", "96", "64", "95.0000001",
                  "63.99", '"7"', "true", "null", "[]", "{}", "1.0e2", "0.5e1", "12345678901234567890"]


def mutate(text: str, rng: random.Random, pool: list[str]) -> str:
    """One to four random edits of ``text``: cut, duplicate, insert, replace numbers, splice, truncate."""
    for _ in range(rng.randint(1, 4)):
        choice = rng.random()
        n = len(text)
        i, j = sorted((rng.randint(0, n), rng.randint(0, n)))
        if choice < 0.15:
            text = text[:i] + text[j:]  # delete a span
        elif choice < 0.25:
            text = text[:j] + text[i:j] + text[j:]  # duplicate a span
        elif choice < 0.45:
            text = text[:i] + rng.choice(_PIECES) + text[i:]  # insert a piece
        elif choice < 0.60:
            numbers = list(_NUMBER.finditer(text))
            if numbers:
                m = rng.choice(numbers)
                text = text[: m.start()] + rng.choice(_WEIRD_NUMBERS) + text[m.end():]
        elif choice < 0.70:
            other = rng.choice(pool)
            k = rng.randint(0, len(other))
            text = text[:i] + other[k:]  # splice two examples
        elif choice < 0.78:
            text = text[:i]  # truncate
        elif choice < 0.84:
            text = text.upper() if rng.random() < 0.5 else text.swapcase()
        elif choice < 0.92 and n:
            text = text[:i] + chr(rng.randint(0, 0x2FFF)) + text[i + 1:]  # replace a character
        else:
            words = text.split(" ")
            rng.shuffle(words)
            text = " ".join(words)
    return text


def fuzz_inputs(pool: list[str], count: int, seed: int):
    """``count`` inputs: the real examples, then seeded mutations of them (and random noise)."""
    rng = random.Random(seed)
    for index in range(count):
        if index < len(pool):
            yield pool[index]
        elif rng.random() < 0.05:
            yield "".join(rng.choice(_PIECES) for _ in range(rng.randint(0, 30)))
        else:
            yield mutate(rng.choice(pool), rng, pool)


# -- hypothesis strategies ---------------------------------------------------------------------------
_TEXT = st.text(st.characters(codec="utf-8"), max_size=200)


def _mutated(pool: list[str]):
    return st.builds(lambda text, seed: mutate(text, random.Random(seed), pool),
                     st.sampled_from(pool), st.integers(0, 2**32 - 1))


def _json_value():
    return st.one_of(
        st.integers(-10**20, 10**20),
        st.floats(allow_nan=True, allow_infinity=True),
        st.booleans(),
        st.none(),
        st.text(max_size=8),
        st.lists(st.integers(0, 100), max_size=2),
    )


@st.composite
def locator_objects(draw):
    """A JSON object like a locator answer, every field possibly missing or of a wrong type."""
    obj = {}
    for key in ("x", "y", "confidence", "description"):
        if draw(st.integers(0, 4)):
            if key == "description":
                obj[key] = draw(st.one_of(st.text(max_size=30), _json_value()))
            elif key == "confidence":
                obj[key] = draw(st.one_of(st.floats(-0.5, 1.5), _json_value()))
            else:
                obj[key] = draw(st.one_of(st.floats(-5, 100), st.integers(-5, 100), _json_value()))
    return obj


@st.composite
def wrapped_json(draw, obj):
    """``obj`` as JSON with code fences and prose around it (what VLMs say)."""
    text = json.dumps(obj)
    before = draw(st.sampled_from(["", "Answer: ", "```json\n", "```\n", "Sure!\n"]))
    after = draw(st.sampled_from(["", "\n```", ". Done.", " {not json}", ' {"x": 1, "y": 1, "confidence": 1}']))
    return before + text + after


def vlm_texts():
    """Any text, mutated real answers, and generated answers."""
    return st.one_of(_TEXT, _mutated(VLM_ANSWERS), locator_objects().flatmap(lambda o: wrapped_json(o)))


def instruction_texts():
    words = st.sampled_from(" ".join(INSTRUCTIONS).split() + ["it", "them", "and", "then", ",", "between", "of"])
    return st.one_of(_TEXT, _mutated([i for i in INSTRUCTIONS if i]),
                     st.lists(words, max_size=14).map(" ".join))


def caption_texts():
    pool = captions()
    return st.one_of(_TEXT, _mutated(pool), _TEXT.map(lambda body: f"<spatial>{body}</spatial>"))


# -- the properties ---------------------------------------------------------------------------------
def _number(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def expected_uv(text: str, width: int, height: int):
    """The oracle: coordinates only from the first JSON object of ``text`` with finite in-image x, y
    and a confidence in [0, 1]; ``None`` otherwise."""
    cleaned = re.sub(r"```[a-zA-Z0-9_-]*", " ", text)
    decoder = json.JSONDecoder()
    for start in [m.start() for m in re.finditer(r"\{", cleaned)]:
        try:
            obj, _ = decoder.raw_decode(cleaned, start)
        except (json.JSONDecodeError, RecursionError):
            continue
        if not isinstance(obj, dict):
            continue
        x, y, c = _number(obj.get("x")), _number(obj.get("y")), _number(obj.get("confidence"))
        if c is None or not 0 <= c <= 1:
            return None
        if x is not None and y is not None and 0 <= x <= width - 1 and 0 <= y <= height - 1:
            return (x, y)
        return None
    return None


def check_vlm(text: str, width: int = WIDTH, height: int = HEIGHT) -> None:
    """``parse_locator_answer`` keeps its contract on ``text`` (raises AssertionError otherwise)."""
    answer = parse_locator_answer(text, width, height)
    assert answer.raw_text == text
    assert 0.0 <= answer.confidence <= 1.0 and math.isfinite(answer.confidence)
    assert answer.uv is None or answer.description is None
    if answer.uv is not None:
        u, v = answer.uv
        assert math.isfinite(u) and math.isfinite(v) and 0 <= u <= width - 1 and 0 <= v <= height - 1, answer
    assert answer.uv == expected_uv(text, width, height), (text, answer)
    if answer.description is not None:
        assert answer.description.strip() == answer.description and answer.description
    if answer.abstained:
        assert answer.confidence == 0.0


def check_instruction(text: str) -> None:
    """``parse_instruction`` raises only ValueError (with the text in the message) or returns queries."""
    try:
        queries = parse_instruction(text)
    except ValueError as error:
        assert "parse_instruction" in str(error)
        return
    assert isinstance(queries, list) and queries
    assert len(set(queries)) == len(queries)
    # the parser's own normalisation (lower case, hyphens as spaces, only [a-z0-9',;. ] kept)
    normal = re.sub(r"[^a-z0-9',;. ]+", " ", text.lower().replace("’", "'").replace("-", " "))
    pieces = re.split(r"[\s,;]+", normal)  # clauses split at commas and semicolons
    words = set(pieces) | {w.strip(".") for w in pieces} | set(re.split(r"[\s,;.]+", normal))
    for query in queries:
        assert isinstance(query, str) and query.strip() == query and query
        assert set(query.split()) <= words | {"pick", "and", "place"}, (text, query)


_CLAIM_KINDS = {"position", "region", "depth", "depth_diff", "direction", "align", "depth_order", "same_depth",
                "hint", "grip", "unlocated", "proximity", "quote"}


def check_caption(text: str, names=CAPTION_NAMES[:3]) -> None:
    """``parse_spatial_caption`` never raises for a str; its claims are well-formed."""
    parsed = parse_spatial_caption(text, names=list(names))
    assert isinstance(parsed.tags_ok, bool) and all(isinstance(e, str) for e in parsed.errors)
    if not parsed.tags_ok:
        assert not parsed.ok
    for claim in parsed.claims:
        assert claim.kind in _CLAIM_KINDS, claim
        # a claim without a subject is never part of a well-formed parse
        assert (isinstance(claim.subject, str) and claim.subject) or not parsed.ok, (text, claim)
        for value in (claim.value if isinstance(claim.value, tuple) else (claim.value,)):
            if isinstance(value, float):
                assert math.isfinite(value), (text, claim)
