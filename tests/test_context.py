"""The method's semantics: masks, compression, modes, padding, and the split vs one joint pass."""

import pytest
import torch

from contextvla import ContextVLAPolicy, context
from contextvla.backbones import blocks
from helpers import fixed_noise, library_decoder, library_layer, random_batch, with_changed_frame


def make(cfg, **overrides):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg.replace(**overrides) if overrides else cfg).eval()


def prefix_of(policy, batch):
    return policy.encode(policy.prepare_observation(batch))


def past_of(policy, batch):
    obs = policy.prepare_observation(batch)
    emb = context.embed_frames(policy.backbone, obs["images"])
    return context.encode_past(policy.backbone, policy.config, emb[:, :-1], obs["frame_pad"][:, :-1])


def tokens(frames, per_frame, text_valid, pad=None):
    """A layout of ``frames`` frames (the last is current) of ``per_frame`` visual tokens, then text."""
    b = text_valid.shape[0]
    pad = torch.zeros(b, frames - 1, dtype=torch.bool) if pad is None else pad
    cfg = type("Layout", (), {"num_frames": frames, "cameras": ["v"] * per_frame, "tokens_per_view": 1})()
    return context._past_tokens(cfg, pad) + context._current_tokens(cfg, per_frame, text_valid)


def grid(rows):
    return torch.tensor([[c == "1" for c in r.replace(" ", "")] for r in rows])


# Two past frames and the current one (2 tokens each, e.g. two views), then 2 text tokens, the last padded.
# Rows are queries, columns keys, in sequence order: f0 f0 | f1 f1 | cur cur | text text(pad).
RULES = {
    ("native", "bidirectional"): [  # pi0's prefix: every valid token sees every valid token
        "11 11 11 10", "11 11 11 10", "11 11 11 10", "11 11 11 10", "11 11 11 10", "11 11 11 10",
        "11 11 11 10", "11 11 11 11"],
    ("causal", "bidirectional"): [  # the paper's rule on pi0: frame-causal visual tokens, text sees all
        "11 00 00 00", "11 00 00 00", "11 11 00 00", "11 11 00 00", "11 11 11 00", "11 11 11 00",
        "11 11 11 10", "11 11 11 11"],
    ("native", "causal"): [  # Qwen2.5-VL: token-causal
        "10 00 00 00", "11 00 00 00", "11 10 00 00", "11 11 00 00", "11 11 10 00", "11 11 11 00",
        "11 11 11 10", "11 11 11 11"],
    ("causal", "causal"): [  # the paper's rule on a causal backbone is the backbone's own
        "10 00 00 00", "11 00 00 00", "11 10 00 00", "11 11 00 00", "11 11 10 00", "11 11 11 00",
        "11 11 11 10", "11 11 11 11"],
}


@pytest.mark.parametrize("rule,native", list(RULES))
def test_attention_rules_written_out(rule, native):
    toks = tokens(3, 2, torch.tensor([[True, False]]))
    mask = context.attention_mask(rule, native, toks, len(toks))
    assert torch.equal(mask[0], grid(RULES[rule, native]))
    # a stream attending to cached earlier keys gets its rows of the same mask
    tail = context.attention_mask(rule, native, toks, 4)
    assert torch.equal(tail[0], mask[0, -4:])


def test_context_token_rules_from_block_n():
    """[m, current (2 tokens), text (2)]: on pi0 all see each other; on Qwen each sees what precedes it."""
    text_valid = torch.tensor([[True, True]])
    cfg = type("Layout", (), {"num_frames": 3, "cameras": ["v"] * 2, "tokens_per_view": 1})()
    toks = context._context_token(cfg, torch.tensor([[True]])) + context._current_tokens(cfg, 2, text_valid)
    bidir = context.attention_mask("native", "bidirectional", toks, 5)[0]
    assert bidir.all()
    causal = context.attention_mask("native", "causal", toks, 5)[0]
    assert torch.equal(causal, torch.ones(5, 5, dtype=torch.bool).tril())
    no_past = context._context_token(cfg, torch.tensor([[False]])) + context._current_tokens(cfg, 2, text_valid)
    assert not context.attention_mask("native", "bidirectional", no_past, 5)[0, 1:, 0].any()


def test_padded_frames_are_never_attended_to():
    pad = torch.tensor([[True, False]])
    toks = tokens(3, 2, torch.tensor([[True, True]]), pad)
    for rule, native in RULES:
        mask = context.attention_mask(rule, native, toks, len(toks))[0]
        assert not mask[2:, :2].any(), (rule, native)  # nobody else sees frame 0
        assert torch.equal(mask[:2, :2], torch.eye(2, dtype=torch.bool)), (rule, native)  # its tokens: themselves


