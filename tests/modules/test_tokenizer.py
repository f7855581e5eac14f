"""The offline tokenizer: shipped file reproducible, tags and placeholders single tokens, lossless."""
import pytest

from talker_rl.modules import (
    DEFAULT_TOKENIZER_PATH,
    EVIDENCE_CLOSE,
    EVIDENCE_OPEN,
    SPECIAL_TOKENS,
    ensure_prompt_tokens,
    load_default_tokenizer,
    save_default_tokenizer,
    tokenizer_corpus,
    train_tokenizer,
)


def test_shipped_file_is_the_documented_regeneration(tmp_path):
    # The regeneration procedure of the module docstring gives the shipped bytes.
    path = save_default_tokenizer(tmp_path / "tokenizer.json")
    assert path.read_bytes() == DEFAULT_TOKENIZER_PATH.read_bytes()


def test_special_tokens_and_tags_are_single_ids():
    tok = load_default_tokenizer()
    assert len(tok) == 1026
    for text in [*SPECIAL_TOKENS.values(), EVIDENCE_OPEN, EVIDENCE_CLOSE]:
        ids = tok(text, add_special_tokens=False).input_ids
        assert len(ids) == 1 and tok.convert_ids_to_tokens(ids) == [text]
    assert tok.pad_token == "<pad>" and tok.bos_token == "<bos>" and tok.eos_token == "<eos>"


@pytest.mark.parametrize(
    "text",
    [
        "put the white mug on the left plate",
        "<spatial>My open gripper sits upper-center. The white mug lies lower-right.</spatial>",
        "<spatial>gripper: (x=128, y=96, depth=0.71, open); mug: (x=170, y=140, depth=0.79);</spatial>",
        "Unseen wörds, émojis 🤖 and digits 31415 still round-trip",
    ],
)
def test_round_trip_is_lossless(text):
    tok = load_default_tokenizer()
    ids = tok(text, add_special_tokens=False).input_ids
    assert tok.unk_token_id not in ids
    assert tok.decode(ids) == text


def test_captions_are_compact():
    # BPE learned the caption vocabulary: a caption costs far fewer tokens than bytes.
    tok = load_default_tokenizer()
    caption = tokenizer_corpus(size=2, seed=3)[1]
    assert len(tok(caption, add_special_tokens=False).input_ids) < len(caption.encode()) / 3


def test_ensure_prompt_tokens_is_idempotent():
    tok = train_tokenizer(tokenizer_corpus(size=100), vocab_size=300)
    before = len(tok)
    assert len(ensure_prompt_tokens(tok)) == before


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="scripts/make_tokenizer.py"):
        load_default_tokenizer(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="vocab_size must be >= 300"):
        train_tokenizer(["a"], vocab_size=10)
    with pytest.raises(ValueError, match="size must be >= 1"):
        tokenizer_corpus(size=0)
