"""ObjectDetection, VLMLocator, ToolCascade and their oracle backends."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torchrl.envs import Compose, SerialEnv, TransformedEnv

from _battery import TransformBattery, point_env, raw_rollout, two_arm_env
from talker_rl import schema
from talker_rl.tools import Detection, LocatorAnswer, ScriptedVLM, SegmentationOracle
from talker_rl.tools._oracle import describe_position, match_objects
from talker_rl.transforms import InstructionParser, KeyframeGate, ObjectDetection, ToolCascade, VLMLocator
from talker_rl.schema import LOCATOR_TEXT_KEY, OBJECT_DESCRIPTIONS_KEY, OBJECTS_MATCHES_MASK_KEY, OBJECTS_MATCHES_UV_KEY

OBJ = schema.OBJECTS_UV_KEY, schema.OBJECTS_SCORE_KEY, schema.OBJECTS_SOURCE_KEY


def make_detection():
    return Compose(InstructionParser(max_objects=3), ObjectDetection(SegmentationOracle()))


def make_locator():
    return Compose(InstructionParser(max_objects=3), VLMLocator(ScriptedVLM(noise_px=1.0, describe_prob=0.3)))


def make_cascade():
    return Compose(
        KeyframeGate(period=2),
        InstructionParser(max_objects=3),
        ToolCascade(SegmentationOracle(min_visible=0.9), ScriptedVLM(), threshold=0.95),
    )


class TestObjectDetectionBattery(TransformBattery):
    make_transform = staticmethod(make_detection)
    out_keys = [*OBJ, OBJECTS_MATCHES_UV_KEY, schema.TOOL_CALLS_KEY]
    env_factory = staticmethod(two_arm_env)


class TestVLMLocatorBattery(TransformBattery):
    make_transform = staticmethod(make_locator)
    out_keys = [*OBJ, OBJECT_DESCRIPTIONS_KEY, LOCATOR_TEXT_KEY]
    noise_key = LOCATOR_TEXT_KEY


class TestToolCascadeBattery(TransformBattery):
    make_transform = staticmethod(make_cascade)
    out_keys = [*OBJ, LOCATOR_TEXT_KEY, schema.TOOL_CALLS_KEY]


def mask_centroid(seg, object_id):
    rows, cols = np.nonzero(np.asarray(seg) == int(object_id))
    return np.array([cols.mean(), rows.mean()])


def test_oracle_pixels_are_mask_centroids_on_multi_object_scene():
    data = raw_rollout(two_arm_env)
    out = make_detection()(data.clone())
    source = out["evidence", "objects", "source"]
    for t in range(data.shape[0]):
        seg = data["observation", "segmentation"][t, 0].numpy()
        for slot, object_id in enumerate(data["privileged", "object_ids"][t]):
            if source[t, slot] == schema.SOURCE_DETECTOR:
                expected = mask_centroid(seg, object_id)
                np.testing.assert_allclose(out["evidence", "objects", "uv"][t, slot].numpy(), expected, atol=1e-4)
            else:  # abstained: the object is unseen or mostly behind nearer instances; no pixel invented
                rows, cols = np.nonzero(seg == int(object_id))
                if rows.size:
                    depth = data["observation", "depth"][t, 0].numpy()
                    visible = SegmentationOracle._visible_fraction(seg, rows, cols, int(object_id), {"depth": depth})
                    assert visible < 0.2
                assert torch.isnan(out["evidence", "objects", "uv"][t, slot]).all()
    assert (source == schema.SOURCE_DETECTOR).float().mean() > 0.6
    assert out["evidence", "tool_calls"][:, 1].tolist() == [1] * data.shape[0]  # rows alone: own calls
    along_time = Compose(InstructionParser(max_objects=3), ObjectDetection(SegmentationOracle(), time_dim=0))
    assert along_time(data.clone())["evidence", "tool_calls"][:, 1].tolist() == list(range(1, data.shape[0] + 1))


def test_all_matches_are_kept():
    data = raw_rollout(two_arm_env)[0].clone()
    data.set("language_instruction", "pick up the cube")  # two cubes match the head noun
    out = make_detection()(data)
    assert out[OBJECTS_MATCHES_MASK_KEY][0].tolist()[:2] == [True, True]
    seg = data["observation", "segmentation"][0].numpy()
    ids = data["privileged", "object_ids"]
    found = out[OBJECTS_MATCHES_UV_KEY][0, :2].numpy()
    expected = np.stack([mask_centroid(seg, ids[0]), mask_centroid(seg, ids[2])])
    assert np.allclose(np.sort(found, 0), np.sort(expected, 0), atol=1e-4)


def test_match_objects_rules():
    names = ["white mug", "red mug", "plate", "cube"]
    assert match_objects("the white mug", names) == [0]
    assert match_objects("mug", names) == [0, 1]
    assert match_objects("red cube", names) == [3]
    assert match_objects("green mug", names) == []
    assert match_objects("plates", names) == [2]


def test_unknown_object_abstains_or_raises():
    seg = np.full((8, 8), -1)
    seg[2:4, 2:4] = 5
    context = {"segmentation": seg, "object_ids": [5], "object_names": ["cube"]}
    assert SegmentationOracle()(np.zeros((8, 8, 3), np.uint8), ["banana"], context) == [[]]
    with pytest.raises(KeyError, match="banana.*Available: \\['cube'\\]"):
        SegmentationOracle(on_unknown="raise")(np.zeros((8, 8, 3), np.uint8), ["banana"], context)


def test_oracle_score_is_stateless():
    # the score of a frame never depends on frames seen before (replay-buffer rows, branches)
    seg_small = np.full((10, 10), -1)
    seg_small[0:2, 0:2] = 5
    seg_big = np.full((10, 10), -1)
    seg_big[0:4, 0:4] = 5
    context = lambda seg: {"segmentation": seg, "object_ids": [5], "object_names": ["cube"]}
    image = np.zeros((10, 10, 3), np.uint8)
    fresh = SegmentationOracle()(image, ["cube"], context(seg_small))[0][0].score
    oracle = SegmentationOracle()
    oracle(image, ["cube"], context(seg_big))
    assert oracle(image, ["cube"], context(seg_small))[0][0].score == fresh == 1.0


def test_occluders_farther_than_the_object_do_not_count():
    seg = np.full((10, 10), -1)
    seg[2:6, 4:6] = 5  # the object, 8 px
    seg[2:6, 2:4] = 9  # another instance beside it
    depth = np.full((10, 10), 2.0)
    depth[2:6, 4:6] = 1.0
    context = {"segmentation": seg, "object_ids": [5], "object_names": ["cube"], "depth": depth}
    image = np.zeros((10, 10, 3), np.uint8)
    assert SegmentationOracle()(image, ["cube"], context)[0][0].score == 1.0  # 9 is behind: no occlusion
    depth[2:6, 2:4] = 0.5  # 9 in front of the object: half of the footprint hidden
    assert SegmentationOracle()(image, ["cube"], context)[0][0].score == pytest.approx(0.5)


def test_occlusion_lowers_score_and_abstains():
    oracle = SegmentationOracle(min_visible=0.5)
    image = np.zeros((10, 10, 3), np.uint8)
    seg = np.full((10, 10), -1)
    seg[0:4, 0:4] = 5  # 16 px unoccluded
    context = {"segmentation": seg, "object_ids": [5], "object_names": ["cube"]}
    assert oracle(image, ["cube"], context)[0][0].score == 1.0
    seg[0:4, 0:2] = 9  # half occluded
    assert oracle(image, ["cube"], context)[0][0].score == pytest.approx(0.5)
    seg[0:4, 0:3] = 9  # 1/4 visible: below min_visible
    assert oracle(image, ["cube"], context) == [[]]


def test_oracle_pixels_on_g1_tabletop():
    from talker_rl.envs import g1_tabletop

    env = TransformedEnv(g1_tabletop(image_size=64), make_detection())
    env.set_seed(0)
    td = env.reset()
    seg = td["observation", "segmentation"][0].numpy()
    for slot, object_id in enumerate(td["privileged", "object_ids"]):
        if td["evidence", "objects", "source"][slot] == schema.SOURCE_DETECTOR:
            np.testing.assert_allclose(
                td["evidence", "objects", "uv"][slot].numpy(), mask_centroid(seg, object_id), atol=2.0
            )
    assert (td["evidence", "objects", "source"] == schema.SOURCE_DETECTOR).sum() >= 2
    env.close()


@pytest.mark.slow
def test_oracle_pixels_on_robosuite_lift():
    from talker_rl.envs import RobosuiteEnv, project_points

    env = TransformedEnv(RobosuiteEnv("Lift", image_size=64), make_detection())
    env.set_seed(0)
    td = env.reset()
    seg = td["observation", "segmentation"][0].numpy()
    uv = td["evidence", "objects", "uv"][0].numpy()
    np.testing.assert_allclose(uv, mask_centroid(seg, td["privileged", "object_ids"][0]), atol=2.0)
    projected, _ = project_points(
        td["privileged", "object_pos"].numpy(),
        td["camera", "intrinsics"].double().numpy(),
        td["camera", "extrinsics"].double().numpy(),
    )
    assert np.linalg.norm(uv - projected[0]) < 2.0
    env.close()


class CountingDetector:
    """Fixed scores per query; counts calls."""

    def __init__(self, scores):
        self.scores = scores
        self.calls = 0

    def __call__(self, image, queries, context=None):
        self.calls += 1
        out = []
        for q in queries:
            score = self.scores.get(q)
            out.append([] if score is None else [Detection(uv=(10.0, 12.0), score=score)])
        return out


class CountingVLM:
    def __init__(self, answers):
        self.answers = answers
        self.asked = []

    def __call__(self, image, query, context=None):
        self.asked.append(query)
        return self.answers[query]


def test_cascade_calls_vlm_exactly_for_low_score_and_missed_slots():
    detector = CountingDetector({"red cube": 0.9, "white plate": 0.1})  # green cube: missed
    vlm = CountingVLM(
        {
            "white plate": LocatorAnswer(uv=(30.0, 20.0), confidence=0.7, raw_text='{"x": 30, "y": 20, "confidence": 0.7}'),
            "green cube": LocatorAnswer(description="lower left", confidence=0.4, raw_text="..."),
        }
    )
    env = TransformedEnv(
        two_arm_env(),
        Compose(KeyframeGate(period=3), InstructionParser(max_objects=4), ToolCascade(detector, vlm, threshold=0.5)),
    )
    env.set_seed(0)
    r = env.rollout(4, lambda td: td.set("action", torch.zeros(8).add_(-1.0)), break_when_any_done=False)
    keyframes = int(r["evidence", "keyframe"].sum()) + int(r["next", "evidence", "keyframe"][-1].sum())
    assert detector.calls == keyframes
    assert vlm.asked == ["white plate", "green cube"] * keyframes
    td = r["next"][-1]
    assert td["evidence", "objects", "source"].tolist() == [1, 2, 2, 0]
    assert td["evidence", "objects", "score"].tolist() == pytest.approx([0.9, 0.7, 0.4, 0.0])
    assert td["evidence", "objects", "uv"][1].tolist() == [30.0, 20.0]
    assert torch.isnan(td["evidence", "objects", "uv"][2:]).all()
    assert td.get(OBJECT_DESCRIPTIONS_KEY).tolist() == ["", "", "lower left", ""]
    assert td["evidence", "tool_calls"].tolist() == [0, keyframes, 2 * keyframes]
    assert (td["evidence", "tool_time"][1:] > 0).all()


def test_vlm_abstentions_never_give_coordinates():
    vlm = CountingVLM(
        {
            "red cube": LocatorAnswer(raw_text='{"x": 12, "y":'),  # truncated: abstained by the parser
            "white plate": LocatorAnswer(uv=(500.0, 3.0), confidence=0.9, raw_text='{"x": 500, "y": 3}'),
            "green cube": LocatorAnswer(uv=(5.0, 6.0), confidence=1.5, raw_text="ok"),
        }
    )
    data = raw_rollout(two_arm_env)[0].clone()
    out = Compose(InstructionParser(max_objects=3), VLMLocator(vlm))(data)
    assert out["evidence", "objects", "source"].tolist() == [0, 0, 2]
    assert torch.isnan(out["evidence", "objects", "uv"][:2]).all()
    assert out["evidence", "objects", "score"].tolist() == [0.0, 0.0, 1.0]  # confidence clipped
    assert out.get(LOCATOR_TEXT_KEY).tolist() == ['{"x": 12, "y":', '{"x": 500, "y": 3}', "ok"]


def test_vlm_backend_must_return_locator_answer():
    data = raw_rollout()[0].clone()
    with pytest.raises(TypeError, match="LocatorAnswer"):
        Compose(InstructionParser(), VLMLocator(lambda image, query, context: (1, 2)))(data)


def test_detector_wrong_length_raises():
    data = raw_rollout()[0].clone()
    with pytest.raises(ValueError, match="one\\s+\\(possibly empty\\) list per query"):
        Compose(InstructionParser(), ObjectDetection(lambda image, queries, context: []))(data)


def test_detector_drops_out_of_image_matches():
    data = raw_rollout()[0].clone()
    detector = lambda image, queries, context: [[Detection(uv=(-5.0, 3.0), score=0.9), Detection(uv=(4.0, 3.0), score=0.2)]]
    out = Compose(InstructionParser(max_objects=1), ObjectDetection(detector))(data)
    assert out["evidence", "objects", "uv"][0].tolist() == [4.0, 3.0]
    assert out["evidence", "objects", "score"].tolist() == pytest.approx([0.2])


def test_scripted_vlm_truth_noise_and_descriptions():
    data = raw_rollout()[0]
    context = {
        "object_names": ["red cube"],
        "object_pos": data["privileged", "object_pos"].numpy(),
        "intrinsics": data["camera", "intrinsics"].numpy(),
        "extrinsics": data["camera", "extrinsics"].numpy(),
    }
    image = np.zeros((48, 48, 3), np.uint8)
    exact = ScriptedVLM()(image, "red cube", context)
    x = context["intrinsics"] @ (context["extrinsics"][:3] @ np.append(context["object_pos"][0], 1.0))
    assert exact.uv == pytest.approx((x[0] / x[2], x[1] / x[2]), abs=1e-4)
    assert json.loads(exact.raw_text)["confidence"] == 0.8
    a = [ScriptedVLM(noise_px=3.0, seed=7)(image, "red cube", context).uv for _ in range(2)]
    assert a[0] == a[1]  # same seed, same answer
    noisy = ScriptedVLM(noise_px=3.0, seed=1)
    errors = np.array([np.subtract(noisy(image, "red cube", context).uv, exact.uv) for _ in range(300)])
    assert 2.0 < errors.std() < 4.0
    described = ScriptedVLM(describe_prob=1.0)(image, "red cube", context)
    assert described.uv is None and described.description == describe_position(*exact.uv, 48, 48)
    assert ScriptedVLM()(image, "banana", context).abstained


def test_locator_threshold_validation():
    with pytest.raises(ValueError, match="threshold"):
        VLMLocator(ScriptedVLM(), threshold=1.5)
    with pytest.raises(ValueError, match="threshold"):
        ToolCascade(SegmentationOracle(), ScriptedVLM(), threshold=-0.1)


def test_cascade_in_batched_env_counts_per_row():
    env = TransformedEnv(SerialEnv(2, point_env), make_cascade())
    env.set_seed(0)
    r = env.rollout(3, break_when_any_done=False)
    calls = r["next", "evidence", "tool_calls"][:, -1]
    keyframes = r["evidence", "keyframe"].sum((1, 2)) + r["next", "evidence", "keyframe"][:, -1, 0]
    assert calls[:, 1].tolist() == keyframes.tolist()
    env.close()
