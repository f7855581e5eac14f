"""Tiny random-weight transformers checkpoints for tests, tutorials and docstring examples.

Each factory builds a model from a small config (seeded), with its real
processor classes and a tokenizer made here from a fixed vocabulary (no
download), and saves everything with ``save_pretrained`` to a directory that
the :mod:`talker_rl.tools` backends load offline. The weights are random: the
outputs exercise the loading, pre- and post-processing code, not perception.

Tokenizers are deterministic (no trained merges): a WordPiece vocabulary laid
out like ``bert-base-uncased`` where GroundingDINO hard-codes its ids, and
byte-level, merge-free BPE vocabularies for OWLv2 (CLIP) and Qwen2.5-VL.
"""
from __future__ import annotations

import contextlib
import string
from pathlib import Path

__all__ = [
    "make_tiny_grounding_dino",
    "make_tiny_owlv2",
    "make_tiny_depth_anything",
    "make_tiny_qwen2_5_vl",
]

_WORDS = (
    "a the of on in to and red green blue white black yellow orange purple small large left right "
    "cube mug plate bowl can box block drawer door table cup bottle basket gripper object"
).split()


@contextlib.contextmanager
def _seeded(seed: int):
    """Seed torch inside the block without disturbing the caller's global RNG."""
    import torch

    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {seed!r}.")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def _directory(directory) -> Path:
    path = Path(directory)
    if path.exists() and not path.is_dir():
        raise ValueError(f"directory must be a folder, got the file {str(path)!r}.")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _byte_alphabet() -> list[str]:
    """The 256 printable stand-ins of byte-level BPE (GPT-2's ``bytes_to_unicode``), in byte order."""
    printable = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(
        range(ord("®"), ord("ÿ") + 1)
    )
    mapping, extra = {}, 0
    for b in range(256):
        if b in printable:
            mapping[b] = chr(b)
        else:
            mapping[b] = chr(256 + extra)
            extra += 1
    return [mapping[b] for b in range(256)]


def _bert_vocab() -> dict[str, int]:
    """A WordPiece vocabulary with ``bert-base-uncased``'s special ids.

    GroundingDINO hard-codes ``[CLS]=101, [SEP]=102, '.'=1012, '?'=1029``
    (``SPECIAL_TOKENS`` in its modelling code), so those positions are kept:
    ``[PAD]=0``, ``[UNK]=100``, ``[MASK]=103``, ASCII punctuation, digits and
    lower-case letters from 999 in ASCII order, then ``##`` pieces and a few
    whole words.
    """
    tokens = ["[PAD]"] + [f"[unused{i}]" for i in range(99)] + ["[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    tokens += [f"[unused{i}]" for i in range(99, 99 + 999 - len(tokens))]
    tokens += [chr(c) for c in range(0x21, 0x7F) if not chr(c).isupper()]
    tokens += ["##" + c for c in string.ascii_lowercase + string.digits]
    tokens += [w for w in _WORDS if w not in tokens]
    vocab = {tok: i for i, tok in enumerate(tokens)}
    assert (vocab["[CLS]"], vocab["[SEP]"], vocab["."], vocab["?"]) == (101, 102, 1012, 1029)  # layout invariant
    return vocab


def make_tiny_grounding_dino(directory, *, seed: int = 0) -> Path:
    """A 1.4 M-parameter random GroundingDINO (Swin + BERT, 32 wide) with its real processor.

    The image processor resizes to a 64 px shortest edge (96 px longest) to
    keep tests fast; the tokenizer is a fixed WordPiece vocabulary with
    ``bert-base-uncased``'s special-token ids.

    Args:
        directory: where to save (created if missing).

    Keyword Args:
        seed: torch seed of the random weights.

    Returns:
        ``directory`` as a :class:`~pathlib.Path`, loadable with
        ``AutoModelForZeroShotObjectDetection.from_pretrained`` and ``AutoProcessor``.

    Examples:
        >>> import tempfile
        >>> path = make_tiny_grounding_dino(tempfile.mkdtemp())
        >>> (path / "config.json").exists()
        True
    """
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoProcessor,
        SwinConfig,
    )
    from transformers.models.grounding_dino.image_processing_pil_grounding_dino import (
        GroundingDinoImageProcessorPil,
    )

    path = _directory(directory)
    vocab = _bert_vocab()
    tokenizer = BertTokenizerFast(vocab=vocab, do_lower_case=True)
    backbone = SwinConfig(
        image_size=224, patch_size=4, embed_dim=32, depths=[1, 1, 1, 1], num_heads=[1, 2, 2, 4],
        window_size=7, out_features=["stage2", "stage3", "stage4"],
    )
    text = BertConfig(
        vocab_size=len(vocab), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
        intermediate_size=64, max_position_embeddings=256,
    )
    config = GroundingDinoConfig(
        backbone_config=backbone, text_config=text, d_model=32, encoder_layers=1,
        decoder_layers=2,  # 1 fails on tied weights
        encoder_attention_heads=2, decoder_attention_heads=2, encoder_ffn_dim=64, decoder_ffn_dim=64,
        num_queries=30, num_feature_levels=4, max_text_len=256,
    )
    with _seeded(seed):
        model = GroundingDinoForObjectDetection(config).eval()
    image_processor = GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96})
    model.save_pretrained(path)
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


