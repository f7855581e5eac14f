"""TemporalEnsembling: ACT's weights, hand-computed ensembles, the executed actions, state in the TensorDict, resets, bad input."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.testing import PointTabletopEnv
from talker_rl.transforms import ChunkExecution, TemporalEnsembling, ensemble_weights

H, A = 3, 4


def _env(chunk_size=H, coeff=0.0, horizon=20):
    env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=horizon), StepCounter())
    env.append_transform(ChunkExecution())
    env.append_transform(TemporalEnsembling(chunk_size, coeff=coeff))
    return env


def _chunks(n, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return [0.4 * (2 * torch.rand(H, A, generator=generator) - 1) for _ in range(n)]


def test_weights_are_act_weights():
    m = 0.3
    valid = torch.tensor([True, True, True, False])
    # ACT: predictions ordered oldest first, w_i = exp(-m i); here ages 2, 1, 0 are i = 0, 1, 2
    act = torch.tensor([math.exp(-m * i) for i in range(3)])  # indexed by i, oldest first
    act = act / act.sum()
    torch.testing.assert_close(ensemble_weights(valid, m)[:3], act.flip(0), rtol=1e-6, atol=1e-7)
    assert float(ensemble_weights(valid, m)[3]) == 0.0
    torch.testing.assert_close(ensemble_weights(valid, 0.0), torch.tensor([1 / 3, 1 / 3, 1 / 3, 0.0]))


def test_forward_gives_the_hand_computed_ensemble():
    c1, c2, c3, c4 = _chunks(4)
    transform = TemporalEnsembling(H, coeff=math.log(2.0))
    td = TensorDict({}, [])
    actions = []
    for chunk in (c1, c2, c3, c4):
        td = transform(td.set(schema.ACTION_CHUNK_KEY, chunk))
        actions.append(td[schema.ACTION_KEY].clone())
    # ages 0, 1, 2 weigh 1, 2, 4
    torch.testing.assert_close(actions[0], c1[0])
    torch.testing.assert_close(actions[1], (c2[0] + 2 * c1[1]) / 3)
    torch.testing.assert_close(actions[2], (c3[0] + 2 * c2[1] + 4 * c1[2]) / 7)
    torch.testing.assert_close(actions[3], (c4[0] + 2 * c3[1] + 4 * c2[2]) / 7)  # c1 has no step 4
    assert td[schema.ENSEMBLE_VALID_KEY].tolist() == [[True] * 3, [True, True, False], [True, False, False]]


def test_the_env_executes_the_ensembled_actions_one_step_per_decision():
    chunks = _chunks(6, seed=1)
    transform = TemporalEnsembling(H, coeff=0.5)
    state, expected = TensorDict({}, []), []
    for chunk in chunks:
        state = transform(state.set(schema.ACTION_CHUNK_KEY, chunk))
        expected.append(state[schema.ACTION_KEY].clone())
    env = _env(coeff=0.5)
    bare = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=20), StepCounter())
    env.set_seed(3)
    bare.set_seed(3)
    td, td_bare = env.reset(), bare.reset()
    for step, (chunk, action) in enumerate(zip(chunks, expected), start=1):
        out = env.step(td.set(schema.ACTION_CHUNK_KEY, chunk))
        out_bare = bare.step(td_bare.set("action", action))
        assert int(out["next", "step_count"]) == step
        torch.testing.assert_close(out["next", *schema.EEF_POS_KEY], out_bare["next", *schema.EEF_POS_KEY])
        td, td_bare = out["next"], out_bare["next"]
    # state in the TensorDict: stepping the same input twice gives the same ensemble
    branch = td.clone().set(schema.ACTION_CHUNK_KEY, chunks[0])
    first = env.step(branch.clone())["next", *schema.ENSEMBLE_PREDICTIONS_KEY]
    second = env.step(branch.clone())["next", *schema.ENSEMBLE_PREDICTIONS_KEY]
    torch.testing.assert_close(first, second)


def test_reset_clears_only_the_rows_it_resets_and_specs():
    check_env_specs(_env(), seed=0)
    batched = SerialEnv(2, _env)
    env = TransformedEnv(batched, StepCounter())
    try:
        check_env_specs(batched, seed=0)
        td = batched.reset()
        td = batched.step(td.set(schema.ACTION_CHUNK_KEY, torch.stack(_chunks(2))))["next"]
        assert td[schema.ENSEMBLE_VALID_KEY][:, 0].all()
        holder = _env()  # keeps the transform's parent alive (torchrl holds it by weak reference)
        transform = holder.transform[-1]
        reset = td.clone().set("_reset", torch.tensor([[True], [False]]))
        out = transform._reset(reset, td.clone())
        assert not out[schema.ENSEMBLE_VALID_KEY][0].any()
        torch.testing.assert_close(out[schema.ENSEMBLE_PREDICTIONS_KEY][1], td[schema.ENSEMBLE_PREDICTIONS_KEY][1])
        assert out[schema.ENSEMBLE_VALID_KEY][1].tolist() == td[schema.ENSEMBLE_VALID_KEY][1].tolist()
    finally:
        env.close()


def test_bad_input():
    with pytest.raises(ValueError, match=r"chunk_size must be an int >= 1 \(the policy's chunk length\), got 0"):
        TemporalEnsembling(0)
    with pytest.raises(ValueError, match=r"coeff must be a finite number >= 0 .*got -1.0"):
        TemporalEnsembling(3, coeff=-1)
    with pytest.raises(ValueError, match=r"coeff must be a finite number >= 0 .*got nan"):
        TemporalEnsembling(3, coeff=float("nan"))
    env = _env()
    td = env.reset()
    with pytest.raises(ValueError, match=r"has shape \(1, 4\) but chunk_size=3; the policy must write its whole chunk"):
        env.step(td.set(schema.ACTION_CHUNK_KEY, torch.zeros(1, 4)))
    with pytest.raises(KeyError, match=r"TemporalEnsembling: the policy wrote no action chunk"):
        env.step(env.reset())
    with pytest.raises(RuntimeError, match=r"TemporalEnsembling needs its env to know the action size"):
        TemporalEnsembling(3)._reset(None, TensorDict({}, []))
