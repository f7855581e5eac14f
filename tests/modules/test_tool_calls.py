"""Policy-driven tool calls: InContextVLA's call head, ToolCallingPolicy (exact values), SFT of the call token."""
import json

import pytest
import torch
from tensordict import NonTensorStack
from torchrl.envs.utils import ExplorationType, set_exploration_type

from talker_rl import schema
from talker_rl.data import EvidenceConfig, build_evidence
from talker_rl.modules import InContextVLA, PromptTransform, ToolCallingPolicy
from talker_rl.objectives import MaskedBCLoss
from talker_rl.testing import PointTabletopEnv

CAPTION = "<spatial>The gripper is at (12,30), depth 0.71; the red cube is at (40,52), depth 0.50.</spatial>"
CONFIG = {"seed": 0}
ACTION_KEYS = [("vla_action", "tokens"), ("vla_action", "chunk"), ("vla_action", "log_probs"), ("vla_action", "logits")]
CALL_KEYS = [schema.TOOL_CALL_LOGITS_KEY, schema.TOOL_CALL_KEY, schema.TOOL_CALL_LOG_PROB_KEY]


def _policy(seed=0, **kw):
    torch.manual_seed(seed)
    kw = {
        "action_dim": 4, "chunk_size": 2, "state_dim": 4, "hidden_size": 32, "num_layers": 1, "num_heads": 2,
        "image_patch_size": 4, "image_grid_size": 2, "tool_calls": True, **kw,
    }
    return InContextVLA(**kw).eval()


def _force(policy, call: bool):
    with torch.no_grad():
        policy.call_head.weight.zero_()
        policy.call_head.bias.copy_(torch.tensor([0.0, 1e4 if call else -1e4]))
    return policy


_ENV_ROWS = {}


def _rows(n=6):
    """``n`` reset observations of the point env (different seeds), as a batch ``[n]``."""
    if n not in _ENV_ROWS:
        env = PointTabletopEnv(image_size=16)
        rows = []
        for seed in range(n):
            env.set_seed(seed)
            rows.append(env.reset())
        _ENV_ROWS[n] = torch.stack(rows)
    return _ENV_ROWS[n].clone()


def _with_captions(td, captions):
    td = td.clone()
    td.set(schema.CAPTION_KEY, NonTensorStack(*captions))
    return td


