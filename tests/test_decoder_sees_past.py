"""``decoder_sees_past=False``: the action decoder attends to no past-frame token, the VLM is unchanged.

The diagnostic behind "does the policy read the past through m or directly?" (docs/ranking.md): in
blocks < n pi0's action expert shares attention with the VLM and so reads the past frames' keys
itself; with the flag off, the past reaches the actions only through m and the current tokens.
"""

import dataclasses

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy, context
from contextvla.inference import StreamingPolicy
from contextvla.tokenizers.fast import FASTTokenizer
from helpers import fixed_noise, random_batch, smooth_chunks, with_changed_frame


def make(cfg, **overrides):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg.replace(**overrides)).eval()


def chunk(policy, batch, seed=1):
    return policy.predict_action_chunk(batch, noise=fixed_noise(policy.config, len(batch["task"]), seed))


def without_past_keys(cfg, prefix):
    """The prefix with the past frames' keys/values cut out of every layer (not masked: removed)."""
    n_past = (cfg.num_frames - 1) * context.frame_tokens(cfg)
    kv, valid = [], []
    for (k, v), ok, kinds in zip(prefix.kv, prefix.valid, _layer_kinds(cfg, prefix)):
        keep = ~((kinds == context.VISUAL) & (torch.arange(len(kinds)) < n_past)) if len(kinds) > n_past else None
        if keep is None or keep.all():
            kv.append((k, v))
            valid.append(ok)
        else:
            kv.append((k[:, :, keep], v[:, :, keep]))
            valid.append(ok[:, keep])
    return dataclasses.replace(prefix, kv=kv, valid=valid)


def _layer_kinds(cfg, prefix):
    """Per layer, whether its keys start with the past frames (blocks < past_layers) or not."""
    n_past = (cfg.num_frames - 1) * context.frame_tokens(cfg)
    out = []
    for i, length in enumerate(prefix.layer_lengths):
        kinds = torch.full((length,), context.TEXT)
        if i < cfg.past_layers:
            kinds[:n_past] = context.VISUAL
        out.append(kinds)
    return out


@pytest.mark.parametrize("mode", ["contextvla", "drop", "full_causal", "full"])
def test_hiding_the_past_equals_a_decoder_given_no_past_keys(tiny_config, mode):
    ref = make(tiny_config, mode=mode)
    hidden = make(tiny_config, mode=mode, decoder_sees_past=False)
    batch = random_batch(tiny_config)
    obs = ref.prepare_observation(batch)
    noise = fixed_noise(tiny_config, 2)
    cut = without_past_keys(ref.config, ref.encode(obs))
    expected = ref.decode(cut, obs["state"], noise)
    got = hidden.predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(got, expected, atol=2e-6, rtol=0)
    assert not torch.allclose(got, ref.predict_action_chunk(batch, noise=noise))  # the flag does something


def test_the_vlm_is_unchanged_and_only_past_columns_are_hidden(tiny_config):
    ref = make(tiny_config)
    hidden = make(tiny_config, decoder_sees_past=False)
    obs = ref.prepare_observation(random_batch(tiny_config))
    a, b = ref.encode(obs), hidden.encode(obs)
    n, n_past = tiny_config.compress_layer, (tiny_config.num_frames - 1) * context.frame_tokens(tiny_config)
    for i in range(tiny_config.num_layers):
        assert torch.equal(a.kv[i][0], b.kv[i][0]) and torch.equal(a.kv[i][1], b.kv[i][1])
        if i < n:
            assert a.valid[i][:, :n_past].all() and not b.valid[i][:, :n_past].any()
            assert torch.equal(a.valid[i][:, n_past:], b.valid[i][:, n_past:])
        else:  # [m, current, text]: m stays visible
            assert torch.equal(a.valid[i], b.valid[i]) and b.valid[i][:, 0].all()
    assert torch.equal(a.hidden, b.hidden)


def test_the_past_still_reaches_the_actions_through_m(tiny_config):
    policy = make(tiny_config, decoder_sees_past=False)
    batch = random_batch(tiny_config)
    assert not torch.equal(chunk(policy, batch), chunk(policy, with_changed_frame(batch, tiny_config, 0)))


