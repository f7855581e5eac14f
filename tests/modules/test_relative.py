"""Relative action chunks (delta joint targets): the map, its inverse, replay buffers, the policy, SFT data, train-sft."""
import json

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.vla import UniformActionTokenizer
from torchrl.envs.utils import ExplorationType, set_exploration_type

from talker_rl import schema
from talker_rl.data import DemoWriter, load_demos, load_episode, make_sft_buffer, read_manifest
from talker_rl.modules import InContextVLA, PolicyEnsemble, RelativeActionChunk, parse_dims
from talker_rl.scripts.collect import CollectConfig, collect
from talker_rl.scripts.train_sft import TrainSFTConfig, run


def _td(chunk, state):
    return TensorDict({schema.ACTION_CHUNK_KEY: chunk, schema.STATE_KEY: state}, batch_size=chunk.shape[:1])


def test_hand_computed_values_and_round_trip():
    t = RelativeActionChunk([0, 2], scale=0.5)
    chunk = torch.tensor([[[0.3, 1.0, -0.2], [0.6, -1.0, 0.1]]])
    state = torch.tensor([[0.2, 0.7, 0.0, 0.9]])  # a fourth state dimension the map never reads
    rel = t(_td(chunk, state))[schema.RELATIVE_ACTION_CHUNK_KEY]
    # (0.3 - 0.2) / 0.5 = 0.2, (0.6 - 0.2) / 0.5 = 0.8; dimension 2: -0.2 / 0.5, 0.1 / 0.5; dimension 1 copied
    torch.testing.assert_close(rel, torch.tensor([[[0.2, 1.0, -0.4], [0.8, -1.0, 0.2]]]))
    torch.testing.assert_close(t.absolute(rel, state), chunk)
    # the input chunk is left as it was (the tokens read the relative one, the chunk stays absolute)
    assert t(_td(chunk.clone(), state))[schema.ACTION_CHUNK_KEY].equal(chunk)


def test_clamps_to_the_bounds_both_ways():
    t = RelativeActionChunk([0], scale=0.25, low=torch.tensor([-1.0, -1.0]), high=torch.tensor([0.5, 1.0]))
    chunk = torch.tensor([[[0.9, 0.0]]])
    state = torch.tensor([[0.0, 0.0]])
    rel = t.relative(chunk, state)
    assert rel[0, 0, 0].item() == 0.5  # 0.9 / 0.25 = 3.6, clamped to dimension 0's high bound
    # absolute: 0.8 + 0.25 * 0.5 = 0.925 -> clamped to 0.5, the action's own bound
    assert t.absolute(rel, torch.tensor([[0.8, 0.0]]))[0, 0, 0].item() == 0.5


def test_broadcasts_over_sampled_chunks():
    t = RelativeActionChunk([1], scale=0.1)
    samples = torch.zeros(2, 3, 4, 2)  # [B, N samples, H, A]
    state = torch.tensor([[0.0, 0.3], [0.0, -0.4]])
    out = t.absolute(samples + 0.5, state)
    torch.testing.assert_close(out[0, :, :, 1], torch.full((3, 4), 0.35))
    torch.testing.assert_close(out[1, :, :, 1], torch.full((3, 4), -0.35))
    torch.testing.assert_close(out[..., 0], torch.full((2, 3, 4), 0.5))