def _split_at_the_median(policy, td):
    """Shift the call bias so that exactly half of the rows call (the decision stays the head's own)."""
    with torch.no_grad():
        logits = policy(_with_captions(td, [""] * td.shape[0]))[schema.TOOL_CALL_LOGITS_KEY]
        margin = logits[:, 1] - logits[:, 0]
        threshold = margin.sort().values[td.shape[0] // 2 - 1 : td.shape[0] // 2 + 1].mean()
        policy.call_head.bias[1] -= threshold
    return margin > threshold


# -- the call head -------------------------------------------------------------------------------------
def test_call_head_is_off_by_default_and_additive():
    plain, caller = _policy(tool_calls=False), _policy()
    assert plain.call_head is None and schema.TOOL_CALL_KEY not in plain.out_keys
    assert all(k in caller.out_keys for k in CALL_KEYS)
    # the call head is built last: every other weight is the one of the policy without it
    extra = set(caller.state_dict()) - set(plain.state_dict())
    assert extra == {"call_head.weight", "call_head.bias"}
    for name, value in plain.state_dict().items():
        assert torch.equal(caller.state_dict()[name], value), name
    td = _with_captions(_rows(2), [CAPTION, ""])
    a = plain.get_new_version(return_logits=True)(td.clone())
    b = caller.get_new_version(return_logits=True)(td.clone())
    for key in ACTION_KEYS:
        assert torch.equal(a[key], b[key]), key
    with pytest.raises(ValueError, match="evidence='inject'"):
        _policy(evidence="generate")


def test_call_decision_ignores_the_caption_and_reads_greedy_or_sampled():
    policy = _policy()
    td = _rows(4)
    empty = policy(_with_captions(td, [""] * 4))
    full = policy(_with_captions(td, [CAPTION] * 4))
    # same prompt lengths in each batch, so no padding difference: the call logits are bit-identical
    assert torch.equal(empty[schema.TOOL_CALL_LOGITS_KEY], full[schema.TOOL_CALL_LOGITS_KEY])
    assert not torch.equal(empty["vla_action", "log_probs"], full["vla_action", "log_probs"])
    logits = empty[schema.TOOL_CALL_LOGITS_KEY]
    assert logits.shape == (4, 2) and empty[schema.TOOL_CALL_KEY].dtype == torch.int64
    assert torch.equal(empty[schema.TOOL_CALL_KEY], logits.argmax(-1))
    expected = logits.log_softmax(-1).gather(-1, empty[schema.TOOL_CALL_KEY].unsqueeze(-1)).squeeze(-1)
    assert torch.equal(empty[schema.TOOL_CALL_LOG_PROB_KEY], expected)
    # sampled: a fair head gives both decisions; the log-prob is the sampled token's, recomputed by log_prob
    with torch.no_grad():
        policy.call_head.weight.zero_()
        policy.call_head.bias.zero_()
    big = _rows(6).expand(4, 6).reshape(24).clone()
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = policy(_with_captions(big, [""] * 24))
    tokens = sampled[schema.TOOL_CALL_KEY]
    assert 0 < int(tokens.sum()) < 24
    torch.testing.assert_close(sampled[schema.TOOL_CALL_LOG_PROB_KEY], torch.full((24,), 0.5).log())
    stored = sampled.exclude(schema.TOOL_CALL_LOG_PROB_KEY)
    recomputed = policy.log_prob(stored)[schema.TOOL_CALL_LOG_PROB_KEY]
    torch.testing.assert_close(recomputed, torch.full((24,), 0.5).log())


def test_teacher_forced_pass_writes_caption_free_call_logits():
    policy = _policy()
    td = _with_captions(_rows(3), [CAPTION, "", CAPTION])
    td["vla_action", "tokens"] = torch.zeros(3, 2, 4, dtype=torch.long)
    prompts = PromptTransform(policy.prompt_builder, scheme="inject-action-only")(td.clone())
    forced = policy(prompts, logits_only=True)
    assert schema.TOOL_CALL_KEY not in forced.keys(True)  # logits only: nothing sampled
    acting = policy(_with_captions(td, [""] * 3))[schema.TOOL_CALL_LOGITS_KEY]
    # the teacher-forced prompts hold captions (and left padding), the acting ones none: same decision logits
    torch.testing.assert_close(forced[schema.TOOL_CALL_LOGITS_KEY], acting, rtol=1e-5, atol=1e-5)


# -- ToolCallingPolicy -----------------------------------------------------------------------------------
def test_values_are_exactly_the_policys_on_each_pass():
    policy = _policy().get_new_version(return_logits=True)
    td = _rows(6)
    calls = _split_at_the_median(policy, td)
    assert 0 < int(calls.sum()) < 6
    wrapper = ToolCallingPolicy(policy, CONFIG)
    with torch.no_grad():
        out = wrapper(td.clone())
        empty = policy(_with_captions(td, [""] * 6))
        rows = calls.nonzero().squeeze(-1)
        rendered = list(build_evidence(CONFIG)(td[rows])[schema.CAPTION_KEY])
        called = policy(_with_captions(td[rows], rendered))
    assert torch.equal(out[schema.TOOL_CALL_KEY].bool(), calls)
    assert torch.equal(out[schema.TOOL_CALL_COUNT_KEY], calls.long())
    assert out[schema.TOOL_CALL_PARSED_KEY].shape == (6, 1) and bool(out[schema.TOOL_CALL_PARSED_KEY].all())
    captions = list(out[schema.CAPTION_KEY])
    assert [c != "" for c in captions] == calls.tolist()  # empty exactly on the rows that did not call
    assert [captions[i] for i in rows.tolist()] == rendered and all(c.startswith("<spatial>") for c in rendered)
    for key in ACTION_KEYS:
        assert torch.equal(out[key][calls], called[key]), key  # bit-identical to the policy on the called rows
        assert torch.equal(out[key][~calls], empty[key][~calls]), key  # and to the policy on empty captions
    for key in CALL_KEYS:
        assert torch.equal(out[key], empty[key]), key  # the decision is the caption-free pass's
    assert set(wrapper.out_keys) >= {*ACTION_KEYS, *CALL_KEYS, schema.CAPTION_KEY, schema.TOOL_CALL_COUNT_KEY}
    assert schema.CAPTION_KEY not in wrapper.in_keys


def test_stored_decisions_recompute_their_log_probs():
    """GRPO's ratio: a stored row (the caption read, the tokens) gives back both behaviour log-probs in one pass."""
    policy = _policy()
    td = _rows(6)
    _split_at_the_median(policy, td)
    wrapper = ToolCallingPolicy(policy, CONFIG)
    torch.manual_seed(0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = wrapper(td.clone())
    stored = out.select(*wrapper.replay_keys)
    behaviour = {k: stored.get(k).clone() for k in (("vla_action", "log_probs"), schema.TOOL_CALL_LOG_PROB_KEY)}
    with torch.no_grad():
        recomputed = policy.log_prob(stored.clone())
    for key, value in behaviour.items():
        torch.testing.assert_close(recomputed.get(key), value, rtol=1e-5, atol=1e-5, msg=str(key))


@pytest.mark.parametrize("call", [True, False])
def test_a_forced_call_head_calls_always_or_never(call):
    policy = _force(_policy(), call)
    out = ToolCallingPolicy(policy, CONFIG)(_rows(4))
    assert out[schema.TOOL_CALL_KEY].tolist() == [int(call)] * 4
    assert out[schema.TOOL_CALL_COUNT_KEY].tolist() == [int(call)] * 4
    assert [c != "" for c in out[schema.CAPTION_KEY]] == [call] * 4


def test_heuristic_keyframes_or_policy_calls():
    keyframes = torch.tensor([[True], [False], [True], [False]])
    td = _rows(4).set(schema.KEYFRAME_KEY, keyframes)
    never = ToolCallingPolicy(_force(_policy(), False), CONFIG, heuristic_gate=True)(td.clone())
    assert never[schema.TOOL_CALL_KEY].tolist() == [0] * 4  # the policy did not ask ...
    assert never[schema.TOOL_CALL_COUNT_KEY].tolist() == [1, 0, 1, 0]  # ... the keyframes ran the tools
    assert [c != "" for c in never[schema.CAPTION_KEY]] == [True, False, True, False]
    always = ToolCallingPolicy(_force(_policy(), True), CONFIG, heuristic_gate=True)(td.clone())
    assert always[schema.TOOL_CALL_COUNT_KEY].tolist() == [1] * 4
    # a policy without a call head: heuristic keyframes only
    plain = ToolCallingPolicy(_policy(tool_calls=False), CONFIG, heuristic_gate=True)(td.clone())
    assert plain[schema.TOOL_CALL_COUNT_KEY].tolist() == [1, 0, 1, 0] and schema.TOOL_CALL_KEY not in plain.keys(True)


def test_nested_and_unbatched_inputs():
    policy = _force(_policy(), True)
    wrapper = ToolCallingPolicy(policy, CONFIG)
    td = _rows(4)
    flat = wrapper(td.clone())
    nested = wrapper(td.clone().reshape(2, 2))
    assert nested[schema.TOOL_CALL_COUNT_KEY].shape == (2, 2) and nested["vla_action", "chunk"].shape == (2, 2, 2, 4)
    assert torch.equal(nested["vla_action", "tokens"].reshape(4, 2, 4), flat["vla_action", "tokens"])
    assert [c for row in nested.get(schema.CAPTION_KEY).tolist() for c in row] == list(flat[schema.CAPTION_KEY])
    single = wrapper(td[1].clone())
    assert single[schema.TOOL_CALL_COUNT_KEY].shape == () and single[schema.CAPTION_KEY] == flat[schema.CAPTION_KEY][1]
    assert torch.equal(single["vla_action", "tokens"], flat["vla_action", "tokens"][1])


def test_bad_construction_and_input():
    with pytest.raises(ValueError, match="heuristic_gate"):
        ToolCallingPolicy(_policy(tool_calls=False), CONFIG)
    with pytest.raises(ValueError, match="caption_key"):
        ToolCallingPolicy(_policy(caption_key=None), CONFIG)
    with pytest.raises(ValueError, match="non_keyframe"):
        ToolCallingPolicy(_policy(), {"non_keyframe": "carry"})
    with pytest.raises(TypeError, match="EvidenceConfig"):
        ToolCallingPolicy(_policy(), "oracle")
    with pytest.raises(KeyError, match="keyframe"):
        ToolCallingPolicy(_policy(), CONFIG, heuristic_gate=True)(_rows(2))


# -- checkpoints -------------------------------------------------------------------------------------------
def test_save_and_load_with_tool_calls(tmp_path):
    policy = _policy()
    path = policy.save_pretrained(tmp_path / "ckpt")
    assert json.loads((path / "config.json").read_text())["tool_calls"] is True
    again = InContextVLA.from_pretrained(path).eval()
    assert again.tool_calls
    for name, value in policy.state_dict().items():
        assert torch.equal(again.state_dict()[name], value), name
    td = _with_captions(_rows(2), ["", ""])
    a, b = policy(td.clone()), again(td.clone())
    for key in CALL_KEYS:
        assert torch.equal(a[key], b[key]), key
    # a checkpoint written before the option existed loads with it off
    old = _policy(tool_calls=False).save_pretrained(tmp_path / "old")
    config = json.loads((old / "config.json").read_text())
    del config["tool_calls"]
    (old / "config.json").write_text(json.dumps(config))
    assert InContextVLA.from_pretrained(old).call_head is None


# -- SFT of the call token -----------------------------------------------------------------------------------
def _sft_data(policy, keyframes, scheme="inject-action-only"):
    n = len(keyframes)
    td = _with_captions(_rows(n), [CAPTION if k else "" for k in keyframes])
    td["vla_action", "tokens"] = torch.randint(0, 256, (n, 2, 4), generator=torch.Generator().manual_seed(0))
    td.set(schema.KEYFRAME_KEY, torch.tensor(keyframes).reshape(n, 1))
    return PromptTransform(policy.prompt_builder, scheme=scheme)(td)


def _loss_and_grads(loss_fn, td):
    loss_fn.actor_network.zero_grad(set_to_none=True)
    out = loss_fn(td)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    return out, {n: p.grad.clone() for n, p in loss_fn.actor_network.named_parameters() if p.grad is not None}


def test_call_targets_drive_loss_call_only():
    policy = _policy()
    loss_fn = MaskedBCLoss(policy, scheme="inject-supervise-text", call_coef=0.5)
    assert schema.KEYFRAME_KEY in loss_fn.in_keys
    td = _sft_data(policy, [True, False, True], scheme="inject-supervise-text")
    out, grads = _loss_and_grads(loss_fn, td)
    assert {"loss_call", "call_accuracy"} <= set(out.keys())
    logits = policy(td.clone(), logits_only=True)[schema.TOOL_CALL_LOGITS_KEY]
    reference = 0.5 * torch.nn.functional.cross_entropy(logits, torch.tensor([1, 0, 1]))
    torch.testing.assert_close(out["loss_call"], reference)
    flipped = td.clone().set(schema.KEYFRAME_KEY, torch.tensor([[False], [True], [True]]))
    out2, grads2 = _loss_and_grads(loss_fn, flipped)
    assert not torch.equal(out["loss_call"], out2["loss_call"])
    assert not torch.equal(grads["call_head.weight"], grads2["call_head.weight"])
    for key in ("loss_action", "loss_text", "action_accuracy", "text_accuracy"):
        assert torch.equal(out[key], out2[key]), key  # the call target reaches no other term
    # reduction "none": one cross-entropy per sample
    loss_fn.reduction = "none"
    assert loss_fn(td)["loss_call"].shape == (3,)


def test_call_coef_zero_leaves_the_loss_unchanged():
    keyframes = [True, False, True]
    plain, caller = _policy(tool_calls=False), _policy()
    td = _sft_data(plain, keyframes)
    a, grads_a = _loss_and_grads(MaskedBCLoss(plain), td)
    b, grads_b = _loss_and_grads(MaskedBCLoss(caller), td.exclude(schema.KEYFRAME_KEY))  # the target is not read
    assert set(a.keys()) == set(b.keys()) and "loss_call" not in b.keys()
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key
    for name, grad in grads_a.items():
        assert torch.equal(grads_b[name], grad), name


def test_sft_teaches_the_policy_to_call_on_keyframes():
    keyframes = [True, False, True, False, False, True]
    policy = _policy().train()
    td = _sft_data(policy, keyframes)
    loss_fn = MaskedBCLoss(policy, call_coef=1.0)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    accuracy = 0.0
    for step in range(300):
        out = loss_fn(td)
        accuracy = float(out["call_accuracy"])
        if accuracy == 1.0 and float(out["loss_call"].detach()) < 0.1:
            break
        optimizer.zero_grad()
        (out["loss_action"] + out["loss_call"]).backward()
        optimizer.step()
    assert accuracy == 1.0, (step, float(out["loss_call"].detach()))
    # the taught policy calls the tools exactly on the keyframes of the demos
    policy.eval()
    with torch.no_grad():
        acted = ToolCallingPolicy(policy, CONFIG)(_rows(6))
    assert acted[schema.TOOL_CALL_COUNT_KEY].tolist() == [int(k) for k in keyframes]


def test_bad_call_targets():
    policy = _policy()
    td = _sft_data(policy, [True, False, True])
    with pytest.raises(KeyError, match=r"MaskedBCLoss.*\('evidence', 'keyframe'\).*call_target"):
        MaskedBCLoss(policy, call_coef=1.0)(td.exclude(schema.KEYFRAME_KEY))
    with pytest.raises(ValueError, match="call_target"):
        MaskedBCLoss(policy, call_coef=1.0)(td.clone().set(schema.KEYFRAME_KEY, torch.zeros(3, 2, dtype=torch.bool)))
    with pytest.raises(KeyError, match="call logits"):
        MaskedBCLoss(_policy(tool_calls=False), call_coef=1.0)(td)
    with pytest.raises(ValueError, match="call_coef"):
        MaskedBCLoss(policy, call_coef=-1.0)
    # a custom target key
    loss_fn = MaskedBCLoss(policy, call_coef=1.0)
    loss_fn.set_keys(call_target="calls")
    out = loss_fn(td.clone().set("calls", torch.tensor([1, 0, 1])))
    torch.testing.assert_close(out["loss_call"], MaskedBCLoss(policy, call_coef=1.0)(td)["loss_call"])
