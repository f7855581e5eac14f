"""The transformers backends of talker_rl.tools on tiny random-weight checkpoints (no network)."""
from __future__ import annotations

import math
import socket
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from talker_rl.tools._hf_depth import _has_transformers  # imports no transformers

pytestmark = pytest.mark.skipif(not _has_transformers, reason="needs the [hf] extra (transformers)")

torch = pytest.importorskip("torch")

from talker_rl.tools import Detection, LocatorAnswer  # noqa: E402
from talker_rl.tools._hf_detection import (  # noqa: E402
    GroundingDINODetector,
    OWLv2Detector,
    _assign_boxes_to_queries,
    _edge_boxes_to_detections,
    _owlv2_boxes_to_image,
    _phrase_spans,
)
from talker_rl.tools._hf_depth import TransformersDepth, _normalise_near_one  # noqa: E402
from talker_rl.tools._hf_vlm import (  # noqa: E402
    LOCATOR_PROMPT,
    LocatorPrompt,
    TransformersVLMLocator,
    parse_locator_answer,
)
from talker_rl.testing._tiny_models import (  # noqa: E402
    make_tiny_depth_anything,
    make_tiny_grounding_dino,
    make_tiny_owlv2,
    make_tiny_qwen2_5_vl,
)

H, W = 60, 90  # non-square on purpose: exercises every resize / pad mapping


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    """No test may reach the network: hub offline mode, and any socket connection fails."""
    import huggingface_hub.constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)

    def refuse(self, address, *args, **kwargs):
        raise AssertionError(f"test tried to open a network connection to {address!r}")

    monkeypatch.setattr(socket.socket, "connect", refuse)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The four tiny checkpoints, built once per module."""
    root = tmp_path_factory.mktemp("tiny_models")
    return SimpleNamespace(
        depth=make_tiny_depth_anything(root / "depth"),
        gdino=make_tiny_grounding_dino(root / "gdino"),
        owl=make_tiny_owlv2(root / "owl"),
        qwen=make_tiny_qwen2_5_vl(root / "qwen"),
    )


@pytest.fixture(scope="module")
def image():
    return np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)


class _FixedOutput(torch.nn.Module):
    """Stands in for a detector's network: returns fixed logits and boxes, records its inputs."""

    def __init__(self, logits, pred_boxes):
        super().__init__()
        self.logits = torch.as_tensor(logits, dtype=torch.float32)
        self.pred_boxes = torch.as_tensor(pred_boxes, dtype=torch.float32)
        self.dtype = torch.float32
        self.seen = None

    def forward(self, **inputs):
        self.seen = inputs
        return SimpleNamespace(logits=self.logits.clone(), pred_boxes=self.pred_boxes.clone())


def _check_detections(per_query, n_queries):
    assert isinstance(per_query, list) and len(per_query) == n_queries
    for dets in per_query:
        assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
        for d in dets:
            assert isinstance(d, Detection)
            assert 0.0 <= d.score <= 1.0
            assert 0.0 <= d.uv[0] <= W - 1 and 0.0 <= d.uv[1] <= H - 1
            u0, v0, u1, v1 = d.box
            assert -0.5 <= u0 <= u1 <= W - 0.5 and -0.5 <= v0 <= v1 <= H - 0.5


# ----------------------------------------------------------------------------- depth


def test_depth_end_to_end(tiny, image):
    depth = TransformersDepth(tiny.depth)
    out = depth(image)
    assert out.dtype == np.float32 and out.shape == (H, W)
    assert out.min() == pytest.approx(0.0, abs=1e-6) and out.max() == pytest.approx(1.0, abs=1e-6)
    assert depth.output_kind == "disparity"  # Depth-Anything relative: larger = nearer
    np.testing.assert_array_equal(depth(image), out)  # deterministic


