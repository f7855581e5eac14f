"""MaskedBCLoss: masking proofs, gradient routing, reference equivalence, pad handling, bad input."""
import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import TensorDictModule
from torch.nn import functional as F

from talker_rl import schema
from talker_rl.modules import (
    LABELS_KEY,
    PromptTransform,
    SEGMENT_ACTION,
    SEGMENT_EVIDENCE,
    SEGMENT_SEPARATOR,
    InContextVLA,
)
from talker_rl.objectives import MaskedBCLoss

CAPTION = "<spatial>The gripper is at (12,30), depth 0.71; the red cube is at (40,52), depth 0.50.</spatial>"
PROMPT = "prompt"
TOKENS = ("vla_action", "tokens")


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
    return PromptTransform(policy.prompt_builder, scheme=scheme)(td)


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
def test_changing_an_action_target_changes_loss_and_gradients(scheme):
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme=scheme)
    td = _data(policy, scheme)
    reference = _loss_and_grads(loss_fn, td)
    changed = td.clone()
    tokens = changed.get(TOKENS).clone()
    tokens[0, -1, -1] = (tokens[0, -1, -1] + 128) % 256
    changed.set(TOKENS, tokens)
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
    # under (c) evidence labels are never read, even when a (b) prompt marks them supervised
    loss_c = MaskedBCLoss(policy, scheme="inject-action-only")
    td_b = _data(policy, "inject-supervise-text")
    changed = td_b.clone()
    changed.set(LABELS_KEY, torch.where(td_b[PROMPT, "segment_ids"] == SEGMENT_EVIDENCE, 5, td_b.get(LABELS_KEY)))
    _assert_same(_loss_and_grads(loss_c, td_b), _loss_and_grads(loss_c, changed))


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


def _reference_terms(policy, td, pad):
    """Per-sample lists of action (+ separator) and evidence nll terms, computed one by one."""
    prompts = td[PROMPT]
    seq = policy.sequence_outputs(
        td, input_ids=prompts["input_ids"], attention_mask=prompts["attention_mask"], segment_ids=prompts["segment_ids"]
    )
    hidden, action_logits = seq["hidden"], seq["action_logits"]
    tokens = td["vla_action", "tokens"]
    action_terms, text_terms, hits = [[] for _ in range(3)], [[] for _ in range(3)], []
    for b in range(3):
        for h in range(2):
            if pad[b, h]:
                continue
            for a in range(3):
                logits = action_logits[b, h, a]
                action_terms[b].append(F.cross_entropy(logits[None], tokens[b, h, a][None]))
                hits.append(float(logits.argmax() == tokens[b, h, a]))
        for p in range(1, prompts["input_ids"].shape[1]):
            seg = int(prompts["segment_ids"][b, p])
            if seg in (SEGMENT_SEPARATOR, SEGMENT_EVIDENCE):
                term = F.cross_entropy(policy.text_logits(hidden[b, p - 1])[None], prompts["input_ids"][b, p][None])
                (action_terms if seg == SEGMENT_SEPARATOR else text_terms)[b].append(term)
    return action_terms, text_terms, hits


PAD = torch.tensor([[False, False], [False, True], [False, False]])


