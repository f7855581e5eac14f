"""EvidenceTuple: reading a step's TensorDict, validation and documented abstentions."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from talker_rl import schema
from talker_rl.captions import CaptionEngine, EvidenceTuple, GripperEvidence


def step(overrides: dict | None = None):
    data = {
        schema.IMAGE_KEY: torch.zeros(3, 64, 96, dtype=torch.uint8),
        schema.GRIPPER_UV_KEY: torch.tensor([[30.0, 20.0]]),
        schema.GRIPPER_VISIBLE_KEY: torch.tensor([True]),
        schema.GRIPPER_DEPTH_KEY: torch.tensor([0.6]),
        schema.GRIPPER_OPEN_KEY: torch.tensor([False]),
        schema.OBJECTS_UV_KEY: torch.tensor([[50.0, 40.0], [float("nan"), float("nan")], [0.0, 0.0]]),
        schema.OBJECTS_DEPTH_KEY: torch.tensor([0.4, float("nan"), 0.0]),
        schema.OBJECTS_SCORE_KEY: torch.tensor([0.9, 0.0, 0.0]),
        schema.OBJECTS_SOURCE_KEY: torch.tensor([1, 0, 0]),
        schema.OBJECTS_MASK_KEY: torch.tensor([True, True, False]),
    }
    data.update(overrides or {})
    td = TensorDict(data, batch_size=[])
    td.set("object_queries", NonTensorStack("white mug", "plate", ""))
    td.set(schema.OBJECT_NAMES_KEY, NonTensorStack("cube", "disc", ""))
    return td


def test_from_tensordict_reads_every_field():
    t = EvidenceTuple.from_tensordict(step())
    assert t.image_size == (64, 96)
    assert t.grippers == (GripperEvidence((30.0, 20.0), depth=pytest.approx(0.6), open=False),)
    mug, plate = t.objects
    assert (mug.name, mug.uv, round(mug.depth, 3), mug.source, round(mug.score, 3)) == ("white mug", (50.0, 40.0), 0.4, 1, 0.9)
    assert (plate.name, plate.uv, plate.depth, plate.source) == ("plate", None, None, schema.SOURCE_NONE)


def test_names_fall_back_to_object_names_and_image_size_to_intrinsics():
    td = step()
    del td["object_queries"]
    del td[schema.IMAGE_KEY]
    K = torch.tensor([[50.0, 0, 47.5], [0, 50.0, 31.5], [0, 0, 1]])
    td.set(schema.INTRINSICS_KEY, K)
    t = EvidenceTuple.from_tensordict(td)
    assert [o.name for o in t.objects] == ["cube", "disc"] and t.image_size == (64, 96)
    del td[schema.INTRINSICS_KEY]
    with pytest.raises(ValueError, match=r"cannot tell the image size.*image_size=\(height, width\)"):
        EvidenceTuple.from_tensordict(td)
    assert EvidenceTuple.from_tensordict(td, image_size=(64, 96)).image_size == (64, 96)


def test_matches_become_distractors_and_descriptions_are_read():
    td = step()
    td.set(("evidence", "objects", "matches_uv"), torch.tensor(
        [[[50.0, 40.0], [10.0, 12.0]], [[math.nan] * 2] * 2, [[math.nan] * 2] * 2]))
    td.set(("evidence", "objects", "matches_mask"), torch.tensor([[True, True], [False, False], [False, False]]))
    td.set(schema.OBJECTS_SOURCE_KEY, torch.tensor([1, 2, 0]))
    td.set("object_descriptions", NonTensorStack("", "near the back edge", ""))
    t = EvidenceTuple.from_tensordict(td)
    assert t.objects[0].distractors == ((10.0, 12.0),)
    assert (t.objects[1].uv, t.objects[1].description, t.objects[1].source) == (None, "near the back edge", 2)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({schema.OBJECTS_UV_KEY: torch.tensor([[float("nan"), 3.0], [0.0, 0.0], [0.0, 0.0]])}, r"object 0 \('white mug'\): pixel \(nan, 3.0\) is NaN or outside the 96x64 image"),
        ({schema.OBJECTS_UV_KEY: torch.tensor([[120.0, 3.0], [0.0, 0.0], [0.0, 0.0]])}, r"pixel \(120.0, 3.0\) is NaN or outside"),
        ({schema.GRIPPER_UV_KEY: torch.tensor([[30.0, 64.0]])}, r"gripper 0: visible gripper pixel \(30.0, 64.0\)"),
        ({schema.OBJECTS_DEPTH_KEY: torch.tensor([1.5, 0.0, 0.0])}, r"depth 1.5 is outside \[0, 1\]"),
        ({schema.OBJECTS_SCORE_KEY: torch.tensor([-0.1, 0.0, 0.0])}, r"score -0.1\d* is outside \[0, 1\]"),
    ],
)
def test_invalid_evidence_raises_or_abstains(overrides, match):
    td = step(overrides)
    with pytest.raises(ValueError, match=match + r".*invalid='abstain'"):
        EvidenceTuple.from_tensordict(td)
    t = EvidenceTuple.from_tensordict(td, invalid="abstain")
    assert t.abstentions and t.abstentions[0][0] in ("object 0 ('white mug')", "gripper 0")
    # the abstained entity gets no position in any caption
    for text in CaptionEngine(invalid="abstain").pool(td):
        assert "(nan" not in text and "120" not in text


def test_unknown_source_code_always_raises():
    td = step({schema.OBJECTS_SOURCE_KEY: torch.tensor([7, 0, 0])})
    for invalid in ("raise", "abstain"):
        with pytest.raises(ValueError, match=r"unknown source code 7\. Known codes: 0 .* 1 .* 2"):
            EvidenceTuple.from_tensordict(td, invalid=invalid)


def test_empty_object_list_describes_the_gripper_only():
    td = step({schema.OBJECTS_MASK_KEY: torch.tensor([False, False, False])})
    t = EvidenceTuple.from_tensordict(td)
    assert t.objects == ()
    pool = CaptionEngine().pool(t)
    assert len(pool) >= 20 and all("gripper" in c or "I am" in c or "end effector" in c for c in pool)
    empty = EvidenceTuple.build(grippers=[GripperEvidence((1.0, 1.0))], objects=[], image_size=8)
    assert empty.objects == ()


def test_shape_and_batch_errors():
    with pytest.raises(ValueError, match=r"takes one step \(batch_size \[\]\), got batch_size \(2,\)"):
        EvidenceTuple.from_tensordict(torch.stack([step(), step()]))
    td = step()
    del td[schema.GRIPPER_UV_KEY]
    with pytest.raises(KeyError, match="Run GripperProjection first"):
        EvidenceTuple.from_tensordict(td)
    td = step()
    td.set("object_queries", NonTensorStack("white mug", "plate"))
    with pytest.raises(ValueError, match=r"object names \(2: \['white mug', 'plate'\]\) do not match the 3 object slots"):
        EvidenceTuple.from_tensordict(td)
    with pytest.raises(ValueError, match="at least one GripperEvidence"):
        EvidenceTuple.build(grippers=[], objects=[], image_size=8)
    with pytest.raises(ValueError, match=r"image_size must be positive"):
        EvidenceTuple.build(grippers=[GripperEvidence(None)], objects=[], image_size=(0, 8))


def test_fingerprint_is_stable_and_distinguishes_tuples():
    a = EvidenceTuple.from_tensordict(step())
    b = EvidenceTuple.from_tensordict(step())
    c = EvidenceTuple.from_tensordict(step({schema.GRIPPER_DEPTH_KEY: torch.tensor([0.61])}))
    assert a.fingerprint == b.fingerprint != c.fingerprint
    assert a.region((0.0, 63.0)) == (-1, 1) and a.region((47.5, 31.5)) == (0, 0)
