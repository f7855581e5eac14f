"""PolicyEnsemble: the mixture of the members' bin distributions, read as a member reads its own; its errors."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from talker_rl.modules import InContextVLA, PolicyEnsemble


def _member(seed: int, **overrides) -> InContextVLA:
    torch.manual_seed(seed)
    options = dict(action_dim=2, chunk_size=3, num_bins=8, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                   image_patch_size=8, image_grid_size=2)
    options.update(overrides)
    return InContextVLA(**options).eval()


def _batch(rows: int = 3) -> TensorDict:
    generator = torch.Generator().manual_seed(7)
    return TensorDict(
        {
            ("observation", "image"): torch.randint(0, 255, (rows, 3, 16, 16), dtype=torch.uint8, generator=generator),
            ("observation", "state"): torch.randn(rows, 4, generator=generator),
            "language_instruction": "lift the cube",
            "caption": "<spatial>cube at (3, 4)</spatial>",
        },
        batch_size=[rows],
    )


@pytest.mark.parametrize("decode", ["argmax", "local-mean"])
def test_an_ensemble_of_one_acts_as_its_member(decode):
    member = _member(0, action_decode=decode, decode_window=2)
    alone = member(_batch())
    together = PolicyEnsemble([member])(_batch())
    assert torch.equal(together["vla_action", "tokens"], alone["vla_action", "tokens"])
    torch.testing.assert_close(together["vla_action", "chunk"], alone["vla_action", "chunk"], atol=1e-6, rtol=0)


def test_two_members_act_on_the_mean_of_their_probabilities():
    a, b = _member(0), _member(1)
    td = _batch()
    probs = (a.acting_logits(td).softmax(-1) + b.acting_logits(td).softmax(-1)) / 2
    out = PolicyEnsemble([a, b])(_batch())
    tokens = probs.argmax(-1)
    assert torch.equal(out["vla_action", "tokens"], tokens)
    assert torch.equal(out["vla_action", "chunk"], a.action_tokenizer.decode(tokens))
    # the members disagree somewhere, so the mixture is not one member's choice everywhere
    own = [p.acting_logits(td).argmax(-1) for p in (a, b)]
    assert not torch.equal(own[0], own[1])


def test_local_mean_of_the_mixture_by_hand():
    # one action dim, 5 bins with centres -0.8, -0.4, 0, 0.4, 0.8; member a prefers -0.8, b and c 0.8
    members = [_member(s, action_dim=1, chunk_size=1, num_bins=5, action_decode="local-mean", decode_window=1)
               for s in range(3)]
    member_probs = [torch.tensor([0.6, 0.4, 0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, 0.4, 0.6]),
                    torch.tensor([0.0, 0.0, 0.0, 0.4, 0.6])]
    for member, probs in zip(members, member_probs):
        member.acting_logits = lambda td, probs=probs: probs.clamp_min(1e-12).log().reshape(1, 1, 1, 5)
    out = PolicyEnsemble(members)(_batch(1))
    # mixture [0.2, 0.1333, 0, 0.2667, 0.4]: bin 4; window bins 3-4: (0.2667 * 0.4 + 0.4 * 0.8) / 0.6667 = 0.64
    assert out["vla_action", "tokens"].tolist() == [[[4]]]
    assert out["vla_action", "chunk"].item() == pytest.approx(0.64, abs=1e-6)
    # member a alone: bins 0-1, (0.6 * -0.8 + 0.4 * -0.4) / 1 = -0.64
    assert PolicyEnsemble(members[:1])(_batch(1))["vla_action", "chunk"].item() == pytest.approx(-0.64, abs=1e-6)


def test_random_interaction_draws_from_the_mixture():
    from tensordict.nn import InteractionType, set_interaction_type

    members = [_member(s, action_dim=1, chunk_size=1, num_bins=5) for s in range(2)]
    member_probs = [torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0])]
    for member, probs in zip(members, member_probs):
        member.acting_logits = lambda td, probs=probs: probs.clamp_min(1e-30).log().reshape(1, 1, 1, 5)
    torch.manual_seed(0)
    with set_interaction_type(InteractionType.RANDOM):
        drawn = [int(PolicyEnsemble(members)(_batch(1))["vla_action", "tokens"]) for _ in range(200)]
    assert set(drawn) == {0, 4}
    assert 60 < drawn.count(0) < 140  # each bin has probability 1/2


def test_ensemble_exposes_what_evaluation_reads():
    a, b = _member(0), _member(1)
    ensemble = PolicyEnsemble([a, b])
    assert (ensemble.chunk_size, ensemble.action_dim, ensemble.state_dim, ensemble.evidence) == (3, 2, 4, "inject")
    assert ensemble.in_keys == a.in_keys
    assert len(list(ensemble.parameters())) == 2 * len(list(a.parameters()))


@pytest.mark.parametrize("members, error, match", [
    (lambda: [], ValueError, r"members must hold at least one policy, got none"),
    (lambda: [_member(0), torch.nn.Linear(2, 2)], TypeError, r"members\[1\] must be an InContextVLA, got Linear"),
    (lambda: [_member(0), _member(1, chunk_size=4)], ValueError,
     r"members\[1\] has chunk_size=4 but members\[0\] has chunk_size=3"),
    (lambda: [_member(0), _member(1, num_bins=16)], ValueError,
     r"members\[1\] has num_bins=16 but members\[0\] has num_bins=8"),
    (lambda: [_member(0), _member(1, action_decode="local-mean")], ValueError,
     r"members\[1\] has action_decode='local-mean' but members\[0\] has action_decode='argmax'"),
    (lambda: [_member(0), _member(1, action_low=-2.0, action_high=2.0)], ValueError,
     r"members\[1\]'s action tokenizer has other bounds"),
    (lambda: [_member(0, evidence="generate")], ValueError, r"members generate their own evidence"),
])
def test_bad_members(members, error, match):
    with pytest.raises(error, match=match):
        PolicyEnsemble(members())


def test_acting_logits_refuses_a_generating_policy():
    with pytest.raises(ValueError, match=r"acting_logits needs a policy that reads its evidence"):
        _member(0, evidence="generate").acting_logits(_batch(1))
