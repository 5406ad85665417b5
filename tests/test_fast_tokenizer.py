"""FAST action tokenizer: round trip within the quantisation bound, compression, invalid
sequences (never silent zeros), save/load, and the ``contextvla fit-fast`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import fft

from contextvla.tokenizers import FASTDecodeError, FASTTokenizer
from contextvla.tokenizers.fast import chunk_to_coefficients

H, D = 16, 7
SCALE = 10.0


def smooth_chunks(n: int, horizon: int = H, dim: int = D, seed: int = 0, amp: float = 0.4) -> np.ndarray:
    """Sums of three low-frequency sines per dimension (<= 1.5 periods per chunk) plus an offset."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, horizon)[None, :, None]
    x = rng.uniform(-0.5, 0.5, (n, 1, dim))
    for _ in range(3):
        freq = rng.uniform(0.1, 1.5, (n, 1, dim))
        phase = rng.uniform(0, 2 * np.pi, (n, 1, dim))
        x = x + rng.uniform(0, amp, (n, 1, dim)) * np.sin(2 * np.pi * freq * t + phase)
    return x


@pytest.fixture(scope="module")
def chunks() -> np.ndarray:
    return smooth_chunks(1500)


@pytest.fixture(scope="module")
def tok(chunks) -> FASTTokenizer:
    return FASTTokenizer.fit(chunks, vocab_size=512, scale=SCALE)


# ---------------------------------------------------------------------------- round trip
def test_round_trip_within_quantisation_bound(tok, chunks):
    # Each rounded coefficient moves by <= 0.5/scale; the orthonormal IDCT keeps the L2 norm of
    # that error, so a chunk's L2 error (and hence every element's) is <= 0.5/scale*sqrt(H*D).
    bound = 0.5 / SCALE * np.sqrt(H * D)
    assert tok.error_bound == pytest.approx(bound)
    sample = chunks[:300]
    assert not tok.out_of_range(sample).any()
    ids = tok.encode(sample)
    decoded, ok = tok.decode_batch(ids)
    assert ok.all() and decoded.shape == sample.shape
    l2 = np.sqrt(((decoded - sample) ** 2).sum(axis=(1, 2)))
    assert l2.max() <= bound + 1e-9
    # Stronger: in the DCT domain every coefficient is within half a quantisation step.
    coeff_err = fft.dct(decoded, type=2, norm="ortho", axis=1) - fft.dct(sample, type=2, norm="ortho", axis=1)
    assert np.abs(coeff_err).max() <= 0.5 / SCALE + 1e-9
    # ... and the error is really quantisation-sized, not zero by accident of the test data.
    assert np.abs(decoded - sample).max() > 1e-3


def test_single_chunk_decode_matches_batch_and_layout(tok, chunks):
    x = chunks[7]
    ids = tok.encode(x)
    assert isinstance(ids, list) and all(isinstance(i, int) for i in ids)
    assert all(0 <= i < tok.vocab_size for i in ids)
    out, ok = tok.decode(ids)
    assert ok and out.shape == (H, D)
    assert np.allclose(out, tok.decode_batch([ids])[0][0])
    # Frequency-major flattening: the first D codes are the D dimensions' DC coefficients.
    codes = tok.coefficient_codes(x)[0]
    q = chunk_to_coefficients(x, SCALE)
    assert np.array_equal(codes[:D] + tok.min_token, q[0])
    assert np.array_equal(codes + tok.min_token, q.reshape(-1))


