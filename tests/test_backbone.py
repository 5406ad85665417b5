import torch

from contextvla import ContextVLAConfig
from contextvla.backbones import blocks
from contextvla.backbones.paligemma import PaliGemmaBackbone
from helpers import library_layer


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
    assert isinstance(layer, blocks.DecoderBlock)
    q, k, v = blocks.project(layer, h, cos, sin)
    ours = blocks.finish(layer, h, blocks.attend(q, k, v, mask, blocks.scale_of(layer)))
    additive = torch.zeros(mask.shape).masked_fill(~mask, torch.finfo(torch.float32).min)[:, None]
    theirs = library_layer(layer, bb.vlm.config.text_config, 1)(h, attention_mask=additive,
                                                                position_embeddings=(cos, sin))
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)
    # the block's forward is the same three steps, and prepends the keys it is given
    out, (keys, values), (own_k, own_v) = layer(h, cos, sin, mask)
    torch.testing.assert_close(out, ours, rtol=0, atol=0)
    assert torch.equal(keys, k) and torch.equal(own_v, v)
    past = (torch.randn_like(k[:, :, :3]), torch.randn_like(v[:, :, :3]))
    wide = torch.cat([torch.ones(2, 10, 3, dtype=torch.bool), mask], dim=2)
    out, (keys, values), (own_k, _) = layer(h, cos, sin, wide, (past,))
    assert keys.shape[2] == 13 and torch.equal(keys[:, :, :3], past[0]) and torch.equal(own_k, k)
    ref = blocks.finish(layer, h, blocks.attend(q, torch.cat([past[0], k], 2), torch.cat([past[1], v], 2), wide,
                                                blocks.scale_of(layer)))
    torch.testing.assert_close(out, ref, rtol=0, atol=0)


def test_decoder_blocks_keep_the_library_parameter_names():
    """The layers become DecoderBlocks holding the library's own submodules: same names and shapes."""
    from transformers import PaliGemmaForConditionalGeneration

    from contextvla.backbones.paligemma import hf_config

    cfg = ContextVLAConfig.from_preset("tiny")
    bb = PaliGemmaBackbone(cfg.backbone, cfg.image_size[0])
    library = PaliGemmaForConditionalGeneration(hf_config(cfg.backbone, cfg.image_size[0]))
    ours = {k: tuple(v.shape) for k, v in bb.vlm.state_dict().items()}
    assert ours == {k: tuple(v.shape) for k, v in library.state_dict().items()}
    assert all(type(layer).__name__ == "DecoderBlock" for layer in bb.layers)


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