def test_equals_a_naive_reference():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme="inject-supervise-text", text_coef=0.5)
    td = _data(policy, "inject-supervise-text", pad=PAD)
    out = loss_fn(td)
    action_terms, text_terms, hits = _reference_terms(policy, td, PAD)
    flat_action = [t for row in action_terms for t in row]
    flat_text = [t for row in text_terms for t in row]
    torch.testing.assert_close(out["loss_action"], torch.stack(flat_action).mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_text"], 0.5 * torch.stack(flat_text).mean(), rtol=1e-5, atol=1e-6)
    assert out["num_action_tokens"] == 5 * 3 + 3  # 5 unpadded steps x 3 dims + 3 separators
    assert out["num_text_tokens"] == len(flat_text)
    torch.testing.assert_close(out["action_accuracy"], torch.tensor(sum(hits) / len(hits)))
    assert not out["action_accuracy"].requires_grad and out["loss_action"].requires_grad


@pytest.mark.parametrize("reduction", ["none", "mean", "sum"])
@pytest.mark.parametrize("normalization", ["group_mean", "sum"])
def test_reductions_and_eq2_weighting(reduction, normalization):
    policy = _policy()
    td = _data(policy, "inject-supervise-text", pad=PAD)
    out = MaskedBCLoss(policy, scheme="inject-supervise-text", reduction=reduction, normalization=normalization)(td)
    action_terms, text_terms, _ = _reference_terms(policy, td, PAD)
    sums = {"action": torch.stack([torch.stack(r).sum() for r in action_terms]),
            "text": torch.stack([torch.stack(r).sum() if r else torch.zeros(()) for r in text_terms])}
    counts = {"action": sum(len(r) for r in action_terms), "text": sum(len(r) for r in text_terms)}
    for group, key in (("action", "loss_action"), ("text", "loss_text")):
        per_sample = sums[group] if normalization == "sum" else sums[group] * 3 / counts[group]
        expected = {"none": per_sample, "mean": per_sample.mean(), "sum": per_sample.sum()}[reduction]
        torch.testing.assert_close(out[key], expected, rtol=1e-5, atol=1e-5)
    assert out["loss_action"].shape == ((3,) if reduction == "none" else ())
    if normalization == "group_mean" and reduction == "mean":  # the token mean of the group over the batch
        torch.testing.assert_close(out["loss_action"], sums["action"].sum() / counts["action"], rtol=1e-5, atol=1e-6)


def test_any_batch_shape():
    policy = _policy()
    td = _data(policy, "inject-supervise-text", pad=PAD)
    flat = MaskedBCLoss(policy, scheme="inject-supervise-text", reduction="none")(td)
    # [3] -> [1, 3]: the same per-sample values in a 2-D batch
    grid = MaskedBCLoss(policy, scheme="inject-supervise-text", reduction="none")(td.unsqueeze(0))
    assert grid["loss_action"].shape == (1, 3)
    torch.testing.assert_close(grid["loss_action"][0], flat["loss_action"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grid["loss_text"][0], flat["loss_text"], rtol=1e-5, atol=1e-6)
    for key in ("action_accuracy", "num_action_tokens", "num_text_tokens"):
        torch.testing.assert_close(grid[key], flat[key])
    # a 2-D batch built from scratch: 2 x 3 rows (the prompts are built on the [2, 3] batch directly)
    pair = torch.stack([td.exclude(PROMPT), td.exclude(PROMPT)], 0)
    pair = PromptTransform(policy.prompt_builder, scheme="inject-supervise-text")(pair)
    out = MaskedBCLoss(policy, scheme="inject-supervise-text")(pair)
    torch.testing.assert_close(out["loss_action"], MaskedBCLoss(policy, scheme="inject-supervise-text")(td)["loss_action"],
                               rtol=1e-5, atol=1e-6)


class _BagOfTokensPolicy(torch.nn.Module):
    """A second policy class: bag-of-embeddings over the prompt, no transformer, no images."""

    def __init__(self, vocab=1100, width=16, horizon=2, dim=3, bins=256):
        super().__init__()
        self.embed = torch.nn.Embedding(vocab, width)
        self.action_head = torch.nn.Linear(width, horizon * dim * bins)
        self.text_head = torch.nn.Linear(width, vocab)
        self.shape = (horizon, dim, bins)

    def forward(self, input_ids, attention_mask):
        tokens = self.embed(input_ids) * attention_mask.unsqueeze(-1)
        pooled = tokens.cumsum(-2)  # causal: position i sees tokens <= i
        actions = self.action_head(pooled[..., -1, :]).unflatten(-1, self.shape)
        return actions, self.text_head(pooled)


def test_works_for_another_policy_class():
    torch.manual_seed(0)
    module = _BagOfTokensPolicy()
    actor = TensorDictModule(module, in_keys=[(PROMPT, "input_ids"), (PROMPT, "attention_mask")],
                             out_keys=[("vla_action", "logits"), (PROMPT, "text_logits")])
    td = _data(_policy(), "inject-supervise-text", pad=PAD)
    loss_fn = MaskedBCLoss(actor, scheme="inject-supervise-text")
    assert "actor_network_params" in dict(loss_fn.named_children()) or hasattr(loss_fn, "actor_network_params")
    out = loss_fn(td)
    (out["loss_action"] + out["loss_text"]).backward()
    assert module.action_head.weight.grad is not None and module.text_head.weight.grad.abs().sum() > 0
    assert out["num_action_tokens"] == 5 * 3 + 3
    # reference: cross-entropy of the module's own outputs
    actions, text = module(td[PROMPT, "input_ids"], td[PROMPT, "attention_mask"])
    keep = ~PAD.unsqueeze(-1).expand(3, 2, 3)
    tokens = td["vla_action", "tokens"]
    seg = td[PROMPT, "segment_ids"][:, 1:]
    sep = seg == SEGMENT_SEPARATOR
    nll = F.cross_entropy(actions[keep], tokens[keep], reduction="sum") + F.cross_entropy(
        text[:, :-1][sep], td[PROMPT, "input_ids"][:, 1:][sep], reduction="sum")
    torch.testing.assert_close(out["loss_action"], nll / (5 * 3 + 3), rtol=1e-5, atol=1e-6)
    # an action-only policy: no text logits at all
    action_only = TensorDictModule(lambda ids, mask: module(ids, mask)[0],
                                   in_keys=[(PROMPT, "input_ids"), (PROMPT, "attention_mask")],
                                   out_keys=[("vla_action", "logits")])
    loss_a = MaskedBCLoss(action_only, use_text_logits=False)
    out_a = loss_a(td)
    assert out_a["num_action_tokens"] == 5 * 3 and out_a["separator_accuracy"] == 0


def test_the_actor_is_functional():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy)
    params = dict(loss_fn.actor_network_params.flatten_keys(".").items())
    assert {id(p) for p in params.values()} >= {id(p) for p in policy.parameters()}  # the same tensors
    td = _data(policy, "inject-action-only")
    loss_fn(td)["loss_action"].backward()
    assert all(p.grad is not None for p in policy.token_head.parameters())  # gradients reach the policy


def test_padded_steps_are_excluded():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy)
    pad = torch.tensor([[False, True], [False, False], [True, True]])
    td = _data(policy, "inject-action-only", pad=pad)
    reference = _loss_and_grads(loss_fn, td)
    changed = td.clone()
    tokens = changed.get(TOKENS).clone()
    tokens[0, 1] = 0  # the padded second step of row 0
    tokens[2] = 7  # row 2 is all padding
    changed.set(TOKENS, tokens)
    _assert_same(reference, _loss_and_grads(loss_fn, changed))


