"""A mode as one table entry (modes.MODES) and the one planning function (modes.plan) that training, the
streaming cache and the latency benchmark follow."""

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy, context, modes
from contextvla.inference import StreamingPolicy
from contextvla.modes import ALL, CAUSAL, CURRENT, JOINT, MEMORY, NATIVE, NONE, SPLIT, TO_N, Mode
from helpers import fixed_noise, random_batch

IDENTITY = {"observation.state": "identity", "action": "identity"}


def test_the_table():
    table = {m.name: (m.below, m.above, m.past, m.context_token, m.vision_memory) for m in modes.MODES.values()}
    assert table == {
        "single": (NATIVE, NATIVE, NONE, False, False),
        "full": (NATIVE, NATIVE, ALL, False, False),
        "full_causal": (CAUSAL, CAUSAL, ALL, False, False),
        "contextvla": (CAUSAL, NATIVE, TO_N, True, False),
        "drop": (CAUSAL, NATIVE, TO_N, False, False),
        "mem": (NATIVE, NATIVE, NONE, False, True),
    }
    assert dict(context.BLOCK_RULES) == {name: row[:2] for name, row in table.items()}


@pytest.mark.parametrize("native,expected", [
    ("bidirectional", {"single": CURRENT, "full": JOINT, "full_causal": SPLIT, "contextvla": SPLIT,
                       "drop": SPLIT, "mem": MEMORY}),
    ("causal", {"single": CURRENT, "full": SPLIT, "full_causal": SPLIT, "contextvla": SPLIT,
                "drop": SPLIT, "mem": MEMORY}),
])
def test_one_plan_per_mode_and_backbone_rule(tiny_config, native, expected):
    for mode, path in expected.items():
        cfg = tiny_config.replace(mode=mode)
        how = modes.plan(cfg, native)
        assert how.path == path, mode
        assert how.past_layers == {"single": 0, "mem": 0, "full": 4, "full_causal": 4}.get(mode, 2)
        assert how.uses_past == (mode != "single") and how.caches_past == (path != JOINT)
        assert how.context_token == (mode == "contextvla")
    one = modes.plan(tiny_config.replace(mode="mem", num_frames=1), "bidirectional")
    assert one.path == CURRENT  # no history: mem is single


def test_the_three_callers_follow_the_plan(tiny_config, monkeypatch):
    """context.encode, StreamingPolicy and bench latency all call modes.plan (and nothing else decides)."""
    from contextvla.bench import latency

    calls = []
    real = modes.plan
    monkeypatch.setattr(modes, "plan", lambda cfg, native: calls.append(cfg.mode) or real(cfg, native))
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config.replace(mode="drop")).eval()
    batch = random_batch(policy.config, with_actions=False)
    policy.predict_action_chunk(batch, noise=fixed_noise(policy.config))
    StreamingPolicy(policy)
    latency.phases_of(policy, batch, fixed_noise(policy.config), 2)
    assert calls == ["drop", "drop", "drop"]


def test_a_new_mode_is_one_table_entry(tiny_config, monkeypatch):
    """``causal_drop``: the paper's causal rule in every block, the past dropped at n without m. Nothing
    but its entry is added: the config accepts it, training, the uncached and the cached calls run it."""
    monkeypatch.setitem(modes.MODES, "causal_drop", Mode("causal_drop", CAUSAL, CAUSAL, TO_N, False, False,
                                                         "test: causal everywhere, the past dropped at n"))
    cfg = tiny_config.replace(mode="causal_drop", num_frames=3, frame_stride=2, n_action_steps=2)
    assert cfg.past_layers == cfg.compress_layer == 2 and cfg.input_frames == 3
    assert [context.block_rule(cfg, i) for i in range(4)] == [CAUSAL] * 4
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg).eval()
    assert context.plan(policy.backbone, cfg).path == SPLIT
    loss, _ = policy(random_batch(cfg))
    assert torch.isfinite(loss)
    prefix = policy.encode(policy.prepare_observation(random_batch(cfg)))
    n_tok, text = context.frame_tokens(cfg), prefix.hidden.shape[1] - context.frame_tokens(cfg)
    assert prefix.layer_lengths == [3 * n_tok + text] * 2 + [n_tok + text] * 2  # no context token from n on
    g = torch.Generator().manual_seed(3)
    obs = [{**{f"observation.images.{c}": torch.rand(2, 3, 32, 32, generator=g) for c in cfg.cameras},
            "observation.state": torch.randn(2, cfg.state_dim, generator=g), "task": ["a", "b"]} for _ in range(6)]
    noise = [fixed_noise(cfg, seed=i) for i in range(6)]
    ref = [policy.select_action(o, noise=n) for o, n in zip(obs, noise)]
    stream = StreamingPolicy(policy)
    out = [stream.select_action(o, noise=n) for o, n in zip(obs, noise)]
    assert stream.caches_past and stream.timings["cache_hit"] is not None
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="compress_layer=4 must be in"):
        cfg.replace(compress_layer=4)  # a TO_N mode gets the compress_layer bound from its table entry


def test_unknown_mode_names_the_table():
    with pytest.raises(ValueError, match=r"mode='fulll' is not one of \('single', 'full', 'full_causal', "
                                         r"'contextvla', 'drop', 'mem'\)"):
        ContextVLAConfig.from_preset("tiny", mode="fulll")
