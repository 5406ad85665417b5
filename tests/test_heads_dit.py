"""GR00T-style DiT head: truncated/frozen backbone, VL padding mask, flow convention, embodiments.

(Mode semantics and the save/load round trip of this head are in test_heads_fast.py, parametrized
over both new heads.)"""

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy, context
from helpers import fixed_noise, random_batch

IDENTITY = {"observation.state": "identity", "action": "identity"}


def make(**overrides):
    cfg = ContextVLAConfig.from_preset("tiny", normalization=IDENTITY, action_head="dit", **overrides)
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg).eval()


def prefix_of(policy, batch):
    obs = policy.prepare_observation(batch)
    return policy.encode(obs), obs["state"]


def test_truncated_frozen_backbone_and_shapes():
    policy = make()
    cfg = policy.config
    assert cfg.num_layers == 3 and len(policy.backbone.layers) == 3  # L = 3 of the tiny preset's 4 blocks
    assert not any(k.startswith("backbone.vlm.model.language_model.layers.3.") for k in policy.state_dict())
    assert not any(p.requires_grad for p in policy.backbone.parameters())
    obs = policy.prepare_observation(random_batch(cfg))
    prefix, state = policy.encode(obs), obs["state"]
    per_frame, text = context.frame_tokens(cfg), obs["text_ids"].shape[1]
    # compression still happens at n = 2 < L: [all frames] below, [m, current, text] from block 2 on
    assert prefix.layer_lengths == [cfg.num_frames * per_frame + text] * 2 + [1 + per_frame + text]
    noise = fixed_noise(cfg)
    x = policy.head.predict(policy.backbone, prefix, state, noise)
    assert x.shape == (2, cfg.action_horizon, cfg.max_action_dim)
    v = policy.head.velocity(policy.backbone, prefix, state, noise, torch.tensor([0.0, 0.5]))
    assert v.shape == (2, cfg.action_horizon, cfg.max_action_dim)
    assert policy.predict_action_chunk(random_batch(cfg), noise=noise).shape == (2, cfg.action_horizon, cfg.action_dim)
    full = make(mode="full")
    assert full.config.past_layers == 3 and len(full.encode(full.prepare_observation(random_batch(cfg))).kv) == 3
    with pytest.raises(ValueError, match=r"compress_layer=3 must be in \[1, 2\]"):
        make(compress_layer=3)
    with pytest.raises(ValueError, match=r"dit\.backbone_layers=5 must be in \[1, 4\]"):
        make(dit_backbone_layers=5)


def test_gradients_frozen_by_default_and_switchable():
    for freeze in (True, False):
        policy = make(dit_freeze_backbone=freeze).train()
        loss, _ = policy(random_batch(policy.config))
        loss.backward()
        assert policy.head.blocks[0].attn.q.weight.grad is not None
        grads = [p.grad for p in policy.backbone.layers.parameters()]
        assert all(g is None for g in grads) == freeze


def test_vl_padding_mask_is_respected():
    policy = make()
    batch = random_batch(policy.config)
    prefix, state = prefix_of(policy, batch)
    noise = fixed_noise(policy.config)
    pad = ~prefix.hidden_valid
    assert pad[1].any()  # the shorter prompt is padded to the longer one
    ref = policy.head.predict(policy.backbone, prefix, state, noise)
    garbage = torch.where(pad[..., None], 100 * torch.randn_like(prefix.hidden), prefix.hidden)
    prefix.hidden = garbage
    torch.testing.assert_close(policy.head.predict(policy.backbone, prefix, state, noise), ref, atol=1e-6, rtol=0)
    # and a valid position does matter
    valid_changed = prefix.hidden.clone()
    valid_changed[:, 1] += torch.randn_like(valid_changed[:, 1])  # (a constant shift would be normed away)
    prefix.hidden = valid_changed
    assert not torch.allclose(policy.head.predict(policy.backbone, prefix, state, noise), ref, atol=1e-4)


def test_loss_falls_on_a_fixed_batch():
    """The default frozen backbone gives a constant prefix, so training the policy is training the head on it."""
    policy = make().train()
    batch = random_batch(policy.config)
    obs = policy.prepare_observation(batch)
    actions, mask = policy.prepare_actions(batch, 2)
    with torch.no_grad():
        prefix = policy.encode(obs)
    g = torch.Generator().manual_seed(5)
    noise = torch.randn(4, 2, policy.config.action_horizon, policy.config.max_action_dim, generator=g)
    times = torch.rand(4, 2, generator=g)
    head = policy.head

    def loss(i):
        return head.loss(policy.backbone, prefix, obs["state"], actions, mask, noise=noise[i], t=times[i])

    def eval_loss():
        with torch.no_grad():
            return sum(float(loss(i)) for i in range(4)) / 4

    before = eval_loss()
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3)
    for step in range(100):
        value = loss(step % 4)
        opt.zero_grad()
        value.backward()
        opt.step()
    after = eval_loss()
    assert after < before / 3, (before, after)


def test_groot_flow_convention():
    policy = make()
    head = policy.head
    g = torch.Generator().manual_seed(3)
    target = torch.randn(2, 8, 8, generator=g)
    noise = torch.randn(2, 8, 8, generator=g)

    def true_velocity(x, t):  # the field of the straight path from noise (t=0) to the target (t=1)
        return (target - x) / (1.0 - t)[:, None, None]

    torch.testing.assert_close(head.integrate(true_velocity, noise, steps=4), target, atol=1e-5, rtol=1e-5)
    assert policy.config.dit.num_inference_steps == 4
    # the loss regresses onto actions - noise along x_t = (1 - t) noise + t actions
    prefix, state = prefix_of(policy, random_batch(policy.config))
    t = torch.tensor([0.1, 0.7])
    x_seen = {}

    def oracle(backbone, prefix, state, x_t, t, embodiment_id=None, checkpoint=False):
        x_seen["x"] = x_t
        return (target - x_t) / (1.0 - t)[:, None, None]

    head.velocity = oracle
    loss = head.loss(policy.backbone, prefix, state, target, torch.ones_like(target), noise=noise, t=t)
    assert float(loss) < 1e-10
    torch.testing.assert_close(x_seen["x"][1], 0.3 * noise[1] + 0.7 * target[1])
    del head.velocity
    s = head.sample_time(20000, torch.device("cpu"))
    assert -0.001 / 0.999 - 1e-6 <= float(s.min()) and float(s.max()) <= 1.0
    assert 0.62 < float((s < 0.5).float().mean()) < 0.68  # P(t < 0.5) = 1 - 0.4995 ** 1.5 = 0.647: near noise


def test_embodiment_selects_encoders():
    policy = make()
    batch = random_batch(policy.config)
    noise = fixed_noise(policy.config)
    a = policy.predict_action_chunk(batch, noise=noise)
    assert torch.equal(policy.predict_action_chunk({**batch, "embodiment_id": torch.tensor([0, 0])}, noise=noise), a)
    b = policy.predict_action_chunk({**batch, "embodiment_id": torch.tensor([0, 1])}, noise=noise)
    assert torch.equal(a[0], b[0]) and not torch.allclose(a[1], b[1])
    loss, _ = policy({**batch, "embodiment_id": torch.tensor([1, 1])})
    assert torch.isfinite(loss)
    with pytest.raises(ValueError, match=r"embodiment_id \[0, 2\] outside \[0, dit\.num_embodiments=2\)"):
        policy.predict_action_chunk({**batch, "embodiment_id": torch.tensor([0, 2])}, noise=noise)
