"""Image encoders producing the image tokens of :class:`~talker_rl.modules.InContextVLA`.

Two encoders share one interface (``forward(images) -> [B, num_tokens,
hidden_size]``, ``num_tokens``, ``config_dict()``):

* :class:`PatchImageEncoder`, the default: a small convolutional patch
  encoder trained from scratch (two convolutions, adaptive pooling to a fixed
  ``grid_size x grid_size`` token grid, learned position embeddings). Any
  image size works and the number of tokens does not depend on it.
* :class:`SpatialSoftmaxEncoder` (``encoder="conv-spatial-softmax"``): a
  small convolutional trunk at stride 2 followed by a spatial softmax
  (robomimic's visual core, without the ResNet): each of ``num_keypoints``
  feature maps gives the expected image coordinates of its activation, a
  sub-pixel keypoint; each keypoint (x, y) becomes one token. Small objects
  (the Lift cube is ~8x10 px of 96) keep their exact position instead of
  being averaged into a coarse cell.
* :class:`HFVisionEncoder`: any ``transformers`` vision backbone
  (``AutoModel``: ViT, DINOv2, SigLIP vision tower, ...) given by hub id,
  directory or instance, followed by a linear projection to the language
  model's width. Images are resized to the backbone's ``image_size`` and
  normalised with ``mean``/``std``.

Both accept uint8 images in ``[0, 255]`` or float images in ``[0, 1]``,
shaped ``[B, 3, H, W]``.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["PatchImageEncoder", "SpatialSoftmaxEncoder", "HFVisionEncoder", "vision_encoder_from_config", "make_vision_encoder"]


def _to_float(images: torch.Tensor, name: str) -> torch.Tensor:
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(
            f"{name} expects images shaped [B, 3, H, W], got {tuple(images.shape)}. "
            "Flatten extra batch dims and put channels first."
        )
    if images.dtype == torch.uint8:
        return images.float() / 255.0
    if not images.is_floating_point():
        raise TypeError(f"{name} expects uint8 or float images, got dtype {images.dtype}.")
    return images.float()


class PatchImageEncoder(nn.Module):
    """Convolutional patch encoder: an image -> ``grid_size**2`` tokens.

    Args:
        hidden_size (int): width of the output tokens (the language model's).

    Keyword Args:
        patch_size (int): kernel and stride of the first convolution. Defaults to 8.
        grid_size (int): the feature map is pooled to ``grid_size x grid_size``
            tokens. Defaults to 4 (16 tokens).
        channels (int): convolution channels. Defaults to 64.

    Raises:
        ValueError: when a size is below 1.

    Examples:
        >>> enc = PatchImageEncoder(32, patch_size=4, grid_size=2)
        >>> enc(torch.zeros(1, 3, 16, 16, dtype=torch.uint8)).shape
        torch.Size([1, 4, 32])
    """

    def __init__(self, hidden_size: int, *, patch_size: int = 8, grid_size: int = 4, channels: int = 64) -> None:
        super().__init__()
        for name, value in (("hidden_size", hidden_size), ("patch_size", patch_size), ("grid_size", grid_size), ("channels", channels)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        self.hidden_size, self.patch_size = int(hidden_size), int(patch_size)
        self.grid_size, self.channels = int(grid_size), int(channels)
        self.stem = nn.Conv2d(3, channels, kernel_size=patch_size, stride=patch_size)
        self.mix = nn.Conv2d(channels, channels, kernel_size=3, padding=1)
        self.pool = nn.AdaptiveAvgPool2d(grid_size)
        self.proj = nn.Linear(channels, hidden_size)
        self.position = nn.Parameter(torch.randn(grid_size * grid_size, hidden_size) * 0.02)
        self.norm = nn.LayerNorm(hidden_size)

    @property
    def num_tokens(self) -> int:
        return self.grid_size * self.grid_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = _to_float(images, type(self).__name__) * 2.0 - 1.0
        if min(x.shape[-2:]) < self.patch_size:
            raise ValueError(
                f"images of {tuple(x.shape[-2:])} px are smaller than patch_size={self.patch_size}; "
                "use larger images or a smaller patch_size."
            )
        x = F.gelu(self.stem(x))
        x = F.gelu(self.mix(x)) + x
        x = self.pool(x).flatten(2).transpose(1, 2)  # [B, grid*grid, channels]
        return self.norm(self.proj(x) + self.position)

    def config_dict(self) -> dict:
        return {
            "type": "patch",
            "hidden_size": self.hidden_size,
            "patch_size": self.patch_size,
            "grid_size": self.grid_size,
            "channels": self.channels,
        }


class SpatialSoftmaxEncoder(nn.Module):
    """Conv trunk + spatial-softmax keypoints: an image -> ``num_keypoints`` (+ 1) tokens.

    The trunk is ``conv 5x5 / 2``, a ``conv 3x3 / 2`` to quarter resolution
    when ``downsample=True`` (the default: 4x cheaper on a CPU), then ``depth``
    residual ``conv 3x3`` blocks (GELU) and a ``1x1`` conv to ``num_keypoints`` maps. Each map
    goes through a softmax over its pixels (a learned temperature) and gives
    the expected ``(x, y)`` in ``[-1, 1]``; token ``k`` is
    ``Linear(2 -> hidden)(x_k, y_k) + embedding_k``. With ``global_token`` one
    more token carries the average-pooled trunk features (colour, gripper
    state seen in the image).

    Args:
        hidden_size (int): width of the output tokens.

    Keyword Args:
        channels (int): trunk channels. Default 32.
        num_keypoints (int): keypoints (tokens). Default 32.
        depth (int): residual conv blocks. Default 2.
        downsample (bool): a second stride-2 conv before the blocks. Default True.
        global_token (bool): add the pooled-feature token. Default True.

    Raises:
        ValueError: when a size is below 1.

    Examples:
        >>> enc = SpatialSoftmaxEncoder(32, channels=8, num_keypoints=4)
        >>> enc(torch.zeros(2, 3, 16, 16, dtype=torch.uint8)).shape  # 4 keypoints + 1 global token
        torch.Size([2, 5, 32])
        >>> enc.keypoints(torch.zeros(1, 3, 16, 16)).shape  # (x, y) per keypoint, in [-1, 1]
        torch.Size([1, 4, 2])
    """

    def __init__(
        self,
        hidden_size: int,
        *,
        channels: int = 32,
        num_keypoints: int = 32,
        depth: int = 2,
        downsample: bool = True,
        global_token: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (("hidden_size", hidden_size), ("channels", channels), ("num_keypoints", num_keypoints)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}.")
        if int(depth) < 0:
            raise ValueError(f"depth must be >= 0, got {depth}.")
        self.hidden_size, self.channels = int(hidden_size), int(channels)
        self.num_keypoints, self.depth = int(num_keypoints), int(depth)
        self.downsample, self.global_token = bool(downsample), bool(global_token)
        self.stem = nn.Conv2d(3, channels, kernel_size=5, stride=2, padding=2)
        self.blocks = nn.ModuleList(nn.Conv2d(channels, channels, kernel_size=3, padding=1) for _ in range(depth))
        self.down = nn.Conv2d(channels, channels, kernel_size=3, stride=2, padding=1) if downsample else None
        self.to_maps = nn.Conv2d(channels, num_keypoints, kernel_size=1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.proj = nn.Linear(2, hidden_size)
        self.embedding = nn.Parameter(torch.randn(num_keypoints + int(global_token), hidden_size) * 0.02)
        self.global_proj = nn.Linear(channels, hidden_size) if global_token else None
        self.norm = nn.LayerNorm(hidden_size)

    @property
    def num_tokens(self) -> int:
        return self.num_keypoints + int(self.global_token)

    def _features(self, images: torch.Tensor) -> torch.Tensor:
        x = _to_float(images, type(self).__name__) * 2.0 - 1.0
        x = F.gelu(self.stem(x))
        if self.down is not None:
            x = F.gelu(self.down(x))
        for block in self.blocks:
            x = F.gelu(block(x)) + x
        return x

    def _softmax_points(self, features: torch.Tensor) -> torch.Tensor:
        maps = self.to_maps(features)  # [B, K, h, w]
        b, k, h, w = maps.shape
        weights = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=maps.device, dtype=maps.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=maps.device, dtype=maps.dtype)
        x = (weights.sum(2) * xs).sum(-1)
        y = (weights.sum(3) * ys).sum(-1)
        return torch.stack([x, y], dim=-1)  # [B, K, 2]

    def keypoints(self, images: torch.Tensor) -> torch.Tensor:
        """The expected ``(x, y)`` of every keypoint map, ``[B, K, 2]`` in ``[-1, 1]``."""
        return self._softmax_points(self._features(images))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        features = self._features(images)
        tokens = self.proj(self._softmax_points(features))
        if self.global_proj is not None:
            tokens = torch.cat([tokens, self.global_proj(features.mean((2, 3))).unsqueeze(1)], dim=1)
        return self.norm(tokens + self.embedding)

    def config_dict(self) -> dict:
        return {
            "type": "conv-spatial-softmax",
            "hidden_size": self.hidden_size,
            "channels": self.channels,
            "num_keypoints": self.num_keypoints,
            "depth": self.depth,
            "downsample": self.downsample,
            "global_token": self.global_token,
        }


def make_vision_encoder(encoder: str, hidden_size: int, **kwargs) -> nn.Module:
    """An encoder by name: ``"patch"`` (:class:`PatchImageEncoder`) or
    ``"conv-spatial-softmax"`` (:class:`SpatialSoftmaxEncoder`); ``kwargs`` go to its constructor.

    Raises:
        ValueError: on an unknown name.

    Examples:
        >>> make_vision_encoder("conv-spatial-softmax", 32, num_keypoints=8).num_tokens
        9
    """
    if encoder == "patch":
        return PatchImageEncoder(hidden_size, **kwargs)
    if encoder == "conv-spatial-softmax":
        return SpatialSoftmaxEncoder(hidden_size, **kwargs)
    raise ValueError(f"Unknown encoder {encoder!r}. Available: ['patch', 'conv-spatial-softmax'].")


def _hf_config_dict(config) -> dict:
    data = config.to_dict()
    data["model_type"] = config.model_type
    return data


def _hf_config_from_dict(data: dict):
    from transformers import AutoConfig

    data = dict(data)
    model_type = data.pop("model_type")
    return AutoConfig.for_model(model_type, **data)


class HFVisionEncoder(nn.Module):
    """A ``transformers`` vision backbone followed by a projection to ``hidden_size``.

    The tokens are the backbone's ``last_hidden_state`` (patch tokens plus any
    CLS/register tokens), projected linearly.

    Args:
        backbone: a hub id or local directory (loaded with
            ``AutoModel.from_pretrained``, never with remote code) or a
            ``transformers`` model instance.
        hidden_size (int): width of the output tokens.

    Keyword Args:
        image_size (int, optional): square input size; defaults to the
            backbone config's ``image_size``.
        mean, std (sequence of 3 floats): normalisation after scaling to
            ``[0, 1]``. Defaults to the ImageNet statistics.

    Raises:
        ValueError: when no image size is known.

    Examples:
        >>> from transformers import Dinov2Config, Dinov2Model
        >>> cfg = Dinov2Config(image_size=28, patch_size=14, hidden_size=16, num_hidden_layers=1,
        ...                    num_attention_heads=2, intermediate_size=32)
        >>> enc = HFVisionEncoder(Dinov2Model(cfg), 32)
        >>> enc(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape  # 4 patches + CLS
        torch.Size([2, 5, 32])
    """

    def __init__(
        self,
        backbone,
        hidden_size: int,
        *,
        image_size: int | None = None,
        mean: Sequence[float] = (0.485, 0.456, 0.406),
        std: Sequence[float] = (0.229, 0.224, 0.225),
    ) -> None:
        super().__init__()
        if isinstance(backbone, (str, Path)):
            from transformers import AutoModel

            backbone = AutoModel.from_pretrained(str(backbone), trust_remote_code=False)
        self.backbone = backbone
        config = backbone.config
        size = image_size if image_size is not None else getattr(config, "image_size", None)
        if isinstance(size, (list, tuple)):
            size = size[0]
        if size is None:
            raise ValueError(
                f"{type(backbone).__name__} has no config.image_size; pass image_size=<the input size>."
            )
        self.image_size = int(size)
        self.register_buffer("mean", torch.tensor(list(mean), dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(list(std), dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        width = getattr(config, "hidden_size", None)
        with torch.no_grad():
            probe = self._backbone_tokens(torch.zeros(1, 3, self.image_size, self.image_size))
        self._num_tokens = probe.shape[1]
        self.proj = nn.Linear(width if width is not None else probe.shape[-1], hidden_size)
        self.hidden_size = int(hidden_size)

    @property
    def num_tokens(self) -> int:
        return self._num_tokens

    def _backbone_tokens(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.backbone(pixel_values=pixels).last_hidden_state

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = _to_float(images, type(self).__name__)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        x = (x - self.mean) / self.std
        return self.proj(self._backbone_tokens(x))

    def config_dict(self) -> dict:
        return {
            "type": "hf",
            "hidden_size": self.hidden_size,
            "image_size": self.image_size,
            "mean": self.mean.flatten().tolist(),
            "std": self.std.flatten().tolist(),
            "backbone_config": _hf_config_dict(self.backbone.config),
        }


def vision_encoder_from_config(config: dict) -> nn.Module:
    """Rebuild an encoder (random weights) from its ``config_dict()``.

    Raises:
        ValueError: on an unknown encoder type.

    Examples:
        >>> enc = vision_encoder_from_config(PatchImageEncoder(32, grid_size=2).config_dict())
        >>> enc.num_tokens
        4
    """
    config = dict(config)
    kind = config.pop("type", None)
    if kind == "patch":
        return PatchImageEncoder(**config)
    if kind == "conv-spatial-softmax":
        return SpatialSoftmaxEncoder(**config)
    if kind == "hf":
        from transformers import AutoModel

        backbone = AutoModel.from_config(_hf_config_from_dict(config.pop("backbone_config")))
        hidden = config.pop("hidden_size")
        return HFVisionEncoder(backbone, hidden, **config)
    raise ValueError(f"Unknown vision encoder type {kind!r}. Available: ['patch', 'conv-spatial-softmax', 'hf'].")