def test_ids_cover_vocab_and_single_characters_first(tok):
    assert tok.num_tokens <= tok.vocab_size == 512
    # The first alphabet_size ids are the single coefficient characters in order.
    for v in (0, tok.alphabet_size // 2, tok.alphabet_size - 1):
        assert list(tok._id_codes[v]) == [v]


def test_fit_is_deterministic(chunks, tok):
    again = FASTTokenizer.fit(chunks, vocab_size=512, scale=SCALE)
    assert again.encode(chunks[:50]) == tok.encode(chunks[:50])


# ---------------------------------------------------------------------------- compression
def test_compression_ratio_smooth_vs_noise(tok, chunks, record_property, capsys):
    held_out = smooth_chunks(300, seed=1)
    ratio_fit = tok.compression_ratio(chunks[:500])
    ratio_held = tok.compression_ratio(held_out)
    noise = np.random.default_rng(2).uniform(-0.3, 0.3, (100, H, D))
    ratio_noise = tok.compression_ratio(noise)
    record_property("compression_ratio_smooth", ratio_fit)
    with capsys.disabled():
        print(f"\nFAST H={H} D={D} scale={SCALE:g} vocab=512: compression ratio smooth {ratio_fit:.2f}, "
              f"held-out smooth {ratio_held:.2f}, white noise {ratio_noise:.2f}")
    assert ratio_fit > 1.5 and ratio_held > 1.5
    assert ratio_noise < ratio_held
    ids = tok.encode(chunks[:500])
    assert ratio_fit == pytest.approx(H * D / np.mean([len(s) for s in ids]))


def test_vocab_equal_to_alphabet_learns_no_merges(chunks):
    q = chunk_to_coefficients(chunks, SCALE)
    alphabet = int(q.max() - q.min() + 1)
    t = FASTTokenizer.fit(chunks, vocab_size=alphabet, scale=SCALE)
    assert t.num_tokens == alphabet
    assert t.compression_ratio(chunks[:20]) == pytest.approx(1.0)


# ---------------------------------------------------------------------------- fit / encode errors
def test_fit_errors_when_range_exceeds_vocab(chunks):
    with pytest.raises(ValueError, match=r"vocab_size=16.*(Lower the scale|raise)"):
        FASTTokenizer.fit(chunks, vocab_size=16, scale=SCALE)
    with pytest.raises(ValueError, match=r"\(N, H, D\)"):
        FASTTokenizer.fit(chunks[0], vocab_size=512)
    bad = chunks[:10].copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        FASTTokenizer.fit(bad)
    with pytest.raises(ValueError, match="scale"):
        FASTTokenizer.fit(chunks[:10], scale=0.0)


def test_encode_shapes_and_clipping(tok, chunks):
    batch = tok.encode(chunks[:3])
    assert isinstance(batch, list) and len(batch) == 3 and all(isinstance(s, list) for s in batch)
    with pytest.raises(ValueError, match="shape"):
        tok.encode(chunks[0, :, :3])
    with pytest.raises(ValueError, match="NaN"):
        tok.encode(np.full((H, D), np.nan))
    big = np.full((H, D), 20.0)  # DC coefficient 20*4*10 = 800, far outside the fitted range
    assert tok.out_of_range(big).all()
    with pytest.raises(ValueError, match="outside the fitted range"):
        tok.encode(big, clip=False)
    out, ok = tok.decode(tok.encode(big))  # clipped, but still a valid sequence
    assert ok and out.shape == (H, D)
    assert np.all(out > 0.5)  # saturates at the largest fitted DC value, not zeros


# ---------------------------------------------------------------------------- invalid sequences
@pytest.fixture(scope="module")
def valid_ids(tok, chunks) -> list[int]:
    ids = tok.encode(chunks[3])
    assert len(ids) >= 2
    return ids


@pytest.mark.parametrize(
    "mutate, reason, message",
    [
        (lambda ids, t: ids[:-1], "wrong_length", "wrong number of coefficients"),
        (lambda ids, t: ids + ids[-1:], "wrong_length", "wrong number of coefficients"),
        (lambda ids, t: [], "wrong_length", "0 coefficients"),
        (lambda ids, t: ids[:1] + [t.vocab_size + 5] + ids[1:], "unknown_id", r"unknown token id \d+ at position 1"),
        (lambda ids, t: ids[:-1] + [-1], "unknown_id", "negative"),
        (lambda ids, t: ids[:1] + [1.5] + ids[1:], "not_integer", "not an integer"),
        (lambda ids, t: [ids], "not_a_sequence", "decode_batch"),
        (lambda ids, t: 7, "not_a_sequence", "1-D sequence"),
    ],
)
def test_invalid_sequences_raise_or_fall_back(tok, valid_ids, mutate, reason, message):
    bad = mutate(list(valid_ids), tok)
    with pytest.raises(FASTDecodeError, match=message) as e:
        tok.decode(bad)  # default: raise
    assert e.value.reason == reason
    assert tok.validate(bad) is not None and tok.validate(valid_ids) is None

    hold = np.linspace(-0.5, 0.5, D)
    out, ok = tok.decode(bad, on_error="hold", fallback=hold)
    assert not ok and np.array_equal(out, np.tile(hold, (H, 1)))
    prev_chunk = np.random.default_rng(0).normal(size=(5, D))
    out, ok = tok.decode(bad, on_error="hold", fallback=prev_chunk)  # the last row is held
    assert not ok and np.array_equal(out, np.tile(prev_chunk[-1], (H, 1)))
    out, ok = tok.decode(bad, on_error="zeros")
    assert not ok and out.shape == (H, D) and not out.any()


def test_unlearned_id_below_vocab_size_is_unknown(chunks):
    small = FASTTokenizer.fit(chunks[:3], vocab_size=4000, scale=SCALE)  # too little data for 4000 merges
    assert small.num_tokens < small.vocab_size
    ids = small.encode(chunks[0])
    with pytest.raises(FASTDecodeError, match="not learned"):
        small.decode(ids[:-1] + [small.num_tokens])


def test_valid_sequences_report_ok_and_args_are_checked(tok, valid_ids, chunks):
    out, ok = tok.decode(valid_ids, on_error="hold", fallback=np.zeros(D))
    assert ok and not np.allclose(out, 0.0)
    out2, ok2 = tok.decode(np.asarray(valid_ids))  # numpy arrays (and torch tensors) are accepted
    assert ok2 and np.array_equal(out, out2)
    with pytest.raises(ValueError, match="needs fallback"):
        tok.decode(valid_ids, on_error="hold")  # even on a valid sequence: the misuse shows up at once
    with pytest.raises(ValueError, match="fallback must have shape"):
        tok.decode(valid_ids, on_error="hold", fallback=np.zeros(D + 1))
    with pytest.raises(ValueError, match="on_error"):
        tok.decode(valid_ids, on_error="ignore")


def test_decode_batch_mixed(tok, chunks, valid_ids):
    seqs = [valid_ids, valid_ids[:-1], tok.encode(chunks[4])]
    with pytest.raises(FASTDecodeError):
        tok.decode_batch(seqs)
    last = np.arange(3 * D, dtype=float).reshape(3, D)
    out, ok = tok.decode_batch(seqs, on_error="hold", fallback=last)
    assert ok.tolist() == [True, False, True]
    assert np.array_equal(out[1], np.tile(last[1], (H, 1)))
    assert np.allclose(out[0], tok.decode(valid_ids)[0])


# ---------------------------------------------------------------------------- save / load
def test_save_load_identical(tok, chunks, tmp_path):
    tok.save(tmp_path / "fast")
    cfg = json.loads((tmp_path / "fast" / "fast_config.json").read_text())
    assert {k: cfg[k] for k in ("scale", "min_token", "action_horizon", "action_dim", "vocab_size")} == {
        "scale": SCALE, "min_token": tok.min_token, "action_horizon": H, "action_dim": D, "vocab_size": 512}
    assert (tmp_path / "fast" / "tokenizer.json").is_file()
    loaded = FASTTokenizer.load(tmp_path / "fast")
    assert loaded.config() == tok.config()
    sample = smooth_chunks(200, seed=5)
    assert loaded.encode(sample) == tok.encode(sample)
    ids = tok.encode(sample[:20])
    assert np.array_equal(loaded.decode_batch(ids)[0], tok.decode_batch(ids)[0])
    with pytest.raises(FileNotFoundError, match="not a saved FAST tokenizer"):
        FASTTokenizer.load(tmp_path / "missing")


# ---------------------------------------------------------------------------- CLI
def _write_dataset(root, episode_lengths=(30, 25, 41), dim=3, seed=0):
    """A tiny LeRobot-v3-shaped dataset: two parquet files, episodes split across them, stats.json."""
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    rng = np.random.default_rng(seed)
    acts, eps, frames = [], [], []
    for e, n in enumerate(episode_lengths):
        t = np.linspace(0, 1, n)[:, None]
        a = 3.0 + 2.0 * np.sin(2 * np.pi * (rng.uniform(0.3, 1.0, dim) * t + rng.uniform(0, 1, dim)))
        acts.append(a), eps.append(np.full(n, e)), frames.append(np.arange(n))
    act, ep, fr = np.concatenate(acts).astype(np.float32), np.concatenate(eps), np.concatenate(frames)
    split = episode_lengths[0] + 10  # episode 1 spans both files
    for i, sl in enumerate([slice(0, split), slice(split, None)]):
        table = pa.table({
            "action": pa.FixedSizeListArray.from_arrays(pa.array(act[sl].reshape(-1)), dim),
            "episode_index": pa.array(ep[sl], pa.int64()),
            "frame_index": pa.array(fr[sl], pa.int64()),
        })
        (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / "data" / "chunk-000" / f"file-{i:03d}.parquet")
    stats = {"action": {
        "mean": act.mean(0).tolist(), "std": act.std(0).tolist(),
        "q01": np.quantile(act, 0.01, axis=0).tolist(), "q99": np.quantile(act, 0.99, axis=0).tolist(),
        "min": act.min(0).tolist(), "max": act.max(0).tolist(), "count": [len(act)],
    }}
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "stats.json").write_text(json.dumps(stats))
    return act.astype(np.float64), ep, stats["action"]


