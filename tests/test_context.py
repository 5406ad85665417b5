"""The method's semantics: masks, compression, modes, padding, and the split vs one joint pass."""

import pytest
import torch

from contextvla import ContextVLAPolicy, context
from contextvla.backbones import blocks

from helpers import fixed_noise, random_batch, with_changed_frame


def make(cfg, **overrides):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg.replace(**overrides) if overrides else cfg).eval()


def prefix_of(policy, batch):
    return policy.encode(policy.prepare_observation(batch))


def past_of(policy, batch):
    obs = policy.prepare_observation(batch)
    emb = context.embed_frames(policy.backbone, obs["images"])
    return context.encode_past(policy.backbone, policy.config, emb[:, :-1], obs["frame_pad"][:, :-1])


def joint_hidden_at_n(policy, batch):
    """Reference: one pass over [all frames, text] with the explicit joint mask, through HF's own layer.forward."""
    cfg, bb = policy.config, policy.backbone
    obs = policy.prepare_observation(batch)
    emb = context.embed_frames(bb, obs["images"])
    b, t, ft, _ = emb.shape
    h = torch.cat([emb.reshape(b, t * ft, -1), bb.embed_text(obs["text_ids"])], dim=1)
    pos = torch.cat([bb.visual_positions(b, 0, t * ft, h.device), bb.text_positions(t * ft, obs["text_valid"])], 1)
    mask = context.joint_prefix_mask(t, ft, obs["text_valid"], obs["frame_pad"])
    additive = torch.zeros(mask.shape, dtype=h.dtype).masked_fill(~mask, torch.finfo(h.dtype).min)[:, None]
    cos, sin = bb.rotary(h, pos)
    keys = []
    for layer in bb.layers[: cfg.compress_layer]:
        keys.append(blocks.project(layer, h, cos, sin)[1])
        h = layer(h, attention_mask=additive, position_embeddings=(cos, sin))
    return h, keys, t * ft


