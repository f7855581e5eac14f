"""GRPO: functional core against a naive reference, masking proofs, gradient routing, GRPOLoss, advantages."""
import math

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import TensorDictModule

from talker_rl import schema
from talker_rl.objectives import GRPOLoss, GroupRelativeAdvantage
from talker_rl.objectives.functional import group_relative_advantage, group_statistics, grpo_objective, k3_kl


def _naive(lp, old, ref, adv, mask, eps, beta):
    """Loop reference of Eq. 8 (negated): per-token terms, row means over masked tokens, mean over rows."""
    rows = []
    for i in range(len(lp)):
        terms = []
        for j in range(len(lp[i])):
            if not mask[i][j]:
                continue
            r = math.exp(lp[i][j] - old[i][j])
            a = float(adv[i, 0])
            gain = min(r * a, min(max(r, 1 - eps), 1 + eps) * a)
            d = ref[i][j] - lp[i][j]
            kl = math.exp(d) - d - 1
            terms.append(-(gain - beta * kl))
        if terms:
            rows.append(sum(terms) / len(terms))
    return sum(rows) / len(rows)


def _batch(seed=0, b=5, l=6):
    g = torch.Generator().manual_seed(seed)
    lp = -torch.rand(b, l, generator=g, dtype=torch.float64) * 3
    old = lp + 0.5 * torch.randn(b, l, generator=g, dtype=torch.float64)  # ratios far outside the clip range
    ref = lp + 0.3 * torch.randn(b, l, generator=g, dtype=torch.float64)
    adv = torch.randn(b, 1, generator=g, dtype=torch.float64)
    mask = torch.rand(b, l, generator=g) > 0.3
    mask[0] = False  # a row without tokens is left out of the mean
    return lp, old, ref, adv, mask


@pytest.mark.parametrize("noise", [0.0, 0.5], ids=["unclipped", "clipped"])
def test_grpo_objective_matches_the_naive_reference(noise):
    lp, old, ref, adv, mask = _batch()
    old = lp + noise * (old - lp) / 0.5
    got = grpo_objective(lp, old, ref, adv, mask, clip_epsilon=0.2, beta=0.05)
    expected = _naive(lp.tolist(), old.tolist(), ref.tolist(), adv, mask.tolist(), 0.2, 0.05)
    assert got.item() == pytest.approx(expected, rel=1e-10)
    ratios = (lp - old).exp()[mask]
    clipped = ((ratios - 1).abs() > 0.2).any().item()
    assert clipped == (noise > 0)  # the two cases really exercise both branches


def test_grpo_objective_reductions():
    lp, old, ref, adv, mask = _batch()
    rows = grpo_objective(lp, old, ref, adv, mask, reduction="none")
    assert rows.shape == (5,) and rows[0].item() == 0.0
    assert grpo_objective(lp, old, ref, adv, mask, reduction="sum").item() == pytest.approx(rows.sum().item())
    assert grpo_objective(lp, old, ref, adv, mask).item() == pytest.approx(rows[1:].mean().item())


def test_masked_positions_change_nothing_even_nan():
    lp, old, ref, adv, mask = _batch()
    lp = lp.clone().requires_grad_(True)
    loss = grpo_objective(lp, old, ref, adv, mask)
    (grad,) = torch.autograd.grad(loss, lp)
    poisoned = [t.clone() for t in (lp.detach(), old, ref)]
    for t in poisoned:
        t[~mask] = float("nan")
    lp2 = poisoned[0].requires_grad_(True)
    loss2 = grpo_objective(lp2, poisoned[1], poisoned[2], adv, mask)
    (grad2,) = torch.autograd.grad(loss2, lp2)
    assert loss2.item() == loss.item()
    assert torch.equal(grad, grad2)
    assert bool((grad[~mask] == 0).all()) and bool((grad[mask] != 0).any())


def test_gradients_flow_only_through_log_probs():
    lp, old, ref, adv, mask = (t.clone() for t in _batch())
    for t in (lp, old, ref, adv):
        t.requires_grad_(True)
    grpo_objective(lp, old, ref, adv, mask).backward()
    assert lp.grad is not None and lp.grad.abs().sum() > 0
    assert old.grad is None and ref.grad is None and adv.grad is None


