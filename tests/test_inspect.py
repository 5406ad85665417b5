"""`contextvla inspect`: attention on the context token recomputed exactly, the phase probe, the command."""

import json

import numpy as np
import pytest
import torch

from contextvla.backbones import blocks
from contextvla.context import CONTEXT
from contextvla.inspect.attention import (
    call_probabilities,
    context_column,
    record_blocks,
    stream_calls,
    weighted_values,
)
from contextvla.inspect.probe import balanced_accuracy, evaluate_probe, fit_logistic, phase_label, probe
from contextvla.inspect.rollout import new_accumulator
from contextvla.inspect.trace import trace_window, window_features
from contextvla.policy import ContextVLAPolicy
from helpers import fixed_noise, random_batch


def _policy(cfg, seed=0):
    torch.manual_seed(seed)
    return ContextVLAPolicy(cfg, load_backbone_weights=False).eval()


def _accumulate(policy, trace):
    acc = new_accumulator(policy)
    acc.add(trace.prefix, trace.prefix_calls, trace.suffix_calls, trace.has_past)
    return acc


def _pad_past(batch, cfg, rows, frames):
    """Mark history frames ``frames`` of samples ``rows`` as padding (copies of the first frame)."""
    out = dict(batch)
    for cam in cfg.cameras:
        key = f"observation.images.{cam}"
        pad = torch.zeros(len(batch["task"]), cfg.num_frames, dtype=torch.bool)
        for r in rows:
            pad[r, frames] = True
        out[key + "_is_pad"] = pad
    return out


# ----------------------------------------------------------------------------------------------
# the probabilities are the model's
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["tiny", "qwen_tiny"])
def test_probabilities_reproduce_every_block_call(preset):
    from contextvla import ContextVLAConfig

    cfg = ContextVLAConfig.from_preset(preset, normalization={"observation.state": "identity", "action": "identity"})
    policy = _policy(cfg)
    batch = _pad_past(random_batch(cfg, 2, with_actions=False), cfg, rows=[1], frames=[0])  # one padded frame
    trace = trace_window(policy, batch, noise=fixed_noise(cfg))
    # recording changes nothing: the same actions as the plain call, and no hook is left behind
    torch.testing.assert_close(trace.actions, policy.predict_action_chunk(batch, noise=fixed_noise(cfg)), rtol=0,
                               atol=0)
    assert all(not layer._forward_hooks for layer in [*policy.backbone.layers, *policy.head.expert.layers])
    # below n: past + stream calls; from n: one stream call per block; the expert: one per layer per step
    n, big_n = cfg.compress_layer, cfg.num_layers
    assert len(trace.prefix_calls) == n + big_n
    assert len(trace.suffix_calls) == big_n * cfg.num_inference_steps
    for call in trace.prefix_calls + trace.suffix_calls:
        probs = call_probabilities(call)
        mask = call.mask[:, None].expand_as(probs)
        assert torch.all(probs[~mask] == 0.0)  # a masked key gets exactly 0
        torch.testing.assert_close(probs.sum(-1), torch.ones_like(probs[..., 0]), rtol=0, atol=1e-6)
        q, _, _ = blocks.project(call.block, call.h, call.cos, call.sin)
        sdpa = blocks.attend(q, call.keys, call.values, call.mask, blocks.scale_of(call.block))
        mine = weighted_values(probs, call.values)
        torch.testing.assert_close(mine, sdpa, rtol=0, atol=1e-5)
        torch.testing.assert_close(blocks.finish(call.block, call.h, mine), call.out, rtol=0, atol=1e-5)


