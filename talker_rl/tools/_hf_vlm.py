"""The VLM fallback locator: the paper's locator prompt to a transformers VLM, and its answer parser.

The locator asks a vision-language model for the pixel of one object and
accepts two answers (paper, listing of prompt templates, (i)): coordinates
``{"x", "y", "confidence"}`` or a qualitative ``{"description", "confidence"}``.
:func:`parse_locator_answer` turns anything else (malformed, truncated,
out-of-image, non-numeric, confidence outside ``[0, 1]``) into an abstention
that keeps the raw text; it never invents coordinates.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

from talker_rl.tools._common import (
    _check_image,
    _import_transformers,
    _pretrained_kwargs,
    _to_pil,
)
from talker_rl.tools._types import LocatorAnswer

__all__ = ["LocatorPrompt", "LOCATOR_PROMPT", "parse_locator_answer", "TransformersVLMLocator"]

_IMAGE_MARK = "<image>"
_QUERY_FIELD = "{object_query}"


@dataclasses.dataclass(frozen=True)
class LocatorPrompt:
    """A system message and a user template for the locator.

    ``user`` holds ``<image>`` where the image goes and ``{object_query}`` where
    the query goes (substituted literally, so the JSON braces of the template
    need no escaping). Make a variant with :func:`dataclasses.replace`.

    Attributes:
        system: the system message.
        user: the user template.

    Examples:
        >>> print(LOCATOR_PROMPT.user_text("red cube").splitlines()[1])
        Locate the object described as: "red cube"
    """

    system: str
    user: str

    def __post_init__(self) -> None:
        if self.user.count(_IMAGE_MARK) != 1 or _QUERY_FIELD not in self.user:
            raise ValueError(
                f"LocatorPrompt.user must contain {_IMAGE_MARK!r} exactly once and {_QUERY_FIELD!r}, "
                f"got {self.user!r}."
            )

    def user_text(self, query: str) -> str:
        """The user template with the query filled in (double quotes in it become single quotes)."""
        return self.user.replace(_QUERY_FIELD, query.strip().replace('"', "'"))

    def messages(self, query: str, image: Any = None) -> list[dict[str, Any]]:
        """Chat messages in the transformers multimodal format, the image between the user texts.

        Args:
            query: the object query.
            image: what the image content item carries (a ``PIL.Image`` for a
                processor, ``None`` for a tokenizer-only template).
        """
        before, after = self.user_text(query).split(_IMAGE_MARK)
        image_item: dict[str, Any] = {"type": "image"}
        if image is not None:
            image_item["image"] = image
        user = [c for c in ({"type": "text", "text": before}, image_item, {"type": "text", "text": after})
                if c["type"] == "image" or c["text"]]
        return [
            {"role": "system", "content": [{"type": "text", "text": self.system}]},
            {"role": "user", "content": user},
        ]


#: The paper's VLM fallback locator prompt (listing of prompt templates, (i)).
LOCATOR_PROMPT = LocatorPrompt(
    system="You are a precise visual localization assistant for a robot manipulator.",
    user=(
        "Image: <image>\n"
        'Locate the object described as: "{object_query}"\n'
        "If you can identify a clear pixel location, respond with JSON "
        '{"x": <int>, "y": <int>, "confidence": <0-1>}. '
        "If the object is not visible or ambiguous, respond with JSON "
        '{"description": "<qualitative location, e.g. left half of table, near the edge>", '
        '"confidence": <0-1>}. '
        "Do not guess coordinates you are not confident about."
    ),
)

_FENCE = re.compile(r"```[a-zA-Z0-9_-]*")


def _json_objects(text: str):
    """Every JSON object in ``text`` (code fences and surrounding prose ignored), in order."""
    cleaned = _FENCE.sub(" ", text)
    decoder = json.JSONDecoder()
    pos = cleaned.find("{")
    while pos != -1:
        try:
            obj, end = decoder.raw_decode(cleaned, pos)
        except json.JSONDecodeError:
            pos = cleaned.find("{", pos + 1)
            continue
        if isinstance(obj, dict):
            yield obj
        pos = cleaned.find("{", end)


def _real(value: Any) -> float | None:
    """A finite JSON number as float, else ``None`` (bools, strings, NaN and inf are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def parse_locator_answer(text: str, width: int, height: int) -> LocatorAnswer:
    """Parse a locator answer; anything not exactly usable is an abstention keeping ``text``.

    The first JSON object of ``text`` is read (code fences and prose around it
    are tolerated). It is:

    - a coordinate answer when ``x`` and ``y`` are finite numbers inside the
      image (``0 <= x <= width - 1``, ``0 <= y <= height - 1``, pixel centres
      at integers) and ``confidence`` is a number in ``[0, 1]``. Valid
      coordinates take precedence over a ``description`` in the same object;
    - otherwise a description answer when ``description`` is a non-empty
      string and ``confidence`` is valid;
    - otherwise an abstention: ``uv=None, description=None, confidence=0``.

    Coordinates are returned in the frame of ``width`` x ``height`` (the image
    the model was shown); :class:`TransformersVLMLocator` rescales them to the
    original image.

    Args:
        text: the model's raw output.
        width: width of the image the model saw, in pixels.
        height: its height.

    Returns:
        A :class:`~talker_rl.tools.LocatorAnswer` with ``raw_text=text``.

    Raises:
        TypeError: ``text`` is not a str.
        ValueError: ``width`` or ``height`` is not a positive integer.

    Examples:
        >>> parse_locator_answer('{"x": 12, "y": 30, "confidence": 0.8}', 64, 48).uv
        (12.0, 30.0)
        >>> parse_locator_answer('{"x": 12, "y": 300, "confidence": 0.8}', 64, 48).abstained
        True
    """
    if not isinstance(text, str):
        raise TypeError(f"text must be a str, got {type(text).__name__}.")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}.")
    abstain = LocatorAnswer(uv=None, description=None, confidence=0.0, raw_text=text)
    obj = next(_json_objects(text), None)
    if obj is None:
        return abstain
    confidence = _real(obj.get("confidence"))
    if confidence is None or not 0.0 <= confidence <= 1.0:
        return abstain
    x, y = _real(obj.get("x")), _real(obj.get("y"))
    if x is not None and y is not None and 0.0 <= x <= width - 1 and 0.0 <= y <= height - 1:
        return LocatorAnswer(uv=(x, y), description=None, confidence=confidence, raw_text=text)
    description = obj.get("description")
    if isinstance(description, str) and description.strip():
        return LocatorAnswer(uv=None, description=description.strip(), confidence=confidence, raw_text=text)
    return abstain


