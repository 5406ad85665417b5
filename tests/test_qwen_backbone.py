"""Qwen2.5-VL backbone: image patches, mRoPE positions and the layer-by-layer run against the library's own
model, the core's semantics on ``qwen_tiny`` with the pi0-FAST head, and the official-checkpoint loader."""

import json

import pytest
import torch
from safetensors.torch import save_file, save_model
from torch import nn
from transformers import Qwen2_5_VLForConditionalGeneration

from contextvla import ContextVLAConfig, ContextVLAPolicy, context
from contextvla.backbones import blocks, build_backbone
from contextvla.backbones.qwen2_5_vl import Qwen25VLBackbone, hf_config
from contextvla.tokenizers.fast import FASTTokenizer
from contextvla.weights import qwen as qc
from helpers import library_decoder, random_batch, smooth_chunks, with_changed_frame

IDENTITY = {"observation.state": "identity", "action": "identity"}


def qcfg(**overrides):
    return ContextVLAConfig.from_preset("qwen_tiny", normalization=IDENTITY, **overrides)


def backbone(cfg, seed=0):
    torch.manual_seed(seed)
    return build_backbone(cfg).eval()


# ----------------------------------------------------------------------------------------------
# the library side of a one-frame, no-compression run
# ----------------------------------------------------------------------------------------------
def library_inputs(bb, images, ids, valid):
    """Qwen's own inputs for [image tokens of each view, text]: ids with image placeholders, patches,
    grid, token types, 2-D validity, and positions from ``get_rope_index``. images: (B, V, 3, H, W)."""
    b, v = images.shape[:2]
    n_img = v * bb.tokens_per_image
    ids_full = torch.cat([torch.full((b, n_img), bb.vlm.config.image_token_id), ids], dim=1)
    types = torch.cat([torch.ones(b, n_img, dtype=torch.int), torch.zeros_like(ids, dtype=torch.int)], dim=1)
    pixel_values, grid = bb.patchify(images.flatten(0, 1))
    valid_full = torch.cat([torch.ones(b, n_img, dtype=torch.bool), valid], dim=1)
    pos = None
    if v == 1:  # (get_rope_index groups adjacent image tokens into one image: it needs text between images)
        pos, _ = bb.vlm.model.get_rope_index(ids_full, mm_token_type_ids=types, image_grid_thw=grid,
                                              attention_mask=valid_full.long())
    return dict(input_ids=ids_full, pixel_values=pixel_values, image_grid_thw=grid, mm_token_type_ids=types,
                position_ids=pos), valid_full


def causal_mask(valid_full):
    """Qwen's own rule written out: token-causal, padded keys never attended to, everyone sees itself.
    Additive (B, 1, S, S)."""
    s = valid_full.shape[1]
    allow = (torch.ones(s, s, dtype=torch.bool).tril() & valid_full[:, None, :]) | torch.eye(s, dtype=torch.bool)
    return torch.zeros(allow.shape).masked_fill(~allow, torch.finfo(torch.float32).min)[:, None]