def test_load_action_chunks_pads_within_episodes_and_normalizes(tmp_path):
    from contextvla.tokenizers.cli import load_action_chunks

    act, ep, st = _write_dataset(tmp_path)
    horizon = 8
    chunks = load_action_chunks(tmp_path, horizon)
    assert chunks.shape == (len(act), horizon, 3)  # one chunk per frame
    q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
    norm = 2 * (act - q01) / (q99 - q01 + 1e-6) - 1
    assert np.allclose(chunks[0], norm[:horizon])
    last0 = 29  # final frame of episode 0: every row repeats it (no leak into episode 1)
    assert np.allclose(chunks[last0], np.tile(norm[last0], (horizon, 1)))
    e1 = np.flatnonzero(ep == 1)
    assert np.allclose(chunks[e1[-3]], np.vstack([norm[e1[-3:]], np.tile(norm[e1[-1]], (horizon - 3, 1))]))
    ms = load_action_chunks(tmp_path, horizon, norm="mean_std")
    assert np.allclose(ms[0], ((act - np.asarray(st["mean"])) / (np.asarray(st["std"]) + 1e-6))[:horizon])
    assert load_action_chunks(tmp_path, horizon, max_chunks=10).shape == (10, horizon, 3)


def test_cli_normalization_matches_policy_normalizer(tmp_path):
    torch = pytest.importorskip("torch")
    from contextvla.normalize import Normalizer
    from contextvla.tokenizers.cli import normalize_actions

    act, _, st = _write_dataset(tmp_path)
    ref = Normalizer({"action": "quantile"}, {"action": st}).normalize("action", torch.as_tensor(act))
    assert np.allclose(normalize_actions(act, st, "quantile"), ref.numpy(), atol=1e-6)


