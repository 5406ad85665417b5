"""pi0-FAST head, plus the core's mode semantics and save/load round trip for the FAST and DiT heads."""

import numpy as np
import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy, context
from contextvla.heads.fast import TOKENIZER_DIR, FASTHead, discretize_state
from contextvla.tokenizers.fast import FASTDecodeError, FASTTokenizer
from helpers import fixed_noise, random_batch, smooth_chunks, with_changed_frame

IDENTITY = {"observation.state": "identity", "action": "identity"}


@pytest.fixture(scope="module")
def fast_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fast")
    FASTTokenizer.fit(smooth_chunks(400), vocab_size=256, scale=10.0).save(d)
    return str(d)


def config(head, fast_dir, **overrides):
    fields = {"normalization": IDENTITY, "action_head": head}
    if head == "fast":
        fields.update(fast_tokenizer=fast_dir, max_text_len=64)
    fields.update(overrides)
    return ContextVLAConfig.from_preset("tiny", **fields)


def make(cfg):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg).eval()


def smooth_batch(cfg, seed=0, **kw):
    batch = random_batch(cfg, **kw)
    batch["action"] = torch.tensor(smooth_chunks(len(batch["task"]), seed=seed + 1), dtype=torch.float32)
    return batch


def teacher(policy, batch):
    """FAST: teacher-forced logits of the batch's postfix, and the postfix itself."""
    obs = policy.prepare_observation(batch)
    actions, mask = policy.prepare_actions(batch, len(batch["task"]))
    prefix = policy.encode(obs)
    ids, target = policy.head.postfix(actions, mask)
    return policy.head.teacher_logits(policy.backbone, prefix, ids), ids, target, prefix


# ----------------------------------------------------------------------------------------------
# FAST: vocabulary mapping, prompt
# ----------------------------------------------------------------------------------------------
def test_id_mapping_and_vocabulary_checks(fast_dir):
    cfg = config("fast", fast_dir)
    head = FASTHead(cfg)
    # FAST token t -> vocab_size - 1 - fast_skip_tokens - t = 895 - t (tiny: vocab 1024, skip 128, 256 FAST ids)
    assert (head.top_id, head.low_id) == (895, 640)
    assert head.to_vocab([0, 1, 255]) == [895, 894, 640]
    assert head.low_id > 258  # above every byte-tokenizer id
    ids, target = head.postfix(torch.tensor(smooth_chunks(2), dtype=torch.float32), torch.ones(2, 8, 8))
    p = len(head.action_prefix_ids)
    for row, tgt in zip(ids.tolist(), target.tolist()):
        n = tgt.count(True) + p
        assert bytes(i - 3 for i in row[:p]) == b"Action: "
        assert all(640 <= i <= 895 for i in row[p: n - 2]) and row[n - 2: n] == [head.end_id, head.eos_id]
        assert tgt[:p] == [False] * p and all(tgt[p:n])  # loss on the tokens after "Action: " only
    with pytest.raises(ValueError, match="collide with the byte tokenizer"):
        FASTHead(cfg.replace(backbone={"vocab_size": 512}))
    with pytest.raises(ValueError, match="too small"):
        FASTHead(cfg.replace(backbone={"vocab_size": 300}))
    with pytest.raises(ValueError, match="needs fast_tokenizer"):
        FASTHead(cfg.replace(fast_tokenizer=None))
    with pytest.raises(ValueError, match=r"fitted on chunks \(H, D\) = \(8, 3\)"):
        FASTHead(cfg.replace(action_horizon=10, n_action_steps=4))


def test_prompt_has_discretized_state(fast_dir):
    head = FASTHead(config("fast", fast_dir))
    state = torch.tensor([[-1.0, 0.0, 0.999, 3.0, 0.5, 0.5, 0.5, 0.5]])  # only state_dim=4 dims are written
    assert discretize_state(torch.tensor([-2.0, -1.0, -0.99, 0.0, 1.0])).tolist() == [0, 0, 1, 128, 255]
    assert head.prompts(["Pick_Up the cube "], state) == ["Task: pick up the cube, State: 0 128 255 255;"]


