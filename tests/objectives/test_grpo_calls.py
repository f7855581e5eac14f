"""GRPOLoss with tool-call decisions: the call token is one more token of the ratio and the KL (hand values)."""
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from talker_rl import schema
from talker_rl.objectives import GRPOLoss

LOG = math.log


class _Caller(torch.nn.Module):
    """Logits from two learnable tables: actions ``[H=1, A=2, bins=2]`` and the call decision ``[2]``."""

    def __init__(self, call_logits):
        super().__init__()
        self.actions = torch.nn.Parameter(torch.zeros(1, 2, 2))
        self.call = torch.nn.Parameter(torch.tensor(call_logits))

    def forward(self, obs):
        batch = obs.shape[0]
        return self.actions.expand(batch, 1, 2, 2), self.call.expand(batch, 2)


def _actor(call_logits=(0.0, LOG(3.0))):
    torch.manual_seed(0)
    return TensorDictModule(_Caller(list(call_logits)), ["obs"], [schema.ACTION_LOGITS_KEY, schema.TOOL_CALL_LOGITS_KEY])


def _rows():
    """Two decisions: p(action token) = 0.5 everywhere; p(call) = 0.75 under the actor.

    Row 0 called (behaviour p = 0.5, so r = 1.5), advantage +1; row 1 did not (p = 0.25 now, 0.5 at
    sampling: r = 0.5), advantage -1. The action tokens were sampled at p = 0.5: r = 1.
    """
    return TensorDict(
        {
            "obs": torch.zeros(2, 1),
            "advantage": torch.tensor([[1.0], [-1.0]]),
            schema.ACTION_TOKENS_KEY: torch.tensor([[[0, 1]], [[1, 1]]]),
            schema.ACTION_LOG_PROBS_KEY: torch.full((2, 1, 2), LOG(0.5)),
            schema.TOOL_CALL_KEY: torch.tensor([1, 0]),
            schema.TOOL_CALL_LOG_PROB_KEY: torch.tensor([LOG(0.5), LOG(0.5)]),
        },
        batch_size=[2],
    )


def test_the_call_token_enters_the_ratio_by_hand():
    loss = GRPOLoss(_actor(), clip_epsilon=0.2, beta=0.0)
    out = loss(_rows())
    # row 0: tokens (r A) = (1, 1, min(1.5, 1.2) = 1.2): -3.2 / 3; row 1: (-1, -1, min(-0.5, -0.8) = -0.8): +2.8 / 3
    assert out["loss_objective"].item() == pytest.approx(-(3.2 - 2.8) / 6, abs=1e-6)
    assert out["num_tokens"].item() == 6  # 2 x (2 action tokens + 1 call token)
    assert out["clip_fraction"].item() == pytest.approx(2 / 6)  # the two call ratios, 1.5 and 0.5
    # ESS of the row weights exp(sum of log-ratios) = (1.5, 0.5): (2)^2 / (2.25 + 0.25) / 2
    assert out["ess"].item() == pytest.approx(4 / 2.5 / 2, abs=1e-6)
    # without the call tokens in the data the loss is the action tokens' alone: (-1 + 1) / 2
    no_call = GRPOLoss(_actor(), beta=0.0)(_rows().exclude(schema.TOOL_CALL_KEY, schema.TOOL_CALL_LOG_PROB_KEY))
    assert no_call["loss_objective"].item() == pytest.approx(0.0, abs=1e-7) and no_call["num_tokens"].item() == 4


def test_the_call_token_enters_the_kl_stored_and_computed_reference():
    rows = _rows()
    rows[schema.REF_LOG_PROBS_KEY] = torch.full((2, 1, 2), LOG(0.5))  # actions: reference = current
    rows[schema.REF_TOOL_CALL_LOG_PROB_KEY] = torch.tensor([LOG(0.5), LOG(0.25)])  # row 1: = current
    out = GRPOLoss(_actor(), beta=0.1)(rows)
    d = LOG(0.5) - LOG(0.75)  # row 0's call: ref - lp
    k3 = math.exp(d) - d - 1
    assert out["kl_to_ref"].item() == pytest.approx(k3 / 3 / 2, rel=1e-5)
    assert out["loss_kl_to_ref"].item() == pytest.approx(0.1 * k3 / 6, rel=1e-5)
    # computed reference: the frozen copy of the initial table (p(call) = 0.5) after the actor moved to 0.75
    loss = GRPOLoss(_actor((0.0, 0.0)), beta=0.1)
    with torch.no_grad():
        loss.actor_network_params["module", "call"].copy_(torch.tensor([0.0, LOG(3.0)]))
    computed = loss(_rows())
    d1 = LOG(0.5) - LOG(0.25)  # row 1 took "act": 0.5 under the reference, 0.25 now
    assert computed["kl_to_ref"].item() == pytest.approx((k3 + math.exp(d1) - d1 - 1) / 3 / 2, rel=1e-5)


