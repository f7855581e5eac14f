"""MaskedBCLoss: masking proofs, gradient routing, reference equivalence, pad handling, bad input."""
import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torch.nn import functional as F

from talker_rl import schema
from talker_rl.modules import (
    LABELS_KEY,
    SEGMENT_ACTION,
    SEGMENT_EVIDENCE,
    SEGMENT_SEPARATOR,
    InContextVLA,
)
from talker_rl.objectives import MaskedBCLoss

CAPTION = "<spatial>The gripper is at (12,30), depth 0.71; the red cube is at (40,52), depth 0.50.</spatial>"
PROMPT = "prompt"


def _policy():
    torch.manual_seed(0)
    return InContextVLA(action_dim=3, chunk_size=2, state_dim=2, hidden_size=32, num_layers=2, num_heads=2,
                        image_patch_size=4, image_grid_size=2)


def _data(policy, scheme, *, pad=None):
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (3, 3, 16, 16), dtype=torch.uint8, generator=g),
                "state": torch.randn(3, 2, generator=g),
            },
            "language_instruction": NonTensorStack("pick up the red cube", "open the drawer", "lift the mug"),
            "vla_action": {"tokens": torch.randint(0, 256, (3, 2, 3), generator=g)},
            "action_is_pad": torch.zeros(3, 2, dtype=torch.bool) if pad is None else pad,
        },
        batch_size=[3],
    ).set(schema.CAPTION_KEY, NonTensorStack(CAPTION, "", CAPTION.replace("red cube", "mug")))
    return td.update(policy.build_prompts(td, scheme=scheme))


def _loss_and_grads(loss_fn, td):
    loss_fn.actor_network.zero_grad(set_to_none=True)
    out = loss_fn(td)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    total.backward()
    grads = {n: p.grad.clone() for n, p in loss_fn.actor_network.named_parameters() if p.grad is not None}
    return out, grads


def _assert_same(a, b):
    out_a, grads_a = a
    out_b, grads_b = b
    for key in out_a.keys():
        torch.testing.assert_close(out_b[key], out_a[key], rtol=0, atol=0, msg=key)
    assert grads_a.keys() == grads_b.keys()
    for name in grads_a:
        torch.testing.assert_close(grads_b[name], grads_a[name], rtol=0, atol=0, msg=name)


def _differs(a, b):
    return any(not torch.equal(a[1][n], b[1][n]) for n in a[1]) and not torch.equal(
        a[0]["loss_action"] + a[0].get("loss_text", 0), b[0]["loss_action"] + b[0].get("loss_text", 0)
    )


@pytest.mark.parametrize("scheme", ["inject-action-only", "inject-supervise-text", "generate"])
def test_labels_at_masked_positions_change_nothing(scheme):
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme=scheme)
    td = _data(policy, scheme)
    reference = _loss_and_grads(loss_fn, td)
    masked = ~td[PROMPT, "label_mask"]
    assert masked.sum() > 20
    for garbage in (10**9, -(10**9), 7):  # huge targets, out of any vocabulary, or a plain other id
        changed = td.clone()
        changed.set(LABELS_KEY, torch.where(masked, torch.full_like(td.get(LABELS_KEY), garbage), td.get(LABELS_KEY)))
        _assert_same(reference, _loss_and_grads(loss_fn, changed))


@pytest.mark.parametrize("scheme", ["inject-action-only", "inject-supervise-text", "generate"])
def test_changing_an_action_label_changes_loss_and_gradients(scheme):
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme=scheme)
    td = _data(policy, scheme)
    reference = _loss_and_grads(loss_fn, td)
    changed = td.clone()
    labels = changed.get(LABELS_KEY).clone()
    labels[0, -1] = (labels[0, -1] + 128) % 256
    changed.set(LABELS_KEY, labels)
    assert _differs(reference, _loss_and_grads(loss_fn, changed))


def test_evidence_labels_matter_only_when_text_is_supervised():
    policy = _policy()
    results = {}
    for scheme in ("inject-action-only", "inject-supervise-text"):
        loss_fn = MaskedBCLoss(policy, scheme=scheme)
        td = _data(policy, scheme)
        evidence = td[PROMPT, "segment_ids"] == SEGMENT_EVIDENCE
        changed = td.clone()
        changed.set(LABELS_KEY, torch.where(evidence, 5, td.get(LABELS_KEY)))
        results[scheme] = (_loss_and_grads(loss_fn, td), _loss_and_grads(loss_fn, changed))
    _assert_same(*results["inject-action-only"])
    assert _differs(*results["inject-supervise-text"])


def test_evidence_tokens_still_drive_the_actions_in_scheme_c():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme="inject-action-only")
    td = _data(policy, "inject-action-only")
    captured = {}

    def keep(module, inputs, output):
        output.retain_grad()
        captured["embeddings"] = output

    handle = policy.model.get_input_embeddings().register_forward_hook(keep)
    try:
        out = loss_fn(td)
        out["loss_action"].backward()
    finally:
        handle.remove()
    grad = captured["embeddings"].grad.norm(dim=-1)  # [B, L]
    segments = td[PROMPT, "segment_ids"]
    evidence = segments == SEGMENT_EVIDENCE
    assert evidence[0].any() and not evidence[1].any()
    assert (grad[evidence] > 0).all()  # every evidence token influences the supervised action logits
    # the supervised tokens are never targets of a text loss in (c): only actions and separators
    assert set(segments[td[PROMPT, "label_mask"]].tolist()) == {SEGMENT_SEPARATOR, SEGMENT_ACTION}