def make_tiny_owlv2(directory, *, seed: int = 0) -> Path:
    """A 0.14 M-parameter random OWLv2 (32 wide, 1 layer, patch 32, 64 px input) with its real processor.

    The CLIP tokenizer is byte-level BPE without merges (one token per
    character) with ``<|startoftext|>`` and ``<|endoftext|>`` at the end of the
    vocabulary: OWLv2 pools the text at the largest id (the end token) and
    treats a query whose first id is 0 as padding. Queries are padded to 32
    tokens with ``!`` (id 0), as in the released checkpoints.

    Args:
        directory: where to save (created if missing).

    Keyword Args:
        seed: torch seed of the random weights.

    Returns:
        ``directory`` as a :class:`~pathlib.Path`.

    Examples:
        >>> import tempfile
        >>> path = make_tiny_owlv2(tempfile.mkdtemp())
        >>> (path / "processor_config.json").exists()
        True
    """
    from transformers import CLIPTokenizer, Owlv2Config, Owlv2ForObjectDetection, Owlv2Processor
    from transformers.models.owlv2.image_processing_pil_owlv2 import Owlv2ImageProcessorPil

    path = _directory(directory)
    alphabet = _byte_alphabet()
    tokens = alphabet + [c + "</w>" for c in alphabet] + ["<|startoftext|>", "<|endoftext|>"]
    vocab = {tok: i for i, tok in enumerate(tokens)}
    max_len = 32
    tokenizer = CLIPTokenizer(vocab=vocab, merges=[], pad_token="!", model_max_length=max_len)
    config = Owlv2Config(
        text_config=dict(
            vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
            num_attention_heads=2, max_position_embeddings=max_len,
            bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"], pad_token_id=0,
        ),
        vision_config=dict(
            hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
            image_size=64, patch_size=32,
        ),
        projection_dim=32,
    )
    with _seeded(seed):
        model = Owlv2ForObjectDetection(config).eval()
    image_processor = Owlv2ImageProcessorPil(size={"height": 64, "width": 64})
    model.save_pretrained(path)
    Owlv2Processor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)
    return path