def test_block_rules_per_mode(tiny_config):
    n = tiny_config.compress_layer
    expect = {"single": ["native"] * 4, "full": ["native"] * 4, "full_causal": ["causal"] * 4,
              "contextvla": ["causal"] * n + ["native"] * (4 - n), "drop": ["causal"] * n + ["native"] * (4 - n),
              "mem": ["native"] * 4}  # mem: the VLM never sees a past frame (the history is in the vision tower)
    assert set(expect) == set(context.BLOCK_RULES)
    for mode, rules in expect.items():
        cfg = tiny_config.replace(mode=mode)
        assert [context.block_rule(cfg, i) for i in range(cfg.num_layers)] == rules
    cacheable = {m: context.past_is_cacheable(tiny_config.replace(mode=m), "bidirectional") for m in expect}
    assert cacheable == {"single": True, "full": False, "full_causal": True, "contextvla": True, "drop": True,
                         "mem": True}
    assert all(context.past_is_cacheable(tiny_config.replace(mode=m), "causal") for m in expect)


def joint_hidden_at_n(policy, batch):
    """Reference: one pass over [all frames, text] under the paper's rule, through HF's own layer.forward."""
    cfg, bb = policy.config, policy.backbone
    obs = policy.prepare_observation(batch)
    emb = context.embed_frames(bb, obs["images"])
    b, t, ft, _ = emb.shape
    h = torch.cat([emb.reshape(b, t * ft, -1), bb.embed_text(obs["text_ids"])], dim=1)
    pos = torch.cat([bb.visual_positions(b, 0, t * ft, h.device), bb.text_positions(t * ft, obs["text_valid"])], 1)
    toks = tokens(t, ft, obs["text_valid"], obs["frame_pad"][:, :-1])
    mask = context.attention_mask("causal", "bidirectional", toks, len(toks))
    additive = torch.zeros(mask.shape, dtype=h.dtype).masked_fill(~mask, torch.finfo(h.dtype).min)[:, None]
    cos, sin = bb.rotary(h, pos)
    keys = []
    for i, layer in enumerate(bb.layers[: cfg.compress_layer]):
        keys.append(blocks.project(layer, h, cos, sin)[1])
        h = library_layer(layer, bb.vlm.config.text_config, i)(h, attention_mask=additive,
                                                               position_embeddings=(cos, sin))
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


