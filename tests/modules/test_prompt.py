"""PromptBuilder: layout, supervision masks of the three schemes, padding, truncation, bad input."""
import pytest
import torch

from talker_rl.modules import (
    IGNORE_INDEX,
    SEGMENT_ACTION,
    SEGMENT_EVIDENCE,
    SEGMENT_IMAGE,
    SEGMENT_INSTRUCTION,
    SEGMENT_PAD,
    SEGMENT_SEPARATOR,
    SEGMENT_STATE,
    PromptBuilder,
    load_default_tokenizer,
)

INSTRUCTION = "pick up the red cube"
CAPTION = "<spatial>The gripper is at (12,30), depth 0.71; the red cube is at (40,52).</spatial>"
KEY = "prompt"


@pytest.fixture(scope="module")
def tokenizer():
    return load_default_tokenizer()


def _builder(tokenizer, **kw):
    kw = {"num_image_tokens": 4, "chunk_size": 2, "action_dim": 3, **kw}
    return PromptBuilder(tokenizer, **kw)


def _get(td, name):
    return td[KEY, name]


def test_layout_and_labels(tokenizer):
    builder = _builder(tokenizer)
    actions = torch.tensor([[1, 2, 3], [250, 0, 7]])
    td = builder.build(INSTRUCTION, CAPTION, actions, scheme="inject-action-only")
    ids, seg, labels = _get(td, "input_ids"), _get(td, "segment_ids"), _get(td, "labels")
    n_instr = len(tokenizer(INSTRUCTION, add_special_tokens=False).input_ids) + 1  # + <bos>
    n_cap = len(tokenizer(CAPTION, add_special_tokens=False).input_ids)
    expected = (
        [SEGMENT_INSTRUCTION] * n_instr + [SEGMENT_IMAGE] * 4 + [SEGMENT_STATE] + [SEGMENT_EVIDENCE] * n_cap
        + [SEGMENT_SEPARATOR] + [SEGMENT_ACTION] * 6
    )
    assert seg.tolist() == expected
    assert ids[0] == tokenizer.bos_token_id
    assert ids[seg == SEGMENT_IMAGE].tolist() == [builder.image_id] * 4
    assert ids[seg == SEGMENT_SEPARATOR].tolist() == [builder.sep_id]
    assert ids[seg == SEGMENT_ACTION].tolist() == [builder.action_id] * 6
    # the evidence span is exactly the tokenised caption, tags included
    assert tokenizer.decode(ids[seg == SEGMENT_EVIDENCE]) == CAPTION
    # labels: action bins at action positions, text ids at text positions, ignore elsewhere
    assert labels[seg == SEGMENT_ACTION].tolist() == [1, 2, 3, 250, 0, 7]
    assert torch.equal(labels[seg == SEGMENT_EVIDENCE], ids[seg == SEGMENT_EVIDENCE])
    assert (labels[(seg == SEGMENT_IMAGE) | (seg == SEGMENT_STATE)] == IGNORE_INDEX).all()
    assert labels[0] == IGNORE_INDEX
    assert _get(td, "attention_mask").all()
    assert _get(td, "truncated_tokens").tolist() == [0]


@pytest.mark.parametrize(
    "scheme, supervised",
    [
        ("inject-action-only", {SEGMENT_SEPARATOR, SEGMENT_ACTION}),
        ("inject-supervise-text", {SEGMENT_EVIDENCE, SEGMENT_SEPARATOR, SEGMENT_ACTION}),
        ("generate", {SEGMENT_EVIDENCE, SEGMENT_SEPARATOR, SEGMENT_ACTION}),
    ],
)
def test_label_mask_per_scheme(tokenizer, scheme, supervised):
    td = _builder(tokenizer).build(INSTRUCTION, CAPTION, torch.zeros(2, 3, dtype=torch.long), scheme=scheme)
    seg, mask = _get(td, "segment_ids"), _get(td, "label_mask")
    assert set(seg[mask].tolist()) == supervised
    # every position of a supervised segment is supervised, nothing else
    assert torch.equal(mask, torch.isin(seg, torch.tensor(sorted(supervised))))


def test_schemes_a_and_b_train_on_the_same_sequence(tokenizer):
    builder = _builder(tokenizer)
    a = builder.build(INSTRUCTION, CAPTION, torch.ones(2, 3, dtype=torch.long), scheme="generate")
    b = builder.build(INSTRUCTION, CAPTION, torch.ones(2, 3, dtype=torch.long), scheme="inject-supervise-text")
    assert (a == b).all()


def test_empty_caption_is_a_plain_vla_prompt(tokenizer):
    builder = _builder(tokenizer)
    td = builder.build(INSTRUCTION, "", None, scheme="inject-supervise-text")
    seg = _get(td, "segment_ids")
    assert not (seg == SEGMENT_EVIDENCE).any()
    # inference prompt: no action targets, only the separator is supervised
    assert (_get(td, "labels")[seg == SEGMENT_ACTION] == IGNORE_INDEX).all()
    assert seg[_get(td, "label_mask")].tolist() == [SEGMENT_SEPARATOR]


