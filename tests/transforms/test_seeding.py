"""EpisodeSeed: seeds from the env's reset, carried in the TensorDict, reaching every random transform."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, SerialEnv, TransformedEnv

from _battery import TransformBattery, point_env, raw_rollout
from talker_rl import schema
from talker_rl.transforms import CentroidNoise, EpisodeSeed, make_evidence_pipeline, mix_seed


def make_seed():
    return EpisodeSeed(seed=3)


class TestEpisodeSeedBattery(TransformBattery):
    make_transform = staticmethod(make_seed)
    out_keys = [schema.EPISODE_SEED_KEY, schema.EPISODE_STEP_KEY]
    noise_key = schema.EPISODE_SEED_KEY


def test_seed_is_the_hash_of_the_reset_observation():
    env = TransformedEnv(point_env(), EpisodeSeed(seed=3))
    env.set_seed(0)
    td = env.reset()
    expected = mix_seed(3, *(td[key].reshape(-1) for key in (
        schema.STATE_KEY, schema.EEF_POS_KEY, schema.OBJECT_POS_KEY, schema.EXTRINSICS_KEY)))
    assert int(td["evidence", "episode_seed"]) == expected
    r = env.rollout(4, auto_reset=False, tensordict=td)
    assert r["evidence", "episode_step"].squeeze(-1).tolist() == [0, 1, 2, 3]
    assert (r["evidence", "episode_seed"] == expected).all()


def test_each_episode_and_each_batch_row_gets_its_own_seed():
    env = TransformedEnv(SerialEnv(2, point_env), EpisodeSeed())
    env.set_seed(0)
    first = env.reset()["evidence", "episode_seed"][:, 0]
    second = env.reset()["evidence", "episode_seed"][:, 0]
    assert first[0] != first[1] and not torch.equal(first, second)
    env.close()


def test_partial_reset_draws_only_for_the_reset_rows():
    env = TransformedEnv(SerialEnv(2, point_env), EpisodeSeed())
    env.set_seed(0)
    td = env.reset()
    for _ in range(2):
        td = env.rand_step(td)["next"]
    before = td["evidence", "episode_seed"].clone()
    td["_reset"] = torch.tensor([[False], [True]])
    td = env.reset(td)
    assert td["evidence", "episode_seed"][0] == before[0] and td["evidence", "episode_seed"][1] != before[1]
    assert td["evidence", "episode_step"].squeeze(-1).tolist() == [2, 0]
    env.close()


def test_same_env_seed_same_noise_through_the_pipeline():
    def noise(seed, pipeline_seed=0):
        env = TransformedEnv(point_env(), make_evidence_pipeline(
            max_objects=1, centroid_noise_px=4.0, period=2, seed=pipeline_seed))
        env.set_seed(seed)
        torch.manual_seed(0)
        r = env.rollout(6, break_when_any_done=False)
        return r["evidence", "objects", "uv"]  # the noisy centroids

    a, b, c, d = noise(5), noise(5), noise(6), noise(5, pipeline_seed=1)
    assert torch.equal(a, b)  # bit for bit
    assert not torch.equal(a, c) and not torch.equal(a, d)


def test_forward_time_mode_and_rows_alone_draw_the_same_noise():
    data = raw_rollout().clone()  # detections fed by hand: the same for every row
    data["evidence", "objects", "uv"] = torch.full((6, 1, 2), 20.0)
    data["evidence", "objects", "score"] = torch.ones(6, 1)
    data["evidence", "objects", "source"] = torch.ones(6, 1, dtype=torch.long)
    along_time = Compose(EpisodeSeed(time_dim=0), CentroidNoise(3.0, time_dim=0))(data.clone())
    assert along_time["evidence", "episode_step"].squeeze(-1).tolist() == list(range(6))
    # each row alone with the seeds it was stored with draws the same noise
    for t in range(6):
        alone = Compose(EpisodeSeed(), CentroidNoise(3.0))(along_time[t].clone().set(
            ("evidence", "objects", "uv"), torch.full((1, 2), 20.0)))
        assert torch.equal(alone["evidence", "objects", "uv"], along_time["evidence", "objects", "uv"][t])


def test_missing_sources_raise():
    with pytest.raises(KeyError, match="EpisodeSeed: none of the source keys"):
        EpisodeSeed()(TensorDict({"x": torch.zeros(2)}, [2]))


def test_env_written_seed_is_used():
    td = raw_rollout()[0:2].clone()
    td["evidence", "episode_seed"] = torch.tensor([[7], [7]])
    out = EpisodeSeed(seed=1)._reset(None, td)
    assert out["evidence", "episode_seed"].squeeze(-1).tolist() == [mix_seed(1, "env", 7)] * 2