def test_depth_normalisation_near_is_one(tiny, image, monkeypatch):
    """A hand-made disparity ramp (larger on the right = nearer) comes back as 1 on the right."""
    depth = TransformersDepth(tiny.depth)
    ramp = torch.linspace(0.0, 5.0, 84).repeat(56, 1)[None]  # the model's 56 x 84 output grid
    monkeypatch.setattr(depth, "model", _DepthStub(ramp))
    out = depth(image)
    assert out.shape == (H, W)
    assert out[:, -1].mean() > 0.99 and out[:, 0].mean() < 0.01
    assert np.all(np.diff(out[H // 2]) >= -1e-6)  # monotone left to right
    depth.output_kind = "depth"  # metric reading: larger = farther, so the right is now far
    flipped = depth(image)
    np.testing.assert_allclose(flipped, 1.0 - out, atol=1e-6)


class _DepthStub(torch.nn.Module):
    def __init__(self, prediction):
        super().__init__()
        self.prediction = prediction
        self.dtype = torch.float32

    def forward(self, pixel_values):
        return SimpleNamespace(predicted_depth=self.prediction.clone())


def test_normalise_near_one_table():
    p = np.array([[1.0, 3.0], [2.0, 5.0]], dtype=np.float32)
    np.testing.assert_allclose(_normalise_near_one(p, kind="disparity"), [[0.0, 0.5], [0.25, 1.0]])
    np.testing.assert_allclose(_normalise_near_one(p, kind="depth"), [[1.0, 0.5], [0.75, 0.0]])
    np.testing.assert_array_equal(_normalise_near_one(np.full((2, 3), 7.0), kind="disparity"), 0.5)
    with pytest.raises(RuntimeError, match="non-finite"):
        _normalise_near_one(np.array([[1.0, np.nan]]), kind="disparity")


def test_depth_bad_options(tiny):
    with pytest.raises(ValueError, match="output_kind"):
        TransformersDepth(tiny.depth, output_kind="inverse")


# ----------------------------------------------------------------------------- GroundingDINO


def test_grounding_dino_end_to_end(tiny, image):
    det = GroundingDINODetector(tiny.gdino, box_threshold=0.0, text_threshold=0.0)
    out = det(image, ["Red cube", "blue plate"])
    _check_detections(out, 2)
    assert sum(len(d) for d in out) > 0  # thresholds at 0: the random model's boxes are kept
    # Same query up to case/spacing: asked once, the same list for both; an empty call: empty list.
    again = det(image, ["red  cube", "RED CUBE"])
    assert again[0] == again[1] == det(image, ["red cube"])[0]
    assert det(image, []) == []


def test_grounding_dino_prompt_and_spans(tiny):
    det = GroundingDINODetector(tiny.gdino)
    queries = [det._normalise(q) for q in ["The Red cube.", "left plate?"]]
    assert queries == ["the red cube", "left plate"]
    prompt = det.format_prompt(queries)
    assert prompt == "the red cube. left plate."
    ids = det.processor.tokenizer(prompt)["input_ids"]
    spans = _phrase_spans(ids, det._separator_ids, det._special_ids)
    tokens = det.processor.tokenizer.convert_ids_to_tokens(ids)
    assert [[tokens[i] for i in s] for s in spans] == [["the", "red", "cube"], ["left", "plate"]]


def test_assign_boxes_to_queries_table():
    probs = np.array(
        [
            [0.0, 0.9, 0.2, 0.0, 0.1, 0.1],  # best on query 0's tokens
            [0.0, 0.1, 0.1, 0.0, 0.3, 0.8],  # best on query 1
            [0.0, 0.1, 0.2, 0.0, 0.1, 0.2],  # nothing above text_threshold
            [0.0, 0.6, 0.0, 0.0, 0.6, 0.0],  # a tie: the first query
        ]
    )
    spans = [[1, 2], [4, 5]]
    got = _assign_boxes_to_queries(probs, spans, text_threshold=0.25)
    assert got == [(0, 0.9), (1, 0.8), None, (0, 0.6)]


def test_grounding_dino_maps_boxes_to_their_query(tiny, image, monkeypatch):
    """A box lit on the tokens of the second phrase lands in the second query's list, scaled to pixels."""
    det = GroundingDINODetector(tiny.gdino, box_threshold=0.3, text_threshold=0.25)
    # prompt "red cube. blue plate." -> [CLS] red cube . blue plate . [SEP]
    logits = torch.full((1, 3, 256), -10.0)
    logits[0, 0, 4:6] = 3.0  # box 0 -> "blue plate"
    logits[0, 1, 1:3] = 1.0  # box 1 -> "red cube"
    logits[0, 2, 1:3] = -3.0  # box 2 -> below box_threshold everywhere
    boxes = torch.tensor([[[0.5, 0.5, 0.2, 0.2], [0.25, 0.75, 0.1, 0.1], [0.5, 0.5, 1.0, 1.0]]])
    monkeypatch.setattr(det, "model", _FixedOutput(logits, boxes))
    red, blue = det(image, ["red cube", "blue plate"])
    s0, s1 = 1 / (1 + math.exp(-3.0)), 1 / (1 + math.exp(-1.0))
    assert len(blue) == 1 and len(red) == 1
    assert blue[0].score == pytest.approx(s0, abs=1e-6) and red[0].score == pytest.approx(s1, abs=1e-6)
    # box 0: centre (0.5 W, 0.5 H) in edge coordinates -> minus half a pixel
    assert blue[0].uv == pytest.approx((0.5 * W - 0.5, 0.5 * H - 0.5), abs=1e-4)
    assert blue[0].box == pytest.approx((0.4 * W - 0.5, 0.4 * H - 0.5, 0.6 * W - 0.5, 0.6 * H - 0.5), abs=1e-4)
    assert red[0].uv == pytest.approx((0.25 * W - 0.5, 0.75 * H - 0.5), abs=1e-4)


def test_grounding_dino_too_many_queries(tiny, image):
    det = GroundingDINODetector(tiny.gdino)
    with pytest.raises(ValueError, match="max_text_len"):
        det(image, [f"object {i}" for i in range(100)])


# ----------------------------------------------------------------------------- OWLv2


def test_owlv2_end_to_end(tiny, image):
    det = OWLv2Detector(tiny.owl, threshold=0.0)
    out = det(image, ["red cube", "blue plate"])
    _check_detections(out, 2)
    assert sum(len(d) for d in out) > 0


def test_owlv2_box_mapping_by_hand():
    """Normalised boxes of the padded square scale by max(H, W) = 90 in both axes, not by (W, H)."""
    got = _owlv2_boxes_to_image(np.array([[0.4, 0.2, 0.6, 0.3]]), height=H, width=W)
    np.testing.assert_allclose(got, [[36.0, 18.0, 54.0, 27.0]])
    tall = _owlv2_boxes_to_image(np.array([[0.1, 0.5, 0.2, 1.0]]), height=90, width=30)
    np.testing.assert_allclose(tall, [[9.0, 45.0, 18.0, 90.0]])


def test_owlv2_boxes_on_non_square_image(tiny, image, monkeypatch):
    """End to end through the real processor: the padded-square mapping, padding boxes dropped."""
    det = OWLv2Detector(tiny.owl, threshold=0.5)
    logits = torch.tensor([[[4.0, -4.0], [4.0, -4.0], [-4.0, 3.0], [-4.0, -4.0]]])
    boxes = torch.tensor(
        [
            [
                [0.5, 0.25, 0.2, 0.1],  # query 0, inside the image
                [0.5, 0.80, 0.2, 0.1],  # query 0, centre at y = 72 px > H: in the padding
                [0.9, 0.50, 0.2, 0.2],  # query 1, inside
                [0.1, 0.10, 0.1, 0.1],  # below threshold
            ]
        ]
    )
    monkeypatch.setattr(det, "model", _FixedOutput(logits, boxes))
    cube, plate = det(image, ["red cube", "blue plate"])
    assert det.model.seen["pixel_values"].shape[-2:] == (64, 64)  # padded to a square, resized
    assert len(cube) == 1 and len(plate) == 1
    # (cx, cy, w, h) = (0.5, 0.25, 0.2, 0.1) * 90 -> (36, 18, 54, 27) edges -> -0.5 px
    assert cube[0].box == pytest.approx((35.5, 17.5, 53.5, 26.5), abs=1e-4)
    assert cube[0].uv == pytest.approx((44.5, 22.0), abs=1e-4)  # naive (W, H) scaling: v = 14.5
    assert cube[0].score == pytest.approx(1 / (1 + math.exp(-4.0)), abs=1e-6)
    # (0.8, 0.4, 1.0, 0.6) * 90 = (72, 36, 90, 54): x1 = 90 is the right edge, clipped to W - 0.5
    assert plate[0].box == pytest.approx((71.5, 35.5, 89.5, 53.5), abs=1e-4)
    assert plate[0].uv == pytest.approx((80.5, 44.5), abs=1e-4)
    # Agrees with transformers' own target_sizes scaling.
    ref = det.processor.image_processor.post_process_object_detection(
        SimpleNamespace(logits=logits, pred_boxes=boxes), threshold=0.5, target_sizes=[(H, W)]
    )[0]["boxes"]
    np.testing.assert_allclose(ref[0].numpy() - 0.5, cube[0].box, atol=1e-4)


def test_edge_boxes_to_detections_clips_and_sorts():
    boxes = np.array([[-10.0, -10.0, 10.0, 10.0], [80.0, 50.0, 100.0, 70.0], [95.0, 0.0, 120.0, 5.0]])
    dets = _edge_boxes_to_detections(boxes, np.array([0.2, 0.7, 0.9]), height=H, width=W)
    assert [d.score for d in dets] == [0.7, 0.2]  # third box centred right of the image: dropped
    assert dets[0].box == (79.5, 49.5, 89.5, 59.5)
    assert dets[1].box == (-0.5, -0.5, 9.5, 9.5) and dets[1].uv == (4.5, 4.5)


# ----------------------------------------------------------------------------- locator parsing

_VALID_COORDS = LocatorAnswer(uv=(12.0, 30.0), description=None, confidence=0.8)


@pytest.mark.parametrize(
    "text, expected",
    [
        ('{"x": 12, "y": 30, "confidence": 0.8}', _VALID_COORDS),
        ('{"x": 12.0, "y": 30, "confidence": 0.8}', _VALID_COORDS),
        ('Sure! ```json\n{"x": 12, "y": 30, "confidence": 0.8}\n``` Hope that helps.', _VALID_COORDS),
        ('The cube: {"x": 12, "y": 30, "confidence": 0.8} and {"x": 1, "y": 1, "confidence": 1}', _VALID_COORDS),
        ('{"x": 0, "y": 47, "confidence": 0}', LocatorAnswer(uv=(0.0, 47.0), confidence=0.0)),
        ('{"x": 63, "y": 0, "confidence": 1}', LocatorAnswer(uv=(63.0, 0.0), confidence=1.0)),
        (
            '{"description": " left half of table, near the edge ", "confidence": 0.4}',
            LocatorAnswer(description="left half of table, near the edge", confidence=0.4),
        ),
        # both fields: valid coordinates win, the description is dropped (kept in raw_text)
        ('{"x": 12, "y": 30, "description": "near the plate", "confidence": 0.8}', _VALID_COORDS),
        # invalid coordinates next to a description: the description, never the coordinates
        (
            '{"x": 640, "y": 30, "description": "near the plate", "confidence": 0.5}',
            LocatorAnswer(description="near the plate", confidence=0.5),
        ),
    ],
)
def test_parse_locator_answer_usable(text, expected):
    got = parse_locator_answer(text, 64, 48)
    assert got == LocatorAnswer(expected.uv, expected.description, expected.confidence, raw_text=text)
    assert not got.abstained


@pytest.mark.parametrize(
    "text",
    [
        "",
        "I cannot see a red cube.",
        '{"x": 12, "y": 30, "confidence": 0.8',  # truncated
        '{"x": 12, "y": 30, "conf',  # truncated mid-key
        "{'x': 12, 'y': 30, 'confidence': 0.8}",  # not JSON
        '{"x": 12, "y": 30}',  # missing confidence
        '{"x": 12, "confidence": 0.8}',  # missing y
        '{"confidence": 0.8}',  # neither answer
        '{"x": "12", "y": "30", "confidence": 0.8}',  # non-numeric coordinates
        '{"x": 12, "y": 30, "confidence": "high"}',  # non-numeric confidence
        '{"x": true, "y": 30, "confidence": 0.8}',  # a bool is not a coordinate
        '{"x": NaN, "y": 30, "confidence": 0.8}',
        '{"x": 12, "y": 30, "confidence": NaN}',
        '{"x": Infinity, "y": 30, "confidence": 0.8}',
        '{"x": 12, "y": 30, "confidence": 1.5}',  # confidence > 1
        '{"x": 12, "y": 30, "confidence": -0.1}',
        '{"x": 64, "y": 30, "confidence": 0.8}',  # x == width: outside (last centre is 63)
        '{"x": -1, "y": 30, "confidence": 0.8}',
        '{"x": 12, "y": 48, "confidence": 0.8}',
        '{"description": "", "confidence": 0.8}',
        '{"description": 3, "confidence": 0.8}',
        '[12, 30, 0.8]',
    ],
)
def test_parse_locator_answer_abstains(text):
    got = parse_locator_answer(text, 64, 48)
    assert got.abstained and got.uv is None and got.description is None
    assert got.confidence == 0.0 and got.raw_text == text


def test_parse_locator_answer_bad_arguments():
    with pytest.raises(TypeError, match="text must be a str"):
        parse_locator_answer(None, 64, 48)
    with pytest.raises(ValueError, match="width must be a positive integer"):
        parse_locator_answer("{}", 0, 48)


def test_locator_prompt_is_the_papers():
    text = LOCATOR_PROMPT.user_text('the "red" cube')
    assert 'Locate the object described as: "the \'red\' cube"' in text
    assert '{"x": <int>, "y": <int>, "confidence": <0-1>}' in text
    assert "Do not guess coordinates you are not confident about." in text
    assert LOCATOR_PROMPT.system == "You are a precise visual localization assistant for a robot manipulator."
    messages = LOCATOR_PROMPT.messages("cube")
    assert [c["type"] for c in messages[1]["content"]] == ["text", "image", "text"]
    with pytest.raises(ValueError, match="<image>"):
        LocatorPrompt(system="s", user="no image here {object_query}")


# ----------------------------------------------------------------------------- locator model


def test_locator_end_to_end_random_model_abstains(tiny, image):
    vlm = TransformersVLMLocator(tiny.qwen, max_new_tokens=12)
    assert vlm.processor is None and vlm._template_inputs is not None  # processor needs torchvision
    assert vlm.coordinate_frame == "input"
    answer = vlm(image, "red cube")
    assert isinstance(answer, LocatorAnswer)
    assert answer.abstained and answer.confidence == 0.0
    assert isinstance(answer.raw_text, str) and len(answer.raw_text) > 0  # garbage, kept for diagnosis


class _ScriptedGenerate:
    """Replaces ``model.generate``: records the prompt, answers with fixed text."""

    def __init__(self, tokenizer, answer):
        self.tokenizer = tokenizer
        self.answer = answer
        self.inputs = None

    def __call__(self, **inputs):
        self.inputs = inputs
        ids = self.tokenizer(self.answer, add_special_tokens=False, return_tensors="pt")["input_ids"]
        return torch.cat([inputs["input_ids"], ids], dim=-1)


def test_locator_rescales_coordinates_from_the_resized_input(tiny, image, monkeypatch):
    vlm = TransformersVLMLocator(tiny.qwen)
    scripted = _ScriptedGenerate(vlm._tokenizer, '```json\n{"x": 41, "y": 13, "confidence": 0.9}\n```')
    monkeypatch.setattr(vlm.model, "generate", scripted)
    answer = vlm(image, "red cube")
    # 60 x 90 is resized to 56 x 84 (multiples of 28): grid 4 x 6 patches -> 6 merged image tokens.
    assert scripted.inputs["image_grid_thw"].tolist() == [[1, 4, 6]]
    image_token = vlm.model.config.image_token_id
    assert int((scripted.inputs["input_ids"] == image_token).sum()) == 6
    prompt = vlm._tokenizer.decode(scripted.inputs["input_ids"][0])
    assert 'Locate the object described as: "red cube"' in prompt and LOCATOR_PROMPT.system in prompt
    assert answer.uv == pytest.approx(((41 + 0.5) * 90 / 84 - 0.5, (13 + 0.5) * 60 / 56 - 0.5))
    assert answer.confidence == 0.9 and answer.description is None
    # x = 84 is outside the 84-px-wide input: abstain, even though 84 < W = 90.
    scripted.answer = '{"x": 84, "y": 13, "confidence": 0.9}'
    outside = vlm(image, "red cube")
    assert outside.abstained and outside.raw_text == scripted.answer


def test_locator_image_tokens_for_224(tiny, monkeypatch):
    vlm = TransformersVLMLocator(tiny.qwen)
    scripted = _ScriptedGenerate(vlm._tokenizer, '{"description": "left of the plate", "confidence": 0.3}')
    monkeypatch.setattr(vlm.model, "generate", scripted)
    answer = vlm(np.zeros((224, 224, 3), dtype=np.uint8), "mug")
    assert int((scripted.inputs["input_ids"] == vlm.model.config.image_token_id).sum()) == 64
    assert answer == LocatorAnswer(None, "left of the plate", 0.3, raw_text=scripted.answer)


def test_locator_reads_a_processor_level_chat_template(tiny, tmp_path, image):
    """Checkpoints that keep the template in chat_template.json (not the tokenizer) still work."""
    import json
    import shutil

    path = shutil.copytree(tiny.qwen, tmp_path / "qwen")
    config = json.loads((path / "tokenizer_config.json").read_text())
    template = config.pop("chat_template", None) or (path / "chat_template.jinja").read_text()
    (path / "tokenizer_config.json").write_text(json.dumps(config))
    (path / "chat_template.jinja").unlink(missing_ok=True)
    (path / "chat_template.json").write_text(json.dumps({"chat_template": template}))
    vlm = TransformersVLMLocator(path, max_new_tokens=4)
    assert vlm._tokenizer.chat_template == template
    assert vlm(image, "cube").abstained


def test_locator_bad_options(tiny):
    with pytest.raises(ValueError, match="max_new_tokens"):
        TransformersVLMLocator(tiny.qwen, max_new_tokens=0)
    with pytest.raises(ValueError, match="coordinate_frame"):
        TransformersVLMLocator(tiny.qwen, coordinate_frame="pixels")


# ----------------------------------------------------------------------------- shared contract


def _backends(tiny):
    return [
        (TransformersDepth, tiny.depth, lambda b, img: b(img)),
        (GroundingDINODetector, tiny.gdino, lambda b, img: b(img, ["cube"])),
        (OWLv2Detector, tiny.owl, lambda b, img: b(img, ["cube"])),
        (TransformersVLMLocator, tiny.qwen, lambda b, img: b(img, "cube")),
    ]


def test_trust_remote_code_off_by_default(tiny, monkeypatch):
    import transformers

    seen = []
    depth = [0]  # record only our own calls, not the ones transformers makes inside them
    for name in (
        "AutoProcessor", "AutoImageProcessor", "AutoTokenizer", "AutoModelForDepthEstimation",
        "AutoModelForZeroShotObjectDetection", "AutoModelForImageTextToText",
    ):
        cls = getattr(transformers, name)
        original = cls.from_pretrained

        def recording(*args, _original=original, _name=name, **kwargs):
            if depth[0] == 0:
                seen.append((_name, kwargs))
            depth[0] += 1
            try:
                return _original(*args, **kwargs)
            finally:
                depth[0] -= 1

        monkeypatch.setattr(cls, "from_pretrained", recording)
    for backend, path, _ in _backends(tiny):
        backend(path)
    assert {name for name, _ in seen} >= {
        "AutoProcessor", "AutoImageProcessor", "AutoTokenizer", "AutoModelForDepthEstimation",
        "AutoModelForZeroShotObjectDetection", "AutoModelForImageTextToText",
    }
    assert all(kwargs.get("trust_remote_code") is False for _, kwargs in seen)
    seen.clear()
    TransformersDepth(tiny.depth, trust_remote_code=True, local_files_only=True)
    assert all(k["trust_remote_code"] is True and k["local_files_only"] is True for _, k in seen)


def test_real_model_ids_are_the_defaults():
    import inspect

    defaults = {
        cls: inspect.signature(cls).parameters["model"].default
        for cls in (TransformersDepth, GroundingDINODetector, OWLv2Detector, TransformersVLMLocator)
    }
    assert defaults == {
        TransformersDepth: "depth-anything/Depth-Anything-V2-Small-hf",
        GroundingDINODetector: "IDEA-Research/grounding-dino-tiny",
        OWLv2Detector: "google/owlv2-base-patch16-ensemble",
        TransformersVLMLocator: "Qwen/Qwen2.5-VL-3B-Instruct",
    }


@pytest.fixture(scope="module")
def built(tiny):
    """One instance of each backend with its call, for the input-checking tests."""
    return [(cls(path), call) for cls, path, call in _backends(tiny)]


@pytest.mark.parametrize("index", range(4), ids=["depth", "gdino", "owlv2", "vlm"])
@pytest.mark.parametrize(
    "bad, error, match",
    [
        (np.zeros((H, W, 3), dtype=np.float32), TypeError, "dtype uint8"),
        (np.zeros((H, W), dtype=np.uint8), ValueError, r"\[H, W, 3\]"),
        (np.zeros((H, W, 4), dtype=np.uint8), ValueError, r"\[H, W, 3\]"),
        (np.zeros((2, H, W, 3), dtype=np.uint8), ValueError, r"\[H, W, 3\]"),
        (np.zeros((0, W, 3), dtype=np.uint8), ValueError, "at least 1x1"),
        (torch.zeros(H, W, 3, dtype=torch.uint8), TypeError, "numpy uint8 array"),
        ("not an image", TypeError, "numpy uint8 array"),
    ],
    ids=["float32", "2d", "rgba", "batched", "empty", "tensor", "str"],
)
def test_bad_images(built, index, bad, error, match):
    backend, call = built[index]
    with pytest.raises(error, match=match):
        call(backend, bad)


def test_bad_queries_and_thresholds(tiny, image):
    det = OWLv2Detector(tiny.owl)
    with pytest.raises(TypeError, match="sequence of strings"):
        det(image, "red cube")
    with pytest.raises(ValueError, match=r"queries\[1\] is empty"):
        det(image, ["red cube", "  "])
    with pytest.raises(TypeError, match=r"queries\[0\] must be a str"):
        det(image, [3])
    with pytest.raises(ValueError, match="threshold must be a number in"):
        OWLv2Detector(tiny.owl, threshold=1.5)
    with pytest.raises(ValueError, match="box_threshold must be a number in"):
        GroundingDINODetector(tiny.gdino, box_threshold=-0.1)
    vlm = TransformersVLMLocator(tiny.qwen)
    with pytest.raises(ValueError, match="query is empty"):
        vlm(image, " ")
    with pytest.raises(TypeError, match="query must be a str"):
        vlm(image, ["cube"])


def test_missing_transformers_keeps_the_error_visible(monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(ModuleNotFoundError, match=r"pip install talker_rl\[hf\]"):
        TransformersDepth("depth-anything/Depth-Anything-V2-Small-hf")


def test_tiny_factories_are_seeded(tmp_path):
    a = make_tiny_depth_anything(tmp_path / "a", seed=3)
    b = make_tiny_depth_anything(tmp_path / "b", seed=3)
    c = make_tiny_depth_anything(tmp_path / "c", seed=4)
    assert (a / "model.safetensors").read_bytes() == (b / "model.safetensors").read_bytes()
    assert (a / "model.safetensors").read_bytes() != (c / "model.safetensors").read_bytes()
    with pytest.raises(ValueError, match="must be a folder"):
        make_tiny_owlv2(a / "config.json")