def test_replay_buffer_samples_are_their_own_rows():
    torch.manual_seed(0)
    rows = 32
    data = _td(torch.rand(rows, 4, 3) * 2 - 1, torch.rand(rows, 3) * 2 - 1)
    t = RelativeActionChunk([0, 1], scale=0.5)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(rows), batch_size=8)
    buffer.extend(data)
    buffer.append_transform(t)
    buffer.set_rng(torch.Generator().manual_seed(3))
    sample = buffer.sample()
    for row, index in enumerate(sample["index"].tolist()):
        alone = t.relative(data[index : index + 1][schema.ACTION_CHUNK_KEY], data[index : index + 1][schema.STATE_KEY])
        torch.testing.assert_close(sample[schema.RELATIVE_ACTION_CHUNK_KEY][row], alone[0])
    # the same tensordict transformed twice gives the same output (no state on the transform)
    first = t(data[:4].clone())[schema.RELATIVE_ACTION_CHUNK_KEY]
    assert t(data[:4].clone())[schema.RELATIVE_ACTION_CHUNK_KEY].equal(first)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dims": []}, "at least one action dimension"),
        ({"dims": [1, 1]}, "distinct non-negative"),
        ({"dims": [-1]}, "distinct non-negative"),
        ({"dims": [0], "scale": 0.0}, "scale must be a positive finite"),
        ({"dims": [0], "scale": float("nan")}, "scale must be a positive finite"),
        ({"dims": [0], "low": 1.0, "high": 1.0}, "high must be > low"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RelativeActionChunk(**kwargs)


def test_bad_calls():
    t = RelativeActionChunk([2])
    with pytest.raises(ValueError, match=r"A > 2"):
        t.relative(torch.zeros(1, 4, 2), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="the state has 2 dimensions but dims=\\[2\\] needs 3"):
        t.relative(torch.zeros(1, 4, 3), torch.zeros(1, 2))
    with pytest.raises(KeyError, match=r"RelativeActionChunk: \('observation', 'state'\) is missing"):
        t(TensorDict({schema.ACTION_CHUNK_KEY: torch.zeros(1, 4, 3)}, batch_size=[1]))


def test_parse_dims():
    assert parse_dims("0-6,8-14") == [*range(7), *range(8, 15)]
    assert parse_dims(" 3 ") == [3]
    with pytest.raises(ValueError, match="could not read 'a'"):
        parse_dims("0,a")
    with pytest.raises(ValueError, match="must read 'a-b' with 0 <= a <= b"):
        parse_dims("5-2")


# -- the policy ----------------------------------------------------------------------------------------
def _policy(dims=None, scale=0.5, **kwargs):
    torch.manual_seed(0)
    return InContextVLA(action_dim=3, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                        image_patch_size=4, image_grid_size=2, relative_action_dims=dims,
                        relative_action_scale=scale, **kwargs)


def _inputs():
    torch.manual_seed(1)
    return TensorDict({
        "observation": {"image": torch.randint(0, 255, (2, 3, 16, 16), dtype=torch.uint8),
                        "state": torch.tensor([[0.1, 0.2, 0.3, 0.4], [0.9, -0.9, 0.0, 0.0]])},
        "language_instruction": NonTensorStack("pick up the cube", "open the drawer"),
        "caption": NonTensorStack("", ""),
    }, batch_size=[2])


@pytest.mark.parametrize("decode", ["argmax", "local-mean"])
def test_policy_decodes_the_step_from_the_state(decode):
    absolute, relative = _policy(action_decode=decode), _policy([0, 1], action_decode=decode)
    assert absolute.state_dict().keys() == relative.state_dict().keys()  # no weights of its own: same network
    td = _inputs()
    out_a, out_r = absolute(td.clone()), relative(td.clone())
    assert out_a["vla_action", "tokens"].equal(out_r["vla_action", "tokens"])  # the same bins ...
    chunk_a, chunk_r = out_a["vla_action", "chunk"], out_r["vla_action", "chunk"]
    state = td["observation", "state"]
    # ... read as a step from the state on dimensions 0 and 1: state + 0.5 * bin value, clamped to [-1, 1]
    expected = (state[:, None, :2] + 0.5 * chunk_a[..., :2]).clamp(-1, 1)
    torch.testing.assert_close(chunk_r[..., :2], expected)
    torch.testing.assert_close(chunk_r[..., 2], chunk_a[..., 2])  # dimension 2 stays absolute
    assert not torch.allclose(chunk_r, chunk_a)


def test_sampled_chunks_are_absolute_too():
    relative = _policy([0])
    td = _inputs()
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(5)
        out = relative(td.clone())
    bins = relative.action_tokenizer.decode(out["vla_action", "tokens"])
    expected = (td["observation", "state"][:, None, 0] + 0.5 * bins[..., 0]).clamp(-1, 1)
    torch.testing.assert_close(out["vla_action", "chunk"][..., 0], expected)


def test_policy_checkpoint_keeps_the_map(tmp_path):
    relative = _policy([0, 2], scale=0.3)
    again = InContextVLA.from_pretrained(relative.save_pretrained(tmp_path / "p"))
    assert (again.relative_action_dims, again.relative_action_scale) == ([0, 2], 0.3)
    td = _inputs()
    assert again(td.clone())["vla_action", "chunk"].equal(relative(td.clone())["vla_action", "chunk"])
    # a checkpoint written before the option loads with absolute actions
    config = json.loads((tmp_path / "p" / "config.json").read_text())
    del config["relative_action_dims"], config["relative_action_scale"]
    (tmp_path / "p" / "config.json").write_text(json.dumps(config))
    assert InContextVLA.from_pretrained(tmp_path / "p").relative_actions is None


def test_policy_bad_arguments():
    with pytest.raises(ValueError, match="the policy reads no state"):
        InContextVLA(action_dim=3, chunk_size=2, hidden_size=32, num_layers=1, num_heads=2,
                     relative_action_dims=[0])
    with pytest.raises(ValueError, match="names dimension 3, but the action has action_dim=3"):
        _policy([0, 3])
    with pytest.raises(ValueError, match="state_dim=2"):
        InContextVLA(action_dim=3, chunk_size=2, state_dim=2, hidden_size=32, num_layers=1, num_heads=2,
                     relative_action_dims=[2])


def test_ensemble_of_relative_policies():
    member = _policy([0, 1])
    ensemble = PolicyEnsemble([member, _policy([0, 1])])
    td = _inputs()
    # two identical members: the ensemble acts as one of them, absolute chunk included
    torch.testing.assert_close(ensemble(td.clone())["vla_action", "chunk"], member(td.clone())["vla_action", "chunk"])
    with pytest.raises(ValueError, match="relative_action_dims"):
        PolicyEnsemble([member, _policy(None)])


# -- SFT data and train-sft ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("relative")
    collect(CollectConfig(env="testing:point", episodes=3, out=str(out), image_size=32, logger="none", videos=0),
            progress=False)
    return out


def test_sft_tokens_encode_the_relative_chunk(demos):
    tokenizer = UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4)
    relative = RelativeActionChunk([0, 1, 2], scale=0.25)
    data = make_sft_buffer(demos, chunk_size=4, action_tokenizer=tokenizer, batch_size=8, captions="none",
                           relative_actions=relative)
    plain = make_sft_buffer(demos, chunk_size=4, action_tokenizer=tokenizer, batch_size=8, captions="none")
    index = torch.tensor([0, 5, 9, len(data) - 1])
    rows, plain_rows = data.rows(index), plain.rows(index)
    stored = load_demos(demos)[index]
    assert rows["vla_action", "chunk"].equal(plain_rows["vla_action", "chunk"])  # the chunk stays the demos'
    by_hand = relative.relative(plain_rows["vla_action", "chunk"], stored["observation", "state"])
    torch.testing.assert_close(rows["vla_action", "tokens"], tokenizer.encode(by_hand))
    assert not rows["vla_action", "tokens"][..., :3].equal(plain_rows["vla_action", "tokens"][..., :3])
    assert rows["vla_action", "tokens"][..., 3].equal(plain_rows["vla_action", "tokens"][..., 3])  # gripper