def test_equals_a_naive_reference():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme="inject-supervise-text", text_coef=0.5)
    pad = torch.tensor([[False, False], [False, True], [False, False]])
    td = _data(policy, "inject-supervise-text", pad=pad)
    out = loss_fn(td)
    prompts = td[PROMPT]
    seq = policy.sequence_outputs(
        td, input_ids=prompts["input_ids"], attention_mask=prompts["attention_mask"], segment_ids=prompts["segment_ids"]
    )
    hidden, action_logits = seq["hidden"], seq["action_logits"]
    tokens = td["vla_action", "tokens"]
    action_terms, text_terms, hits = [], [], []
    for b in range(3):
        for h in range(2):
            if pad[b, h]:
                continue
            for a in range(3):
                logits = action_logits[b, h, a]
                action_terms.append(F.cross_entropy(logits[None], tokens[b, h, a][None]))
                hits.append(float(logits.argmax() == tokens[b, h, a]))
        for p in range(1, prompts["input_ids"].shape[1]):
            seg = int(prompts["segment_ids"][b, p])
            if seg in (SEGMENT_SEPARATOR, SEGMENT_EVIDENCE):
                term = F.cross_entropy(policy.text_logits(hidden[b, p - 1])[None], prompts["input_ids"][b, p][None])
                (action_terms if seg == SEGMENT_SEPARATOR else text_terms).append(term)
    torch.testing.assert_close(out["loss_action"], torch.stack(action_terms).mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_text"], 0.5 * torch.stack(text_terms).mean(), rtol=1e-5, atol=1e-6)
    assert out["num_action_tokens"] == 5 * 3 + 3  # 5 unpadded steps x 3 dims + 3 separators
    assert out["num_text_tokens"] == len(text_terms)
    torch.testing.assert_close(out["action_accuracy"], torch.tensor(sum(hits) / len(hits)))
    assert not out["action_accuracy"].requires_grad and out["loss_action"].requires_grad


def test_padded_steps_are_excluded():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy)
    pad = torch.tensor([[False, True], [False, False], [True, True]])
    td = _data(policy, "inject-action-only", pad=pad)
    reference = _loss_and_grads(loss_fn, td)
    changed = td.clone()
    labels = changed.get(LABELS_KEY).clone()
    labels[0, -3:] = 0  # the padded second step of row 0
    labels[2, -6:] = 0  # row 2 is all padding
    changed.set(LABELS_KEY, labels)
    _assert_same(reference, _loss_and_grads(loss_fn, changed))


def test_loss_builds_missing_prompts_and_accepts_other_keys():
    policy = _policy()
    td = _data(policy, "inject-action-only")
    built = MaskedBCLoss(policy)(td.exclude(PROMPT))
    renamed = td.clone()
    renamed.rename_key_((PROMPT, "labels"), "my_labels")
    loss_fn = MaskedBCLoss(policy)
    loss_fn.set_keys(labels="my_labels")
    torch.testing.assert_close(loss_fn(renamed)["loss_action"], built["loss_action"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(logits="x")


@pytest.mark.parametrize(
    "edit, error, match",
    [
        (lambda td: td.exclude((PROMPT, "label_mask")), KeyError, r"\('prompt', 'label_mask'\) \(label_mask\) is missing"),
        (lambda td: td.set("action_is_pad", torch.zeros(3, dtype=torch.bool)), ValueError, r"must be shaped \[B, chunk_size\] = \[3, 2\]"),
        (lambda td: td.set("action_is_pad", torch.zeros(3, 2, 1, dtype=torch.bool)), ValueError, r"got \(3, 2, 1\)"),
        (lambda td: td.reshape(1, 3), ValueError, "expects a flat batch"),
    ],
)
def test_bad_input(edit, error, match):
    policy = _policy()
    td = _data(policy, "inject-action-only")
    with pytest.raises(error, match=match):
        MaskedBCLoss(policy)(edit(td))


def test_scheme_mismatch_and_options():
    policy = _policy()
    td = _data(policy, "inject-supervise-text")
    with pytest.raises(ValueError, match="supervise evidence tokens but the loss scheme is 'inject-action-only'"):
        MaskedBCLoss(policy, scheme="inject-action-only")(td)
    with pytest.raises(ValueError, match="Unknown scheme 'cot'"):
        MaskedBCLoss(policy, scheme="cot")
    with pytest.raises(ValueError, match="text_coef must be >= 0"):
        MaskedBCLoss(policy, text_coef=-1)
    assert "loss_text" not in MaskedBCLoss(policy)(_data(policy, "inject-action-only")).keys()
