"""Image augmentation for behaviour cloning from images: DrQ / robomimic random shift, and hiding the named object."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch.nn import functional as F
from torchrl.envs.transforms import Transform

from talker_rl import schema

__all__ = ["RandomShift", "OccludeTarget"]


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


class OccludeTarget(Transform):
    """Hides the instruction's named object in a random fraction of the samples (modality dropout).

    For each sample, with probability ``prob``, the pixels of the named object's
    instance mask, grown by ``margin`` pixels (a square dilation), are painted
    over, so that the image no longer shows where the object is: with
    ``fill="median"`` in the image's per-channel median colour (at these image
    sizes mostly the table; a flat patch on a shaded table still shows where
    it is), with ``fill="interpolate"`` each masked run of a row linearly
    interpolated between the unmasked pixels left and right of it (the
    border pixel repeated at the image's edge), which follows the table's
    shading.
    A policy that must still act on such samples has to take the object's
    position from elsewhere: from the caption, whose pixel numbers were written
    from the unoccluded frame. It is meant for SFT samples of demos that store
    the simulator's segmentation, after
    :class:`~talker_rl.transforms.InstructionParser` (which writes the queries):
    the query in slot ``slot`` is matched to the scene's object names
    (:func:`~talker_rl.tools.match_objects`, the first match) and its instance
    id found in ``object_ids``. A sample whose query is empty or matches no
    object, or whose object is not in view, is left as it is. Use it for
    training only.

    Deterministic under a seed, as :class:`RandomShift`: one uniform draw per
    sample, in row order, from the transform's generator (or the one passed).

    Args:
        prob (float): probability that a sample's object is hidden. Default 0.5.

    Keyword Args:
        margin (int): pixels added around the mask on each side. Default 2.
        fill (Literal["median", "interpolate"]): how the pixels are painted
            (above). Default ``"median"``.
        slot (int): the query slot of the named object. Default 0 (the
            instruction's target).
        seed (int | None): seed of the own generator. Default 0.
        generator (torch.Generator, optional): draw from this generator instead.
        image_key, segmentation_key, object_ids_key, object_names_key, queries_key (NestedKey):
            the uint8 image ``[*B, 3, H, W]``, the instance segmentation
            ``[*B, 1, H, W]`` (or ``[*B, H, W]``), the objects' instance ids
            ``[*B, K]``, their names and the parsed queries. Defaults from
            :mod:`talker_rl.schema`.

    Raises:
        ValueError: for ``prob`` outside ``[0, 1]``, a negative ``margin`` or
            ``slot``, an unknown ``fill``; at call time, for an image that is not ``[*B, 3, H, W]``
            or a segmentation of another height and width.
        KeyError: at call time, when the image, segmentation, object ids,
            names or queries are missing (naming the key and the fix).

    Examples:
        >>> from tensordict import TensorDict
        >>> from talker_rl import schema
        >>> image = torch.full((1, 3, 6, 6), 10, dtype=torch.uint8)
        >>> image[..., 1:3, 1:3] = 200  # the cube
        >>> seg = torch.full((1, 1, 6, 6), -1, dtype=torch.int32)
        >>> seg[..., 1:3, 1:3] = 7
        >>> td = TensorDict({schema.IMAGE_KEY: image, schema.SEGMENTATION_KEY: seg,
        ...                  schema.OBJECT_IDS_KEY: torch.tensor([[7]])}, batch_size=[1])
        >>> _ = td.set_non_tensor(schema.OBJECT_NAMES_KEY, ["cube"])
        >>> _ = td.set_non_tensor(schema.OBJECT_QUERIES_KEY, ["red cube"])
        >>> out = OccludeTarget(1.0, margin=0)(td)
        >>> out[schema.IMAGE_KEY][0, 0].tolist()[1]  # the cube's pixels now show the median colour
        [10, 10, 10, 10, 10, 10]
    """

    def __init__(
        self,
        prob: float = 0.5,
        *,
        margin: int = 2,
        fill: Literal["median", "interpolate"] = "median",
        slot: int = 0,
        seed: int | None = 0,
        generator: torch.Generator | None = None,
        image_key: NestedKey = schema.IMAGE_KEY,
        segmentation_key: NestedKey = schema.SEGMENTATION_KEY,
        object_ids_key: NestedKey = schema.OBJECT_IDS_KEY,
        object_names_key: NestedKey = schema.OBJECT_NAMES_KEY,
        queries_key: NestedKey = schema.OBJECT_QUERIES_KEY,
    ) -> None:
        if not 0.0 <= float(prob) <= 1.0:
            raise ValueError(f"prob must be in [0, 1] (the fraction of samples whose object is hidden), got {prob}.")
        if int(margin) < 0:
            raise ValueError(f"margin must be >= 0 pixels, got {margin}.")
        if int(slot) < 0:
            raise ValueError(f"slot must be >= 0 (a query slot of InstructionParser), got {slot}.")
        if fill not in ("median", "interpolate"):
            raise ValueError(f"Unknown fill {fill!r}. Available: ['median', 'interpolate'].")
        super().__init__(in_keys=[image_key], out_keys=[image_key])
        self.prob, self.margin, self.slot, self.fill = float(prob), int(margin), int(slot), fill
        self.image_key, self.segmentation_key = image_key, segmentation_key
        self.object_ids_key, self.object_names_key, self.queries_key = object_ids_key, object_names_key, queries_key
        if generator is not None:
            self.generator = generator
        else:
            self.generator = torch.Generator()
            if seed is None:
                self.generator.seed()
            else:
                self.generator.manual_seed(int(seed))

    def _require(self, td: TensorDictBase, key: NestedKey, what: str):
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"OccludeTarget: {what} {key!r} is not in the tensordict. It needs demos collected from a simulator "
                f"env (talker-rl collect stores the segmentation, object ids and names) and InstructionParser in "
                f"front of it (the queries)."
            )
        return value

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        from talker_rl.tools import match_objects
        from talker_rl.transforms._base import _flat_strings

        image = self._require(next_tensordict, self.image_key, "the image")
        batch = next_tensordict.batch_size
        if image.dim() != len(batch) + 3 or image.shape[-3] != 3:
            raise ValueError(
                f"OccludeTarget: the image must be [*B, 3, H, W] for batch size {tuple(batch)}, got {tuple(image.shape)}."
            )
        height, width = image.shape[-2:]
        n = batch.numel()
        # one draw per sample, always (the stream does not depend on the content)
        hide = (torch.rand(n, generator=self.generator) < self.prob).tolist()
        if not any(hide):
            return next_tensordict
        seg = self._require(next_tensordict, self.segmentation_key, "the segmentation")
        if tuple(seg.shape[-2:]) != (height, width):
            raise ValueError(
                f"OccludeTarget: the segmentation {tuple(seg.shape)} does not match the image's height and width "
                f"{(height, width)}."
            )
        seg = seg.reshape(n, height, width)
        ids = self._require(next_tensordict, self.object_ids_key, "the object ids").reshape(n, -1).tolist()
        names = _flat_strings(self._require(next_tensordict, self.object_names_key, "the object names"), batch)
        queries = _flat_strings(self._require(next_tensordict, self.queries_key, "the queries"), batch)
        flat = image.reshape(n, 3, height, width).clone()
        for row in range(n):
            if not hide[row]:
                continue
            row_queries = queries[row] if isinstance(queries[row], (list, tuple)) else [queries[row]]
            query = row_queries[self.slot] if self.slot < len(row_queries) else ""
            matches = match_objects(query, list(names[row])) if query else []
            if not matches or matches[0] >= len(ids[row]):
                continue
            mask = seg[row] == int(ids[row][matches[0]])
            if not bool(mask.any()):
                continue
            if self.margin:
                size = 2 * self.margin + 1
                grown = F.max_pool2d(mask[None, None].float(), size, stride=1, padding=self.margin)
                mask = grown[0, 0] > 0
            if self.fill == "median":
                colour = flat[row].reshape(3, -1).median(dim=1).values  # the lower median per channel
                flat[row] = torch.where(mask, colour[:, None, None], flat[row])
            else:
                flat[row] = _interpolate_rows(flat[row], mask)
        next_tensordict.set(self.image_key, flat.reshape(image.shape))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(prob={self.prob}, margin={self.margin}, fill={self.fill!r}, slot={self.slot})"


def _interpolate_rows(image: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``image`` ``[C, H, W]`` uint8 with every masked run of each row linearly interpolated between the
    unmasked pixels on its left and right (``np.interp``: the nearest unmasked pixel repeated past the
    row's last one); rows masked whole are left as they are."""
    out = image.numpy().copy()
    keep = ~mask.numpy()
    columns = np.arange(image.shape[-1])
    for r in np.flatnonzero(~keep.all(1)):
        known = keep[r]
        if not known.any():
            continue
        hidden = columns[~known]
        for c in range(out.shape[0]):
            values = np.interp(hidden, columns[known], out[c, r, known].astype(np.float64))
            out[c, r, hidden] = np.rint(values).astype(np.uint8)
    return torch.from_numpy(out)
