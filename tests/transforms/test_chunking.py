"""ChunkExecution: one outer step per decision, open-loop chunk execution, early stop on done, bad input."""
import pytest
import torch
from torchrl.envs import SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from talker_rl import schema
from talker_rl.testing import PointTabletopEnv
from talker_rl.transforms import ChunkExecution


def _compose(execute, horizon):
    env = TransformedEnv(PointTabletopEnv(image_size=16, max_episode_steps=horizon), StepCounter())
    env.append_transform(ChunkExecution(execute=execute))
    return env


def test_executes_the_chunk_open_loop():
    env = _compose(None, 50)
    env.set_seed(0)
    td = env.reset()
    start = td[schema.EEF_POS_KEY].clone()
    chunk = torch.zeros(3, 4)
    chunk[:, 2] = 1.0  # +z, 5 cm per step
    td[schema.ACTION_CHUNK_KEY] = chunk
    out = env.step(td)
    assert int(out["next", "step_count"]) == 3
    torch.testing.assert_close(out["next", *schema.EEF_POS_KEY][0, 2], start[0, 2] + 0.15)
    replan = _compose(2, 50)
    replan.set_seed(0)
    td = replan.reset()
    td[schema.ACTION_CHUNK_KEY] = chunk
    assert int(replan.step(td)["next", "step_count"]) == 2  # only execute=2 actions of the chunk


def test_stops_at_done_and_specs():
    env = _compose(None, 4)
    env.set_seed(0)
    td = env.reset()
    td[schema.ACTION_CHUNK_KEY] = torch.zeros(6, 4)
    out = env.step(td)
    assert int(out["next", "step_count"]) == 4 and bool(out["next", "done"])  # truncated inside the chunk
    check_env_specs(_compose(None, 10), seed=0)
    batched = SerialEnv(2, lambda: _compose(None, 10))
    try:
        check_env_specs(batched, seed=0)
        rollout = batched.rollout(3, lambda td: td.set(schema.ACTION_CHUNK_KEY, torch.zeros(2, 2, 4)))
        assert rollout["next", "step_count"][:, -1].flatten().tolist() == [6, 6]
    finally:
        batched.close()


def test_bad_input():
    with pytest.raises(ValueError, match="execute must be >= 1 or None, got 0"):
        ChunkExecution(execute=0)
    env = _compose(3, 10)
    td = env.reset()
    td[schema.ACTION_CHUNK_KEY] = torch.zeros(2, 4)
    with pytest.raises(ValueError, match="the chunk holds 2 actions but execute=3"):
        env.step(td)
    td[schema.ACTION_CHUNK_KEY] = torch.zeros(3, 5)
    with pytest.raises(ValueError, match="the policy's actions have 5 dimensions but the env takes 4"):
        env.step(td)
    with pytest.raises(KeyError, match=r"wrote no action chunk at \('vla_action', 'chunk'\)"):
        env.step(env.reset())