@pytest.fixture(scope="module")
def target_demos(demos, tmp_path_factory):
    """The point demos as absolute position targets: the state's position plus the step the action took.

    The point env moves its gripper by ``0.05 * action[:3]`` and its state starts with the gripper position, so
    ``state[:3] + 0.05 * action[:3]`` is where the gripper goes: an absolute target on the state's scale.
    """
    out = tmp_path_factory.mktemp("targets")
    writer = DemoWriter(out, env_name="testing:point", seed=0)
    for record in read_manifest(demos)["episodes"]:
        episode = load_episode(demos, record["index"]).clone()
        action = episode["action"].clone()
        action[:, :3] = episode["observation", "state"][:, :3] + 0.05 * action[:, :3]
        episode.set("action", action)
        writer.write_episode(record["index"], episode.exclude("episode"))
    writer.consolidate()
    return out


def test_train_sft_learns_absolute_targets_as_steps(target_demos, tmp_path):
    summary = run(TrainSFTConfig(demos=str(target_demos), evidence="none", out=str(tmp_path / "run"), steps=300,
                                 batch_size=16, lr=3e-3, warmup_steps=10, checkpoint_every=1000, hidden_size=64,
                                 num_layers=2, num_heads=2, image_patch_size=4, image_grid_size=2, logger="none",
                                 chunk_size=4, threads=1, relative_action_dims="0-2", relative_action_scale=0.1),
                  progress=False)
    assert summary["final_action_accuracy"] >= 0.9  # the relative tokens are learnable (teacher-forced)
    policy = InContextVLA.from_pretrained(summary["policy"]).eval()
    assert (policy.relative_action_dims, policy.relative_action_scale) == ([0, 1, 2], 0.1)
    # its greedy chunk is absolute: the state plus the learnt step, the demos' own targets to a bin (0.2 / 256 m)
    # on most steps (the point expert's steps are +-5 cm, so a wrong one is 10 cm off)
    stored = load_demos(target_demos)[:14].clone()  # the first episode (16 steps)
    stored.set(schema.CAPTION_KEY, NonTensorStack(*[""] * 14))
    with torch.no_grad():
        chunk = policy(stored.select(*policy.in_keys).clone())["vla_action", "chunk"]
    error = (chunk[:, 0, :3] - stored["action"][:, :3]).abs()
    assert float((error < 1e-3).float().mean()) >= 0.85, error
    steps = (stored["action"][:, :3] - stored["observation", "state"][:, :3]).abs()
    assert float(steps.max()) > 0.04  # the targets are not the state itself: the policy learnt the steps


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"relative_action_dims": "0-x"}, "could not read '0-x'"),
        ({"relative_action_dims": "0-2", "relative_action_scale": 0.0}, "relative_action_scale must be a positive"),
        ({"relative_action_dims": "0-2", "use_state": False}, "which --no-use-state removes"),
    ],
)
def test_train_sft_bad_options(demos, kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrainSFTConfig(demos=str(demos), **kwargs)


def test_sft_relative_actions_need_the_state(demos, tmp_path):
    writer = DemoWriter(tmp_path / "stateless", env_name="testing:point", seed=0)
    for record in read_manifest(demos)["episodes"]:
        episode = load_episode(demos, record["index"]).clone()
        writer.write_episode(record["index"], episode.exclude("episode", schema.STATE_KEY, ("next", *schema.STATE_KEY)))
    writer.consolidate()
    tokenizer = UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4)
    with pytest.raises(ValueError, match="store no \\('observation', 'state'\\)"):
        make_sft_buffer(tmp_path / "stateless", chunk_size=4, action_tokenizer=tokenizer, batch_size=4,
                        captions="none", relative_actions=RelativeActionChunk([0]))