def test_grpo_objective_bad_input():
    lp, old, ref, adv, mask = _batch()
    with pytest.raises(ValueError, match=r"advantages must have shape \(5, 1\)"):
        grpo_objective(lp, old, ref, adv.squeeze(-1), mask)
    with pytest.raises(ValueError, match="ref_log_probs is None but beta=0.01"):
        grpo_objective(lp, old, None, adv, mask)
    assert torch.isfinite(grpo_objective(lp, old, None, adv, mask, beta=0.0))
    with pytest.raises(ValueError, match="mask must be a bool tensor"):
        grpo_objective(lp, old, ref, adv, mask.float())
    with pytest.raises(ValueError, match="old_log_probs must have the shape"):
        grpo_objective(lp, old[:, :2], ref, adv, mask)
    with pytest.raises(ValueError, match=r"clip_epsilon must lie in \(0, 1\)"):
        grpo_objective(lp, old, ref, adv, mask, clip_epsilon=1.5)
    with pytest.raises(ValueError, match="beta must be >= 0"):
        grpo_objective(lp, old, ref, adv, mask, beta=-1.0)
    with pytest.raises(ValueError, match="reduction must be"):
        grpo_objective(lp, old, ref, adv, mask, reduction="max")


def test_k3_is_nonnegative_and_zero_at_agreement():
    x = torch.linspace(-3, 3, 13)
    assert bool((k3_kl(x, x.flip(0)) >= 0).all())
    assert torch.equal(k3_kl(x, x), torch.zeros_like(x))


def test_group_relative_advantage_by_hand():
    rewards = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.3, 0.3, 0.3])
    groups = torch.tensor([4, 4, 4, 4, 9, 9, 9])
    adv = group_relative_advantage(rewards, groups)
    std = math.sqrt(1 / 3)  # sample std of (1, 0, 1, 0)
    assert adv[:4].tolist() == pytest.approx([0.5 / std, -0.5 / std, 0.5 / std, -0.5 / std])
    assert adv[4:].tolist() == [0.0, 0.0, 0.0]  # 0.3 * 3 / 3 is not exactly 0.3: the tolerance absorbs it
    mean, std_rows, size = group_statistics(rewards, groups)
    assert size.tolist() == [4, 4, 4, 4, 3, 3, 3] and mean[0].item() == 0.5
    assert group_relative_advantage(rewards.unsqueeze(-1), groups).shape == (7, 1)


def test_group_relative_advantage_bad_input():
    with pytest.raises(ValueError, match="groups of size 1 with ids \\[2\\]"):
        group_relative_advantage(torch.tensor([1.0, 0.0, 1.0]), torch.tensor([1, 1, 2]))
    with pytest.raises(ValueError, match="rewards must be finite, got NaN or inf at trajectories \\[1\\]"):
        group_relative_advantage(torch.tensor([1.0, float("nan")]), torch.tensor([0, 0]))
    with pytest.raises(TypeError, match="rewards must be a floating-point tensor"):
        group_relative_advantage(torch.tensor([1, 0]), torch.tensor([0, 0]))
    with pytest.raises(TypeError, match="group_ids must be an integer tensor"):
        group_relative_advantage(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 0.0]))
    with pytest.raises(ValueError, match="one value per trajectory"):
        group_relative_advantage(torch.tensor([1.0, 0.0]), torch.tensor([0, 0, 0]))


def test_group_relative_advantage_transform_counts_trajectories_not_rows():
    # trajectory 0 has 3 decisions, trajectory 1 has 1: the group mean is over 2 trajectories
    td = TensorDict(
        {
            "collector": {"traj_ids": torch.tensor([0, 0, 0, 1, 2, 3])},
            "group_id": torch.tensor([[1], [1], [1], [1], [2], [2]]),
            "next": {"reward": torch.tensor([[0.0], [0.0], [1.0], [0.0], [0.5], [0.5]])},
        },
        batch_size=[6],
    )
    out = GroupRelativeAdvantage()(td)
    s = math.sqrt(0.5)
    assert out["advantage"].squeeze(-1).tolist() == pytest.approx([0.5 / s] * 3 + [-0.5 / s, 0.0, 0.0])
    assert out[schema.ZERO_VARIANCE_GROUP_KEY].squeeze(-1).tolist() == [False] * 4 + [True] * 2
    td2 = td.clone()
    td2["group_id"][1] = 7
    with pytest.raises(ValueError, match="different group ids"):
        GroupRelativeAdvantage()(td2)
    with pytest.raises(KeyError, match="GroupRelativeAdvantage: required key"):
        GroupRelativeAdvantage()(td.exclude("group_id"))