def test_accepts_other_keys():
    policy = _policy()
    td = _data(policy, "inject-action-only")
    reference = MaskedBCLoss(policy)(td)
    renamed = td.clone()
    renamed.rename_key_((PROMPT, "labels"), "my_labels")
    renamed.rename_key_(TOKENS, "my_targets")
    loss_fn = MaskedBCLoss(policy)
    loss_fn.set_keys(labels="my_labels", action_target="my_targets")
    torch.testing.assert_close(loss_fn(renamed)["loss_action"], reference["loss_action"], rtol=0, atol=0)
    assert "my_labels" in loss_fn.in_keys and "my_targets" in loss_fn.in_keys
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss_fn.set_keys(logits="x")


@pytest.mark.parametrize(
    "edit, error, match",
    [
        (lambda td: td.exclude((PROMPT, "label_mask")), KeyError, r"\('prompt', 'label_mask'\) \(label_mask\) is missing"),
        (lambda td: td.exclude((PROMPT, "input_ids")), KeyError, r"must write the text logits.*build them with PromptTransform"),
        (lambda td: td.exclude(TOKENS), KeyError, r"\('vla_action', 'tokens'\) \(action_target\) is missing"),
        (lambda td: td.set("action_is_pad", torch.zeros(3, dtype=torch.bool)), ValueError,
         r"must be shaped \[\*B, chunk_size\] = \[3, 2\]"),
        (lambda td: td.set("action_is_pad", torch.zeros(3, 2, 1, dtype=torch.bool)), ValueError, r"got \(3, 2, 1\)"),
        (lambda td: td.set(TOKENS, torch.zeros(3, 2, 4, dtype=torch.long)), ValueError,
         r"action logits \(3, 2, 3, 256\) do not match the targets \(3, 2, 4\)"),
    ],
)
def test_bad_input(edit, error, match):
    policy = _policy()
    td = _data(policy, "inject-action-only")
    with pytest.raises(error, match=match):
        MaskedBCLoss(policy)(edit(td))


