"""The SFT dataset on the demo replay buffer: chunks within episodes, tokens, prompts, captions, seeding."""
import pytest
import torch
from torchrl.data.vla import UniformActionTokenizer

from talker_rl import schema
from talker_rl.data import annotate_demos, load_demos, make_sft_buffer
from talker_rl.modules import InContextVLA, PromptTransform
from talker_rl.scripts.collect import CollectConfig, collect

TOKENIZER = UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=4)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("sft")
    collect(CollectConfig(env="testing:point", episodes=3, out=str(root / "d"), image_size=32, logger="none",
                          videos=0), progress=False)
    annotate_demos(root / "d", root / "a", {"period": 3})
    return root


def test_chunks_never_cross_an_episode(demos):
    data = make_sft_buffer(demos / "d", chunk_size=4, action_tokenizer=TOKENIZER, batch_size=8, captions="none")
    stored = load_demos(demos / "d")[:]
    actions, episodes = stored["action"], stored["episode"]
    rows = data.rows(torch.arange(len(data)))
    for i in range(len(data)):
        chunk, pad = rows["vla_action", "chunk"][i], rows["action_is_pad"][i]
        for h in range(4):
            same = i + h < len(data) and episodes[i + h] == episodes[i]
            assert bool(pad[h]) == (not same)  # padded exactly past the episode's end
            if same:
                torch.testing.assert_close(chunk[h], actions[i + h])
    torch.testing.assert_close(rows["vla_action", "tokens"], TOKENIZER.encode(rows["vla_action", "chunk"]))
    assert pad.any()  # the last step of the last episode is padded


def test_sampling_is_seeded_by_the_generator(demos):
    def draw(seed, n=3):
        data = make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=5, captions="none",
                               generator=torch.Generator().manual_seed(seed))
        return [data.sample()["index"].tolist() for _ in range(n)]

    assert draw(0) == draw(0) and draw(0) != draw(1)
    data = make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=5, captions="none",
                           generator=torch.Generator().manual_seed(0))
    data.sample()
    state = data.generator.get_state()
    after = data.sample()["index"]
    data.generator.set_state(state)
    assert torch.equal(data.sample()["index"], after)  # restoring the state replays the batches


def test_captions_and_prompts(demos):
    torch.manual_seed(0)
    policy = InContextVLA(action_dim=4, chunk_size=2, state_dim=4, hidden_size=32, num_layers=1, num_heads=2,
                          image_patch_size=4, image_grid_size=2)
    data = make_sft_buffer(demos / "a", chunk_size=2, action_tokenizer=policy.action_tokenizer, batch_size=6,
                           transforms=[PromptTransform(policy.prompt_builder, scheme="inject-supervise-text")])
    assert data.has_captions and data.state_dim == 4 and data.action_dim == 4
    batch = data.sample()
    captions = batch.get(schema.CAPTION_KEY).tolist()
    evidence = (batch["prompt", "segment_ids"] == 4).any(-1).tolist()
    assert evidence == [bool(c) for c in captions]  # prompts carry exactly the non-empty captions
    blank = make_sft_buffer(demos / "a", chunk_size=2, action_tokenizer=policy.action_tokenizer, batch_size=6,
                            captions="none")
    assert set(blank.sample().get(schema.CAPTION_KEY).tolist()) == {""}


def test_bad_input(demos):
    with pytest.raises(ValueError, match="have no captions, so an In-Context policy would silently train"):
        make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=2)
    with pytest.raises(ValueError, match="the action tokenizer has action_dim=3 but the demos' actions have 4"):
        make_sft_buffer(demos / "d", chunk_size=2, batch_size=2, captions="none",
                        action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0, action_dim=3))
    with pytest.raises(ValueError, match="chunk_size and batch_size must be >= 1"):
        make_sft_buffer(demos / "d", chunk_size=0, action_tokenizer=TOKENIZER, batch_size=2)
    with pytest.raises(ValueError, match=r"Unknown captions 'some'"):
        make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=2, captions="some")


def test_prefetch_gives_the_same_batches_and_resumes_exactly(demos):
    def make(prefetch, seed=0):
        return make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=5, captions="none",
                               generator=torch.Generator().manual_seed(seed), prefetch=prefetch)

    plain = make(0)
    expected = [plain.sample() for _ in range(6)]
    fetched = make(1)
    assert fetched.buffer._prefetch_cap == 1  # a torchrl prefetching replay buffer
    batches = [fetched.sample() for _ in range(3)]
    # the generator already drew batch 4 in the prefetch thread; generator_state() is the state before that draw
    state = fetched.generator_state()
    fetched.buffer._prefetch_queue[0].result()  # the prefetch thread has drawn batch 4
    assert not torch.equal(fetched.generator.get_state(), state)
    batches += [fetched.sample() for _ in range(3)]
    for got, want in zip(batches, expected):
        assert torch.equal(got["index"], want["index"])
        torch.testing.assert_close(got["vla_action", "tokens"], want["vla_action", "tokens"])
        torch.testing.assert_close(got["observation", "image"], want["observation", "image"])
    assert plain.generator_state().equal(plain.generator.get_state())  # without prefetch: the generator's state
    resumed = make(1, seed=123)
    resumed.generator.set_state(state)
    assert [resumed.sample()["index"].tolist() for _ in range(3)] == [b["index"].tolist() for b in expected[3:]]


def test_prefetch_bad_input(demos):
    from talker_rl.data import RandomShift

    generator = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="prefetch must be 0 or 1, got 2: with more prefetch threads"):
        make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=2, captions="none",
                        prefetch=2)
    with pytest.raises(ValueError, match="prefetch=1 with an augment transform drawing from the sampler's generator"):
        make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=2, captions="none",
                        generator=generator, augment=RandomShift(2, generator=generator), prefetch=1)
    # an augmentation with its own generator is fine
    data = make_sft_buffer(demos / "d", chunk_size=2, action_tokenizer=TOKENIZER, batch_size=2, captions="none",
                           generator=generator, augment=RandomShift(2, generator=torch.Generator().manual_seed(1)),
                           prefetch=1)
    assert data.sample()["observation", "image"].shape[0] == 2