class _Head(torch.nn.Module):
    def __init__(self, tokens=3, bins=4):
        super().__init__()
        self.linear = torch.nn.Linear(2, tokens * bins)
        self.shape = (tokens, bins)

    def forward(self, obs):
        return self.linear(obs).unflatten(-1, self.shape)


def _toy(seed=0, b=6):
    torch.manual_seed(seed)
    actor = TensorDictModule(_Head(), ["obs"], [schema.ACTION_LOGITS_KEY])
    g = torch.Generator().manual_seed(seed + 1)
    td = TensorDict(
        {
            "obs": torch.randn(b, 2, generator=g),
            "advantage": torch.randn(b, 1, generator=g),
            schema.ACTION_TOKENS_KEY: torch.randint(4, (b, 3), generator=g),
        },
        batch_size=[b],
    )
    with torch.no_grad():
        lp = actor(td.copy())[schema.ACTION_LOGITS_KEY].log_softmax(-1)
        lp = lp.gather(-1, td[schema.ACTION_TOKENS_KEY].unsqueeze(-1)).squeeze(-1)
    td[schema.ACTION_LOG_PROBS_KEY] = lp + 0.3 * torch.randn(lp.shape, generator=g)
    return actor, td


def test_grpo_loss_equals_the_functional_core_and_routes_gradients():
    actor, td = _toy()
    loss = GRPOLoss(actor, clip_epsilon=0.2, beta=0.1)
    # move the actor away from its reference so the KL term is not zero
    with torch.no_grad():
        weight = loss.actor_network_params["module", "linear", "weight"]
        weight.add_(0.5 * torch.randn(weight.shape, generator=torch.Generator().manual_seed(3)))
    out = loss(td)
    with loss.actor_network_params.to_module(loss.actor_network):
        lp = actor(td.copy())[schema.ACTION_LOGITS_KEY].log_softmax(-1)
    lp = lp.gather(-1, td[schema.ACTION_TOKENS_KEY].unsqueeze(-1)).squeeze(-1)
    with loss.target_actor_network_params.to_module(loss.actor_network):
        ref = actor(td.copy())[schema.ACTION_LOGITS_KEY].log_softmax(-1)
    ref = ref.gather(-1, td[schema.ACTION_TOKENS_KEY].unsqueeze(-1)).squeeze(-1)
    mask = torch.ones_like(lp, dtype=torch.bool)
    total = grpo_objective(lp, td[schema.ACTION_LOG_PROBS_KEY], ref, td["advantage"], mask, beta=0.1)
    assert (out["loss_objective"] + out["loss_kl_to_ref"]).item() == pytest.approx(total.item(), rel=1e-6)
    assert out["kl_to_ref"].item() > 0 and 0 < out["ess"].item() <= 1
    assert 0 < out["clip_fraction"].item() < 1 and out["num_tokens"].item() == 18
    (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
    grads = loss.actor_network_params["module", "linear", "weight"].grad
    assert grads is not None and grads.abs().sum() > 0
    # the reference is frozen: not among the trained parameters, no gradient reaches it
    trained = {id(p) for p in loss.parameters()}
    assert all(id(p) not in trained and p.grad is None for p in loss.target_actor_network_params.values(True, True))
    assert math.isnan(out["group_reward_std"].item())


def test_grpo_loss_pad_and_generated_masks_and_stored_reference():
    actor, td = _toy()
    loss = GRPOLoss(actor, beta=0.0)
    base = loss(td)["loss_objective"]
    # a decision whose tokens are all padding leaves the batch mean
    td_pad = td.clone()
    td_pad["generated_mask"] = torch.ones(6, 3, dtype=torch.bool)
    td_pad.set(schema.GENERATED_TOKEN_MASK_KEY, torch.ones(6, 3, dtype=torch.bool))
    td_pad[schema.GENERATED_TOKEN_MASK_KEY][0] = False
    td_pad[schema.ACTION_LOG_PROBS_KEY][0] = float("nan")
    per_row = GRPOLoss(actor, beta=0.0, reduction="none")(td)["loss_objective"]
    assert loss(td_pad)["loss_objective"].item() == pytest.approx(per_row[1:].mean().item(), rel=1e-6)
    assert base.item() == pytest.approx(per_row.mean().item(), rel=1e-6)
    # stored reference log-probs are used as they are
    td_ref = td.clone()
    td_ref[schema.REF_LOG_PROBS_KEY] = td[schema.ACTION_LOG_PROBS_KEY] - 1.0
    kl = GRPOLoss(actor, beta=1.0)(td_ref)["kl_to_ref"]
    assert kl.item() > GRPOLoss(actor, beta=1.0)(td)["kl_to_ref"].item()


def test_grpo_loss_bad_input():
    actor, td = _toy()
    loss = GRPOLoss(actor)
    with pytest.raises(KeyError, match=r"'advantage' \(advantage\) is not in the input.*set_keys\(advantage="):
        loss(td.exclude("advantage"))
    with pytest.raises(ValueError, match=r"advantage \(6,\) must be \[\*B, 1\] with a trailing 1"):
        loss(td.set("advantage", td["advantage"].squeeze(-1)))
    with pytest.raises(ValueError, match="clip_epsilon must lie"):
        GRPOLoss(actor, clip_epsilon=0.0)
    with pytest.raises(ValueError, match="reduction must be"):
        GRPOLoss(actor, reduction="avg")
    loss.set_keys(action_logits=("elsewhere", "logits"))
    _, td = _toy()
    with pytest.raises(KeyError, match="the actor wrote no logits"):
        loss(td)


def test_grpo_raises_the_probability_of_the_rewarded_action():
    """A bandit: one decision token of 4 bins, bin 2 rewarded; groups of 8 samples, a few GRPO steps."""
    torch.manual_seed(0)
    actor = TensorDictModule(_Head(tokens=1), ["obs"], [schema.ACTION_LOGITS_KEY])
    loss = GRPOLoss(actor, beta=0.01)
    optim = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=0.05)
    obs = torch.zeros(32, 2)
    advantage = GroupRelativeAdvantage()

    def prob_of_two():
        with torch.no_grad(), loss.actor_network_params.to_module(loss.actor_network):
            return actor(TensorDict({"obs": obs[:1]}, [1]))[schema.ACTION_LOGITS_KEY].softmax(-1)[0, 0, 2].item()

    before = prob_of_two()
    g = torch.Generator().manual_seed(0)
    for _ in range(15):
        with torch.no_grad(), loss.actor_network_params.to_module(loss.actor_network):
            logits = actor(TensorDict({"obs": obs}, [32]))[schema.ACTION_LOGITS_KEY]
        tokens = torch.multinomial(logits.softmax(-1).reshape(32, 4), 1, generator=g).reshape(32, 1)
        lp = logits.log_softmax(-1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
        td = TensorDict(
            {
                "obs": obs,
                "collector": {"traj_ids": torch.arange(32)},
                "group_id": torch.arange(32).div(8, rounding_mode="floor").unsqueeze(-1),
                "next": {"reward": (tokens == 2).float()},
                schema.ACTION_TOKENS_KEY: tokens,
                schema.ACTION_LOG_PROBS_KEY: lp,
            },
            batch_size=[32],
        )
        td = advantage(td)
        for _ in range(2):
            out = loss(td)
            optim.zero_grad()
            (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
            optim.step()
    assert before == pytest.approx(0.25, abs=0.15)
    assert prob_of_two() > before + 0.3


def test_grpo_loss_on_in_context_vla():
    from talker_rl.modules import InContextVLA

    torch.manual_seed(0)
    policy = InContextVLA(action_dim=2, chunk_size=2, state_dim=2, hidden_size=32, num_layers=1, num_heads=2,
                          image_patch_size=4, image_grid_size=2, num_bins=16)
    td = TensorDict(
        {
            "observation": {"image": torch.zeros(4, 3, 16, 16, dtype=torch.uint8), "state": torch.zeros(4, 2)},
            "language_instruction": NonTensorStack(*["pick up the red cube"] * 4),
            schema.CAPTION_KEY: NonTensorStack(*["<spatial>cube at (3,4)</spatial>"] * 4),
        },
        batch_size=[4],
    )
    with torch.no_grad():
        sampled = policy(td.copy())
    td[schema.ACTION_TOKENS_KEY] = sampled[schema.ACTION_TOKENS_KEY]
    td[schema.ACTION_LOG_PROBS_KEY] = sampled[schema.ACTION_LOG_PROBS_KEY]
    td["advantage"] = torch.tensor([[1.0], [-1.0], [0.5], [-0.5]])
    td[schema.ACTION_IS_PAD_KEY] = torch.tensor([[False, False], [False, True], [False, False], [False, False]])
    out = GRPOLoss(policy)(td)
    # greedy tokens recomputed by the same weights: ratio 1 everywhere, reference = policy
    assert out["ess"].item() == pytest.approx(1.0, abs=1e-5)
    assert out["kl_to_ref"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["num_tokens"].item() == 4 * 4 - 2
    assert out["clip_fraction"].item() == 0.0
