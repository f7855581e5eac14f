"""RedirectTarget: battery, the redirected caption, its place in build_evidence, bad input."""
from __future__ import annotations

import pytest
from tensordict import NonTensorStack, TensorDict
from torchrl.envs import Compose, TransformedEnv

from _battery import TransformBattery, two_arm_env
from talker_rl import schema
from talker_rl.data import EvidenceConfig, build_evidence
from talker_rl.schema import OBJECT_QUERIES_KEY
from talker_rl.transforms import InstructionParser, RedirectTarget


def make_redirect():
    return Compose(InstructionParser(max_objects=3), RedirectTarget(2))


class TestRedirectTargetBattery(TransformBattery):
    make_transform = staticmethod(make_redirect)
    out_keys = [OBJECT_QUERIES_KEY]
    model_key = schema.OBJECTS_MASK_KEY
    env_factory = staticmethod(two_arm_env)


def _td(instruction: str, names: list[str]) -> TensorDict:
    return TensorDict({"language_instruction": NonTensorStack(instruction), "object_names": NonTensorStack(names)},
                      batch_size=[1])


def test_the_target_query_becomes_the_slot_object_and_a_queried_one_swaps():
    names = ["red cube", "white plate", "green cube"]
    parsed = InstructionParser(max_objects=2)(_td("put the red cube on the white plate", names))
    assert RedirectTarget(2)(parsed.clone()).get(OBJECT_QUERIES_KEY).tolist() == [["green cube", "white plate"]]
    # the plate is queried in slot 1: the cube takes its place (no name twice)
    assert RedirectTarget(1)(parsed.clone()).get(OBJECT_QUERIES_KEY).tolist() == [["white plate", "red cube"]]


def test_build_evidence_locates_the_other_object_as_the_target():
    """In the two-arm scene the evidence's slot 0 is then the green cube's pixel, and the caption names it."""
    plain = TransformedEnv(two_arm_env(), build_evidence(EvidenceConfig(single_template=True)))
    lied = TransformedEnv(two_arm_env(), build_evidence(EvidenceConfig(single_template=True, redirect_target=2)))
    plain.set_seed(3), lied.set_seed(3)
    a, b = plain.reset(), lied.reset()
    assert a.get(OBJECT_QUERIES_KEY).tolist()[:3] == ["red cube", "white plate", "green cube"]
    assert b.get(OBJECT_QUERIES_KEY).tolist()[:3] == ["green cube", "white plate", "red cube"]
    uv_a, uv_b = a.get(schema.OBJECTS_UV_KEY), b.get(schema.OBJECTS_UV_KEY)
    assert uv_b[0].tolist() == uv_a[2].tolist() and uv_b[2].tolist() == uv_a[0].tolist()
    assert uv_b[1].tolist() == uv_a[1].tolist()  # the plate as before
    caption = b.get(schema.CAPTION_KEY).data
    assert caption.index("green cube") < caption.index("red cube"), caption  # described first, as the target
    plain_caption = a.get(schema.CAPTION_KEY).data
    green = plain_caption[plain_caption.index("green cube:"):].split(")")[0]
    assert green in caption  # at the pixel and depth the plain evidence measured for it
    # what the policy is told is unchanged
    assert a.get(schema.INSTRUCTION_KEY).data == b.get(schema.INSTRUCTION_KEY).data
    # along a rollout: the parser carries the previous step's (redirected) queries, redirected again alike
    rollout = lied.rollout(4, break_when_any_done=False)
    for queries in rollout.get(("next", OBJECT_QUERIES_KEY)).tolist():
        assert queries[:3] == ["green cube", "white plate", "red cube"]
    redirected = RedirectTarget(2)(b.clone()).get(OBJECT_QUERIES_KEY).tolist()
    assert redirected == b.get(OBJECT_QUERIES_KEY).tolist()  # idempotent
    names = [type(t).__name__ for t in build_evidence(EvidenceConfig(redirect_target=2))]
    assert names[names.index("InstructionParser") + 1] == "RedirectTarget"
    assert "RedirectTarget" not in [type(t).__name__ for t in build_evidence(EvidenceConfig())]


def test_bad_input():
    with pytest.raises(TypeError, match=r"slot must be an int .*got str \('2'\)"):
        RedirectTarget("2")
    with pytest.raises(ValueError, match=r"slot must be >= 1 .*got 0"):
        RedirectTarget(0)
    parsed = InstructionParser(max_objects=2)(_td("lift the red cube", ["red cube"]))
    with pytest.raises(ValueError, match=r"row 0 has no object in slot 3 \(its objects: \['red cube'\]\)\. Its scene "
                                         r"holds the named object only"):
        RedirectTarget(3)(parsed)
    two = InstructionParser(max_objects=2)(_td("lift the red cube", ["red cube", "plate"]))
    with pytest.raises(ValueError, match=r"no object in slot 2 .*Pass a slot in \[1, 1\]"):
        RedirectTarget(2)(two)
    with pytest.raises(KeyError, match=r"RedirectTarget: required key 'object_queries'"):
        RedirectTarget(1)(_td("lift the red cube", ["red cube", "plate"]))
    with pytest.raises(ValueError, match=r"redirect_target must be an int >= 0 .*got -1"):
        EvidenceConfig(redirect_target=-1)