def _rescale(value: float, seen: int, original: int, frame: str) -> float:
    """A coordinate in the model's frame -> pixel-centre coordinate in the original image."""
    if frame == "input":
        out = (value + 0.5) * original / seen - 0.5
    elif frame == "norm1000":
        out = value / 1000.0 * original - 0.5
    else:
        out = value
    return float(min(max(out, 0.0), original - 1.0))


class _TemplateInputs:
    """Qwen2-VL-style inputs without a processor: a tokenizer chat template plus an image processor.

    Used when the checkpoint's processor cannot be built (Qwen2.5-VL's processor
    needs torchvision for its video half). The chat template writes one image
    placeholder (``<|image_pad|>``); it is expanded here to the number of merged
    vision patches, ``prod(image_grid_thw) // merge_size**2``, as the processor
    would (a 224 x 224 image: 16 x 16 patches of 14 px, merged 2 x 2 -> 64 tokens).
    """

    def __init__(self, tokenizer, image_processor, image_token: str) -> None:
        self.tokenizer = tokenizer
        self.image_processor = image_processor
        self.image_token = image_token

    def __call__(self, prompt: LocatorPrompt, query: str, image) -> dict[str, Any]:
        text = self.tokenizer.apply_chat_template(
            prompt.messages(query), add_generation_prompt=True, tokenize=False
        )
        if text.count(self.image_token) != 1:
            raise ValueError(
                f"The tokenizer's chat template wrote {text.count(self.image_token)} {self.image_token!r} "
                "placeholders for one image; this checkpoint needs its processor."
            )
        vision = self.image_processor(images=[image], return_tensors="pt")
        merge = int(self.image_processor.merge_size)
        n_tokens = int(vision["image_grid_thw"][0].prod()) // (merge * merge)
        text = text.replace(self.image_token, self.image_token * n_tokens)
        encoded = self.tokenizer(text, return_tensors="pt", add_special_tokens=False)
        return {**encoded, **vision}


