"""Offline paraphrase expansion: every LM proposal passes the round-trip filter before use."""
from __future__ import annotations

import subprocess
import sys

import pytest

from talker_rl.captions import (
    RENDERER_PROMPT,
    CaptionEngine,
    EvidenceTuple,
    GripperEvidence,
    Lexicon,
    ObjectEvidence,
    ParaphraseExpander,
    RoundTripFilter,
)


@pytest.fixture
def scene():
    return EvidenceTuple.build(
        grippers=[GripperEvidence((128.0, 96.0), depth=0.71, open=True)],
        objects=[ObjectEvidence("mug", (170.0, 140.0), depth=0.79)],
        image_size=224,
    )


def scripted(outputs):
    calls = []

    def generator(prompt, n):
        calls.append(prompt)
        return outputs[:n]

    generator.calls = calls
    return generator


def test_expand_lexicon_keeps_only_round_trip_verified_phrases(scene):
    generator = scripted([
        "leftwards of",            # new, correct: accepted
        'on the port side of" and more',  # new, correct (text after the quote is dropped)
        "to the right of",         # flips the relation: rejected
        "not left of",             # negation: rejected
        "left of",                 # already in the table: duplicate
        "12 px left of",           # a number nobody owns: rejected
        "behind and left of",      # adds a depth claim: rejected
        "",                        # malformed
    ])
    expander = ParaphraseExpander(generator=generator, seed=0)
    report = expander.expand_lexicon(["left"], per_relation=8)
    assert report.entries == [("left", "leftwards of"), ("left", "on the port side of")]
    assert (report.proposed, report.accepted, report.rejected, report.duplicates) == (8, 2, 5, 1)
    assert report.rejection_rate == pytest.approx(5 / 7)
    assert set(report.reasons) <= {"contradiction", "unparseable", "malformed", "roundtrip"}
    assert 'the object is to the left of the gripper' in generator.calls[0]
    # the new phrases are used by an engine sharing the lexicon, and still round-trip
    t = EvidenceTuple.build(grippers=[GripperEvidence((100.0, 50.0), depth=0.5)],
                            objects=[ObjectEvidence("mug", (20.0, 52.0), depth=0.5)], image_size=160)
    pools = [c for seed in range(6) for c in CaptionEngine(seed=seed, lexicon=expander.lexicon).pool(t)]
    assert any("leftwards of" in c or "port side of" in c for c in pools)
    assert "leftwards of" not in Lexicon().relations["left"]


def test_proposed_realisations_are_filtered(scene):
    generator = scripted([
        "The mug is 42 px right of and 44 px below the gripper.</spatial> trailing",
        "The mug is 42 px left of the gripper.",
        "The mug is at (170, 140) and the gripper at (128, 96).",
        "Certainly! Here is a realization.",
    ])
    expander = ParaphraseExpander(generator=generator)
    prompt = expander.prompt(scene, style="coordinate", depth_style="numeric")
    assert "pixel_offset=(42, 44)" in prompt and "depth_diff=+0.08" in prompt and "source=detector" in prompt
    assert prompt.startswith("SYSTEM: " + RENDERER_PROMPT["system"])
    report = expander.propose_realizations(scene, n=4)
    assert report.entries == [
        "<spatial>The mug is 42 px right of and 44 px below the gripper.</spatial>",
        "<spatial>The mug is at (170, 140) and the gripper at (128, 96).</spatial>",
    ]
    assert (report.accepted, report.rejected, report.rejection_rate) == (2, 2, 0.5)
    for text in report.entries:
        assert RoundTripFilter().check(scene, text).ok


def _tiny_causal_lm(directory):
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers
    from transformers import GPT2Config, GPT2LMHeadModel, PreTrainedTokenizerFast

    corpus = [RENDERER_PROMPT["system"], RENDERER_PROMPT["user"]] + [
        p for phrases in Lexicon().relations.values() for p in phrases
    ] * 3
    backend = Tokenizer(models.BPE(unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    backend.train_from_iterator(
        corpus,
        trainers.BpeTrainer(vocab_size=400, special_tokens=["<unk>", "<pad>", "<eos>"],
                            initial_alphabet=pre_tokenizers.ByteLevel.alphabet()),
    )
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, unk_token="<unk>", pad_token="<pad>", eos_token="<eos>")
    import torch

    torch.manual_seed(0)
    model = GPT2LMHeadModel(GPT2Config(vocab_size=len(tokenizer), n_positions=1024, n_embd=32, n_layer=1, n_head=2,
                                       eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id))
    model.save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    return directory


def test_tiny_random_gpt2_end_to_end(tmp_path, scene):
    pytest.importorskip("transformers")
    path = str(_tiny_causal_lm(tmp_path / "gpt2"))
    expander = ParaphraseExpander(path, max_new_tokens=12, seed=0)
    report = expander.expand_lexicon(["left", "nearer"], per_relation=4)
    assert report.proposed == 8
    assert report.accepted + report.rejected + report.duplicates == 8
    for relation, phrase in report.entries:  # anything a random model got accepted really round-trips
        ok, _ = ParaphraseExpander(generator=scripted([]), lexicon=Lexicon()).vet_phrase(relation, phrase)
        assert ok
    realisations = expander.propose_realizations(scene, n=3)
    assert realisations.proposed == 3
    assert realisations.rejection_rate == realisations.rejected / 3


def test_constructor_errors_and_lazy_import():
    with pytest.raises(ValueError, match=r"needs model= \(with tokenizer=\) or generator="):
        ParaphraseExpander()
    with pytest.raises(ValueError, match="needs the model's tokenizer"):
        ParaphraseExpander(object())
    with pytest.raises(ValueError, match="Unknown relation 'beside'"):
        ParaphraseExpander(generator=scripted([])).vet_phrase("beside", "next to")
    code = "import sys, talker_rl.captions; print('transformers' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
