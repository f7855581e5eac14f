"""Image augmentation for behaviour cloning from images (DrQ / robomimic random shift)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = ["RandomShift"]


class RandomShift(Transform):
    """Shifts every image by a random integer offset of up to ``pad`` pixels (replicate padding).

    The image is padded by ``pad`` pixels on each side, repeating its border
    pixels, and a window of the original size is cut out at a random offset
    drawn uniformly in ``[0, 2 * pad]`` per image and axis (DrQ, Kostrikov et
    al. 2021; robomimic's random crop is the same idea without the padding).
    The image keeps its shape and dtype (uint8 stays uint8: replicate padding
    and integer shifts only copy pixels).

    It is meant for replay-buffer samples (``buffer.append_transform(RandomShift(4))``
    or applied to a batch directly), shaped ``[*B, 3, H, W]`` with any number
    of batch dims; each image of the batch gets its own offset. Use it for
    training only: an env wrapped in it would shift the images the policy acts on.

    Deterministic under a seed: a transform built with the same ``seed`` (or
    re-seeded with :meth:`set_seed`) applied to the same sequence of batches
    gives the same images. ``pad=0`` is the identity.

    Args:
        pad (int): the largest shift in pixels. Default 4 (as DrQ at 84 px).

    Keyword Args:
        seed (int | None): seed of the transform's own ``torch.Generator``
            (None: a random seed). Default 0.
        generator (torch.Generator, optional): draw from this generator instead
            (``seed`` is then ignored), e.g. the replay buffer's sampler, so that
            one saved generator state resumes sampling and augmentation exactly.
        in_keys (sequence of NestedKey): image keys. Default ``[("observation", "image")]``.

    Raises:
        ValueError: for a negative ``pad``; at call time, for an image that is
            not shaped ``[*B, C, H, W]``.

    Examples:
        >>> from tensordict import TensorDict
        >>> image = torch.arange(16, dtype=torch.uint8).reshape(1, 1, 4, 4).expand(2, 3, 4, 4)
        >>> td = TensorDict({"observation": {"image": image.clone()}}, batch_size=[2])
        >>> out = RandomShift(1, seed=1)(td.clone())  # it writes in place: keep td for the checks below
        >>> out["observation", "image"].dtype, out["observation", "image"].shape
        (torch.uint8, torch.Size([2, 3, 4, 4]))
        >>> out["observation", "image"][0, 0]  # one column to the left, the border repeated
        tensor([[ 1,  2,  3,  3],
                [ 5,  6,  7,  7],
                [ 9, 10, 11, 11],
                [13, 14, 15, 15]], dtype=torch.uint8)
        >>> out["observation", "image"][1, 0]  # one column to the left and one row down
        tensor([[ 1,  2,  3,  3],
                [ 1,  2,  3,  3],
                [ 5,  6,  7,  7],
                [ 9, 10, 11, 11]], dtype=torch.uint8)
        >>> torch.equal(RandomShift(1, seed=1)(td.clone())["observation", "image"], out["observation", "image"])
        True
        >>> torch.equal(RandomShift(0)(td.clone())["observation", "image"], image)
        True
    """

    def __init__(
        self,
        pad: int = 4,
        *,
        seed: int | None = 0,
        generator: torch.Generator | None = None,
        in_keys: Sequence[NestedKey] | None = None,
    ) -> None:
        if int(pad) < 0:
            raise ValueError(f"pad must be >= 0, got {pad}.")
        keys = [schema.IMAGE_KEY] if in_keys is None else list(in_keys)
        super().__init__(in_keys=keys, out_keys=keys)
        self.pad = int(pad)
        if generator is not None:
            self.generator = generator
        else:
            self.generator = torch.Generator()
            self.set_seed(seed)

    def set_seed(self, seed: int | None) -> None:
        """Re-seed the generator (None: a random seed)."""
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    def shift(self, images: torch.Tensor) -> torch.Tensor:
        """The shifted images: ``[*B, C, H, W]`` in, same shape and dtype out."""
        if images.ndim < 3:
            raise ValueError(f"RandomShift expects images shaped [*B, C, H, W], got {tuple(images.shape)}.")
        if self.pad == 0 or images.numel() == 0:
            return images
        *batch, channels, height, width = images.shape
        flat = images.reshape(-1, channels, height, width)
        n, pad = flat.shape[0], self.pad
        padded = F.pad(flat.float(), (pad, pad, pad, pad), mode="replicate")
        offsets = torch.randint(0, 2 * pad + 1, (n, 2), generator=self.generator)
        rows = (offsets[:, 0:1] + torch.arange(height)).view(n, 1, height, 1)
        cols = (offsets[:, 1:2] + torch.arange(width)).view(n, 1, 1, width)
        index = torch.arange(n).view(n, 1, 1, 1)
        out = padded[index, torch.arange(channels).view(1, channels, 1, 1), rows, cols]
        return out.round().to(images.dtype).reshape(*batch, channels, height, width)

    def _apply_transform(self, obs: torch.Tensor) -> torch.Tensor:
        return self.shift(obs)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            value = next_tensordict.get(in_key, None)
            if value is not None:
                next_tensordict.set(out_key, self.shift(value))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(pad={self.pad}, in_keys={self.in_keys})"