@torch.no_grad()
def test_mass_on_m_equals_sdpa_reading_an_indicator_value(tiny_config):
    """Independently of our softmax: SDPA with values = 1 at the m key and 0 elsewhere outputs, per
    head, exactly the probability each query puts on m."""
    cfg = tiny_config
    policy = _policy(cfg)
    batch = random_batch(cfg, 2, with_actions=False)
    trace = trace_window(policy, batch, noise=fixed_noise(cfg))
    summary = _accumulate(policy, trace).summary()
    m_col = context_column(trace.prefix)
    assert m_col == 0 and trace.prefix.kinds[0] == CONTEXT
    current = (trace.prefix.kinds == 1)[None] & trace.prefix.hidden_valid
    text = (trace.prefix.kinds == 2)[None] & trace.prefix.hidden_valid
    assert sorted(summary) == [str(i) for i in range(cfg.compress_layer, cfg.num_layers)]
    for call in stream_calls(trace.prefix_calls, cfg.num_layers)[cfg.compress_layer:]:
        q, _, _ = blocks.project(call.block, call.h, call.cos, call.sin)
        onehot = torch.zeros_like(call.values)
        onehot[:, :, m_col] = 1.0
        on_m = blocks.attend(q, call.keys, onehot, call.mask, blocks.scale_of(call.block))  # (B, L, H * d)
        on_m = on_m.view(*on_m.shape[:2], q.shape[1], -1)[..., 0]  # (B, L, H)
        for head in range(q.shape[1]):
            for kind, sel in (("current", current), ("text", text)):
                expect = float(on_m[..., head][sel].mean())
                assert summary[str(call.layer)][str(head)][kind] == pytest.approx(expect, abs=1e-6)
                uniform = float((1.0 / call.mask.sum(-1).double())[sel].mean())
                assert summary[str(call.layer)][str(head)][f"uniform_{kind}"] == pytest.approx(uniform, abs=1e-12)
    # the action expert's queries: every denoising step, all of its tokens
    layer = cfg.num_layers - 1
    calls = [c for c in trace.suffix_calls if c.layer == layer]
    expect = []
    for call in calls:
        q, _, _ = blocks.project(call.block, call.h, call.cos, call.sin)
        onehot = torch.zeros_like(call.values)
        onehot[:, :, m_col] = 1.0
        on_m = blocks.attend(q, call.keys, onehot, call.mask, blocks.scale_of(call.block))
        expect.append(on_m.view(*on_m.shape[:2], q.shape[1], -1)[..., 0])
    expect = torch.cat(expect, dim=1)  # (B, steps * Ls, H)
    for head in range(expect.shape[-1]):
        assert summary[str(layer)][str(head)]["action"] == pytest.approx(float(expect[..., head].mean()), abs=1e-6)


def test_an_unattendable_m_gets_exactly_zero_and_its_window_is_left_out(tiny_config):
    cfg = tiny_config
    policy = _policy(cfg)
    batch = random_batch(cfg, 2, with_actions=False)
    every_past_padded = _pad_past(batch, cfg, rows=[1], frames=list(range(cfg.num_frames - 1)))
    trace = trace_window(policy, every_past_padded, noise=fixed_noise(cfg))
    assert trace.has_past.tolist() == [True, False]
    for call in stream_calls(trace.prefix_calls, cfg.num_layers)[cfg.compress_layer:] + trace.suffix_calls:
        if call.layer < cfg.compress_layer:
            continue
        probs = call_probabilities(call)
        others = probs[1, :, 1:, 0] if call in trace.prefix_calls else probs[1, :, :, 0]  # m itself may see itself
        assert torch.all(others == 0.0)
        assert bool((probs[0, :, :, 0] > 0).all())  # sample 0 has its m
    acc = _accumulate(policy, trace)
    assert acc.windows == 2 and acc.windows_without_past == 1
    alone = _accumulate(policy, trace_window(policy, {k: (v[:1] if k != "task" else v[:1]) for k, v in batch.items()},
                                             noise=fixed_noise(cfg)[:1]))
    for block, heads in alone.summary().items():
        for head, row in heads.items():
            for key, value in row.items():
                assert acc.summary()[block][head][key] == pytest.approx(value, abs=1e-6), (block, head, key)
    features = window_features(trace, cfg.compress_layer, cfg.num_layers)
    assert set(features) == {"m", "current_block_n", "current_last_block"}


