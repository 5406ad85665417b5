"""The policy API: training signal, save/load, select_action, input validation."""

import json

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy
from helpers import fixed_noise, random_batch


def test_config_json_round_trip_and_presets(tmp_path):
    for name in ("tiny", "small", "pi0"):
        cfg = ContextVLAConfig.from_preset(name, mode="drop")
        cfg.to_json(tmp_path / "c.json")
        assert ContextVLAConfig.from_json(tmp_path / "c.json") == cfg
    with pytest.raises(ValueError, match="compress_layer"):
        ContextVLAConfig.from_preset("tiny", compress_layer=4)
    with pytest.raises(ValueError, match="unknown preset"):
        ContextVLAConfig.from_preset("nope")
    with pytest.raises(ValueError, match="unknown config field 'num_frame'"):
        ContextVLAConfig.from_preset("tiny", num_frame=3)


def test_tiny_policy_overfits_one_batch(tiny_config):
    cfg = tiny_config.replace(num_frames=2)  # the context path is exercised; two frames keep it quick
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg)
    batch = random_batch(cfg, batch_size=2)
    g = torch.Generator().manual_seed(5)
    eval_noise = torch.randn(16, 2, cfg.action_horizon, cfg.max_action_dim, generator=g)
    eval_t = torch.rand(16, 2, generator=g) * 0.98 + 0.01

    def eval_loss():
        with torch.no_grad():
            return sum(float(policy(batch, noise=n, time=t)[0]) for n, t in zip(eval_noise, eval_t)) / 16

    before = eval_loss()
    opt = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    for _ in range(300):
        loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = eval_loss()
    assert after < before / 10, (before, after)


def test_save_load_round_trip_is_exact(tmp_path):
    cfg = ContextVLAConfig.from_preset("tiny")
    stats = {
        "observation.state": {"mean": [0.1, 0.2, 0.3, 0.4], "std": [1.0, 2.0, 3.0, 4.0]},
        "action": {"mean": [1.0, -1.0, 0.5], "std": [0.5, 0.25, 2.0]},
    }
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg, stats).eval()
    batch = random_batch(cfg)
    noise = fixed_noise(cfg)
    ref = policy.predict_action_chunk(batch, noise=noise)
    policy.save_pretrained(tmp_path / "ckpt")
    assert {p.name for p in (tmp_path / "ckpt").iterdir()} == {"config.json", "model.safetensors", "stats.json"}
    loaded = ContextVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
    assert loaded.config == cfg
    assert torch.equal(loaded.predict_action_chunk(batch, noise=noise), ref)
    assert json.loads((tmp_path / "ckpt" / "stats.json").read_text())["action"]["std"] == [0.5, 0.25, 2.0]
    # un-normalization is applied: actions live in the raw action space
    identity = ContextVLAPolicy(cfg.replace(normalization={"observation.state": "identity", "action": "identity"}))
    identity.load_state_dict(policy.state_dict())
    assert not torch.allclose(identity.eval().predict_action_chunk(batch, noise=noise), ref)


def test_same_noise_same_actions_and_noise_matters(tiny_config):
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config).eval()
    batch = random_batch(tiny_config)
    a = policy.predict_action_chunk(batch, noise=fixed_noise(tiny_config, seed=1))
    b = policy.predict_action_chunk(batch, noise=fixed_noise(tiny_config, seed=1))
    c = policy.predict_action_chunk(batch, noise=fixed_noise(tiny_config, seed=2))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    assert a.shape == (2, tiny_config.action_horizon, tiny_config.action_dim)


@pytest.mark.parametrize(
    "corrupt,match",
    [
        (lambda b: b.pop("observation.images.wrist"),
         r"missing 'observation.images.wrist'.*cameras \['front', 'wrist'\]"),
        (lambda b: b.__setitem__("observation.images.front", b["observation.images.front"][:, 1:]),
         r"observation.images.front: expected shape \(B, T, C, H, W\) = \(2, 4, 3, 32, 32\), got \(2, 3, 3, 32, 32\)"),
        (lambda b: b.__setitem__("observation.images.front", torch.rand(2, 4, 3, 64, 64)),
         r"observation.images.front: expected shape .* = \(2, 4, 3, 32, 32\), got \(2, 4, 3, 64, 64\)"),
        (lambda b: b["observation.state"].__setitem__((0, 1), float("nan")), r"observation.state contains NaN"),
        (lambda b: b.__setitem__("action", torch.zeros(2, 8, 5)),
         r"action: expected shape \(B, H, D\) = \(2, 8, 3\), got \(2, 8, 5\) \(action_dim 5 > configured 3\)"),
        (lambda b: b.__setitem__("observation.state", torch.zeros(2, 6)),
         r"observation.state: expected shape .* = \(2, 4\), got \(2, 6\)"),
        (lambda b: b.__setitem__("observation.images.front", b["observation.images.front"] * 255),
         r"observation.images.front: values must lie in \[0, 1\]"),
        (lambda b: b.update({f"observation.images.{c}_is_pad": torch.ones(2, 4, dtype=torch.bool)
                             for c in ("front", "wrist")}),
         r"current \(last\) frame is marked as padding"),
    ],
)
def test_bad_inputs_raise_clear_errors(tiny_config, corrupt, match):
    policy = ContextVLAPolicy(tiny_config)
    batch = random_batch(tiny_config)
    corrupt(batch)
    with pytest.raises(ValueError, match=match):
        policy(batch)