def test_a_masked_call_changes_nothing():
    rows = _rows()
    rows[schema.TOOL_CALL_MASK_KEY] = torch.tensor([True, False])
    loss = GRPOLoss(_actor(), beta=0.1)

    def run(td):
        for p in loss.actor_network_params.values(True, True):
            p.grad = None
        out = loss(td)
        (out["loss_objective"] + out["loss_kl_to_ref"]).backward()
        return out, [p.grad.clone() for p in loss.actor_network_params.values(True, True)]

    a, grads_a = run(rows)
    # row 1 keeps only its action tokens: -(-1 - 1) / 2 = 1; row 0: -3.2 / 3
    assert a["loss_objective"].item() == pytest.approx((-3.2 / 3 + 1.0) / 2, abs=1e-6)
    assert a["num_tokens"].item() == 5
    changed = rows.clone()
    changed[schema.TOOL_CALL_LOG_PROB_KEY][1] = float("nan")
    changed[schema.TOOL_CALL_KEY][1] = 1
    b, grads_b = run(changed)
    for key in ("loss_objective", "loss_kl_to_ref", "clip_fraction", "kl_to_ref", "ess", "num_tokens"):
        assert torch.equal(a[key], b[key]), key
    for ga, gb in zip(grads_a, grads_b):
        assert torch.equal(ga, gb)


def test_the_gradient_reaches_the_call_head():
    loss = GRPOLoss(_actor(), beta=0.0)
    out = loss(_rows())
    out["loss_objective"].backward()
    grad = loss.actor_network_params["module", "call"].grad
    # only row 0's call ratio (1.5, clipped at 1.2 with A > 0) and row 1's (0.5, clipped at 0.8 with A < 0)
    # are outside the range: min() picks the clipped (constant) branch on both, so no gradient ...
    assert torch.equal(grad, torch.zeros(2))
    # ... inside the clip range, d loss / d call logits = -(1/3)(1/2) A r (onehot - p) per row
    rows = _rows()
    rows[schema.TOOL_CALL_LOG_PROB_KEY] = torch.tensor([LOG(0.75), LOG(0.25)])  # r = 1 on both calls
    loss = GRPOLoss(_actor(), beta=0.0)
    loss(rows)["loss_objective"].backward()
    grad = loss.actor_network_params["module", "call"].grad
    p = torch.tensor([0.25, 0.75])
    expected = -(1 / 6) * (1.0 * (torch.tensor([0.0, 1.0]) - p) - 1.0 * (torch.tensor([1.0, 0.0]) - p))
    torch.testing.assert_close(grad, expected)
    assert grad[1] < 0  # gradient descent raises the logit of the call the positive row made


def test_call_input_errors():
    rows = _rows()
    with pytest.raises(KeyError, match=r"\('tool_call', 'log_prob'\) \(tool_call_log_prob\)"):
        GRPOLoss(_actor())(rows.exclude(schema.TOOL_CALL_LOG_PROB_KEY))
    plain = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], 1, 2, 2), ["obs"], [schema.ACTION_LOGITS_KEY])
    with pytest.raises(KeyError, match="wrote no call logits"):
        GRPOLoss(plain, beta=0.0)(rows)
    with pytest.raises(ValueError, match=r"call tokens \(2, 1\).*must be \[\*B\]"):
        GRPOLoss(_actor())(rows.clone().set(schema.TOOL_CALL_KEY, torch.tensor([[1], [0]])))
    bad = rows.clone()
    bad[schema.TOOL_CALL_MASK_KEY] = torch.ones(2, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="must have the call tokens' shape"):
        GRPOLoss(_actor())(bad)