def test_options():
    policy = _policy()
    with pytest.raises(ValueError, match="Unknown scheme 'cot'"):
        MaskedBCLoss(policy, scheme="cot")
    with pytest.raises(ValueError, match="text_coef must be >= 0"):
        MaskedBCLoss(policy, text_coef=-1)
    with pytest.raises(ValueError, match=r"Unknown reduction 'avg'. Available: \['none', 'mean', 'sum'\]"):
        MaskedBCLoss(policy, reduction="avg")
    with pytest.raises(ValueError, match=r"use_text_logits=False \(an action-only policy\) cannot supervise"):
        MaskedBCLoss(policy, scheme="generate", use_text_logits=False)
    with pytest.raises(ValueError, match=r"Unknown normalization 'tokens'"):
        MaskedBCLoss(policy, normalization="tokens")
    assert "loss_text" not in MaskedBCLoss(policy)(_data(policy, "inject-action-only")).keys()


def test_vmap_over_the_batch():
    """torch.vmap runs the forward (it refuses data-dependent Python branches such as bool(tensor))."""
    torch.manual_seed(0)
    module = _BagOfTokensPolicy()
    actor = TensorDictModule(module, in_keys=[(PROMPT, "input_ids"), (PROMPT, "attention_mask")],
                             out_keys=[("vla_action", "logits"), (PROMPT, "text_logits")])
    td = _data(_policy(), "inject-supervise-text", pad=PAD).select(
        *[(PROMPT, k) for k in ("input_ids", "attention_mask", "labels", "label_mask", "segment_ids")], TOKENS,
        "action_is_pad")
    loss_fn = MaskedBCLoss(actor, scheme="inject-supervise-text", reduction="none", normalization="sum")
    reference = loss_fn(td)
    mapped = torch.vmap(lambda row: loss_fn(row.unsqueeze(0)).select("loss_action", "loss_text"))(td)
    for key in ("loss_action", "loss_text"):  # Eq. 2 sums are per sample: the same with or without vmap
        torch.testing.assert_close(mapped[key].squeeze(-1), reference[key], rtol=1e-5, atol=1e-5)


def test_gaussian_targets_equal_a_hand_computed_cross_entropy():
    policy = _policy()
    td = _data(policy, "inject-action-only")
    sigma = 1.5
    out = MaskedBCLoss(policy, label_sigma=sigma, normalization="sum", reduction="none")(td)
    logits = policy(td.copy(), logits_only=True)["vla_action", "logits"].float()
    labels = td.get(TOKENS)
    bins = torch.arange(256).float()
    expected = torch.zeros(3)
    for b in range(3):
        for h in range(2):
            for a in range(3):
                q = torch.exp(-0.5 * ((bins - labels[b, h, a].float()) / sigma) ** 2)
                q = q / q.sum()
                expected[b] -= (q * logits[b, h, a].log_softmax(-1)).sum()
    # the separator keeps its one-hot target: take it from the one-hot loss
    one_hot = MaskedBCLoss(policy, normalization="sum", reduction="none")(td)["loss_action"]
    hard = -logits.log_softmax(-1).gather(-1, labels.unsqueeze(-1)).squeeze(-1).sum((-2, -1))
    torch.testing.assert_close(out["loss_action"], expected + (one_hot - hard), rtol=1e-5, atol=1e-4)