def text_batch(b=2, length=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    ids = torch.randint(0, 480, (b, length), generator=g)  # below the rows the FAST test reverses
    valid = torch.ones(b, length, dtype=torch.bool)
    valid[1, length - 2:] = False  # right padding
    return ids, valid


def library_logits(vlm, bb, images, ids, valid):
    inputs, valid_full = library_inputs(bb, images, ids, valid)
    out = vlm.model(**inputs, attention_mask=valid_full.long())  # the library's own causal mask
    return out.last_hidden_state, vlm.lm_head(out.last_hidden_state), valid_full


def our_single(bb, cfg, images, ids, valid):
    prefix = context.encode(bb, cfg, images[:, None], torch.zeros(images.shape[0], 1, dtype=torch.bool), ids, valid)
    return prefix, bb.lm_head(prefix.hidden)


# ----------------------------------------------------------------------------------------------
# images and positions
# ----------------------------------------------------------------------------------------------
def test_patches_equal_the_library_image_processor():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    bb = Qwen25VLBackbone(qcfg().backbone, (32, 48))
    images = torch.rand(3, 3, 32, 48, generator=torch.Generator().manual_seed(0))
    proc = Qwen2VLImageProcessorPil(patch_size=4, merge_size=2, temporal_patch_size=2)
    ref = proc(images=[im.numpy() for im in images], do_resize=False, do_rescale=False, return_tensors="pt",
               input_data_format="channels_first")
    ours, grid = bb.patchify(images)
    assert torch.equal(grid, ref["image_grid_thw"]) and grid.tolist() == [[1, 8, 12]] * 3
    torch.testing.assert_close(ours, ref["pixel_values"].float(), atol=1e-5, rtol=1e-5)
    tokens = bb.embed_images(images)
    assert tokens.shape == (3, 4 * 6, 64) and bb.tokens_per_image == 24


def test_positions_follow_qwen_rope_index():
    """Non-square grid (4 x 6 merged tokens), so the h/w sections cannot be swapped unnoticed."""
    bb = Qwen25VLBackbone(qcfg().backbone, (32, 48))
    ids, valid = text_batch()
    p = bb.tokens_per_image
    inputs, valid_full = library_inputs(bb, torch.rand(2, 1, 3, 32, 48), ids, valid)
    ours = torch.cat([bb.visual_positions(2, 0, p, "cpu"), bb.text_positions(p, valid)], dim=-1)
    assert ours.shape == (3, 2, p + ids.shape[1])
    assert torch.equal(ours[:, valid_full], inputs["position_ids"][:, valid_full])
    lib_max = inputs["position_ids"].masked_fill(~valid_full, -1).amax(dim=(0, 2))
    assert torch.equal(bb.next_position(p, valid), lib_max + 1)
    # several images in a row: each starts at max(previous) + 1 (the library's per-image rule, chained)
    grid = torch.tensor([1, 8, 12])
    start, expected = 0, []
    for _ in range(3):
        expected.append(bb.vlm.model.get_vision_position_ids(start, grid, 1, 2))
        start = int(expected[-1].max()) + 1
    expected = torch.cat(expected, dim=1)
    assert torch.equal(bb.visual_positions(1, 0, 3 * p, "cpu")[:, 0], expected)
    assert torch.equal(bb.visual_positions(1, 2 * p + 5, 7, "cpu")[:, 0], expected[:, 2 * p + 5: 2 * p + 12])
    assert torch.equal(bb.text_positions(3 * p, valid)[:, 0, 0], torch.full((3,), start))
    # the context token takes the slot just before the current frame: the last past token's position
    assert bb.visual_positions(1, 2 * p - 1, 1, "cpu")[:, 0, 0].tolist() == [6, 6 + 3, 6 + 5]
    with pytest.raises(ValueError, match="whole image"):
        bb.text_positions(p + 1, valid)


def test_rotary_text_positions_equal_three_equal_sections():
    bb = backbone(qcfg())
    h = torch.zeros(2, 5, 64)
    pos = torch.arange(5)[None].expand(2, -1) + 3
    cos1, sin1 = bb.rotary(h, pos)
    cos3, sin3 = bb.rotary(h, pos[None].expand(3, -1, -1))
    assert cos1.shape == (2, 5, 16) and torch.equal(cos1, cos3) and torch.equal(sin1, sin3)


# ----------------------------------------------------------------------------------------------
# our layer-by-layer run == the library's forward
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("views", [1, 2])
def test_single_mode_equals_library_forward(views):
    """One frame + text, no compression: same hidden states and logits as ``Qwen2_5_VLForConditionalGeneration``
    (vision tower, placeholder scatter, get_rope_index positions) under the library's own causal mask (Qwen's
    native rule: ``single`` is the backbone's own attention). With two views the
    library's positions come from get_rope_index with the images as one run per view (the chained rule)."""
    cfg = qcfg(mode="single", cameras=["front", "wrist"][:views])
    bb = backbone(cfg)
    images = torch.rand(2, views, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    ids, valid = text_batch()
    lib = library_decoder(bb.vlm, bb.vlm.config)  # the same weights in the library's own layers
    with torch.no_grad():
        prefix, logits = our_single(bb, cfg, images, ids, valid)
        if views == 1:
            hidden_ref, logits_ref, valid_full = library_logits(lib, bb, images, ids, valid)
        else:  # get_rope_index merges adjacent images into one group: give it the per-image rule, chained
            inputs, valid_full = library_inputs(bb, images, ids, valid)
            grid = inputs["image_grid_thw"][0]
            chained = torch.cat([bb.vlm.model.get_vision_position_ids(0, grid, 1, 2),
                                 bb.vlm.model.get_vision_position_ids(4, grid, 1, 2)], dim=1)  # starts 0, max+1
            text = torch.arange(ids.shape[1]).expand(3, 2, -1) + 8
            inputs["position_ids"] = torch.cat([chained[:, None].expand(3, 2, -1), text], dim=-1)
            out = lib.model(**inputs, attention_mask=valid_full.long())  # the library's own causal mask
            hidden_ref, logits_ref = out.last_hidden_state, lib.lm_head(out.last_hidden_state)
    assert prefix.hidden.shape == hidden_ref.shape
    torch.testing.assert_close(prefix.hidden[valid_full], hidden_ref[valid_full], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(logits[valid_full], logits_ref[valid_full], atol=1e-4, rtol=1e-4)
    assert torch.equal(prefix.next_position, valid.sum(1) + views * 4)  # text starts after views * span


@pytest.mark.parametrize("mode", ["full", "full_causal", "contextvla"])
def test_causal_backbone_modes_equal_one_library_pass(mode):
    """On a natively causal backbone every mode's past is cacheable: our split (past apart, attended through its
    cached keys) == one library forward over [all frames, text] under the library's own causal mask and our
    positions, through the blocks the past goes through (all of them for full / full_causal, n for contextvla)."""
    cfg = qcfg(mode=mode, num_frames=3)
    bb = backbone(cfg)
    g = torch.Generator().manual_seed(2)
    images = torch.rand(2, 3, 2, 3, 32, 32, generator=g)
    pad = torch.tensor([[True, False, False], [False, False, False]])
    ids, valid = text_batch()
    with torch.no_grad():
        prefix = context.encode(bb, cfg, images, pad, ids, valid)
        emb = context.embed_frames(bb, images)
        b, t, ft, _ = emb.shape
        h = torch.cat([emb.reshape(b, t * ft, -1), bb.embed_text(ids)], dim=1)
        pos = torch.cat([bb.visual_positions(b, 0, t * ft, h.device), bb.text_positions(t * ft, valid)], dim=-1)
        valid_full = torch.cat([(~pad).repeat_interleave(ft, dim=1), valid], dim=1)
        lm = library_decoder(bb.vlm.model.language_model, bb.vlm.config.text_config)  # the library's own layers
        out = lm(inputs_embeds=h, position_ids=pos, attention_mask=causal_mask(valid_full), output_hidden_states=True)
    n_past = (t - 1) * ft
    own = torch.cat([torch.ones(b, ft, dtype=torch.bool), valid], dim=1)
    if mode == "contextvla":  # the joint pass is the same up to block n: compare the keys there
        keys = [k for k, _ in prefix.kv[: cfg.compress_layer]]
        hs = out.hidden_states
        for i, k in enumerate(keys):
            cos, sin = bb.rotary(hs[i], pos)
            ref_k = blocks.project(bb.layers[i], hs[i], cos, sin)[1]
            torch.testing.assert_close(k, ref_k, atol=1e-4, rtol=1e-4)
    else:
        torch.testing.assert_close(prefix.hidden[own], out.last_hidden_state[:, n_past:][own], atol=1e-4, rtol=1e-4)


# ----------------------------------------------------------------------------------------------
# the core's semantics on qwen_tiny with the pi0-FAST head
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fast_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fast")
    FASTTokenizer.fit(smooth_chunks(300), vocab_size=256, scale=10.0).save(d)
    return str(d)


def fast_policy(fast_dir, **overrides):
    torch.manual_seed(0)
    cfg = qcfg(action_head="fast", fast_tokenizer=fast_dir, max_text_len=64, **overrides)
    return ContextVLAPolicy(cfg).eval()


def batch_of(cfg, seed=0):
    batch = random_batch(cfg, seed=seed)
    batch["action"] = torch.tensor(smooth_chunks(2, seed=seed + 1), dtype=torch.float32)
    return batch


def teacher(policy, batch):
    obs = policy.prepare_observation(batch)
    actions, mask = policy.prepare_actions(batch, len(batch["task"]))
    prefix = policy.encode(obs)
    ids, _ = policy.head.postfix(actions, mask)
    return policy.head.teacher_logits(policy.backbone, prefix, ids), ids, prefix


def test_qwen_fast_policy_causality_lengths_and_cached_decoding(fast_dir):
    policy = fast_policy(fast_dir)
    cfg = policy.config
    batch = batch_of(cfg)
    with torch.no_grad():
        # past hidden states at block n do not depend on the current frame or the text
        past = []
        for b in (batch, with_changed_frame(batch, cfg, -1), {**batch, "task": ["something else", "and more"]}):
            obs = policy.prepare_observation(b)
            emb = context.embed_frames(policy.backbone, obs["images"])
            past.append(context.encode_past(policy.backbone, cfg, emb[:, :-1], obs["frame_pad"][:, :-1]).hidden)
        assert torch.equal(past[0], past[1]) and torch.equal(past[0], past[2])
        # compressed sequence: [m | current frame | text] from block n on
        logits, ids, prefix = teacher(policy, batch)
        n, per_frame = cfg.compress_layer, context.frame_tokens(cfg)
        text = policy.prepare_observation(batch)["text_valid"]
        length = text.shape[1]
        assert prefix.layer_lengths == [cfg.num_frames * per_frame + length] * n + \
            [1 + per_frame + length] * (cfg.num_layers - n)
        assert prefix.kinds[0] == context.CONTEXT and prefix.hidden.shape[1] == 1 + per_frame + length
        # suffix positions continue after the text, text-style (current frame = image 6 of 8, span 4)
        assert torch.equal(prefix.next_position, cfg.num_frames * len(cfg.cameras) * 4 + text.sum(1))
        # teacher forcing == KV-cached greedy decoding with the same tokens (positions included)
        p = len(policy.head.action_prefix_ids)
        _, cached = policy.head.generate(policy.backbone, prefix, forced=ids[:, p:], return_logits=True)
        torch.testing.assert_close(cached, logits[:, p - 1: -1], atol=1e-5, rtol=1e-5)
    # training reaches every frame's pixels
    policy.train()
    img = batch["observation.images.front"].clone().requires_grad_(True)
    loss, _ = policy({**batch, "observation.images.front": img})
    loss.backward()
    assert torch.isfinite(loss) and all(img.grad[:, f].abs().sum() > 0 for f in range(cfg.num_frames))


@pytest.mark.parametrize("mode,invariant", [("single", True), ("drop", False), ("contextvla", False), ("full", False)])
def test_qwen_mode_semantics_oldest_frame(fast_dir, mode, invariant):
    policy = fast_policy(fast_dir, mode=mode)
    batch = batch_of(policy.config)
    with torch.no_grad():
        a = teacher(policy, batch)[0]
        b = teacher(policy, with_changed_frame(batch, policy.config, 0))[0]
    assert torch.equal(a, b) == invariant


def test_qwen_all_past_padded_equals_single_and_round_trip(tmp_path, fast_dir):
    policy = fast_policy(fast_dir)
    batch = batch_of(policy.config)
    for cam in policy.config.cameras:
        batch[f"observation.images.{cam}_is_pad"] = torch.tensor([[True] * 3 + [False]] * 2)
    single = fast_policy(fast_dir, mode="single")
    single.load_state_dict(policy.state_dict())
    with torch.no_grad():
        ref = teacher(policy, batch)[0]
        torch.testing.assert_close(ref, teacher(single, batch)[0], atol=1e-4, rtol=1e-4)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ContextVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config.backbone == policy.config.backbone
    with torch.no_grad():
        assert torch.equal(teacher(loaded, batch)[0], ref)


def test_streaming_cache_equals_uncached_with_the_flow_head():
    """The flow expert (same head counts as the backbone) on mRoPE, and past frames cached across control
    steps: equal to the uncached policy step by step."""
    from contextvla.inference import StreamingPolicy

    torch.manual_seed(0)
    policy = ContextVLAPolicy(qcfg(num_frames=3, frame_stride=2, n_action_steps=2)).eval()
    g = torch.Generator().manual_seed(0)
    obs = [{**{f"observation.images.{c}": torch.rand(2, 3, 32, 32, generator=g) for c in policy.config.cameras},
            "observation.state": torch.randn(2, 4, generator=g), "task": ["pick up the cube", "open it"]}
           for _ in range(6)]
    noise = [torch.randn(2, 8, 8, generator=g) for _ in obs]
    policy.reset()
    ref = [policy.select_action(o, noise=n) for o, n in zip(obs, noise)]
    with StreamingPolicy(policy, background=False) as stream:
        stream.reset()
        out = [stream.select_action(o, noise=n) for o, n in zip(obs, noise)]
    for x, y in zip(out, ref):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)
    assert not torch.equal(ref[0], ref[2])


def test_config_validation_for_qwen(tmp_path):
    cfg = qcfg()
    for name in ("qwen_tiny", "qwen_3b"):
        preset = ContextVLAConfig.from_preset(name)
        preset.to_json(tmp_path / "c.json")
        assert ContextVLAConfig.from_json(tmp_path / "c.json") == preset
    with pytest.raises(ValueError, match="mrope_section"):
        qcfg(backbone={"mrope_section": [4, 4, 4]})
    with pytest.raises(ValueError, match="head_dim"):
        qcfg(backbone={"text": {"head_dim": 32}})
    with pytest.raises(ValueError, match="flow expert shares attention"):
        qcfg(expert={"num_attention_heads": 2})
    with pytest.raises(ValueError, match="family"):
        qcfg(backbone={"family": "llava"})
    with pytest.raises(ValueError, match="multiple of the patch size 8"):
        qcfg(image_size=[36, 36])
    assert cfg.tokens_per_view == 16
    big = ContextVLAConfig.from_preset("qwen_3b")
    assert (big.tokens_per_view, big.backbone.vocab_size, big.backbone.text.head_dim) == (64, 153713, 128)


# ----------------------------------------------------------------------------------------------
# the official checkpoint's layout -> our modules
# ----------------------------------------------------------------------------------------------
class LayerWrapper(nn.Module):
    """The parameter layout of the official ``LayerWrapper``: the decoder layer under ``.layer``."""

    def __init__(self, layer):
        super().__init__()
        self.layer = layer


def official_module(ref):
    """``ref``'s tensors in the official module tree (transformers 4.53 ``Qwen2_5_VLForConditionalGeneration``
    + ``LayerWrapper``): ``visual``, ``model.{embed_tokens, layers[i].layer, norm}``, ``lm_head``."""
    root = nn.Module()
    root.visual = ref.model.visual
    root.model = nn.Module()
    lm = ref.model.language_model
    root.model.embed_tokens = lm.embed_tokens
    root.model.layers = nn.ModuleList(LayerWrapper(layer) for layer in lm.layers)
    root.model.norm = lm.norm
    root.lm_head = ref.lm_head
    return root


@pytest.fixture(scope="module")
def reference():
    torch.manual_seed(123)
    return Qwen2_5_VLForConditionalGeneration(hf_config(qcfg().backbone)).eval()


@pytest.fixture(scope="module")
def official_dir(tmp_path_factory, reference):
    """Sharded, as on the hub (``load_sharded_checkpoint`` reads the index)."""
    d = tmp_path_factory.mktemp("official")
    save_model(official_module(reference), str(d / "all.safetensors"))
    from safetensors.torch import load_file

    state = load_file(str(d / "all.safetensors"))
    (d / "all.safetensors").unlink()
    keys = sorted(state)
    shards = {"model-00001-of-00002.safetensors": keys[: len(keys) // 2],
              "model-00002-of-00002.safetensors": keys[len(keys) // 2:]}
    for name, part in shards.items():
        save_file({k: state[k] for k in part}, str(d / name), metadata={"format": "pt"})
    (d / "model.safetensors.index.json").write_text(json.dumps(
        {"metadata": {}, "weight_map": {k: name for name, part in shards.items() for k in part}}))
    return d


def test_official_layout_loads_and_reproduces_library_logits(official_dir, reference):
    cfg = qcfg(mode="single", cameras=["front"])
    bb = backbone(cfg, seed=7)
    report = qc.load_checkpoint(bb, official_dir, reverse_fast_rows=None)
    assert report.layout == "contextvla" and report.loaded == len(reference.state_dict())
    names = json.loads((official_dir / "model.safetensors.index.json").read_text())["weight_map"]
    assert "model.layers.0.layer.self_attn.q_proj.bias" in names and "visual.merger.mlp.2.weight" in names
    images = torch.rand(2, 1, 3, 32, 32, generator=torch.Generator().manual_seed(3))
    ids, valid = text_batch()
    with torch.no_grad():
        _, logits = our_single(bb, cfg, images, ids, valid)
        _, logits_ref, valid_full = library_logits(reference, bb, images, ids, valid)
    torch.testing.assert_close(logits[valid_full], logits_ref[valid_full], atol=1e-4, rtol=1e-4)
    # our FAST id order (counting down) on the official range (counting up): rows reversed
    bb2 = backbone(cfg, seed=8)
    report = qc.load_checkpoint(bb2, official_dir, reverse_fast_rows=(500, 256))
    assert report.reversed_rows == (500, 256)
    with torch.no_grad():
        _, flipped = our_single(bb2, cfg, images, ids, valid)
    torch.testing.assert_close(flipped[..., 500:756], logits[..., 500:756].flip(-1), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(flipped[..., :500], logits[..., :500], atol=1e-4, rtol=1e-4)
    # and through the config: backbone.pretrained loads when the policy is built
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg.replace(backbone={"pretrained": str(official_dir)}))
    merger = policy.backbone.vlm.model.visual.merger.mlp[2].weight
    assert torch.equal(merger, reference.model.visual.merger.mlp[2].weight)


def test_legacy_and_current_hf_layouts_match_the_library_loader(tmp_path, reference):
    legacy = {}
    for k, v in reference.state_dict().items():
        k = "visual." + k[len("model.visual."):] if k.startswith("model.visual.") else \
            "model." + k[len("model.language_model."):] if k.startswith("model.language_model.") else k
        legacy[k] = v.clone()
    legacy["model.layers.0.self_attn.rotary_emb.inv_freq"] = torch.ones(4)  # persisted by old transformers
    (tmp_path / "legacy").mkdir()
    save_file(legacy, str(tmp_path / "legacy" / "model.safetensors"), metadata={"format": "pt"})
    reference.config.save_pretrained(tmp_path / "legacy")
    library = Qwen2_5_VLForConditionalGeneration.from_pretrained(tmp_path / "legacy").eval()  # its own renaming
    bb = backbone(qcfg(), seed=9)
    report = qc.load_checkpoint(bb, tmp_path / "legacy")
    assert report.layout == "hf_legacy" and report.ignored == ["model.layers.0.self_attn.rotary_emb.inv_freq"]
    ours, lib = bb.vlm.state_dict(), library.state_dict()
    assert set(ours) == set(lib) and all(torch.equal(ours[k], lib[k]) for k in ours)
    save_model(reference, str(tmp_path / "current.safetensors"))
    bb = backbone(qcfg(), seed=10)
    assert qc.load_checkpoint(bb, tmp_path / "current.safetensors").layout == "hf"
    assert all(torch.equal(v, lib[k]) for k, v in bb.vlm.state_dict().items())


def test_loader_is_strict_and_names_the_keys(tmp_path, reference):
    state = {k: v.clone() for k, v in official_module(reference).state_dict().items()}

    def attempt(st, cfg=None, **kw):
        path = tmp_path / "x.safetensors"
        save_file(st, str(path))
        return qc.load_checkpoint(backbone(cfg or qcfg()), path, **kw)

    with pytest.raises(qc.CheckpointError, match=r"missing .*model\.language_model\.norm\.weight"):
        attempt({k: v for k, v in state.items() if k != "model.norm.weight"})
    with pytest.raises(qc.CheckpointError, match=r"unexpected .*model\.layers\.9\.layer\.extra"):
        attempt({**state, "model.layers.9.layer.extra": torch.zeros(1)})
    with pytest.raises(qc.CheckpointError,
                       match=r"shape mismatch: model\.embed_tokens\.weight: checkpoint \(1000, 64\) "
                             r"vs model \(1024, 64\).*vocab"):
        attempt({**state, "model.embed_tokens.weight": torch.zeros(1000, 64)})
    with pytest.raises(qc.CheckpointError, match="4 decoder layers, the config 5"):
        attempt(state, qcfg(backbone={"text": {"num_hidden_layers": 5}}, expert={"num_hidden_layers": 5}))
    # a smaller vocabulary, copied into the first rows on request (the official 151936 -> 153713 expansion)
    small = {**state, "model.embed_tokens.weight": state["model.embed_tokens.weight"][:1000].clone(),
             "lm_head.weight": state["lm_head.weight"][:1000].clone()}
    report = attempt(small, expand_vocab=990)
    assert report.expanded_from == 1000
    # tied embeddings: no lm_head in the file is fine, a different one is not
    tied = qcfg(backbone={"tie_word_embeddings": True})
    no_head = {k: v for k, v in state.items() if k != "lm_head.weight"}
    assert attempt(no_head, tied).loaded == len(no_head)
    with pytest.raises(qc.CheckpointError, match="tie_word_embeddings=True"):
        attempt(no_head)
    with pytest.raises(qc.CheckpointError, match="differs from embed_tokens"):
        attempt(state, tied)
