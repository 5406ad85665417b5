"""mode="mem": MEM-style video memory in the SigLIP tower (backbones/siglip_memory.py).

Checked against a joint space-time reference written here from the paper's composition (every
frame at once, explicit softmaxes), against ``single`` (exactly, with one frame or no valid past),
for frame causality, view independence and padding, and for what the VLM sees."""

import math

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy, context, memory_path
from contextvla.backbones import siglip_memory
from helpers import fixed_noise, random_batch, with_changed_frame


def make(cfg, **overrides):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg.replace(mode="mem", **overrides)).eval()


def actions(policy, batch, seed=1):
    return policy.predict_action_chunk(batch, noise=fixed_noise(policy.config, len(batch["task"]), seed))


def last_frame(batch):
    return {k: (v[:, -1:] if k.startswith("observation.images.") and not k.endswith("_is_pad") else v)
            for k, v in batch.items() if not k.endswith("_is_pad")}


def pad_history(batch, cfg, pad):
    out = dict(batch)
    for cam in cfg.cameras:
        out[f"observation.images.{cam}_is_pad"] = pad
    return out


def test_space_time_layers_and_temporal_embedding():
    layers = lambda n, every: ContextVLAConfig.from_preset(  # noqa: E731
        "tiny", mode="mem", mem_temporal_every=every, backbone={"vision": {"num_hidden_layers": n}}).mem_temporal_layers
    assert layers(27, 4) == [3, 7, 11, 15, 19, 23] and layers(2, 1) == [0, 1] and layers(3, 2) == [1]
    e = siglip_memory.temporal_embedding(4, 6, "cpu", torch.float32)
    assert e.shape == (4, 6) and torch.equal(e[-1], torch.zeros(6))  # e(0) = 0: the current frame is unchanged
    t, j = -3.0, 1  # the oldest of 4 frames, second frequency
    freq = 10000.0 ** (-2 * j / 6)
    torch.testing.assert_close(e[0, 2 * j], torch.tensor(math.sin(t * freq)))
    torch.testing.assert_close(e[0, 2 * j + 1], torch.tensor(math.cos(t * freq) - 1.0))
    cfg = ContextVLAConfig.from_preset("pi0", mode="mem")
    assert cfg.mem_temporal_every == 4 and cfg.mem_temporal_layers == [3, 7, 11, 15, 19, 23]
    assert cfg.past_layers == 0 and cfg.input_frames == cfg.num_frames
    assert ContextVLAConfig.from_preset("pi0", mode="contextvla").mem_temporal_layers == []
    assert ContextVLAConfig.from_preset("demo", mode="mem").mem_temporal_layers == [0, 1]


def test_config_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"mem_temporal_every=3 exceeds the vision tower's 2 layers"):
        ContextVLAConfig.from_preset("tiny", mode="mem", mem_temporal_every=3)
    with pytest.raises(ValueError, match=r"mem_temporal_every=0 must be an int >= 1"):
        ContextVLAConfig.from_preset("tiny", mem_temporal_every=0)
    with pytest.raises(ValueError, match=r"mode='mem' needs a SigLIP vision tower.*qwen2_5_vl"):
        ContextVLAConfig.from_preset("qwen_tiny", mode="mem")
    ContextVLAConfig.from_preset("tiny", mode="contextvla", mem_temporal_every=3)  # only mode="mem" uses it


@pytest.mark.parametrize("pool", [1, 2])
def test_one_frame_or_no_valid_past_equals_single_exactly(tiny_config, pool):
    tiny_config = tiny_config.replace(backbone={"vision_pool": pool})
    mem = make(tiny_config)
    single = ContextVLAPolicy(tiny_config.replace(mode="single")).eval()
    single.load_state_dict(mem.state_dict())
    batch = random_batch(tiny_config)
    ref = actions(single, last_frame(batch))
    padded = pad_history(batch, tiny_config, torch.tensor([[True, True, True, False]] * 2))
    assert torch.equal(actions(mem, padded), ref)
    one = make(tiny_config, num_frames=1)
    one.load_state_dict(mem.state_dict())
    assert not one.config.uses_memory and torch.equal(actions(one, last_frame(batch)), ref)
    assert not torch.allclose(actions(mem, batch), ref)  # a real history does change the actions


