"""Image encoders: token counts, input conventions, transformers backbones from a directory."""
import pytest
import torch

from talker_rl.modules import HFVisionEncoder, PatchImageEncoder, vision_encoder_from_config


def test_patch_encoder_tokens_do_not_depend_on_image_size():
    torch.manual_seed(0)
    enc = PatchImageEncoder(32, patch_size=4, grid_size=3)
    assert enc.num_tokens == 9
    for size in (16, 24, 64):
        assert enc(torch.zeros(2, 3, size, size, dtype=torch.uint8)).shape == (2, 9, 32)


def test_uint8_and_unit_float_images_agree():
    torch.manual_seed(0)
    enc = PatchImageEncoder(16, patch_size=4, grid_size=2)
    images = torch.randint(0, 256, (2, 3, 16, 16), dtype=torch.uint8)
    torch.testing.assert_close(enc(images), enc(images.float() / 255.0), rtol=0, atol=0)
    # images differ -> tokens differ (the encoder sees the pixels)
    assert not torch.allclose(enc(images), enc(255 - images))


def test_patch_encoder_errors():
    enc = PatchImageEncoder(16, patch_size=8, grid_size=2)
    with pytest.raises(ValueError, match=r"shaped \[B, 3, H, W\]"):
        enc(torch.zeros(3, 16, 16))
    with pytest.raises(ValueError, match="smaller than patch_size=8"):
        enc(torch.zeros(1, 3, 4, 4))
    with pytest.raises(TypeError, match="uint8 or float"):
        enc(torch.zeros(1, 3, 16, 16, dtype=torch.int32))
    with pytest.raises(ValueError, match="grid_size must be >= 1"):
        PatchImageEncoder(16, grid_size=0)
    with pytest.raises(ValueError, match="Unknown vision encoder type 'clip'"):
        vision_encoder_from_config({"type": "clip"})


def _tiny_dinov2(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(image_size=28, patch_size=14, hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                       intermediate_size=32)
    Dinov2Model(cfg).save_pretrained(tmp_path / "dinov2")
    return tmp_path / "dinov2"


def test_hf_backbone_from_directory_and_config(tmp_path):
    enc = HFVisionEncoder(_tiny_dinov2(tmp_path), 24)
    assert enc.num_tokens == 5  # 2 x 2 patches + CLS
    images = torch.randint(0, 256, (2, 3, 40, 40), dtype=torch.uint8)
    tokens = enc(images)
    assert tokens.shape == (2, 5, 24)
    # rebuilt from its config with the same weights: the same tokens
    again = vision_encoder_from_config(enc.config_dict())
    again.load_state_dict(enc.state_dict())
    torch.testing.assert_close(again(images), tokens, rtol=0, atol=0)