def test_contextvla_weights_run_as_drop_put_nothing_on_m(tiny_config):
    cfg = tiny_config
    ctx = _policy(cfg)
    drop = ContextVLAPolicy(cfg.replace(mode="drop"), load_backbone_weights=False).eval()
    drop.load_state_dict(ctx.state_dict())
    batch = random_batch(cfg, 1, with_actions=False)  # one prompt length: the uniform shares are 1 / keys exactly
    t_ctx = trace_window(ctx, batch, noise=fixed_noise(cfg, 1))
    t_drop = trace_window(drop, batch, noise=fixed_noise(cfg, 1))
    assert context_column(t_drop.prefix) is None and context_column(t_ctx.prefix) == 0
    for call in t_drop.prefix_calls + t_drop.suffix_calls:  # still the model's own attention
        torch.testing.assert_close(blocks.finish(call.block, call.h, weighted_values(call_probabilities(call),
                                                                                      call.values)),
                                   call.out, rtol=0, atol=1e-5)
    s_drop, s_ctx = _accumulate(drop, t_drop).summary(), _accumulate(ctx, t_ctx).summary()
    for block in s_drop:
        for head in s_drop[block]:
            d, c = s_drop[block][head], s_ctx[block][head]
            assert d["current"] == d["text"] == d["action"] == 0.0
            assert c["current"] > 0 and c["text"] > 0 and c["action"] > 0
            # one key fewer to spread over: PaliGemma's bidirectional prefix, every token sees m in contextvla
            assert 1.0 / d["uniform_current"] == pytest.approx(1.0 / c["uniform_current"] - 1.0)
            assert 1.0 / d["uniform_text"] == pytest.approx(1.0 / c["uniform_text"] - 1.0)
    assert "m" not in window_features(t_drop, cfg.compress_layer, cfg.num_layers)


@pytest.mark.parametrize("head", ["fast", "dit"])
def test_other_action_heads(tmp_path, tiny_config, head):
    """FAST decodes through the backbone's own blocks (recorded apart from the prefix); the DiT
    cross-attends to the final features only, so it has no per-layer action attention."""
    overrides = {"action_head": head}
    if head == "fast":
        from contextvla.tokenizers.fast import FASTTokenizer
        from helpers import smooth_chunks

        FASTTokenizer.fit(smooth_chunks(200), vocab_size=128, scale=10.0).save(tmp_path / "fast")
        overrides.update(fast_tokenizer=str(tmp_path / "fast"), max_text_len=64, fast_max_decode_len=12)
    cfg = tiny_config.replace(**overrides)
    policy = _policy(cfg)
    batch = random_batch(cfg, 2, with_actions=False)
    trace = trace_window(policy, batch, noise=fixed_noise(cfg))
    assert len(trace.prefix_calls) == cfg.compress_layer + cfg.num_layers  # the decoding is not in the prefix
    summary = _accumulate(policy, trace).summary()
    if head == "dit":
        assert trace.suffix_calls == []
        assert all(row["action"] is None and row["uniform_action"] is None
                   for heads in summary.values() for row in heads.values())
        return
    assert len(trace.suffix_calls) > cfg.num_layers and {c.layer for c in trace.suffix_calls} == set(range(4))
    for call in trace.suffix_calls:  # each decoding step attends to the prefix, earlier tokens and itself
        probs = call_probabilities(call)
        assert torch.all(probs[~call.mask[:, None].expand_as(probs)] == 0.0)
        torch.testing.assert_close(blocks.finish(call.block, call.h, weighted_values(probs, call.values)), call.out,
                                   rtol=0, atol=1e-5)
        assert call.keys.shape[2] > len(trace.prefix.kinds)
    assert all(0.0 < row["action"] < 1.0 for heads in summary.values() for row in heads.values())


def test_hooks_are_removed_when_the_recorded_call_fails(tiny_config):
    policy = _policy(tiny_config)
    with pytest.raises(RuntimeError, match="boom"):
        with record_blocks(policy.backbone.layers):
            raise RuntimeError("boom")
    assert all(not layer._forward_hooks for layer in policy.backbone.layers)
    with pytest.raises(TypeError, match="DecoderBlock"):
        with record_blocks([torch.nn.Linear(2, 2)]):
            pass


