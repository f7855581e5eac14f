"""DART noise injection: the env executes the noisy action, the demos store the expert's own."""
import json
import math

import numpy as np
import pytest
import torch

from talker_rl.data import load_episode
from talker_rl.envs.experts import PerturbedExpert, ScriptedExpert, relabel
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.testing import PointTabletopEnv, PointTabletopExpert


def _rollout(seed, steps=8, **kw):
    env = PointTabletopEnv(image_size=16)
    expert = PerturbedExpert(PointTabletopExpert(env), **kw)
    env.set_seed(seed)
    expert.start_episode(seed)
    with torch.no_grad():
        return env.rollout(steps, policy=expert, break_when_any_done=False)


def test_the_label_is_the_expert_action_at_the_visited_state_and_the_env_executes_the_noisy_one():
    env = PointTabletopEnv(image_size=16)
    expert = PerturbedExpert(PointTabletopExpert(env), sigma=0.3, correlation=0.5)
    env.set_seed(1)
    expert.start_episode(1)
    td = env.reset()
    for _ in range(6):
        eef, obj = env._sim_eef_pos()[0].copy(), env._sim_object_pos()[0].copy()
        td = expert(td)
        # the label is the clean expert's action for this state, by hand
        torch.testing.assert_close(td["expert_action"][:3], torch.as_tensor(np.clip((obj - eef) / 0.05, -1, 1), dtype=torch.float32))
        assert td["expert_action"][3] == td["action"][3] == 1.0  # the gripper stays clean
        td = env.step(td)
        # the env moved by the executed (noisy, clipped) action, not by the label
        moved = env._sim_eef_pos()[0] - eef
        executed = td["action"][:3].numpy()
        assert np.abs(executed).max() <= 1.0
        assert not np.allclose(executed, td["expert_action"][:3].numpy())
        assert np.corrcoef(moved, executed)[0, 1] > 0.99
        td = td["next"].clone()


class _StillExpert(ScriptedExpert):
    """Commands zero: the executed action is the noise itself."""

    def reset(self):
        pass

    def act(self, tensordict):
        return torch.zeros(4)


def test_the_noise_is_the_documented_ar1_process():
    env = PointTabletopEnv(image_size=16)
    expert = PerturbedExpert(_StillExpert(env), sigma=0.05, correlation=0.9, dims=[0, 2])
    generator = torch.Generator().manual_seed(7)
    env.set_seed(0)
    expert.start_episode(7)
    td = env.reset()
    expected = torch.zeros(2)
    for _ in range(6):
        td = expert(td)
        expected = 0.9 * expected + math.sqrt(1 - 0.81) * 0.05 * torch.randn(2, generator=generator)
        torch.testing.assert_close(td["action"][[0, 2]], expected, atol=1e-7, rtol=0)
        assert td["action"][1] == td["action"][3] == 0.0  # dims not listed stay the expert's
        td = env.step(td)["next"].clone()
    # a new episode starts the noise at 0 again (the next draw alone, not the drift)
    expert.start_episode(7)
    td = expert(env.reset())
    first = math.sqrt(1 - 0.81) * 0.05 * torch.randn(2, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(td["action"][[0, 2]], first, atol=1e-7, rtol=0)


def test_the_same_seed_gives_the_same_noise_and_another_seed_another():
    a, b, c = _rollout(3, sigma=0.2), _rollout(3, sigma=0.2), _rollout(4, sigma=0.2)
    assert a["action"].equal(b["action"])
    noise = lambda td: td["action"] - td["expert_action"]  # noqa: E731
    assert not noise(a).equal(noise(c))


def test_sigma_zero_is_the_expert():
    env = PointTabletopEnv(image_size=16)
    plain = PointTabletopExpert(env)
    env.set_seed(2)
    with torch.no_grad():
        reference = env.rollout(8, policy=plain, break_when_any_done=False)
    perturbed = _rollout(2, sigma=0.0)
    assert perturbed["action"].equal(reference["action"])


def test_relabel_moves_the_label_to_action():
    td = _rollout(0, sigma=0.3)
    noisy, clean = td["action"].clone(), td["expert_action"].clone()
    out = relabel(td)
    assert out["action"].equal(clean) and out["executed_action"].equal(noisy)
    assert "expert_action" not in out.keys()
    with pytest.raises(KeyError, match="has no 'expert_action' entry; it was not played by a PerturbedExpert"):
        relabel(out)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"sigma": -0.1}, r"sigma must be >= 0 \(action units\), got -0.1"),
        ({"correlation": 1.0}, r"correlation must be in \[0, 1\), got 1.0"),
        ({"dims": [4]}, r"dims must index the 4 action dimensions, got \[4\]"),
    ],
)
def test_errors(kwargs, match):
    env = PointTabletopEnv(image_size=16)
    with pytest.raises(ValueError, match=match):
        PerturbedExpert(PointTabletopExpert(env), **kwargs)


def test_collect_stores_the_expert_labels_and_the_executed_actions(tmp_path):
    config = CollectConfig(env="testing:point", episodes=2, out=str(tmp_path / "noisy"), image_size=16, logger="none",
                           videos=0, expert_noise=0.3, expert_noise_correlation=0.5)
    collect(config, progress=False)
    episode = load_episode(tmp_path / "noisy", 1)
    replay = _rollout(1, steps=episode.shape[0], sigma=0.3, correlation=0.5)  # episode 1 has seed 0 + 1
    torch.testing.assert_close(torch.as_tensor(episode["action"]), replay["expert_action"])
    torch.testing.assert_close(torch.as_tensor(episode["executed_action"]), replay["action"])
    with pytest.raises(ValueError, match="--expert-noise perturbs the expert of the local path only, got --collector multi"):
        CollectConfig(env="testing:point", expert_noise=0.1, collector="multi", workers=2)
    with pytest.raises(ValueError, match=r"expert_noise_correlation must be in \[0, 1\), got 1.5"):
        CollectConfig(env="testing:point", expert_noise=0.1, expert_noise_correlation=1.5)


def test_a_resume_with_other_expert_noise_is_refused(tmp_path):
    out = tmp_path / "noisy"
    base = dict(env="testing:point", out=str(out), image_size=16, logger="none", videos=0)
    collect(CollectConfig(episodes=1, expert_noise=0.3, **base), progress=False)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["expert"] == {"noise": 0.3, "noise_correlation": 0.0}
    with pytest.raises(ValueError, match=r"holds demos played with expert options \{'noise': 0.3, 'noise_correlation': "
                                         r"0.0\}, not \{'noise': 0.1, 'noise_correlation': 0.0\}"):
        collect(CollectConfig(episodes=2, expert_noise=0.1, **base), progress=False)
    with pytest.raises(ValueError, match=r"expert options \{'noise': 0.3, 'noise_correlation': 0.0\}, not \{\}"):
        collect(CollectConfig(episodes=2, **base), progress=False)  # no noise is another expert too
    assert collect(CollectConfig(episodes=2, expert_noise=0.3, **base), progress=False)["new_episodes"] == 1
    # a manifest written before the field existed is not checked (older demos resume as before)
    del manifest["expert"]
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert collect(CollectConfig(episodes=3, expert_noise=0.3, **base), progress=False)["new_episodes"] == 1