def test_cli_fit_fast(tmp_path, capsys):
    from contextvla.cli import main

    _write_dataset(tmp_path / "ds")
    out = tmp_path / "tok"
    rc = main(["fit-fast", "--dataset", str(tmp_path / "ds"), "--action-horizon", "10", "--vocab-size", "256",
               "--scale", "10", "--out", str(out), "--max-chunks", "80"])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "compression ratio" in printed and "round trip" in printed
    report = json.loads((out / "fit_report.json").read_text())
    ev = report["evaluation"]
    assert report["fit_chunks"] == 80 and report["tokenizer"]["action_dim"] == 3
    assert ev["compression_ratio"] > 1.0 and ev["decode_failures"] == 0
    assert ev["round_trip"]["max_chunk_l2_error"] <= ev["round_trip"]["chunk_l2_error_bound"] + 1e-9
    tok = FASTTokenizer.load(out)
    assert (tok.action_horizon, tok.action_dim, tok.vocab_size) == (10, 3, 256)

    rc = main(["fit-fast", "--dataset", str(tmp_path / "nowhere"), "--action-horizon", "10", "--out", str(out)])
    assert rc == 1 and "no parquet files" in capsys.readouterr().err
    rc = main(["fit-fast", "--dataset", str(tmp_path / "ds"), "--action-horizon", "10", "--vocab-size", "4",
               "--out", str(tmp_path / "tok2")])
    assert rc == 1 and "vocab_size=4" in capsys.readouterr().err