class TransformersVLMLocator:
    """The VLM fallback locator on any transformers ``AutoModelForImageTextToText`` checkpoint.

    The prompt (:data:`LOCATOR_PROMPT` by default) goes through the processor's
    chat template with the image in the user turn. Generation is greedy
    (``do_sample=False``) for at most ``max_new_tokens`` tokens; the decoded
    answer is parsed by :func:`parse_locator_answer`, so malformed, truncated or
    out-of-image answers abstain with the raw text kept.

    Coordinates refer to the image the model was shown. ``coordinate_frame``
    says how to map them to the original image:

    - ``"input"``: absolute pixels of the resized model input (Qwen2.5-VL, whose
      processor resizes to multiples of 28 px): ``u = (x + 0.5) * W / W' - 0.5``;
    - ``"norm1000"``: 0-1000 normalised coordinates (Qwen2-VL);
    - ``"original"``: pixels of the original image;
    - ``"auto"`` (default): ``"norm1000"`` for ``qwen2_vl`` checkpoints,
      ``"input"`` when the processor reports a resized grid
      (``image_grid_thw``), else ``"original"``.

    Rescaled coordinates are clipped to ``[0, W - 1] x [0, H - 1]``.

    When the checkpoint's processor cannot be built (Qwen2.5-VL's needs
    torchvision), a Qwen2-VL-style fallback is used: the tokenizer's chat
    template, the (PIL) image processor and the ``<|image_pad|>`` placeholders
    expanded by hand.

    Args:
        model: a hub id or a local directory saved with ``save_pretrained``.

    Keyword Args:
        max_new_tokens: generation budget; an answer cut off by it abstains.
        prompt: the :class:`LocatorPrompt`.
        coordinate_frame: see above.
        device: torch device.
        dtype: model dtype; ``None`` keeps the checkpoint's.
        local_files_only: passed to ``from_pretrained``; ``None`` defers to transformers.
        revision: a hub revision.
        trust_remote_code: allow a checkpoint's own code (off by default).

    Raises:
        ModuleNotFoundError: transformers is not installed (``pip install talker_rl[hf]``).
        ValueError: ``max_new_tokens < 1`` or an unknown ``coordinate_frame``.

    Examples:
        >>> import numpy as np, tempfile
        >>> from talker_rl.testing import make_tiny_qwen2_5_vl
        >>> vlm = TransformersVLMLocator(make_tiny_qwen2_5_vl(tempfile.mkdtemp()), max_new_tokens=8)
        >>> answer = vlm(np.zeros((56, 56, 3), dtype=np.uint8), "red cube")
        >>> answer.abstained, isinstance(answer.raw_text, str)  # random weights: garbage, abstains
        (True, True)
    """

    def __init__(
        self,
        model: str = "Qwen/Qwen2.5-VL-3B-Instruct",
        *,
        max_new_tokens: int = 64,
        prompt: LocatorPrompt = LOCATOR_PROMPT,
        coordinate_frame: Literal["auto", "input", "norm1000", "original"] = "auto",
        device: str = "cpu",
        dtype: Any = None,
        local_files_only: bool | None = None,
        revision: str | None = None,
        trust_remote_code: bool = False,
    ) -> None:
        if isinstance(max_new_tokens, bool) or not isinstance(max_new_tokens, int) or max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be an int >= 1, got {max_new_tokens!r}.")
        if coordinate_frame not in ("auto", "input", "norm1000", "original"):
            raise ValueError(
                "coordinate_frame must be 'auto', 'input', 'norm1000' or 'original', "
                f"got {coordinate_frame!r}."
            )
        if not isinstance(prompt, LocatorPrompt):
            raise TypeError(f"prompt must be a LocatorPrompt, got {type(prompt).__name__}.")
        transformers = _import_transformers()
        kwargs = _pretrained_kwargs(
            local_files_only=local_files_only, revision=revision, trust_remote_code=trust_remote_code
        )
        model_kwargs = dict(kwargs)
        if dtype is not None:
            model_kwargs["dtype"] = dtype
        self.model_name = str(model)
        self.device = device
        self.max_new_tokens = max_new_tokens
        self.prompt = prompt
        self.model = transformers.AutoModelForImageTextToText.from_pretrained(self.model_name, **model_kwargs)
        self.model.to(device).eval()
        self.processor = None
        self._template_inputs = None
        try:
            self.processor = transformers.AutoProcessor.from_pretrained(self.model_name, **kwargs)
        except (ImportError, AttributeError) as err:
            self._template_inputs = self._fallback_inputs(transformers, kwargs, err)
        if coordinate_frame == "auto":
            model_type = getattr(self.model.config, "model_type", "")
            if model_type == "qwen2_vl":
                coordinate_frame = "norm1000"
            elif hasattr(self._image_processor, "merge_size"):
                coordinate_frame = "input"
            else:
                coordinate_frame = "original"
        self.coordinate_frame = coordinate_frame

    def _fallback_inputs(self, transformers, kwargs, err: Exception) -> _TemplateInputs:
        tokenizer = transformers.AutoTokenizer.from_pretrained(self.model_name, **kwargs)
        image_processor = transformers.AutoImageProcessor.from_pretrained(self.model_name, **kwargs)
        image_token = getattr(tokenizer, "image_token", None) or "<|image_pad|>"
        if not getattr(tokenizer, "chat_template", None):
            tokenizer.chat_template = self._processor_chat_template(transformers, kwargs)
        usable = (
            hasattr(image_processor, "merge_size")
            and getattr(tokenizer, "chat_template", None)
            and image_token in tokenizer.get_vocab()
        )
        if not usable:
            raise err
        return _TemplateInputs(tokenizer, image_processor, image_token)

    def _processor_chat_template(self, transformers, kwargs) -> str | None:
        """The processor-level chat template (``chat_template.jinja`` or ``.json``), if the checkpoint has one."""
        lookup = {k: v for k, v in kwargs.items() if k in ("local_files_only", "revision")}
        for filename in ("chat_template.jinja", "chat_template.json"):
            path = transformers.utils.cached_file(
                self.model_name, filename, _raise_exceptions_for_missing_entries=False, **lookup
            )
            if path is None:
                continue
            with open(path, encoding="utf-8") as handle:
                text = handle.read()
            return json.loads(text)["chat_template"] if filename.endswith(".json") else text
        return None

    @property
    def _image_processor(self):
        if self._template_inputs is not None:
            return self._template_inputs.image_processor
        return getattr(self.processor, "image_processor", None)

    @property
    def _tokenizer(self):
        if self._template_inputs is not None:
            return self._template_inputs.tokenizer
        return getattr(self.processor, "tokenizer", self.processor)

    def _encode(self, pil_image, query: str) -> dict[str, Any]:
        if self._template_inputs is not None:
            return self._template_inputs(self.prompt, query, pil_image)
        if getattr(self.processor, "chat_template", None):
            return self.processor.apply_chat_template(
                self.prompt.messages(query, pil_image),
                add_generation_prompt=True,
                tokenize=True,
                return_dict=True,
                return_tensors="pt",
            )
        # No chat template: a plain prompt with the processor's own image placeholder.
        image_token = getattr(self.processor, "image_token", None)
        if image_token is None:
            raise ValueError(
                f"The processor of {self.model_name!r} has neither a chat template nor an image token; "
                "pass a chat checkpoint (an '-Instruct' model)."
            )
        text = f"{self.prompt.system}\n\n{self.prompt.user_text(query).replace(_IMAGE_MARK, image_token)}"
        return self.processor(images=pil_image, text=text, return_tensors="pt")

    def _model_frame(self, inputs: Mapping[str, Any], height: int, width: int) -> tuple[int, int]:
        """``(width, height)`` of the frame the model's coordinates live in."""
        if self.coordinate_frame == "norm1000":
            return 1001, 1001
        if self.coordinate_frame == "input":
            grid = inputs.get("image_grid_thw")
            patch = getattr(self._image_processor, "patch_size", None)
            if grid is None or patch is None:
                raise ValueError(
                    "coordinate_frame='input' needs a processor that reports image_grid_thw and patch_size; "
                    f"{self.model_name!r} does not: use coordinate_frame='original'."
                )
            _, grid_h, grid_w = (int(v) for v in grid[0])
            return grid_w * int(patch), grid_h * int(patch)
        return width, height

    def __call__(self, image: np.ndarray, query: str, context: Mapping[str, Any] | None = None) -> LocatorAnswer:
        """Ask the VLM where ``query`` is.

        Args:
            image: numpy ``uint8 [H, W, 3]`` upright RGB.
            query: the object phrase.
            context: ignored (the protocol's simulator context).

        Returns:
            A :class:`~talker_rl.tools.LocatorAnswer`: coordinates in the original
            image's pixels, a description, or an abstention; ``raw_text`` always
            holds the decoded answer.

        Raises:
            TypeError: ``image`` is not a ``uint8`` numpy array, or ``query`` not a str.
            ValueError: ``image`` is not ``[H, W, 3]``, or ``query`` is empty.
        """
        import torch

        image = _check_image(image)
        if not isinstance(query, str):
            raise TypeError(f"query must be a str, got {type(query).__name__} ({query!r}).")
        if not query.strip():
            raise ValueError(f"query is empty ({query!r}); it must name an object.")
        height, width = image.shape[:2]
        inputs = self._encode(_to_pil(image), query)
        frame_w, frame_h = self._model_frame(inputs, height, width)
        model_inputs = {}
        for key, value in inputs.items():
            if hasattr(value, "to"):
                value = value.to(self.device)
                if value.is_floating_point():
                    value = value.to(self.model.dtype)
            model_inputs[key] = value
        prompt_len = model_inputs["input_ids"].shape[-1]
        with torch.inference_mode():
            generated = self.model.generate(
                **model_inputs, max_new_tokens=self.max_new_tokens, do_sample=False
            )
        text = self._tokenizer.decode(generated[0, prompt_len:], skip_special_tokens=True)
        answer = parse_locator_answer(text, frame_w, frame_h)
        if answer.uv is None:
            return answer
        u = _rescale(answer.uv[0], frame_w, width, self.coordinate_frame)
        v = _rescale(answer.uv[1], frame_h, height, self.coordinate_frame)
        return dataclasses.replace(answer, uv=(u, v))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(model={self.model_name!r}, device={self.device!r}, "
            f"max_new_tokens={self.max_new_tokens}, coordinate_frame={self.coordinate_frame!r})"
        )