def reference_tokens(policy, images, frame_pad):
    """MEM's space-time tower over all T frames jointly, from the paper's composition: at a space-time
    layer z + e(t) -> q, k, v; per patch, softmax over earlier valid frames of q.k mixes the values;
    per frame, softmax over patches of q.k applied to the mixed values; out_proj; residual; MLP. Other
    layers: SigLIP's own, per frame. Returns the current frame's projected tokens (B, V*P, D)."""
    cfg, bb = policy.config, policy.backbone
    tower = bb.vision_tower
    b, t, v = images.shape[:3]
    x = tower.embeddings(images.flatten(0, 2) * 2 - 1)  # (B*T*V, P, D)
    n_p, dim = x.shape[1:]
    x = x.view(b, t, v, n_p, dim)
    e = siglip_memory.temporal_embedding(t, dim, "cpu", x.dtype)
    valid = ~frame_pad  # (B, T)
    temporal = cfg.mem_temporal_layers
    for i, layer in enumerate(tower.encoder.layers):
        if i not in temporal:
            x = layer(x.flatten(0, 2), None).view(b, t, v, n_p, dim)
            continue
        attn = layer.self_attn
        hn = layer.layer_norm1(x + e[None, :, None, None, :])
        heads, d = attn.num_heads, attn.head_dim

        def split(proj):
            return proj(hn).view(b, t, v, n_p, heads, d)

        q, k, val = split(attn.q_proj), split(attn.k_proj), split(attn.v_proj)
        scores = torch.einsum("btvphd,bsvphd->bvphts", q, k) * attn.scale  # per patch, over frames
        allowed = (torch.ones(t, t, dtype=torch.bool).tril()[None] & valid[:, None, :]) | torch.eye(t, dtype=torch.bool)
        scores = scores.masked_fill(~allowed[:, None, None, None], float("-inf"))
        mixed = torch.einsum("bvphts,bsvphd->btvphd", scores.softmax(-1), val)
        spatial = torch.einsum("btvphd,btvqhd->btvhpq", q, k) * attn.scale  # per frame, over patches
        out = torch.einsum("btvhpq,btvqhd->btvphd", spatial.softmax(-1), mixed).reshape(b, t, v, n_p, heads * d)
        x = x + attn.out_proj(out)
        x = x + layer.mlp(layer.layer_norm2(x))
    cur = tower.post_layernorm(x[:, -1]).flatten(0, 1)  # (B*V, P, D)
    k = cfg.backbone.vision_pool
    if k > 1:  # backbone.vision_pool: the mean of each k x k block of the patch grid, before the projector
        g = int(math.isqrt(n_p))
        cur = torch.nn.functional.avg_pool2d(cur.transpose(1, 2).reshape(-1, dim, g, g), k).flatten(2).transpose(1, 2)
    return bb.vlm.model.multi_modal_projector(cur).reshape(b, -1, bb.hidden_size)


@pytest.mark.parametrize("layers,every,pool", [(2, 1, 1), (3, 2, 1), (4, 2, 1), (2, 1, 2)])
def test_split_equals_the_joint_space_time_reference(tiny_config, layers, every, pool):
    """(2, 1): both layers space-time; (3, 2): spatial, space-time, current-only; (4, 2): the past mixes at
    layer 1, a spatial layer between, the last space-time layer at 3; pool 2: backbone.vision_pool after the tower."""
    cfg = tiny_config.replace(backbone={"vision": {"num_hidden_layers": layers}, "vision_pool": pool},
                              mem_temporal_every=every)
    policy = make(cfg)
    batch = random_batch(cfg)
    batch = pad_history(batch, cfg, torch.tensor([[True, False, False, False], [False, False, False, False]]))
    obs = policy.prepare_observation(batch)
    with torch.no_grad():
        split = memory_path.memory_tokens(policy.backbone, policy.config, obs["images"], obs["frame_pad"])
        ref = reference_tokens(policy, obs["images"], obs["frame_pad"])
    torch.testing.assert_close(split, ref, atol=1e-5, rtol=1e-5)


