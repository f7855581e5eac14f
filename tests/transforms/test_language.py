"""InstructionParser: battery, slot values, batched instructions, bad input."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from _battery import TransformBattery, two_arm_env
from talker_rl import schema
from talker_rl.transforms import InstructionParser
from talker_rl.schema import OBJECT_QUERIES_KEY


def make_parser():
    return InstructionParser(max_objects=3)


class TestInstructionParserBattery(TransformBattery):
    make_transform = staticmethod(make_parser)
    out_keys = [OBJECT_QUERIES_KEY, schema.OBJECTS_MASK_KEY]
    model_key = schema.OBJECTS_MASK_KEY


class TestInstructionParserTwoArms(TransformBattery):
    make_transform = staticmethod(make_parser)
    out_keys = [OBJECT_QUERIES_KEY, schema.OBJECTS_MASK_KEY]
    model_key = schema.OBJECTS_MASK_KEY
    env_factory = staticmethod(two_arm_env)


def _td(*texts):
    td = TensorDict({}, batch_size=[len(texts)])
    from tensordict import NonTensorStack

    td.set("language_instruction", NonTensorStack.from_list(list(texts)))
    return td


def test_slots_in_evidence_order_and_padding():
    td = _td("put the red cube on the white plate next to the green cube", "lift the cube")
    out = InstructionParser(max_objects=4)(td)
    assert out.get(OBJECT_QUERIES_KEY).tolist() == [
        ["red cube", "white plate", "green cube", ""],
        ["cube", "", "", ""],
    ]
    assert out[schema.OBJECTS_MASK_KEY].tolist() == [[True, True, True, False], [True, False, False, False]]


def test_truncates_to_max_objects_keeping_the_target():
    out = InstructionParser(max_objects=1)(_td("put the bowl between the plate and the mug"))
    assert out.get(OBJECT_QUERIES_KEY).tolist() == [["bowl"]]


def test_unparseable_raises_or_is_empty():
    with pytest.raises(ValueError, match="'stop'"):
        InstructionParser()(_td("stop"))
    out = InstructionParser(max_objects=2, on_error="empty")(_td("", "lift the cube"))
    assert out.get(OBJECT_QUERIES_KEY).tolist() == [["", ""], ["cube", ""]]
    assert not out[schema.OBJECTS_MASK_KEY][0].any()


def test_missing_instruction_and_bad_options():
    with pytest.raises(KeyError, match="InstructionParser.*language_instruction"):
        InstructionParser()(TensorDict({"x": torch.zeros(1)}))
    with pytest.raises(ValueError, match="max_objects"):
        InstructionParser(max_objects=0)
    with pytest.raises(ValueError, match="on_error"):
        InstructionParser(on_error="ignore")