def test_gaussian_targets_give_credit_to_near_misses_and_keep_the_mask():
    policy = _policy()
    td = _data(policy, "inject-action-only", pad=torch.tensor([[False, True], [False, False], [False, False]]))
    loss = MaskedBCLoss(policy, label_sigma=2.0)
    base = _loss_and_grads(loss, td)
    masked = td.clone()
    masked.get(TOKENS)[0, 1] = (masked.get(TOKENS)[0, 1] + 100) % 256  # a padded step: never read
    _assert_same(base, _loss_and_grads(loss, masked))
    # a logit bump one bin from the label lowers the loss only with soft targets
    labels = td.get(TOKENS)
    logits = torch.zeros(3, 2, 3, 256)
    neighbour = torch.where(labels < 255, labels + 1, labels - 1)
    near = logits.clone().scatter_(-1, neighbour.unsqueeze(-1), 5.0)
    module = TensorDictModule(lambda x: x, in_keys=[("logits_in",)], out_keys=[schema.ACTION_LOGITS_KEY])
    for sigma, lower in ((0.0, False), (2.0, True)):
        fn = MaskedBCLoss(module, label_sigma=sigma, use_text_logits=False)
        flat = fn(td.clone().set("logits_in", logits))["loss_action"]
        bumped = fn(td.clone().set("logits_in", near))["loss_action"]
        assert bool(bumped < flat) is lower, sigma
    out = loss(td)
    assert 0 <= float(out["action_bin_error"]) <= 255
    with pytest.raises(ValueError, match=r"label_sigma must be >= 0 bins"):
        MaskedBCLoss(policy, label_sigma=-1.0)


@pytest.mark.parametrize("scheme", ["inject-action-only", "inject-supervise-text", "generate"])
def test_text_logits_at_the_supervised_positions_only_give_the_same_loss_and_gradients(scheme):
    """select_text_positions (the default with InContextVLA) against the dense [*B, L, vocab] path."""
    policy = _policy()
    td = _data(policy, scheme, pad=PAD)  # row 1 has no caption: rows differ in supervised positions
    sparse_fn = MaskedBCLoss(policy, scheme=scheme, text_coef=0.5)
    dense_fn = MaskedBCLoss(policy, scheme=scheme, text_coef=0.5, select_text_positions=False)
    assert sparse_fn.select_text_positions and not dense_fn.select_text_positions
    sparse, dense = _loss_and_grads(sparse_fn, td), _loss_and_grads(dense_fn, td)
    for key in dense[0].keys():
        torch.testing.assert_close(sparse[0][key], dense[0][key], rtol=1e-6, atol=1e-7, msg=key)
    for name in dense[1]:
        torch.testing.assert_close(sparse[1][name], dense[1][name], rtol=1e-5, atol=1e-7, msg=name)
    if scheme != "inject-action-only":
        assert float(dense[0]["num_text_tokens"]) > 0


def test_the_policy_writes_the_logits_of_the_asked_positions():
    policy = _policy()
    td = _data(policy, "inject-supervise-text")
    dense = policy(td.copy(), logits_only=True)[PROMPT, "text_logits"]  # [3, L, vocab]
    positions = torch.tensor([[0, 5, 7], [2, 2, 0], [9, 1, 3]])
    asked = policy(td.copy().set((PROMPT, "text_logits_positions"), positions), logits_only=True)
    assert (PROMPT, "text_logits") not in asked.keys(True)  # the [*B, L, vocab] tensor is never built
    selected = asked[PROMPT, "selected_text_logits"]
    assert selected.shape == (3, 3, dense.shape[-1])
    for row in range(3):
        torch.testing.assert_close(selected[row], dense[row, positions[row]], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"text_logits_positions.* must lie in \[0, "):
        policy(td.copy().set((PROMPT, "text_logits_positions"), positions + 1000), logits_only=True)
    with pytest.raises(ValueError, match=r"must be int64 \[\*B, P\] with \*B = \[3\]"):
        policy(td.copy().set((PROMPT, "text_logits_positions"), positions.float()), logits_only=True)


def test_supervised_positions_are_ascending_and_padded():
    from talker_rl.objectives._bc import _supervised_positions

    used = torch.tensor([[False, True, False, True], [False, False, False, False], [True, False, False, False]])
    positions, valid = _supervised_positions(used)
    assert positions.tolist() == [[1, 3], [0, 0], [0, 0]]
    assert valid.tolist() == [[True, True], [False, False], [True, False]]
