"""``contextvla bench codec``: raw frames through each video codec setting, measured against the raw render."""

from __future__ import annotations

import json
import tempfile

import av
import numpy as np
import pytest

from contextvla.bench import codec


def smooth_frames(t=6, size=32, seed=0):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    frames = [np.stack([(np.sin(6 * x + k) + 1) * 100, (np.cos(5 * y) + 1) * 90, np.full_like(x, 60.0 + k)], -1)
              for k in range(t)]
    frames = np.stack(frames) + rng.integers(0, 3, (t, size, size, 3))
    return np.clip(frames, 0, 255).astype(np.uint8)


def test_roundtrip_keeps_every_frame_and_lossy_settings_rank_below_lossless():
    raw = smooth_frames()
    got = {}
    for name in ("h264-crf20-420 (our writer)", "h264-crf0-444 (lossless but RGB<->YUV)"):
        decoded, size = codec.roundtrip(raw, **codec.SETTINGS[name])
        assert decoded.shape == raw.shape and decoded.dtype == np.uint8 and size > 0
        got[name] = codec.fidelity(raw, decoded)
    lossless, ours = got["h264-crf0-444 (lossless but RGB<->YUV)"], got["h264-crf20-420 (our writer)"]
    assert lossless["psnr_db"] > 45 and lossless["max"] <= 3
    assert ours["psnr_db"] < lossless["psnr_db"] and ours["chroma_mae"] > lossless["chroma_mae"]


def test_fidelity_of_identical_frames_is_exact():
    raw = smooth_frames(t=2)
    f = codec.fidelity(raw, raw.copy())
    assert f["mae"] == 0 and f["max"] == 0 and f["chroma_mae"] == 0 and f["psnr_db"] > 100


def test_unknown_setting_and_missing_encoder_are_named():
    with pytest.raises(ValueError, match="unknown codec setting"):
        codec.run_codec(["pick-place"], settings=["png"])
    with pytest.raises(RuntimeError, match="no 'no-such-codec' encoder"):
        codec.roundtrip(smooth_frames(t=2), codec="no-such-codec")


def test_bench_codec_on_a_built_in_task_writes_json_and_png(tmp_path):
    pytest.importorskip("mujoco")
    names = ["h264-crf20-420 (our writer)", "h264-crf0-444 (lossless but RGB<->YUV)"]
    result = codec.run_codec(["pick-place"], image_size=32, settings=names)
    out, png = codec.write_outputs(result, tmp_path / "codec.json")
    rows = json.loads(out.read_text())["rows"]
    assert {(r["camera"], r["setting"]) for r in rows} == {(c, n) for c in ("front", "wrist") for n in names}
    assert all(r["frames"] > 10 for r in rows)
    assert png is None or png.stat().st_size > 0
    assert "| pick-place |" in codec.format_table(result)


def test_writer_encodes_av1_with_lerobots_settings_not_the_encoders_defaults():
    """An AV1 dataset written here matches LeRobot's writer (lerobot.configs.video.VideoEncoderConfig: crf 30,
    SVT preset 12): by default, the bytes decode to what those explicit settings give, and SVT's own
    defaults (no crf / preset given to the encoder) give other frames."""
    raw = smooth_frames(t=6, size=32)
    default, _ = codec.roundtrip(raw, codec="libsvtav1")
    lerobot, _ = codec.roundtrip(raw, codec="libsvtav1", crf=30, preset=12)
    assert np.array_equal(default, lerobot)
    with tempfile.TemporaryDirectory() as tmp:  # SVT's own defaults, through PyAV directly
        out_path = f"{tmp}/svt.mp4"
        with av.open(out_path, "w") as out:
            stream = out.add_stream("libsvtav1", rate=20, options={"g": "2"})
            stream.height, stream.width, stream.pix_fmt = 32, 32, "yuv420p"
            for f in raw:
                out.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
            out.mux(stream.encode())
        with av.open(out_path) as inp:
            svt = np.stack([fr.to_ndarray(format="rgb24") for fr in inp.decode(video=0)])
    assert not np.array_equal(default, svt)
