"""Real-time chunking (heads/rtc.py): the paper's equations, plain sampling without a left-over,
guidance toward the frozen prefix for the flow and DiT heads, inference-mode safety, errors."""

import math

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy
from contextvla.heads.rtc import RTCGuide, RTCInputs, guidance_weight, guided_velocity, prefix_weights
from contextvla.tokenizers.fast import FASTTokenizer
from helpers import fixed_noise, random_batch, smooth_chunks

IDENTITY = {"observation.state": "identity", "action": "identity"}


def make(head="flow", **kw):
    cfg = ContextVLAConfig.from_preset("tiny", normalization=IDENTITY, action_head=head, **kw)
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg).eval()


def paper_weights(h, d, s):
    """Eq. 5 written out term by term."""
    out = []
    for i in range(h):
        if i < d:
            out.append(1.0)
        elif i < h - s:
            c = (h - s - i) / (h - s - d + 1)
            out.append(c * (math.exp(c) - 1) / (math.e - 1))
        else:
            out.append(0.0)
    return torch.tensor(out)


@pytest.mark.parametrize("h, d, s", [(10, 2, 5), (10, 0, 5), (8, 3, 3), (10, 4, 6), (50, 5, 25), (10, 0, 0)])
def test_prefix_weights_follow_eq5(h, d, s):
    torch.testing.assert_close(prefix_weights(h, d, s), paper_weights(h, d, s), atol=1e-6, rtol=0)
    w = prefix_weights(h, d, s, "linear")
    assert torch.all(w[:d] == 1) and torch.all(w[h - s:] == 0)
    assert torch.all(w[d:h - s][1:] < w[d:h - s][:-1])  # strictly decaying over the soft region
    assert prefix_weights(h, d, s, "zeros").tolist() == [1.0] * d + [0.0] * (h - d)
    assert prefix_weights(h, d, s, "ones").tolist() == [1.0] * (h - s) + [0.0] * s
    with pytest.raises(ValueError, match="inference_delay <= H - execution_horizon"):
        prefix_weights(10, 6, 5)


def test_guidance_weight_is_clipped_pigdm():
    assert guidance_weight(0.5, 5.0) == pytest.approx(2.0)  # (1/4 + 1/4) / (1/4)
    assert guidance_weight(0.1, 100.0) == pytest.approx((0.01 + 0.81) / 0.09)
    assert guidance_weight(0.1, 5.0) == 5.0
    assert guidance_weight(0.0, 5.0) == guidance_weight(1.0, 7.0) / 7.0 * 5.0 == 5.0
    with pytest.raises(ValueError, match="max_guidance_weight"):
        guidance_weight(0.5, 0.0)


def test_guided_velocity_on_a_linear_field_matches_the_closed_form():
    torch.manual_seed(0)
    x, y, b = torch.randn(2, 6, 3), torch.randn(2, 6, 3), torch.randn(2, 6, 3)
    a, tau = 0.7, 0.3
    w = torch.rand(1, 6, 3)
    guide = RTCGuide(target=y, weights=w, max_guidance_weight=100.0)
    got = guided_velocity(lambda z: a * z + b, x, tau, guide)
    a1 = x + (1 - tau) * (a * x + b)  # A1_hat; its Jacobian is (1 + (1 - tau) a) I
    want = a * x + b + guidance_weight(tau, 100.0) * (1 + (1 - tau) * a) * w * (y - a1)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("head", ["flow", "dit"])
def test_no_left_over_is_plain_sampling_exactly(head):
    policy = make(head)
    batch, noise = random_batch(policy.config, with_actions=False), fixed_noise(policy.config)
    plain = policy.predict_action_chunk(batch, noise=noise)
    for rtc in (RTCInputs(None, 0), RTCInputs(None, 3), RTCInputs(torch.zeros(2, 0, policy.config.action_dim), 0)):
        assert torch.equal(policy.predict_action_chunk(batch, noise=noise, rtc=rtc), plain)