def test_batch_is_left_padded_with_actions_aligned(tokenizer):
    builder = _builder(tokenizer)
    actions = torch.arange(12).view(2, 2, 3)
    td = builder.build_batch([INSTRUCTION, "open the drawer"], [CAPTION, ""], actions, scheme="inject-action-only")
    assert td.batch_size == (2,)
    seg, mask = _get(td, "segment_ids"), _get(td, "attention_mask")
    assert (seg[:, -6:] == SEGMENT_ACTION).all()
    assert _get(td, "labels")[:, -6:].tolist() == [[0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 10, 11]]
    # the short row is padded on the left, and padding is never supervised
    single = builder.build("open the drawer", "", actions[1], scheme="inject-action-only")
    length = single[KEY, "input_ids"].shape[0]
    pad = seg.shape[1] - length
    assert pad > 0 and not mask[1, :pad].any() and mask[1, pad:].all()
    assert (seg[1, :pad] == SEGMENT_PAD).all() and not _get(td, "label_mask")[1, :pad].any()
    assert torch.equal(_get(td, "input_ids")[1, pad:], single[KEY, "input_ids"])


def test_caption_truncation_keeps_actions_and_closing_tag(tokenizer):
    long_caption = "<spatial>" + " ".join(f"the cube is at ({i},{i})." for i in range(80)) + "</spatial>"
    builder = _builder(tokenizer, max_length=64)
    actions = torch.full((2, 3), 9)
    td = builder.build(INSTRUCTION, long_caption, actions, scheme="inject-supervise-text")
    ids, seg = _get(td, "input_ids"), _get(td, "segment_ids")
    assert ids.shape[0] == 64  # filled to the budget, never beyond
    assert _get(td, "labels")[seg == SEGMENT_ACTION].tolist() == [9] * 6
    evidence = ids[seg == SEGMENT_EVIDENCE].tolist()
    full = tokenizer(long_caption, add_special_tokens=False).input_ids
    assert evidence[:-1] == full[: len(evidence) - 1]
    assert evidence[-1] == builder.close_id and tokenizer.decode(evidence).endswith("</spatial>")
    assert _get(td, "truncated_tokens").item() == len(full) - len(evidence)
    with pytest.raises(ValueError, match="exceeds the context budget of .* truncation='caption'"):
        _builder(tokenizer, max_length=64, truncation="error").build(
            INSTRUCTION, long_caption, actions, scheme="inject-action-only"
        )


def test_prompt_that_cannot_fit_raises(tokenizer):
    builder = _builder(tokenizer, max_length=12)
    with pytest.raises(ValueError, match="needs .* tokens without any caption .* max_length=12"):
        builder.build(INSTRUCTION, "", None, scheme="inject-action-only")


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"caption": "gripper at (1,2)"}, ValueError, "wrapped in <spatial>"),
        ({"scheme": "supervise-everything"}, ValueError, "Unknown scheme 'supervise-everything'. Available"),
        ({"action_tokens": torch.zeros(2, 4, dtype=torch.long)}, ValueError, r"\[chunk_size, action_dim\] = \[2, 3\]"),
        ({"action_tokens": torch.full((2, 3), 256)}, ValueError, r"must lie in \[0, 256\)"),
        ({"action_tokens": torch.zeros(2, 3)}, TypeError, "integer bin ids"),
        ({"instruction": None}, TypeError, "instruction must be a str"),
    ],
)
def test_bad_input(tokenizer, kwargs, error, match):
    args = {"instruction": INSTRUCTION, "caption": CAPTION, "action_tokens": None, "scheme": "inject-action-only", **kwargs}
    with pytest.raises(error, match=match):
        _builder(tokenizer).build(args["instruction"], args["caption"], args["action_tokens"], scheme=args["scheme"])


def test_batch_size_mismatch(tokenizer):
    with pytest.raises(ValueError, match="2 instructions but 1 captions"):
        _builder(tokenizer).build_batch([INSTRUCTION, INSTRUCTION], [""], scheme="inject-action-only")


def test_prompt_transform_matches_build_batch_on_any_batch_shape():
    from tensordict import NonTensorStack, TensorDict

    from talker_rl.modules import PromptTransform

    builder = PromptBuilder(load_default_tokenizer(), num_image_tokens=2, chunk_size=1, action_dim=2, use_state=False)
    instructions = ["lift the cube", "open the drawer", "push the mug", "lift it"]
    captions = ["<spatial>cube at (3,4)</spatial>", "", "", "<spatial>mug at (1,2)</spatial>"]
    tokens = torch.arange(8).reshape(4, 1, 2)
    flat = TensorDict({"language_instruction": NonTensorStack(*instructions), "caption": NonTensorStack(*captions),
                       "vla_action": {"tokens": tokens}}, batch_size=[4])
    expected = builder.build_batch(instructions, captions, tokens, scheme="inject-supervise-text")
    transform = PromptTransform(builder, scheme="inject-supervise-text")
    out = transform(flat.clone())
    for key in ("input_ids", "labels", "label_mask", "segment_ids", "attention_mask"):
        assert torch.equal(out["prompt", key], expected["prompt", key]), key
    grid = transform(flat.clone().reshape(2, 2))  # [2, 2]: the same prompts, row-major
    assert grid["prompt", "input_ids"].shape[:2] == (2, 2)
    assert torch.equal(grid["prompt", "input_ids"].reshape(4, -1), expected["prompt", "input_ids"])
    with pytest.raises(KeyError, match=r"PromptTransform: key 'caption' is missing. Annotate the demos"):
        transform(flat.exclude("caption"))
    with pytest.raises(ValueError, match="Unknown scheme 'cot'"):
        PromptTransform(builder, scheme="cot")
    assert transform.__class__(builder, scheme="inject-action-only", caption_key=None)(
        flat.exclude("caption"))["prompt", "segment_ids"].ne(4).all()  # no evidence segment at all