@pytest.mark.parametrize("mode", ["contextvla", "drop", "full_causal"])
def test_split_equals_encode_joint_for_cacheable_modes(tiny_config, mode):
    policy = make(tiny_config, mode=mode)
    batch = random_batch(tiny_config)
    batch["observation.images.front_is_pad"] = batch["observation.images.wrist_is_pad"] = torch.tensor(
        [[True, True, False, False], [False, False, False, False]])
    obs = policy.prepare_observation(batch)
    bb = policy.backbone
    split = policy.encode(obs)
    joint = context.encode_joint(bb, policy.config, context.embed_frames(bb, obs["images"]), obs["frame_pad"],
                                 bb.embed_text(obs["text_ids"]), obs["text_valid"])
    assert split.layer_lengths == joint.layer_lengths
    for (ks, vs), (kj, vj), a, c in zip(split.kv, joint.kv, split.valid, joint.valid):
        assert torch.equal(a, c)
        torch.testing.assert_close(ks, kj, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(vs, vj, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(split.hidden, joint.hidden, atol=1e-5, rtol=1e-5)
    assert torch.equal(split.kinds, joint.kinds) and torch.equal(split.next_position, joint.next_position)


def test_single_is_the_backbones_own_bidirectional_prefix(tiny_config):
    """single on PaliGemma = HF's Gemma forward over [image tokens, text] with pi0's prefix mask (every valid
    token sees every valid token) and positions (cumsum of validity - 1), both built here from the padding."""
    policy = make(tiny_config, mode="single")
    batch = random_batch(tiny_config, num_frames=1)
    batch["task"] = ["pick up the red cube", "go"]  # the second prompt is padded
    obs = policy.prepare_observation(batch)
    bb = policy.backbone
    emb = context.embed_frames(bb, obs["images"])[:, 0]
    h = torch.cat([emb, bb.embed_text(obs["text_ids"])], dim=1)
    valid = torch.cat([torch.ones(2, emb.shape[1], dtype=torch.bool), obs["text_valid"]], dim=1)
    assert not valid.all()
    pos = torch.cumsum(valid.long(), dim=1) - 1
    additive = torch.zeros(2, 1, h.shape[1], h.shape[1]).masked_fill(~valid[:, None, None, :], torch.finfo(h.dtype).min)
    with torch.no_grad():
        lm = library_decoder(bb.language_model, bb.vlm.config.text_config)
        ref = lm(inputs_embeds=h, position_ids=pos, attention_mask=additive).last_hidden_state
        prefix = policy.encode(obs)
    torch.testing.assert_close(prefix.hidden[valid], ref[valid], atol=1e-5, rtol=1e-5)
    assert torch.equal(prefix.next_position, valid.sum(dim=1))


def test_full_past_sees_the_present_and_full_causal_does_not(tiny_config):
    batch = random_batch(tiny_config)
    other = dict(batch, task=["a completely different instruction", "and another"])
    n_past = (tiny_config.num_frames - 1) * context.frame_tokens(tiny_config)
    for mode, changes in [("full", True), ("full_causal", False)]:
        policy = make(tiny_config, mode=mode)
        k_a = prefix_of(policy, batch).kv[1][0]
        k_b = prefix_of(policy, other).kv[1][0]
        assert torch.equal(k_a[:, :, :n_past], k_b[:, :, :n_past]) != changes, mode
    with pytest.raises(ValueError, match="cannot be computed apart"):
        past_of(make(tiny_config, mode="full"), batch)


def test_no_valid_past_equals_one_frame_but_not_single_on_paligemma(tiny_config):
    """contextvla with a fully padded history == contextvla with num_frames=1 (same rules, an unattendable m,
    positions shifted by a constant); on PaliGemma that is not single: below n the current frame does not
    see the text."""
    policy = make(tiny_config)
    batch = random_batch(tiny_config)
    for cam in tiny_config.cameras:
        batch[f"observation.images.{cam}_is_pad"] = torch.tensor([[True] * 3 + [False]] * 2)
    one = {k: (v[:, -1:] if k.startswith("observation.images.") and not k.endswith("_is_pad") else v)
           for k, v in batch.items() if not k.endswith("_is_pad")}
    one_frame = make(tiny_config, num_frames=1)
    single = make(tiny_config, mode="single")
    for p in (one_frame, single):
        p.load_state_dict(policy.state_dict())
    padded = actions(policy, batch)
    torch.testing.assert_close(padded, actions(one_frame, one), atol=1e-5, rtol=1e-5)
    assert (padded - actions(single, one)).abs().max() > 1e-3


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
@pytest.mark.parametrize("mode,invariant", [("single", True), ("drop", False), ("contextvla", False), ("full", False),
                                            ("full_causal", False), ("mem", False)])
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


def test_contextvla_weights_run_as_drop_equal_an_unattendable_context_token(tiny_config, monkeypatch):
    """What docs/results.md uses to ask whether a trained policy reads m: evaluating a contextvla
    checkpoint with ``mode=drop`` is that policy with nothing allowed to attend to its context token."""
    ctx = make(tiny_config)
    as_drop = make(tiny_config, mode="drop")
    as_drop.load_state_dict(ctx.state_dict())
    batch = random_batch(tiny_config)
    with_m = actions(ctx, batch)
    pool = context._pool

    def unattendable(h, valid):
        m, has_past = pool(h, valid)
        return m, torch.zeros_like(has_past)

    monkeypatch.setattr(context, "_pool", unattendable)
    without_m = actions(ctx, batch)
    assert not torch.allclose(with_m, without_m)  # m is read by this (random) policy
    torch.testing.assert_close(without_m, actions(as_drop, batch), atol=1e-5, rtol=1e-5)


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
    assert prefix.kinds[0] == context.CONTEXT
    assert not prefix.valid[n][:, 0].any()  # context token not attendable
    assert torch.isfinite(prefix.hidden).all()


def test_single_takes_one_frame_or_a_full_window(tiny_config):
    policy = make(tiny_config, mode="single")
    batch = random_batch(tiny_config)
    one = {k: (v[:, -1:] if k.startswith("observation.images.") else v) for k, v in batch.items()}
    torch.testing.assert_close(actions(policy, batch), actions(policy, one), atol=0, rtol=0)
    ctx = make(tiny_config)
    with pytest.raises(ValueError, match=r"expected shape \(B, T, C, H, W\) = \(2, 4, 3, 32, 32\)"):
        ctx.predict_action_chunk(one)
