"""Streaming inference (cross-step KV cache) equals uncached inference, in every mode."""

import pytest
import torch

from contextvla import ContextVLAPolicy, context
from contextvla.inference import StreamingPolicy
from helpers import fixed_noise

MODES = ["single", "full", "full_causal", "contextvla", "drop", "mem"]
STEPS = 12


def make(cfg, mode, **kw):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg.replace(mode=mode, num_frames=4, frame_stride=2, n_action_steps=3, **kw)).eval()


def episode(cfg, steps=STEPS, batch_size=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    obs = []
    for _ in range(steps):
        o = {f"observation.images.{c}": torch.rand(batch_size, 3, h, w, generator=g) for c in cfg.cameras}
        o["observation.state"] = torch.randn(batch_size, cfg.state_dim, generator=g)
        o["task"] = ["pick up the red cube", "open the drawer"][:batch_size]
        obs.append(o)
    noise = [fixed_noise(cfg, batch_size, seed=100 * seed + i) for i in range(steps)]
    return obs, noise


def run_select(agent, obs, noise):
    agent.reset()
    return [agent.select_action(o, noise=n) for o, n in zip(obs, noise)]


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=0)


@pytest.mark.parametrize("background", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_select_action_equals_uncached_policy(tiny_config, mode, background, caplog):
    policy = make(tiny_config, mode)
    obs, noise = episode(policy.config)
    ref = run_select(policy, obs, noise)
    hits = []
    with caplog.at_level("WARNING"), StreamingPolicy(policy, background=background) as stream:
        # full on PaliGemma: the past sees the present (bidirectional), so it says it cannot cache
        assert stream.caches_past == (mode != "full")
        assert ("cannot be cached" in caplog.text) == (mode == "full")
        stream.reset()
        out = []
        for o, n in zip(obs, noise):
            out.append(stream.select_action(o, noise=n))
            if stream.timings.get("step") == len(out) - 1:
                hits.append(stream.timings["cache_hit"])
        assert_same(out, ref)
        # a second episode after reset() is again exact (episode-start padding included)
        assert_same(run_select(stream, obs[:7], noise[:7]), ref[:7])
    assert len(hits) == 4  # calls at steps 0, 3, 6, 9 (n_action_steps=3)
    if mode in ("single", "full"):  # nothing to cache / nothing cacheable: every call computes its window
        assert hits == [None] * 4
    else:  # the first call computes its past on the path; later ones find it prepared
        assert hits == [False, True, True, True]


@pytest.mark.parametrize("mode", ["full_causal", "contextvla", "mem"])
def test_predict_chunk_equals_predict_action_chunk(tiny_config, mode):
    """predict_chunk at expected and unexpected steps, push_observation in between."""
    policy = make(tiny_config, mode)
    obs, noise = episode(policy.config, seed=1)
    stream = StreamingPolicy(policy, next_call_in=3)
    call_steps = {0, 3, 6, 8, 11}  # 8 is earlier than announced: computed on the path, still exact
    policy.reset()
    for t, (o, n) in enumerate(zip(obs, noise)):
        batch = policy.push_observation(o)  # the uncached reference sees the same multi-frame window
        if t in call_steps:
            chunk = stream.predict_chunk(o, noise=n)
            assert chunk.shape == (2, policy.config.action_horizon, policy.config.action_dim)
            torch.testing.assert_close(chunk, policy.predict_action_chunk(batch, noise=n), atol=1e-5, rtol=0)
            assert stream.timings["cache_hit"] == (t in (3, 6, 11))
            assert stream.timings["critical_ms"] > 0
        else:
            stream.push_observation(o)
    assert stream.steps == STEPS


def test_interleaved_instances_are_independent(tiny_config):
    policy = make(tiny_config, "contextvla")
    obs_a, noise_a = episode(policy.config, seed=2)
    obs_b, noise_b = episode(policy.config, seed=3, batch_size=1)
    ref_a = run_select(policy, obs_a, noise_a)
    ref_b = run_select(policy, obs_b, noise_b)
    a, b = StreamingPolicy(policy, background=True), StreamingPolicy(policy)
    out_a, out_b = [], []
    for oa, na, ob, nb in zip(obs_a, noise_a, obs_b, noise_b):
        out_a.append(a.select_action(oa, noise=na))
        out_b.append(b.select_action(ob, noise=nb))
    assert_same(out_a, ref_a)
    assert_same(out_b, ref_b)
    # resetting one leaves the other's episode untouched
    a.reset()
    a.select_action(obs_b[0], noise=noise_b[0])
    assert b.steps == STEPS and a.steps == 1
    a.close()


def test_flow_head_reuses_the_prefix_without_mutating_it(tiny_config):
    policy = make(tiny_config, "contextvla")
    obs, noise = episode(policy.config)
    policy.reset()
    batch = policy.push_observation(obs[0])
    inputs = policy.prepare_observation(batch)
    prefix = policy.encode(inputs)
    tensors = [t for kv in prefix.kv for t in kv] + list(prefix.valid) + [prefix.hidden, prefix.next_position]
    versions = [t._version for t in tensors]
    copies = [t.clone() for t in tensors]
    first = policy.decode(prefix, inputs["state"], noise[0])
    assert [t._version for t in tensors] == versions  # no in-place write, in any of the denoising steps
    assert all(torch.equal(t, c) for t, c in zip(tensors, copies))
    assert torch.equal(policy.decode(prefix, inputs["state"], noise[0]), first)


def test_past_is_prepared_before_the_call_and_only_current_frame_is_embedded(tiny_config, monkeypatch):
    policy = make(tiny_config, "contextvla")
    obs, noise = episode(policy.config, batch_size=1)
    stream = StreamingPolicy(policy)
    embedded, pasts = [], []
    real_embed, real_past = context.embed_frames, context.encode_past
    monkeypatch.setattr(context, "embed_frames", lambda bb, x: embedded.append(x.shape[1]) or real_embed(bb, x))
    monkeypatch.setattr(context, "encode_past", lambda *a, **k: pasts.append(1) or real_past(*a, **k))
    for t in range(7):
        stream.select_action(obs[t], noise=noise[t])
    # every frame went through the vision tower once, alone; one encode_past per call (steps 0, 3, 6)
    assert embedded == [1] * 7
    assert len(pasts) == 3
    # the past of the call at step 6 (steps 0, 2, 4) was ready after step 4's push, before the call
    stream.reset()
    pasts.clear()
    for t in range(5):
        stream.select_action(obs[t], noise=noise[t])
    assert len(pasts) == 3 and stream._prepared is not None and stream._prepared.key == (0, 2, 4)


def test_bad_observations_raise_clear_errors(tiny_config):
    policy = make(tiny_config, "contextvla")
    obs, noise = episode(policy.config)
    stream = StreamingPolicy(policy)
    with pytest.raises(ValueError, match=r"missing 'observation.images.wrist'"):
        stream.select_action({k: v for k, v in obs[0].items() if k != "observation.images.wrist"})
    with pytest.raises(ValueError, match=r"expected one frame per sample \(B, C, H, W\)"):
        stream.select_action({**obs[0], "observation.images.front": torch.rand(2, 4, 3, 32, 32)})
    with pytest.raises(ValueError, match=r"values must lie in \[0, 1\]"):
        stream.select_action({**obs[0], "observation.images.front": obs[0]["observation.images.front"] * 255})
    stream.reset()
    stream.select_action(obs[0], noise=noise[0])
    small = {k: v[:1] for k, v in obs[1].items()}
    with pytest.raises(ValueError, match="batch size changed from 2 to 1"):
        stream.select_action(small)
    as_u8 = {k: ((v * 255).round().to(torch.uint8) if k.startswith("observation.images.") else v)
             for k, v in obs[0].items()}
    as_f = {k: (v.float() / 255 if k.startswith("observation.images.") else v) for k, v in as_u8.items()}
    stream.reset()
    a = stream.predict_chunk(as_u8, noise=noise[0])
    stream.reset()
    assert torch.equal(a, stream.predict_chunk(as_f, noise=noise[0]))


@pytest.mark.parametrize("mode", ["contextvla", "mem"])
def test_dit_head_streams_exactly(tiny_config, mode):
    pytest.importorskip("contextvla.heads.dit")
    policy = make(tiny_config, mode, action_head="dit", dit_freeze_backbone=False)
    obs, noise = episode(policy.config, steps=7)
    ref = run_select(policy, obs, noise)
    assert_same(run_select(StreamingPolicy(policy), obs, noise), ref)


def test_images_of_another_size_are_fitted_as_the_policy_does(tiny_config):
    """image_resize="pad" (pi0 checkpoints): the wrapper fits 24x40 frames like select_action does; without it
    the size error stays."""
    policy = make(tiny_config, "contextvla", image_resize="pad")
    obs, noise = episode(policy.config)
    g = torch.Generator().manual_seed(5)
    for o in obs:
        for cam in tiny_config.cameras:
            o[f"observation.images.{cam}"] = torch.rand(2, 3, 24, 40, generator=g)
    ref = run_select(policy, obs, noise)
    with StreamingPolicy(policy) as stream:
        assert_same(run_select(stream, obs, noise), ref)
    with pytest.raises(ValueError, match=r"\(B, 3, 32, 32\)"):
        StreamingPolicy(make(tiny_config, "contextvla")).select_action(obs[0])


def test_mem_keeps_per_frame_features_and_prepares_the_vision_past(tiny_config, monkeypatch):
    """mode="mem": every frame through the first vision layers once; one vision-tower past per call,
    prepared before the call; the call runs only the current frame through the rest of the tower."""
    policy = make(tiny_config, "mem")
    obs, noise = episode(policy.config, batch_size=1)
    stream = StreamingPolicy(policy)
    featured, pasts, currents = [], [], []
    real_feat, real_past, real_cur = context.memory_features, context.memory_past, context.memory_current
    monkeypatch.setattr(context, "memory_features",
                        lambda bb, cfg, x: featured.append(x.shape[1]) or real_feat(bb, cfg, x))
    monkeypatch.setattr(context, "memory_past", lambda *a, **k: pasts.append(a[2].shape[1]) or real_past(*a, **k))
    monkeypatch.setattr(context, "memory_current",
                        lambda bb, cfg, past, f, **k: currents.append(f.shape) or real_cur(bb, cfg, past, f, **k))
    for t in range(7):
        stream.select_action(obs[t], noise=noise[t])
        if stream.timings.get("step") == t and t:
            assert stream.timings["cache_hit"]
    assert featured == [1] * 7  # each frame once, alone
    assert pasts == [3, 3, 3]  # the 3 past frames of the calls at steps 0, 3, 6
    assert len(currents) == 3 and all(s[0] == 1 for s in currents)