@pytest.mark.parametrize("head", ["flow", "dit"])
def test_guidance_pulls_the_frozen_prefix_to_the_left_over(head):
    policy = make(head)
    cfg = policy.config
    batch, noise = random_batch(cfg, with_actions=False), fixed_noise(cfg)
    plain = policy.predict_action_chunk(batch, noise=noise)
    left = torch.randn(2, 5, cfg.action_dim, generator=torch.Generator().manual_seed(3))
    d = 2
    with torch.inference_mode():  # as the evaluation harness calls it: inference tensors are handled
        guided = policy.predict_action_chunk(batch, noise=noise, rtc=RTCInputs(left, d))
    with torch.no_grad():
        assert torch.equal(policy.predict_action_chunk(batch, noise=noise, rtc=RTCInputs(left, d)), guided)
    err_plain = (plain[:, :d] - left[:, :d]).abs().mean()
    err_guided = (guided[:, :d] - left[:, :d]).abs().mean()
    assert err_guided < 0.6 * err_plain, (float(err_guided), float(err_plain))
    # the free tail (after the overlap, weight 0) is not pulled toward anything; it still moves with the prefix
    assert torch.isfinite(guided).all() and not torch.equal(guided, plain)
    # all-zero weights (hard mask over no step) leave the sample exactly as plain sampling
    zeros = policy.predict_action_chunk(batch, noise=noise, rtc=RTCInputs(left, 0, schedule="zeros"))
    torch.testing.assert_close(zeros, plain, atol=1e-6, rtol=0)


def test_target_is_normalized_with_the_policy_stats():
    cfg = ContextVLAConfig.from_preset("tiny")
    stats = {"observation.state": {"mean": [0.0] * cfg.state_dim, "std": [1.0] * cfg.state_dim},
             "action": {"mean": [1.0, -1.0, 0.5], "std": [0.5, 0.25, 2.0]}}
    policy = ContextVLAPolicy(cfg, stats).eval()
    left = torch.randn(1, 3, cfg.action_dim)
    guide = policy.rtc_guide(RTCInputs(left, 1), 1, torch.device("cpu"))
    torch.testing.assert_close(guide.target[:, :3, :3], (left - torch.tensor([1.0, -1.0, 0.5])) /
                               torch.tensor([0.5, 0.25, 2.0]), atol=1e-4, rtol=1e-4)  # the normalizer's eps
    assert torch.all(guide.target[:, 3:] == 0) and torch.all(guide.weights[..., cfg.action_dim:] == 0)
    assert guide.weights[0, :, 0].tolist()[:3] == pytest.approx(prefix_weights(cfg.action_horizon, 1, 5)[:3].tolist())
    assert torch.all(guide.weights[0, 3:] == 0)  # nothing to inpaint after the left-over


def test_bad_rtc_inputs_name_the_problem():
    policy = make()
    cfg = policy.config
    batch = random_batch(cfg, with_actions=False)
    h, a = cfg.action_horizon, cfg.action_dim
    cases = [
        (RTCInputs(torch.zeros(2, 4, a + 1), 1), r"prev_chunk_left_over: expected shape \(B, L, action_dim\)"),
        (RTCInputs(torch.zeros(3, 4, a), 1), r"expected shape \(B, L, action_dim\) = \(2, L, 3\), got \(3, 4, 3\)"),
        (RTCInputs(torch.zeros(2, h + 1, a), 1), "more than the chunk"),
        (RTCInputs(torch.zeros(2, 2, a), 3), "inference_delay=3 is longer than prev_chunk_left_over"),
        (RTCInputs(torch.zeros(2, 4, a), 1, execution_horizon=2),
         r"execution_horizon=2 must be an int in \[H - L, H - inference_delay\] = \[4, 7\]"),
        (RTCInputs(torch.full((2, 4, a), float("nan")), 1), "NaN"),
        (RTCInputs(torch.zeros(2, 4, a), -1), "inference_delay must be an int >= 0"),
        (RTCInputs(torch.zeros(2, 4, a), 1, schedule="cosine"), "schedule 'cosine'"),
        (RTCInputs(torch.zeros(2, 4, a), 1, max_guidance_weight=0), "max_guidance_weight must be > 0"),
    ]
    for rtc, pattern in cases:
        with pytest.raises(ValueError, match=pattern):
            policy.predict_action_chunk(batch, rtc=rtc)


def test_fast_head_says_why_rtc_is_not_available(tmp_path):
    FASTTokenizer.fit(smooth_chunks(200), vocab_size=256, scale=10.0).save(tmp_path)
    policy = make("fast", fast_tokenizer=str(tmp_path), max_text_len=64)
    batch = random_batch(policy.config, with_actions=False)
    with pytest.raises(ValueError, match=r"not available for action_head='fast': FAST tokens are DCT coefficients"):
        policy.predict_action_chunk(batch, rtc=RTCInputs(torch.zeros(2, 3, policy.config.action_dim), 1))
    assert policy.predict_action_chunk(batch, rtc=None).shape == (2, policy.config.action_horizon, 3)