@pytest.mark.parametrize("norm,style", [("quantile", "lerobot"), ("quantile", "openpi"), ("mean_std", "lerobot")])
def test_fit_fast_normalizes_exactly_as_the_policy(tmp_path, norm, style):
    """The chunks fit-fast fits on are, bit for bit, what the pi0-FAST head encodes: normalize.py in float32
    with the policy's normalization_style (the old CLI had its own float64 formulas and no style at all, so a
    ``lerobot``-style policy saw other numbers than its tokenizer was fitted on)."""
    torch = pytest.importorskip("torch")
    from contextvla import ContextVLAConfig, ContextVLAPolicy
    from contextvla.cli import main
    from contextvla.tokenizers.cli import load_action_chunks, read_actions

    act, _, st = _write_dataset(tmp_path / "ds")
    horizon = 8
    chunks = load_action_chunks(tmp_path / "ds", horizon, norm=norm, style=style)
    raw, episodes = read_actions(tmp_path / "ds")
    starts = np.flatnonzero(np.r_[True, np.diff(episodes) != 0])[:2]  # two chunks inside their episodes
    cfg = ContextVLAConfig.from_preset("tiny", action_horizon=horizon, n_action_steps=4, normalization_style=style,
                                       normalization={"observation.state": "identity", "action": norm})
    policy = ContextVLAPolicy(cfg, stats={"action": st})
    batch = {"action": torch.tensor(np.stack([raw[s: s + horizon] for s in starts]), dtype=torch.float32)}
    seen, _ = policy.prepare_actions(batch, len(starts))
    assert np.array_equal(chunks[starts], seen[..., :3].double().numpy())

    # the tokenizer records it; a policy normalizing otherwise refuses the tokenizer, naming the fix
    rc = main(["fit-fast", "--dataset", str(tmp_path / "ds"), "--action-horizon", str(horizon), "--vocab-size", "256",
               "--norm", norm, "--norm-style", style, "--out", str(tmp_path / "tok")])
    assert rc == 0
    assert FASTTokenizer.load(tmp_path / "tok").normalization == {"mode": norm, "style": style}
    assert json.loads((tmp_path / "tok" / "fit_report.json").read_text())["norm_style"] == style
    fast = cfg.replace(action_head="fast", fast_tokenizer=str(tmp_path / "tok"), max_text_len=64)
    ContextVLAPolicy(fast, stats={"action": st})  # the same normalization: accepted
    other = "openpi" if style == "lerobot" else "lerobot"
    with pytest.raises(ValueError, match=rf"fitted on actions normalized with '{norm}' \({style} style\), the policy "
                                         rf"normalizes them with '{norm}' \({other} style\).*--norm-style {other}"):
        ContextVLAPolicy(fast.replace(normalization_style=other), stats={"action": st})
    with pytest.raises(ValueError, match=r"--norm identity"):
        ContextVLAPolicy(fast.replace(normalization={"observation.state": "identity", "action": "identity"}))