def test_split_equals_one_joint_pass_below_n(tiny_config):
    policy = make(tiny_config)
    batch = random_batch(tiny_config)
    batch["observation.images.front_is_pad"] = batch["observation.images.wrist_is_pad"] = torch.tensor(
        [[True, False, False, False], [False, False, False, False]])
    h_joint, keys_joint, n_vis = joint_hidden_at_n(policy, batch)
    past = past_of(policy, batch)
    n_past = past.hidden.shape[1]
    torch.testing.assert_close(past.hidden, h_joint[:, :n_past], atol=1e-5, rtol=1e-5)
    prefix = prefix_of(policy, batch)
    for i in range(tiny_config.compress_layer):
        # keys the current frame + text attend to at layer i = the joint pass's keys at layer i
        torch.testing.assert_close(prefix.kv[i][0], keys_joint[i], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("change", ["current", "text"])
def test_past_hidden_at_block_n_is_causal(tiny_config, change):
    policy = make(tiny_config)
    a = random_batch(tiny_config)
    b = dict(a)
    if change == "current":
        for cam in tiny_config.cameras:
            key = f"observation.images.{cam}"
            b[key] = a[key].clone()
            b[key][:, -1] = torch.rand_like(b[key][:, -1])
    else:
        b["task"] = ["a completely different instruction", "and another"]
    h_a, _, _ = joint_hidden_at_n(policy, a)
    h_b, _, _ = joint_hidden_at_n(policy, b)
    n_past = (tiny_config.num_frames - 1) * context.frame_tokens(tiny_config)
    assert torch.equal(h_a[:, :n_past], h_b[:, :n_past])  # bitwise, through the joint mask
    assert torch.equal(past_of(policy, a).hidden, past_of(policy, b).hidden)  # and through the split
    assert not torch.equal(h_a[:, n_past:], h_b[:, n_past:])  # the change did reach the later tokens


def test_compressed_sequence_length(tiny_config):
    policy = make(tiny_config)
    batch = random_batch(tiny_config)
    prefix = prefix_of(policy, batch)
    n = tiny_config.compress_layer
    per_frame = context.frame_tokens(tiny_config)
    text = max(len(t.encode()) for t in batch["task"]) + 2  # bos + bytes + newline, padded to the longest
    assert prefix.layer_lengths[:n] == [tiny_config.num_frames * per_frame + text] * n
    assert prefix.layer_lengths[n:] == [1 + per_frame + text] * (tiny_config.num_layers - n)
    assert prefix.hidden.shape[1] == 1 + per_frame + text
    assert prefix.kinds[0] == context.CONTEXT
    for i in range(tiny_config.num_layers):
        assert prefix.kv[i][0].shape[2] == prefix.layer_lengths[i] == prefix.valid[i].shape[1]


def actions(policy, batch, seed=1):
    return policy.predict_action_chunk(batch, noise=fixed_noise(policy.config, len(batch["task"]), seed))


# ``drop`` is the paper's ablation: past frames are attended to in blocks < n and discarded at block n
# without a context token, so the past still reaches the actions through the first n blocks (if it did
# not, ``drop`` would be ``single`` with extra work). What ``drop`` removes is checked below.
@pytest.mark.parametrize("mode,invariant", [("single", True), ("drop", False), ("contextvla", False), ("full", False)])
def test_mode_semantics_oldest_frame(tiny_config, mode, invariant):
    policy = make(tiny_config, mode=mode)
    batch = random_batch(tiny_config)
    other = with_changed_frame(batch, tiny_config, 0)
    same = torch.equal(actions(policy, batch), actions(policy, other))
    assert same == invariant


def test_single_ignores_all_past_frames(tiny_config):
    policy = make(tiny_config, mode="single")
    batch = random_batch(tiny_config)
    other = batch
    for f in range(tiny_config.num_frames - 1):
        other = with_changed_frame(other, tiny_config, f)
    assert torch.equal(actions(policy, batch), actions(policy, other))


def test_full_with_one_frame_equals_single(tiny_config):
    full = make(tiny_config, mode="full", num_frames=1)
    single = make(tiny_config, mode="single", num_frames=1)
    single.load_state_dict(full.state_dict())
    batch = random_batch(tiny_config, num_frames=1)
    torch.testing.assert_close(actions(full, batch), actions(single, batch), atol=0, rtol=0)


def test_gradients_reach_past_pixels_in_contextvla(tiny_config):
    policy = make(tiny_config)
    policy.train()
    batch = random_batch(tiny_config)
    img = batch["observation.images.front"].clone().requires_grad_(True)
    batch["observation.images.front"] = img
    loss, _ = policy(batch)
    loss.backward()
    assert img.grad is not None
    for f in range(tiny_config.num_frames):
        assert img.grad[:, f].abs().sum() > 0, f"no gradient reaches frame {f}"


def test_drop_discards_the_past_at_block_n(tiny_config):
    policy = make(tiny_config, mode="drop")
    batch = random_batch(tiny_config)
    prefix = prefix_of(policy, batch)
    n, per_frame = tiny_config.compress_layer, context.frame_tokens(tiny_config)
    text = max(len(t.encode()) for t in batch["task"]) + 2
    assert context.CONTEXT not in prefix.kinds.tolist()
    assert prefix.layer_lengths[n:] == [per_frame + text] * (tiny_config.num_layers - n)
    # and drop differs from contextvla only by the context token: same weights, different actions
    ctx = make(tiny_config)
    ctx.load_state_dict(policy.state_dict())
    assert not torch.allclose(actions(policy, batch), actions(ctx, batch))


def test_padded_leading_frames_equal_shorter_history(tiny_config):
    long_policy = make(tiny_config, num_frames=4)
    short_policy = make(tiny_config, num_frames=2)
    short_policy.load_state_dict(long_policy.state_dict())
    batch = random_batch(tiny_config, num_frames=4)
    pad = torch.tensor([[True, True, False, False]] * 2)
    long_batch = dict(batch)
    for cam in tiny_config.cameras:
        long_batch[f"observation.images.{cam}_is_pad"] = pad
        # padded frames hold garbage: they must not matter
        long_batch[f"observation.images.{cam}"] = batch[f"observation.images.{cam}"].clone()
        long_batch[f"observation.images.{cam}"][:, :2] = torch.rand(2, 2, 3, 32, 32)
    short_batch = dict(batch)
    for cam in tiny_config.cameras:
        short_batch[f"observation.images.{cam}"] = batch[f"observation.images.{cam}"][:, 2:]
    m_long = past_of(long_policy, long_batch).context
    m_short = past_of(short_policy, short_batch).context
    torch.testing.assert_close(m_long, m_short, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(actions(long_policy, long_batch), actions(short_policy, short_batch),
                               atol=1e-4, rtol=1e-4)


def test_all_past_padded_masks_the_context_token(tiny_config):
    policy = make(tiny_config)
    batch = random_batch(tiny_config)
    pad = torch.tensor([[True] * 3 + [False]] * 2)
    for cam in tiny_config.cameras:
        batch[f"observation.images.{cam}_is_pad"] = pad
    prefix = prefix_of(policy, batch)
    n = tiny_config.compress_layer
    assert not prefix.valid[n][:, 0].any()  # context token not attendable
    assert torch.isfinite(prefix.hidden).all()
    single = make(tiny_config, mode="single")
    single.load_state_dict(policy.state_dict())
    # with no valid past the policy behaves as if it had only the current frame
    torch.testing.assert_close(actions(policy, batch), actions(single, batch), atol=1e-4, rtol=1e-4)


def test_single_takes_one_frame_or_a_full_window(tiny_config):
    policy = make(tiny_config, mode="single")
    batch = random_batch(tiny_config)
    one = {k: (v[:, -1:] if k.startswith("observation.images.") else v) for k, v in batch.items()}
    torch.testing.assert_close(actions(policy, batch), actions(policy, one), atol=0, rtol=0)
    ctx = make(tiny_config)
    with pytest.raises(ValueError, match=r"expected shape \(B, T, C, H, W\) = \(2, 4, 3, 32, 32\)"):
        ctx.predict_action_chunk(one)