def make_tiny_depth_anything(directory, *, seed: int = 0) -> Path:
    """A 0.29 M-parameter random Depth-Anything (DINOv2 backbone, 32 wide, relative depth).

    The DPT image processor resizes to 56 px (aspect kept, multiples of 14).

    Args:
        directory: where to save (created if missing).

    Keyword Args:
        seed: torch seed of the random weights.

    Returns:
        ``directory`` as a :class:`~pathlib.Path`, loadable with
        ``AutoModelForDepthEstimation`` and ``AutoImageProcessor``.

    Examples:
        >>> import tempfile
        >>> path = make_tiny_depth_anything(tempfile.mkdtemp())
        >>> (path / "model.safetensors").exists()
        True
    """
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    path = _directory(directory)
    backbone = Dinov2Config(
        image_size=224, patch_size=14, hidden_size=32, num_hidden_layers=4, num_attention_heads=2,
        intermediate_size=64, out_indices=[1, 2, 3, 4], reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[16, 32, 32, 32],
        fusion_hidden_size=32, head_hidden_size=16, depth_estimation_type="relative",
    )
    with _seeded(seed):
        model = DepthAnythingForDepthEstimation(config).eval()
    image_processor = DPTImageProcessorPil(
        size={"height": 56, "width": 56}, keep_aspect_ratio=True, ensure_multiple_of=14, do_pad=False
    )
    model.save_pretrained(path)
    image_processor.save_pretrained(path)
    return path


# Qwen2-VL's chat layout: system/user/assistant turns, an image as
# <|vision_start|><|image_pad|><|vision_end|> (the pad expanded per image later).
_QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for item in message['content'] %}"
    "{% if item['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif item['type'] == 'text' %}{{ item['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def make_tiny_qwen2_5_vl(directory, *, seed: int = 0) -> Path:
    """A 0.1 M-parameter random Qwen2.5-VL (1 text layer, 1 vision block, 32 wide).

    Saved with its PIL image processor (``Qwen2VLImageProcessorPil``: 14 px
    patches, 2 x 2 merge, at most 224 x 224 pixels, so a 224 x 224 image is 64
    image tokens), a byte-level merge-free tokenizer with the Qwen special
    tokens and a Qwen-style chat template. No processor file: Qwen2.5-VL's
    processor cannot be built without torchvision;
    :class:`~talker_rl.tools.TransformersVLMLocator` falls back to tokenizer +
    image processor.

    Args:
        directory: where to save (created if missing).

    Keyword Args:
        seed: torch seed of the random weights.

    Returns:
        ``directory`` as a :class:`~pathlib.Path`, loadable with
        ``AutoModelForImageTextToText``, ``AutoTokenizer`` and ``AutoImageProcessor``.

    Examples:
        >>> import tempfile
        >>> path = make_tiny_qwen2_5_vl(tempfile.mkdtemp())
        >>> (path / "tokenizer.json").exists()
        True
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    path = _directory(directory)
    specials = [
        "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
        "<|image_pad|>", "<|video_pad|>",
    ]
    vocab = {tok: i for i, tok in enumerate(_byte_alphabet())}
    backend = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    backend.decoder = decoders.ByteLevel()
    backend.add_special_tokens(specials)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend, eos_token="<|im_end|>", pad_token="<|endoftext|>", model_max_length=4096
    )
    tokenizer.chat_template = _QWEN_CHAT_TEMPLATE
    ids = {tok: tokenizer.convert_tokens_to_ids(tok) for tok in specials}
    head_dim = 16  # hidden 32 / 2 heads; the 3-D rotary sections sum to head_dim / 2
    config = Qwen2_5_VLConfig(
        text_config=dict(
            vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
            num_attention_heads=2, num_key_value_heads=1, max_position_embeddings=4096,
            rope_parameters={"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 10000.0},
            bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"],
        ),
        vision_config=dict(
            depth=1, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=14, spatial_merge_size=2,
            temporal_patch_size=2, window_size=56, out_hidden_size=32, fullatt_block_indexes=[0],
        ),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
    )
    assert sum(config.text_config.rope_parameters["mrope_section"]) == head_dim // 2  # config invariant
    with _seeded(seed):
        model = Qwen2_5_VLForConditionalGeneration(config).eval()
    image_processor = Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=224 * 224)
    model.save_pretrained(path)
    image_processor.save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path