def test_nothing_to_hide_when_every_past_frame_is_padded(tiny_config):
    ref = make(tiny_config)
    hidden = make(tiny_config, decoder_sees_past=False)
    batch = random_batch(tiny_config)
    for cam in tiny_config.cameras:
        pad = torch.ones(2, tiny_config.num_frames, dtype=torch.bool)
        pad[:, -1] = False
        batch[f"observation.images.{cam}_is_pad"] = pad
    assert torch.equal(chunk(ref, batch), chunk(hidden, batch))


def test_fast_tokens_see_no_past_key(tiny_config, tmp_path):
    """FAST tokens read every block's keys like the expert."""
    FASTTokenizer.fit(smooth_chunks(200), vocab_size=256, scale=10.0).save(tmp_path)
    fast = {"action_head": "fast", "fast_tokenizer": str(tmp_path), "max_text_len": 64}
    ref = make(tiny_config, **fast)
    hidden = make(tiny_config, **fast, decoder_sees_past=False)
    obs = ref.prepare_observation(random_batch(tiny_config))
    a, b = ref.encode(obs), hidden.encode(obs)
    n_past = (tiny_config.num_frames - 1) * context.frame_tokens(tiny_config)
    assert not b.valid[0][:, :n_past].any() and a.valid[0][:, :n_past].all()
    loss_a, _ = ref(random_batch(tiny_config))
    loss_b, _ = hidden(random_batch(tiny_config))
    assert torch.isfinite(loss_b) and not torch.equal(loss_a, loss_b)


def test_dit_never_sees_a_past_frame_token(tiny_config):
    """The DiT cross-attends to the last block's hidden states, which never hold a past frame (even
    in ``full``), so the flag is refused for it instead of silently doing nothing."""
    policy = make(tiny_config, mode="full", action_head="dit")
    prefix = policy.encode(policy.prepare_observation(random_batch(tiny_config)))
    assert (prefix.kinds == context.VISUAL).sum() == context.frame_tokens(tiny_config)
    with pytest.raises(ValueError, match="dit head .* nothing to hide"):
        tiny_config.replace(action_head="dit", decoder_sees_past=False).validate()


def test_streaming_is_exact_with_the_past_hidden(tiny_config):
    policy = make(tiny_config, decoder_sees_past=False, num_frames=4, frame_stride=2, n_action_steps=3)
    g = torch.Generator().manual_seed(0)
    h, w = tiny_config.image_size
    obs = [{**{f"observation.images.{c}": torch.rand(1, 3, h, w, generator=g) for c in tiny_config.cameras},
            "observation.state": torch.randn(1, tiny_config.state_dim, generator=g), "task": ["pick"]}
           for _ in range(8)]
    noise = [fixed_noise(policy.config, 1, seed=i) for i in range(8)]
    policy.reset()
    ref = [policy.select_action(o, noise=n) for o, n in zip(obs, noise)]
    with StreamingPolicy(policy) as stream:
        stream.reset()
        out = [stream.select_action(o, noise=n) for o, n in zip(obs, noise)]
    for x, y in zip(out, ref):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)


@pytest.mark.parametrize("overrides", [{"mode": "single"}, {"mode": "mem"}, {"mode": "contextvla", "num_frames": 1}])
def test_nothing_to_hide_is_an_error(tiny_config, overrides):
    with pytest.raises(ValueError, match="decoder_sees_past=False.*nothing to hide"):
        tiny_config.replace(decoder_sees_past=False, **overrides).validate()


def test_flag_round_trips_and_old_configs_default_to_seeing_the_past(tiny_config, tmp_path):
    policy = make(tiny_config, decoder_sees_past=False)
    policy.save_pretrained(tmp_path / "p")
    assert ContextVLAPolicy.from_pretrained(tmp_path / "p").config.decoder_sees_past is False
    d = tiny_config.to_dict()
    d.pop("decoder_sees_past")
    assert ContextVLAConfig.from_dict(d).decoder_sees_past is True
    # a trained checkpoint evaluated with the past hidden (`--policy-arg decoder_sees_past=false`)
    ContextVLAPolicy(tiny_config).save_pretrained(tmp_path / "q")
    assert ContextVLAPolicy.from_pretrained(tmp_path / "q", decoder_sees_past=False).config.decoder_sees_past is False