# ----------------------------------------------------------------------------------------------
# FAST: cache exactness, training, decoding
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["contextvla", "full"])
def test_cached_decoding_equals_teacher_forcing(fast_dir, mode):
    policy = make(config("fast", fast_dir, mode=mode))
    batch = smooth_batch(policy.config)
    logits, ids, _, prefix = teacher(policy, batch)
    p = len(policy.head.action_prefix_ids)
    tokens, cached = policy.head.generate(policy.backbone, prefix, forced=ids[:, p:], return_logits=True)
    assert torch.equal(tokens, ids[:, p:])
    assert cached.shape == (2, ids.shape[1] - p, policy.config.backbone.vocab_size)
    torch.testing.assert_close(cached, logits[:, p - 1: -1], atol=1e-5, rtol=1e-5)


def test_training_reduces_the_loss_on_a_fixed_batch(fast_dir):
    policy = make(config("fast", fast_dir)).train()
    batch = smooth_batch(policy.config)
    with torch.no_grad():
        before = float(policy(batch)[0])
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(25):
        loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(policy(batch)[0])
    assert after < before / 3, (before, after)


def test_greedy_decode_shapes_and_explicit_fallbacks(fast_dir):
    cfg = config("fast", fast_dir)
    policy = make(cfg)
    batch = random_batch(cfg)
    # an untrained model does not emit "|": hold has nothing yet -> zeros, flagged and counted
    out = policy.predict_action_chunk(batch)
    assert out.shape == (2, cfg.action_horizon, cfg.action_dim)
    report = policy.head.last_decode
    assert report["ok"].tolist() == [False, False] and "nothing to hold yet" in report["reasons"][0]
    assert torch.equal(out, torch.zeros_like(out)) and policy.head.decode_stats["failed"] == 2
    # constrained decoding always decodes; then an unconstrained failure holds the executed action
    policy.head.cfg = cfg.replace(fast_constrained_decoding=True)
    good = policy.predict_action_chunk(batch)
    assert policy.head.last_decode["ok"].all() and not torch.equal(good, torch.zeros_like(good))
    policy.head.cfg = cfg
    executed = good[:, cfg.n_action_steps - 1]  # the last action executed from the good chunk
    held = policy.predict_action_chunk(batch, hold_action=executed)
    assert not policy.head.last_decode["ok"].any()
    torch.testing.assert_close(held, executed[:, None].expand_as(held), atol=1e-5, rtol=1e-5)
    # the head keeps no episode state: without a hold action it falls back to zeros again
    assert torch.equal(policy.predict_action_chunk(batch), torch.zeros_like(out))
    policy.head.cfg = cfg.replace(fast_decode_fallback="raise")
    with pytest.raises(FASTDecodeError, match="no end marker"):
        policy.predict_action_chunk(batch)


def test_token_sequences_to_chunks(fast_dir):
    head = FASTHead(config("fast", fast_dir))
    chunk = smooth_chunks(1, seed=7)[0]
    good = head.to_vocab(head.fast.encode(chunk)) + [head.end_id, head.eos_id]
    rows = [good, good[:-2] + [head.eos_id], [head.end_id], [5] + good]
    width = max(map(len, rows))
    tokens = torch.tensor([r + [head.eos_id] * (width - len(r)) for r in rows])
    chunks, ok, reasons = head.tokens_to_chunks(tokens)
    assert ok.tolist() == [True, False, False, False]
    assert np.abs(chunks[0] - chunk).max() <= head.fast.error_bound
    assert "no end marker" in reasons[1] and "wrong number of coefficients" in reasons[2]
    assert "token id 5 at position 0 is not a FAST action token" in reasons[3]


# ----------------------------------------------------------------------------------------------
# both new heads: the core's mode semantics and the save/load round trip
# ----------------------------------------------------------------------------------------------
def signature(policy, batch):
    """What must (not) change with the input: FAST's teacher-forced logits and constrained greedy
    actions; the DiT's actions for fixed noise."""
    if policy.config.action_head == "fast":
        return [teacher(policy, batch)[0], policy.predict_action_chunk(batch)]
    return [policy.predict_action_chunk(batch, noise=fixed_noise(policy.config, len(batch["task"])))]