def test_uint8_images_are_accepted_as_0_255(tiny_config):
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config).eval()
    batch = random_batch(tiny_config)
    as_u8 = {k: ((v * 255).round().to(torch.uint8) if k.startswith("observation.images.") else v)
             for k, v in batch.items()}
    as_f = {k: (v.float() / 255 if k.startswith("observation.images.") else v) for k, v in as_u8.items()}
    noise = fixed_noise(tiny_config)
    assert torch.equal(policy.predict_action_chunk(as_u8, noise=noise), policy.predict_action_chunk(as_f, noise=noise))


def test_select_action_history_stride_and_queue(tiny_config):
    cfg = tiny_config.replace(num_frames=3, frame_stride=2, n_action_steps=3)
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg).eval()
    steps = 7
    frames = [{f"observation.images.{c}": torch.rand(1, 3, 32, 32) for c in cfg.cameras} for _ in range(steps)]
    state = torch.randn(1, cfg.state_dim)
    calls = []
    original = policy.predict_action_chunk

    def spy(batch, noise=None, hold_action=None):
        calls.append({k: (v.clone() if torch.is_tensor(v) else v) for k, v in batch.items()})
        return original(batch, noise=fixed_noise(cfg, 1))

    policy.predict_action_chunk = spy
    policy.reset()
    out = [policy.select_action({**f, "observation.state": state, "task": ["go"]}) for f in frames]
    assert len(calls) == 3  # steps 0, 3, 6 with n_action_steps=3
    # step 0: the first frame replicated and flagged as padding
    first = calls[0]
    assert first["observation.images.front_is_pad"].tolist() == [[True, True, False]]
    for j in range(3):
        assert torch.equal(first["observation.images.front"][:, j], frames[0]["observation.images.front"])
    # step 3: frames of steps -1 (pad), 1, 3 ; step 6: steps 2, 4, 6
    assert calls[1]["observation.images.front_is_pad"].tolist() == [[True, False, False]]
    for j, s in enumerate([1, 3]):
        assert torch.equal(calls[1]["observation.images.wrist"][:, j + 1], frames[s]["observation.images.wrist"])
    for j, s in enumerate([2, 4, 6]):
        assert torch.equal(calls[2]["observation.images.front"][:, j], frames[s]["observation.images.front"])
    # the queue hands out the chunk's first n_action_steps actions in order
    chunk = original(calls[1], noise=fixed_noise(cfg, 1))
    for j in range(3):
        assert torch.equal(out[3 + j], chunk[:, j])
    # reset starts a new episode
    policy.reset()
    policy.select_action({**frames[5], "observation.state": state, "task": ["go"]})
    assert calls[-1]["observation.images.front_is_pad"].tolist() == [[True, True, False]]


def test_gradient_checkpointing_gives_the_same_gradients(tiny_config):
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config)
    batch = random_batch(tiny_config)
    noise, t = torch.randn(2, 8, 8), torch.tensor([0.3, 0.7])
    grads = []
    for flag in (False, True):
        policy.zero_grad()
        policy.gradient_checkpointing = flag
        loss, _ = policy(batch, noise=noise, time=t)
        loss.backward()
        grads.append([p.grad.clone() for p in policy.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_vision_pool_averages_token_blocks_before_the_projector(tiny_config):
    """backbone.vision_pool=2: an 8 px patch grid (4x4 at 32 px) pooled 2x2 into 2x2 tokens per view."""
    cfg = tiny_config.replace(backbone={"vision_pool": 2})
    assert cfg.tokens_per_view == 4 and tiny_config.tokens_per_view == 16
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg).eval()
    model = policy.backbone.vlm.model
    pixels = torch.rand(3, 3, 32, 32)
    with torch.no_grad():
        tokens = policy.backbone.embed_images(pixels)
        grid = model.vision_tower(pixels * 2 - 1).last_hidden_state.reshape(3, 4, 4, -1)
        pooled = grid.reshape(3, 2, 2, 2, 2, -1).mean(dim=(2, 4)).reshape(3, 4, -1)  # (n, gy, y, gx, x, c)
        expected = model.multi_modal_projector(pooled)
        plain = ContextVLAPolicy(tiny_config).backbone
    torch.testing.assert_close(tokens, expected, atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # vision_pool=1 is PaliGemma's own get_image_features
        torch.testing.assert_close(plain.embed_images(pixels),
                                   plain.vlm.model.get_image_features(pixels * 2 - 1).pooler_output)
    loss, _ = policy(random_batch(cfg))
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match="vision_pool"):
        ContextVLAConfig.from_preset("qwen_tiny", backbone={"vision_pool": 2})
