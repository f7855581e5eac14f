"""Random evidence tuples for the caption tests (hypothesis strategies and a seeded sampler)."""
from __future__ import annotations

import random

from hypothesis import strategies as st

from talker_rl import schema
from talker_rl.captions import EvidenceTuple, GripperEvidence, ObjectEvidence

NAMES = ["white mug", "left plate", "red cube", "bowl", "ketchup bottle", "cream cheese", "drawer handle", "mug"]
DESCRIPTION = "left half of the table, near the edge"


@st.composite
def tuples(draw, *, max_objects: int = 3, arms: tuple[int, ...] = (1, 1, 2)):
    """A valid evidence tuple: visible or hidden grippers, detector / VLM / abstained objects."""
    height = draw(st.sampled_from([64, 96, 224]))
    width = draw(st.sampled_from([64, 96, 224]))
    u = st.floats(0, width - 1, allow_nan=False)
    v = st.floats(0, height - 1, allow_nan=False)
    depth = st.one_of(st.none(), st.floats(0, 1, allow_nan=False))
    num_arms = draw(st.sampled_from(arms))
    grippers = [
        GripperEvidence(
            draw(st.one_of(st.none(), st.tuples(u, v))) if draw(st.booleans()) else (draw(u), draw(v)),
            depth=draw(depth),
            open=draw(st.sampled_from([None, True, False])),
        )
        for _ in range(num_arms)
    ]
    names = draw(st.lists(st.sampled_from(NAMES), max_size=max_objects, unique=True))
    objects = []
    for name in names:
        source = draw(st.sampled_from([schema.SOURCE_NONE, schema.SOURCE_DETECTOR, schema.SOURCE_DETECTOR, schema.SOURCE_VLM]))
        uv = (draw(u), draw(v))
        description = None
        if source == schema.SOURCE_VLM and draw(st.booleans()):
            uv, description = None, DESCRIPTION
        distractors = ()
        if source == schema.SOURCE_DETECTOR:
            distractors = tuple(draw(st.lists(st.tuples(u, v), max_size=2)))
        objects.append(
            ObjectEvidence(
                name,
                uv if source != schema.SOURCE_NONE else None,
                depth=draw(depth),
                source=source,
                score=draw(st.floats(0, 1, allow_nan=False)),
                description=description,
                distractors=distractors,
            )
        )
    return EvidenceTuple.build(grippers=grippers, objects=objects, image_size=(height, width))


def random_tuple(rng: random.Random, *, max_objects: int = 3) -> EvidenceTuple:
    """The seeded, hypothesis-free twin of :func:`tuples` (for rate statistics)."""
    height, width = rng.choice([64, 96, 224]), rng.choice([64, 96, 224])

    def pixel():
        return (rng.uniform(0, width - 1), rng.uniform(0, height - 1))

    grippers = [
        GripperEvidence(pixel() if rng.random() < 0.85 else None, depth=rng.choice([None, rng.random()]),
                        open=rng.choice([None, True, False]))
        for _ in range(rng.choice([1, 1, 1, 2]))
    ]
    objects = []
    for name in rng.sample(NAMES, rng.randint(0, max_objects)):
        source = rng.choice([0, 1, 1, 2])
        uv, description = pixel(), None
        if source == 2 and rng.random() < 0.3:
            uv, description = None, DESCRIPTION
        distractors = tuple(pixel() for _ in range(rng.choice([0, 0, 1]))) if source == 1 else ()
        objects.append(ObjectEvidence(name, uv if source else None, depth=rng.choice([None, rng.random()]),
                                      source=source, score=rng.random(), description=description,
                                      distractors=distractors))
    return EvidenceTuple.build(grippers=grippers, objects=objects, image_size=(height, width))
