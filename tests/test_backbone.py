import torch

from contextvla import ContextVLAConfig
from contextvla.backbones import blocks
from contextvla.backbones.paligemma import PaliGemmaBackbone


def test_split_block_equals_library_layer_forward():
    cfg = ContextVLAConfig.from_preset("tiny")
    torch.manual_seed(0)
    bb = PaliGemmaBackbone(cfg.backbone, cfg.image_size[0]).eval()
    h = torch.randn(2, 10, cfg.backbone.text.hidden_size)
    pos = torch.arange(10).expand(2, 10)
    mask = torch.rand(2, 10, 10) > 0.4
    mask |= torch.eye(10, dtype=torch.bool)
    cos, sin = bb.rotary(h, pos)
    layer = bb.layers[1]
    q, k, v = blocks.project(layer, h, cos, sin)
    ours = blocks.finish(layer, h, blocks.attend(q, k, v, mask, blocks.scale_of(layer)))
    additive = torch.zeros(mask.shape).masked_fill(~mask, torch.finfo(torch.float32).min)[:, None]
    theirs = layer(h, attention_mask=additive, position_embeddings=(cos, sin))
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


def test_image_tokens_per_view_and_range_convention():
    cfg = ContextVLAConfig.from_preset("tiny")
    bb = PaliGemmaBackbone(cfg.backbone, cfg.image_size[0]).eval()
    x = torch.rand(3, 3, 32, 32)
    tok = bb.embed_images(x)
    assert tok.shape == (3, cfg.tokens_per_view, cfg.backbone.text.hidden_size)
    # [0, 1] inputs are mapped to SigLIP's [-1, 1] inside: same as calling the tower on 2x-1 ourselves
    ref = bb.vlm.model.get_image_features(x * 2 - 1).pooler_output
    torch.testing.assert_close(tok, ref)


def test_text_positions_skip_padding():
    cfg = ContextVLAConfig.from_preset("tiny")
    bb = PaliGemmaBackbone(cfg.backbone, cfg.image_size[0])
    valid = torch.tensor([[True, True, True, False], [True, False, False, False]])
    pos = bb.text_positions(10, valid)
    assert pos[0, :3].tolist() == [10, 11, 12] and pos[1, 0].item() == 10