@pytest.mark.parametrize("head", ["fast", "dit"])
@pytest.mark.parametrize("mode,invariant", [("single", True), ("drop", False), ("contextvla", False), ("full", False)])
def test_mode_semantics_oldest_frame(fast_dir, head, mode, invariant):
    policy = make(config(head, fast_dir, mode=mode, fast_constrained_decoding=True))
    batch = smooth_batch(policy.config)
    a, b = signature(policy, batch), signature(policy, with_changed_frame(batch, policy.config, 0))
    assert torch.equal(a[0], b[0]) == invariant
    if invariant:
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    n = policy.config.num_layers
    expected_past = {"single": 0, "full": n, "contextvla": 2, "drop": 2}[mode]
    assert policy.config.past_layers == expected_past and len(policy.backbone.layers) == n
    prefix = policy.encode(policy.prepare_observation(batch))
    assert len(prefix.kv) == n and (context.CONTEXT in prefix.kinds.tolist()) == (mode == "contextvla")


@pytest.mark.parametrize("head", ["fast", "dit"])
def test_save_load_round_trip_is_exact(tmp_path, fast_dir, head):
    cfg = config(head, fast_dir, fast_constrained_decoding=True,
                 normalization={"observation.state": "mean_std", "action": "mean_std"})
    stats = {"observation.state": {"mean": [0.1, 0.2, 0.3, 0.4], "std": [1.0, 2.0, 3.0, 4.0]},
             "action": {"mean": [1.0, -1.0, 0.5], "std": [0.5, 0.25, 2.0]}}
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg, stats).eval()
    batch = smooth_batch(cfg)
    ref = signature(policy, batch)
    policy.save_pretrained(tmp_path / "ckpt")
    names = {p.name for p in (tmp_path / "ckpt").iterdir()}
    assert names == {"config.json", "model.safetensors", "stats.json"} | ({TOKENIZER_DIR} if head == "fast" else set())
    loaded = ContextVLAPolicy.from_pretrained(tmp_path / "ckpt").eval()
    if head == "fast":  # the checkpoint carries its own tokenizer copy
        assert loaded.config.fast.tokenizer == str(tmp_path / "ckpt" / TOKENIZER_DIR)
        assert loaded.head.fast.config() == policy.head.fast.config()
        assert loaded.config.replace(fast_tokenizer=fast_dir) == cfg
        assert loaded.head.last_decode is None
    else:
        assert loaded.config == cfg
    out = signature(loaded, batch)
    assert all(torch.equal(x, y) for x, y in zip(out, ref))
    assert not torch.equal(ref[-1], torch.zeros_like(ref[-1]))


def test_hold_fallback_is_per_deployment_not_shared(fast_dir):
    """Two robots on one FAST policy: each holds its own last executed action (the head keeps no episode state)."""
    from contextvla.inference import StreamingPolicy

    cfg = config("fast", fast_dir, n_action_steps=2)
    policy = make(cfg)
    frames = random_batch(cfg, batch_size=1)
    obs = {f"observation.images.{c}": frames[f"observation.images.{c}"][:, -1] for c in cfg.cameras}
    obs.update({"observation.state": frames["observation.state"], "task": frames["task"]})
    robots = [StreamingPolicy(policy), StreamingPolicy(policy)]
    policy.head.cfg = cfg.replace(fast_constrained_decoding=True)
    first = robots[0].select_action(obs)  # robot 0 executes a decoded action
    policy.head.cfg = cfg  # from now on decoding fails (untrained model)
    robots[0].select_action(obs)
    held0 = robots[0].select_action(obs)  # new chunk: decoding fails -> holds robot 0's last action
    held1 = robots[1].select_action(obs)  # robot 1 executed nothing yet -> zeros, not robot 0's action
    assert not torch.equal(first, torch.zeros_like(first))
    assert torch.equal(held1, torch.zeros_like(held1))
    assert not torch.equal(held0, torch.zeros_like(held0))
