"""InContextVLA: outputs, greedy/sampled readout, evidence conditioning, Gen-CoT, checkpoints, bad input."""
import json

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from torchrl.data.vla import UniformActionTokenizer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from talker_rl import schema
from talker_rl.modules import GENERATED_CAPTION_KEY, InContextVLA, load_default_tokenizer

CAPTION = "<spatial>The gripper is at (12,30), depth 0.71; the red cube is at (40,52), depth 0.50.</spatial>"


def _policy(seed=0, **kw):
    torch.manual_seed(seed)
    kw = {
        "action_dim": 4, "chunk_size": 2, "state_dim": 4, "hidden_size": 32, "num_layers": 1, "num_heads": 2,
        "image_patch_size": 4, "image_grid_size": 2, **kw,
    }
    return InContextVLA(**kw).eval()


def _td(batch=2, captions=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    captions = captions if captions is not None else [CAPTION, ""][:batch] + [""] * max(0, batch - 2)
    return TensorDict(
        {
            "observation": {
                "image": torch.randint(0, 256, (batch, 3, 16, 16), dtype=torch.uint8, generator=g),
                "state": torch.randn(batch, 4, generator=g),
            },
            "language_instruction": NonTensorStack(*["pick up the red cube"] * batch),
        },
        batch_size=[batch],
    ).set(schema.CAPTION_KEY, NonTensorStack(*captions))


def test_outputs_are_consistent():
    policy = _policy().get_new_version(return_logits=True)
    out = policy(_td())
    tokens, logits = out["vla_action", "tokens"], out["vla_action", "logits"]
    assert tokens.shape == (2, 2, 4) and logits.shape == (2, 2, 4, 256)
    assert torch.equal(tokens, logits.argmax(-1))  # greedy by default
    expected = logits.log_softmax(-1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out["vla_action", "log_probs"], expected)  # one per action token
    torch.testing.assert_close(out["vla_action", "chunk"], policy.action_tokenizer.decode(tokens), rtol=0, atol=0)
    assert policy.out_keys == [("vla_action", "chunk"), ("vla_action", "tokens"), ("vla_action", "log_probs"),
                               ("vla_action", "logits")]


def test_sampled_readout():
    policy = _policy().get_new_version(return_logits=True)
    greedy = policy(_td())["vla_action", "tokens"]
    torch.manual_seed(1)
    with set_exploration_type(ExplorationType.RANDOM):
        out = policy(_td())
    sampled, logits = out["vla_action", "tokens"], out["vla_action", "logits"]
    assert not torch.equal(sampled, greedy)  # random weights: near-uniform bins
    expected = logits.log_softmax(-1).gather(-1, sampled.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(out["vla_action", "log_probs"], expected)
    # log_prob recomputes the same values for the stored tokens
    recomputed = policy.log_prob(out.exclude(("vla_action", "logits")))["vla_action", "log_probs"]
    torch.testing.assert_close(recomputed, expected)


def test_batched_unbatched_and_nested_batches_agree():
    policy = _policy().get_new_version(return_logits=True)
    td = _td(batch=4, captions=[CAPTION, "", CAPTION, ""])
    batched = policy(td.clone())["vla_action", "logits"]
    for i in range(4):
        single = policy(td[i].clone())["vla_action", "logits"]
        torch.testing.assert_close(single, batched[i], atol=1e-5, rtol=1e-5)
    nested = policy(td.clone().reshape(2, 2))["vla_action", "logits"]
    torch.testing.assert_close(nested.reshape(batched.shape), batched, atol=1e-5, rtol=1e-5)


def test_evidence_conditions_the_actions():
    policy = _policy().get_new_version(return_logits=True)
    with_caption = policy(_td(captions=[CAPTION, CAPTION]))["vla_action", "logits"]
    other = CAPTION.replace("(40,52)", "(2,9)")
    changed = policy(_td(captions=[other, other]))["vla_action", "logits"]
    assert (with_caption - changed).abs().max() > 1e-4
    # an empty caption is exactly the plain VLA (caption key never read)
    empty = policy(_td(captions=["", ""]))["vla_action", "logits"]
    plain = _policy(caption_key=None).get_new_version(return_logits=True)
    assert schema.CAPTION_KEY not in plain.in_keys
    torch.testing.assert_close(plain(_td(captions=["", ""]))["vla_action", "logits"], empty, rtol=0, atol=0)


def test_gen_cot_writes_evidence_then_acts():
    policy = _policy(evidence="generate", min_evidence_tokens=6, max_evidence_tokens=6)
    assert schema.CAPTION_KEY not in policy.in_keys
    policy = policy.get_new_version(return_logits=True)
    td = _td()
    out = policy(td)
    texts = out[GENERATED_CAPTION_KEY]
    assert len(texts) == 2 and all(texts)
    tok = policy.tokenizer
    assert all(len(tok(t, add_special_tokens=False).input_ids) == 6 for t in texts)
    # the KV-cached generate-then-act pass equals a teacher-forced pass on the written evidence
    recomputed = policy.log_prob(out.exclude(("vla_action", "logits")).clone())
    torch.testing.assert_close(recomputed["vla_action", "log_probs"], out["vla_action", "log_probs"], atol=1e-5, rtol=1e-5)
    # sampled rationales differ between seeds, greedy ones do not
    again = policy(_td())[GENERATED_CAPTION_KEY]
    assert list(again) == list(texts)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(0)
        first = list(policy(_td())[GENERATED_CAPTION_KEY])
        torch.manual_seed(1)
        second = list(policy(_td())[GENERATED_CAPTION_KEY])
    assert first != second


def test_gen_cot_stops_at_the_separator():
    policy = _policy(evidence="generate", max_evidence_tokens=5)
    with torch.no_grad():
        policy.model.get_output_embeddings().weight.zero_()
        policy.model.get_output_embeddings().weight[policy.prompt_builder.sep_id] = 1.0
    out = policy(_td(batch=1))
    assert list(out[GENERATED_CAPTION_KEY]) == [""]


def test_save_and_from_pretrained_round_trip_exactly(tmp_path):
    policy = _policy(default_interaction_type=InteractionType.DETERMINISTIC)
    path = policy.save_pretrained(tmp_path / "ckpt")
    config = json.loads((path / "config.json").read_text())
    assert config["format"] == "talker_rl.InContextVLA" and config["backbone_config"]["model_type"] == "qwen2"
    again = InContextVLA.from_pretrained(path).eval()
    reference, loaded = policy.state_dict(), again.state_dict()
    assert reference.keys() == loaded.keys()
    for name in reference:
        torch.testing.assert_close(loaded[name], reference[name], rtol=0, atol=0, msg=name)
    a = policy.get_new_version(return_logits=True)(_td())
    b = again.get_new_version(return_logits=True)(_td())
    torch.testing.assert_close(b["vla_action", "logits"], a["vla_action", "logits"], rtol=0, atol=0)
    assert torch.equal(b["vla_action", "tokens"], a["vla_action", "tokens"])
    # overrides that keep the weights: the Gen-CoT view of the same checkpoint
    gen = InContextVLA.from_pretrained(path, evidence="generate", max_evidence_tokens=3)
    assert gen.evidence == "generate" and GENERATED_CAPTION_KEY in gen(_td()).keys()


def test_from_pretrained_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not an InContextVLA checkpoint: config.json is missing"):
        InContextVLA.from_pretrained(tmp_path)
    path = _policy().save_pretrained(tmp_path / "ckpt")
    with pytest.raises(ValueError, match=r"unknown overrides \['hidden'\]"):
        InContextVLA.from_pretrained(path, hidden=3)
    (path / "config.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="is not an InContextVLA config"):
        InContextVLA.from_pretrained(path)


def test_backbone_from_a_directory(tmp_path):
    from transformers import GPT2Config, GPT2LMHeadModel

    torch.manual_seed(0)
    tokenizer = load_default_tokenizer()
    GPT2LMHeadModel(GPT2Config(vocab_size=600, n_embd=32, n_layer=1, n_head=2, n_positions=128)).save_pretrained(
        tmp_path / "gpt2"
    )
    tokenizer.save_pretrained(tmp_path / "gpt2")
    policy = InContextVLA(str(tmp_path / "gpt2"), action_dim=4, chunk_size=2, state_dim=4, max_length=128,
                          image_patch_size=4, image_grid_size=2).eval()
    assert policy.model.get_input_embeddings().num_embeddings == len(tokenizer)  # resized to the tokenizer
    out = policy.get_new_version(return_logits=True)(_td())
    assert out["vla_action", "tokens"].shape == (2, 2, 4)
    again = InContextVLA.from_pretrained(policy.save_pretrained(tmp_path / "ckpt")).eval()
    torch.testing.assert_close(
        again.get_new_version(return_logits=True)(_td())["vla_action", "logits"], out["vla_action", "logits"],
        rtol=0, atol=0,
    )
    with pytest.raises(ValueError, match="max_length=256 exceeds the backbone's max_position_embeddings=128"):
        InContextVLA(str(tmp_path / "gpt2"), action_dim=4)


def test_acts_in_a_torchrl_env_rollout():
    from talker_rl.testing import PointTabletopEnv

    env = PointTabletopEnv(image_size=32)
    policy = _policy(caption_key=None)
    first_action = TensorDictModule(lambda chunk: chunk[..., 0, :], in_keys=[("vla_action", "chunk")], out_keys=["action"])
    try:
        env.set_seed(0)
        with torch.no_grad():
            rollout = env.rollout(3, TensorDictSequential(policy, first_action))
    finally:
        env.close()
    assert rollout["action"].shape == (3, 4)
    torch.testing.assert_close(rollout["action"], rollout["vla_action", "chunk"][:, 0], rtol=0, atol=0)


@pytest.mark.parametrize(
    "drop, error, match",
    [
        (schema.CAPTION_KEY, KeyError, "'caption' is not in the tensordict.*caption_key=None"),
        ("language_instruction", KeyError, "'language_instruction' is not in the tensordict"),
        (("observation", "state"), KeyError, r"\('observation', 'state'\) is not in the tensordict"),
    ],
)
def test_missing_keys(drop, error, match):
    with pytest.raises(error, match=match):
        _policy()(_td().exclude(drop))


def test_action_dimension_must_match_the_tokenizer():
    with pytest.raises(ValueError, match=r"action_low has shape \(7,\) but action_dim=4"):
        _policy(action_low=[-1.0] * 7, action_high=[1.0] * 7)
    tokenizer = UniformActionTokenizer(256, low=torch.full((7,), -1.0), high=torch.ones(7))
    with pytest.raises(ValueError, match="action_tokenizer has action_dim=7 but the policy has action_dim=4"):
        _policy(action_tokenizer=tokenizer)
    policy = _policy()
    td = _td().set(("vla_action", "chunk"), torch.zeros(2, 2, 7))
    with pytest.raises(ValueError, match=r"action chunk must be shaped .* \[2, 2, 4\], got \[2, 2, 7\]"):
        policy.build_prompts(td, scheme="inject-action-only")
    bad_state = _td().set(("observation", "state"), torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"state must be shaped \[\*B, state_dim\] = \[2, 4\]"):
        policy(bad_state)
    with pytest.raises(ValueError, match="evidence must be 'inject' or 'generate'"):
        _policy(evidence="think")


def test_over_long_caption_is_cut_not_the_actions():
    policy = _policy(max_length=40).get_new_version(return_logits=True)
    long_caption = "<spatial>" + " ".join(f"the cube is at ({i},{i})." for i in range(60)) + "</spatial>"
    td = _td(captions=[long_caption, ""])
    prompts = policy.build_prompts(td, scheme="inject-action-only")
    assert prompts["prompt", "input_ids"].shape[-1] == 40
    assert prompts["prompt", "truncated_tokens"][0, 0] > 0 and prompts["prompt", "truncated_tokens"][1, 0] == 0
    assert policy(td)["vla_action", "tokens"].shape == (2, 2, 4)
    strict = _policy(max_length=40, truncation="error")
    with pytest.raises(ValueError, match="exceeds the context budget"):
        strict(_td(captions=[long_caption, ""]))


def test_logits_only_teacher_forcing_matches_acting():
    from talker_rl.modules import PromptTransform

    policy = _policy().get_new_version(return_logits=True)
    td = _td(batch=2)
    acted = policy(td.clone())
    td.set(("vla_action", "tokens"), acted["vla_action", "tokens"])
    prompts = PromptTransform(policy.prompt_builder, scheme="inject-supervise-text")(td.clone())
    forced = policy(prompts.clone(), logits_only=True)
    # parallel decoding: the teacher-forced action logits are the acting ones
    torch.testing.assert_close(forced["vla_action", "logits"], acted["vla_action", "logits"], rtol=1e-5, atol=1e-5)
    length = prompts["prompt", "input_ids"].shape[-1]
    assert forced["prompt", "text_logits"].shape == (2, length, len(policy.tokenizer))
    assert ("vla_action", "tokens") not in forced.exclude(*prompts.keys(True, True)).keys(True, True)
    # without prompts: the logits of the acting prompt (GRPO's log-probs), no text logits
    plain = policy(td.exclude("vla_action").clone(), logits_only=True)
    torch.testing.assert_close(plain["vla_action", "logits"], acted["vla_action", "logits"], rtol=1e-5, atol=1e-5)
    assert ("prompt", "text_logits") not in plain.keys(True)
    # a 2-D batch [1, 2]
    grid = policy(prompts.clone().unsqueeze(0), logits_only=True)
    assert grid["vla_action", "logits"].shape == (1, 2, 2, 4, 256)
    mismatched = TensorDict({"observation": prompts["observation"].to_dict(), "prompt": prompts["prompt"][:1].to_dict()},
                            batch_size=[])
    with pytest.raises(ValueError, match=r"prompts \(1, \d+\) and images \(2,\) disagree on the batch shape"):
        policy(mismatched, logits_only=True)


def test_state_normalisation_is_applied_and_saved(tmp_path):
    mean, std = [1.0, -2.0, 0.5, 3.0], [2.0, 0.5, 1.0, 4.0]
    plain, normed = _policy(), _policy(state_mean=mean, state_std=std)
    td = _td()
    shifted = td.clone()
    shifted["observation", "state"] = td["observation", "state"] * torch.tensor(std) + torch.tensor(mean)
    # the same weights: the normalised policy on shifted states equals the plain one on the raw states
    torch.testing.assert_close(
        normed(shifted.clone()).get(("vla_action", "log_probs")), plain(td.clone()).get(("vla_action", "log_probs"))
    )
    again = InContextVLA.from_pretrained(normed.save_pretrained(tmp_path / "p"))
    assert again.state_mean.tolist() == mean and again.state_std.tolist() == std
    assert torch.equal(again(shifted.clone())["vla_action", "tokens"], normed(shifted.clone())["vla_action", "tokens"])
    with pytest.raises(ValueError, match="state_mean and state_std go together"):
        _policy(state_mean=mean)
    with pytest.raises(ValueError, match=r"must hold state_dim=4 values, got 3 and 4"):
        _policy(state_mean=mean[:3], state_std=std)
    with pytest.raises(ValueError, match=r"state_std must be > 0"):
        _policy(state_mean=mean, state_std=[1.0, 0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"need state_dim"):
        _policy(state_dim=None, state_mean=mean, state_std=std)


def test_local_mean_decoding_refines_the_greedy_chunk_only():
    policy = _policy(action_decode="local-mean", decode_window=2).get_new_version(return_logits=True)
    out = policy(_td())
    logits = out["vla_action", "logits"]
    centres = policy.action_tokenizer.decode(torch.arange(256).unsqueeze(-1).expand(256, 4)).T  # [A, bins]
    probs = logits.softmax(-1)
    top = logits.argmax(-1)
    expected = torch.zeros(2, 2, 4)
    for idx in torch.cartesian_prod(torch.arange(2), torch.arange(2), torch.arange(4)).tolist():
        b, h, a = idx
        lo, hi = max(int(top[b, h, a]) - 2, 0), min(int(top[b, h, a]) + 2, 255)
        p = probs[b, h, a, lo : hi + 1]
        expected[b, h, a] = (p * centres[a, lo : hi + 1]).sum() / p.sum()
    torch.testing.assert_close(out["vla_action", "chunk"], expected)
    assert torch.equal(out["vla_action", "tokens"], top)  # tokens and log-probs stay the argmax's
    assert not out["vla_action", "chunk"].requires_grad
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = policy(_td())
    torch.testing.assert_close(sampled["vla_action", "chunk"], policy.action_tokenizer.decode(sampled["vla_action", "tokens"]))
    with pytest.raises(ValueError, match=r"Unknown action_decode 'mean'"):
        _policy(action_decode="mean")


def test_number_embedding_offsets_number_tokens_only(tmp_path):
    from talker_rl.modules import NumberEmbedding, number_token_values

    tok = load_default_tokenizer()
    values = number_token_values(tok)
    ids = tok("the cube is at (40,52)")["input_ids"]
    assert [float(values[i]) for i in ids if not torch.isnan(values[i])] == [40.0, 52.0]
    emb = NumberEmbedding(values, 16, num_frequencies=3)
    out = emb(torch.tensor([ids]))
    numbers = ~torch.isnan(values[ids])
    assert bool((out[0, ~numbers] == 0).all()) and bool((out[0, numbers] != 0).all())
    # the offset is a linear map of the value code: [v, sin(pi 2^k v), cos(pi 2^k v)] with v = value / 100
    v = torch.tensor(0.40)
    angles = v * torch.pi * torch.tensor([1.0, 2.0, 4.0])
    code = torch.cat([v.reshape(1), angles.sin(), angles.cos()])
    torch.testing.assert_close(out[0, ids.index(tok.convert_tokens_to_ids("40"))], emb.proj(code))
    policy = _policy(number_embedding=True)
    plain = _policy()
    td = _td(captions=[CAPTION, CAPTION.replace("(40,52)", "(41,52)")])
    out = policy(td.clone())["vla_action", "log_probs"]
    assert not torch.equal(out[0], out[1])
    again = InContextVLA.from_pretrained(policy.save_pretrained(tmp_path / "p"))
    assert again.number_embedding is not None and plain.number_embedding is None
    torch.testing.assert_close(again(td.clone())["vla_action", "log_probs"], out)
    with pytest.raises(ValueError, match=r"need num_frequencies >= 1 and scale > 0"):
        NumberEmbedding(values, 16, num_frequencies=0)
