"""RandomShift: shapes, dtype, determinism, replicate padding, replay-buffer batches."""
import pytest
import torch
from tensordict import TensorDict

from talker_rl import schema
from talker_rl.data._augment import RandomShift


def _batch(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (*shape, 3, 12, 10), dtype=torch.uint8, generator=g)
    return TensorDict({schema.IMAGE_KEY: image}, batch_size=list(shape))


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_shape_dtype_and_batch_dims(shape):
    td = _batch(*shape)
    out = RandomShift(3, seed=0)(td.clone())
    assert out[schema.IMAGE_KEY].shape == td[schema.IMAGE_KEY].shape
    assert out[schema.IMAGE_KEY].dtype == torch.uint8


def test_deterministic_under_seed_and_reseed():
    td = _batch(8)
    shift = RandomShift(2, seed=7)
    first = shift(td.clone())[schema.IMAGE_KEY]
    second = shift(td.clone())[schema.IMAGE_KEY]
    assert not torch.equal(first, second)  # the generator advances between batches
    shift.set_seed(7)
    assert torch.equal(shift(td.clone())[schema.IMAGE_KEY], first)
    assert torch.equal(RandomShift(2, seed=7)(td.clone())[schema.IMAGE_KEY], first)


def test_every_output_is_a_replicate_padded_crop():
    td = _batch(16)
    pad = 2
    out = RandomShift(pad, seed=3)(td.clone())[schema.IMAGE_KEY]
    images = td[schema.IMAGE_KEY]
    padded = torch.nn.functional.pad(images.float(), (pad,) * 4, mode="replicate").to(torch.uint8)
    h, w = images.shape[-2:]
    for i in range(images.shape[0]):
        crops = [padded[i, :, dy : dy + h, dx : dx + w] for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)]
        assert any(torch.equal(out[i], c) for c in crops)
    # with 16 images and 25 offsets, not every image is left unshifted
    assert not torch.equal(out, images)


def test_pad_zero_is_identity_and_negative_raises():
    td = _batch(4)
    assert torch.equal(RandomShift(0)(td.clone())[schema.IMAGE_KEY], td[schema.IMAGE_KEY])
    with pytest.raises(ValueError, match="pad must be >= 0"):
        RandomShift(-1)


def test_bad_shape_raises():
    with pytest.raises(ValueError, match=r"\[\*B, C, H, W\]"):
        RandomShift(1).shift(torch.zeros(4, 4, dtype=torch.uint8))


def test_replay_buffer_transform():
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    buffer = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=6)
    buffer.append_transform(RandomShift(2, seed=0))
    data = _batch(10)
    buffer.extend(data)
    sample = buffer.sample()
    assert sample[schema.IMAGE_KEY].shape == (6, 3, 12, 10)
    assert sample[schema.IMAGE_KEY].dtype == torch.uint8
    # the stored images are not modified by sampling
    assert torch.equal(buffer.storage[:][schema.IMAGE_KEY], data[schema.IMAGE_KEY])