# ----------------------------------------------------------------------------------------------
# the probe
# ----------------------------------------------------------------------------------------------
def _planted(n, dim, classes, signal, seed):
    rng = np.random.default_rng(seed)
    y = rng.choice(classes, size=n, p=[0.7] + [0.3 / (len(classes) - 1)] * (len(classes) - 1))
    x = rng.normal(size=(n, dim))
    directions = rng.normal(size=(len(classes), dim))
    x += signal * directions[np.searchsorted(classes, y)]
    return x, y


@pytest.mark.parametrize("classes", [[0, 1], [0, 1, 2, 3]])
def test_probe_recovers_a_planted_signal_and_not_noise(classes):
    x, y = _planted(600, 12, classes, signal=3.0, seed=0)
    r = evaluate_probe(x[:300], y[:300], x[300:], y[300:])
    assert r["accuracy"] > 0.98 and r["balanced_accuracy"] > 0.97
    assert r["majority"] == pytest.approx(np.mean(y[300:] == 0), abs=0.05) and r["n_train"] == r["n_test"] == 300
    noise, y2 = _planted(600, 12, classes, signal=0.0, seed=1)
    r = evaluate_probe(noise[:300], y2[:300], noise[300:], y2[300:])
    assert r["accuracy"] < r["majority"] + 0.05
    assert r["balanced_accuracy"] < 1.0 / len(classes) + 0.1
    assert r["majority_balanced"] == pytest.approx(1.0 / len(set(y2[300:])))


def test_probe_splits_by_episode_and_scores_by_hand():
    assert balanced_accuracy(np.array([0, 0, 0, 1]), np.array([0, 0, 1, 1])) == pytest.approx((2 / 3 + 1) / 2)
    # the label is the episode's parity: a feature that names the episode cannot generalize to new episodes
    episodes = np.repeat(np.arange(4), 10)
    labels = episodes % 2
    onehot = np.eye(4)[episodes]
    r = probe({"episode": onehot, "label": labels[:, None] + 0.01 * np.random.default_rng(0).normal(size=(40, 1))},
              labels, episodes, n_episodes=4)
    assert r["episode"]["n_train"] == 20 and r["episode"]["n_test"] == 20
    assert r["episode"]["accuracy"] == pytest.approx(0.5)  # unseen episodes look like nothing it was fitted on
    assert r["label"]["accuracy"] == 1.0
    one = fit_logistic(np.zeros((3, 2)), np.array([1, 1, 1]))
    assert one.predict(np.ones((2, 2))).tolist() == [1, 1]


def test_phase_labels_from_the_env_info():
    assert phase_label("pnp-twice", {"partial_success": True}) == 1
    assert phase_label("cover-stack", {"partial_success": False}) == 0
    assert phase_label("pick-place", {"partial_success": True}) == 1
    assert [phase_label("clench", {"cycles": c, "partial_success": c > 0}) for c in (0, 1, 4, 5, 7)] == [0, 1, 4, 5, 5]
    with pytest.raises(KeyError, match="no phase label"):
        phase_label("libero_spatial", {})


# ----------------------------------------------------------------------------------------------
# the command
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def tiny_task_checkpoint(tmp_path, tiny_config):
    """A random tiny contextvla checkpoint that fits the built-in tasks (4-D actions, long prompts)."""
    pytest.importorskip("mujoco")
    cfg = tiny_config.replace(action_dim=4, max_text_len=100)
    _policy(cfg).save_pretrained(tmp_path / "ckpt")
    return tmp_path / "ckpt"


def _cli(argv):
    from contextvla.cli import main

    return main(["inspect", *argv])


SCHEMA_KEYS = {"policy", "task", "mode", "compress_layer", "num_layers", "num_frames", "frame_stride", "action_head",
               "episodes", "seed", "every", "max_steps", "windows", "expert", "attention", "attention_queries",
               "probe", "drop_eval"}