def test_past_is_frame_causal_and_views_are_independent(tiny_config):
    policy = make(tiny_config)
    bb, cfg = policy.backbone, policy.config
    batch = random_batch(tiny_config)
    obs = policy.prepare_observation(batch)
    feats = memory_path.memory_features(bb, cfg, obs["images"])
    with torch.no_grad():
        past = memory_path.memory_past(bb, cfg, feats[:, :-1], obs["frame_pad"][:, :-1])
        changed = policy.prepare_observation(with_changed_frame(batch, cfg, 2))  # the newest past frame
        past2 = memory_path.memory_past(bb, cfg, memory_path.memory_features(bb, cfg, changed["images"])[:, :-1],
                                    changed["frame_pad"][:, :-1])
    assert len(past.kv) == len(cfg.mem_temporal_layers) == 2
    for (k, v), (k2, v2) in zip(past.kv, past2.kv):  # (B*V, P, H, S, d)
        assert torch.equal(k[..., :2, :], k2[..., :2, :]) and torch.equal(v[..., :2, :], v2[..., :2, :])
        assert not torch.equal(k[..., 2, :], k2[..., 2, :])
    # the wrist camera's history does not reach the front camera's tokens
    wrist = dict(batch, **{"observation.images.wrist": batch["observation.images.wrist"].clone()})
    wrist["observation.images.wrist"][:, :-1] = torch.rand_like(wrist["observation.images.wrist"][:, :-1])
    p = tiny_config.tokens_per_view
    with torch.no_grad():
        a = memory_path.memory_tokens(bb, cfg, obs["images"], obs["frame_pad"])
        o = policy.prepare_observation(wrist)
        w = memory_path.memory_tokens(bb, cfg, o["images"], o["frame_pad"])
    assert torch.equal(a[:, :p], w[:, :p]) and not torch.equal(a[:, p:], w[:, p:])


def test_padded_frames_do_not_matter_and_the_oldest_frame_does(tiny_config):
    policy = make(tiny_config)
    batch = random_batch(tiny_config)
    assert not torch.equal(actions(policy, batch), actions(policy, with_changed_frame(batch, tiny_config, 0)))
    pad = torch.tensor([[True, False, False, False]] * 2)
    padded = pad_history(batch, tiny_config, pad)
    assert torch.equal(actions(policy, padded), actions(policy, with_changed_frame(padded, tiny_config, 0)))
    # padding two leading frames = a 2-frame window (the temporal embedding is relative to the current frame)
    short = make(tiny_config, num_frames=2)
    short.load_state_dict(policy.state_dict())
    two = {k: (v[:, 2:] if k.startswith("observation.images.") else v) for k, v in batch.items()}
    padded = pad_history(batch, tiny_config, torch.tensor([[True, True, False, False]] * 2))
    torch.testing.assert_close(actions(policy, padded), actions(short, two), atol=1e-5, rtol=1e-5)


def test_the_vlm_sees_only_the_current_frame_and_text(tiny_config):
    policy = make(tiny_config)
    single = ContextVLAPolicy(tiny_config.replace(mode="single")).eval()
    batch = random_batch(tiny_config)
    prefix = policy.encode(policy.prepare_observation(batch))
    ref = single.encode(single.prepare_observation(last_frame(batch)))
    assert prefix.layer_lengths == ref.layer_lengths == [context.frame_tokens(tiny_config) + 22] * 4
    assert torch.equal(prefix.kinds, ref.kinds) and torch.equal(prefix.next_position, ref.next_position)
    assert context.BLOCK_RULES["mem"] == ("native", "native")
    assert context.past_is_cacheable(policy.config, "bidirectional")


def test_gradients_reach_every_frame_and_checkpointing_agrees(tiny_config):
    policy = make(tiny_config).train()
    batch = random_batch(tiny_config)
    img = batch["observation.images.front"].clone().requires_grad_(True)
    noise, t = torch.randn(2, 8, 8), torch.tensor([0.3, 0.7])
    grads = []
    for flag in (False, True):
        policy.zero_grad()
        policy.gradient_checkpointing = flag
        img.grad = None
        loss, _ = policy(dict(batch, **{"observation.images.front": img}), noise=noise, time=t)
        loss.backward()
        assert all(img.grad[:, f].abs().sum() > 0 for f in range(tiny_config.num_frames))
        grads.append([p.grad.clone() for p in policy.parameters() if p.grad is not None])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_save_load_round_trip_is_exact(tiny_config, tmp_path):
    policy = make(tiny_config, mem_temporal_every=2)
    batch = random_batch(tiny_config)
    ref = actions(policy, batch)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = ContextVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config.mode == "mem" and loaded.config.mem_temporal_layers == [1]
    assert torch.equal(actions(loaded, batch), ref)


def test_fsdp_units_refuse_whole_siglip_layers_in_mem(tiny_config):
    from contextvla.train import TrainError
    from contextvla.train.setup import fsdp_units_present

    names = ["SiglipEncoderLayer", "Linear"]
    assert fsdp_units_present(ContextVLAPolicy(tiny_config), names) == names
    with pytest.raises(TrainError, match="remove SiglipEncoderLayer from distributed.fsdp_wrap"):
        fsdp_units_present(make(tiny_config), names)
    assert fsdp_units_present(make(tiny_config), ["Linear"]) == ["Linear"]