def test_cli_end_to_end_writes_json_and_png(tiny_task_checkpoint, tmp_path, capsys):
    from contextvla.inspect import inspect_checkpoint

    out = tmp_path / "out"
    argv = ["--policy", str(tiny_task_checkpoint), "--task", "pnp-twice", "--episodes", "2", "--max-steps", "10",
            "--every", "3", "--out", str(out), "--no-progress"]
    assert _cli(argv) == 0
    printed = capsys.readouterr().out
    assert "attention on m" in printed and "probe of the phase" in printed and "inspect.json" in printed
    report = json.loads((out / "inspect.json").read_text())
    assert set(report) == SCHEMA_KEYS
    assert report["mode"] == "contextvla" and report["compress_layer"] == 2 and report["num_layers"] == 4
    assert report["drop_eval"] is None
    # 2 episodes x steps 0, 3, 6, 9; step 0 has no past frame (frame_stride 1)
    assert report["windows"] == {"traced": 8, "without_past": 2, "with_past": 6}
    assert sorted(report["attention"]) == ["2", "3"]
    for heads in report["attention"].values():
        assert sorted(heads) == ["0", "1"]
        for row in heads.values():
            for kind in ("current", "text", "action"):
                assert 0.0 < row[kind] < 1.0 and 0.0 < row[f"uniform_{kind}"] < 1.0
    pr = report["probe"]
    assert set(pr["features"]) == {"m", "current_block_n", "current_last_block"}
    assert pr["excluded_without_past"] == 2 and pr["split"] == {"train_episodes": [0], "test_episodes": [1]}
    for r in pr["features"].values():
        assert (r["n_train"], r["n_test"]) == (3, 3)
        assert set(r) == {"accuracy", "balanced_accuracy", "majority", "majority_balanced", "n_train", "n_test"}
    png = (out / "inspect.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    # deterministic for a given seed; another seed watches other episodes
    again = inspect_checkpoint(tiny_task_checkpoint, "pnp-twice", episodes=2, max_steps=10, every=3, progress=False)
    assert again == report
    other = inspect_checkpoint(tiny_task_checkpoint, "pnp-twice", episodes=2, max_steps=10, every=3, seed=5,
                               progress=False)
    assert other["attention"] != report["attention"]


@pytest.mark.parametrize("override, named", [({"mode": "single"}, "mode='single'"), ({"mode": "drop"}, "mode='drop'"),
                                             ({"num_frames": 1}, "num_frames=1")])
def test_refuses_a_checkpoint_without_a_context_token(tmp_path, tiny_config, capsys, override, named):
    from contextvla.inspect import NoContextTokenError, inspect_checkpoint

    _policy(tiny_config.replace(**override)).save_pretrained(tmp_path / "ckpt")
    rc = _cli(["--policy", str(tmp_path / "ckpt"), "--task", "pnp-twice", "--out", str(tmp_path / "out"),
               "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and named in err and "no context token" in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(NoContextTokenError, match="no context token"):
        inspect_checkpoint(tmp_path / "ckpt", "pnp-twice")
    assert issubclass(NoContextTokenError, ValueError)


def test_cli_drop_evaluation_on_the_same_seeds(tiny_task_checkpoint, tmp_path):
    from contextvla.eval import mcnemar_exact_p

    out = tmp_path / "out"
    assert _cli(["--policy", str(tiny_task_checkpoint), "--task", "clench", "--episodes", "2", "--max-steps", "6",
                 "--every", "3", "--eval-episodes", "2", "--eval-seed", "7", "--out", str(out), "--no-progress"]) == 0
    d = json.loads((out / "inspect.json").read_text())["drop_eval"]
    assert d["seeds"] == [7, 8] and d["episodes"] == 2
    for arm, mode in (("as_is", "contextvla"), ("drop", "drop")):
        assert d[arm]["success"]["n"] == 2 and len(d[arm]["successes"]) == 2
        results = json.loads((out / "drop_eval" / d[arm]["results"]).read_text())
        assert results["policy_info"]["mode"] == mode  # the override reached the evaluated policy
        assert results["seeds"] == [7, 8] and results["policy_info"]["max_steps"] == 6
    assert d["mcnemar_p"] == mcnemar_exact_p(d["as_is"]["successes"], d["drop"]["successes"])


def test_cue_place_label_is_the_cue_once_the_light_is_out():
    from contextvla.inspect.probe import phase_label

    assert phase_label("cue-place", {"cue_lit": True, "cue": 2, "partial_success": False}) is None
    assert phase_label("cue-place", {"cue_lit": False, "cue": 2, "partial_success": True}) == 2
