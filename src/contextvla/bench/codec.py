"""``contextvla bench codec``: what a dataset's video codec does to the frames a policy trains on.

A policy is trained on frames decoded from the dataset's mp4 files and evaluated (or deployed) on
raw camera frames. At the small image sizes CPU-scale policies use (64 px), the difference is not
negligible, and it depends on the codec settings a dataset was written with: our writer's h264
(``libx264``, crf 20, yuv420p) or LeRobot's default AV1 (``libsvtav1``, crf 30, preset 12,
yuv420p), both with a keyframe every 2 frames. This benchmark renders expert episodes of built-in
tasks (raw frames, as the simulator gives them at evaluation), encodes every camera with each
setting through PyAV, decodes it, and reports per task, camera and setting: PSNR, mean / 99th
percentile / max absolute error (0-255), the error of the chroma alone (the 4:2:0 formats keep one
colour sample per 2x2 pixels) and the bytes per frame. JSON + a PNG (PSNR per setting, and one frame
raw / decoded, enlarged). Frames go through the dataset writer's ``VideoFileWriter`` and the data loader's
``decode_frames``, so what is measured is what training reads.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import av
import numpy as np

# name -> the dataset writer's video settings (``data.video.VideoFileWriter``: codec, pix_fmt, crf, preset;
# None: that codec's default in ``data.video.CODEC_DEFAULTS``, ours for h264 and LeRobot's for AV1)
SETTINGS: dict[str, dict[str, Any]] = {
    "h264-crf20-420 (our writer)": {"codec": "libx264", "pix_fmt": "yuv420p"},
    "av1-crf30-420 (LeRobot's writer)": {"codec": "libsvtav1", "pix_fmt": "yuv420p"},
    "h264-crf20-444": {"codec": "libx264", "pix_fmt": "yuv444p"},
    "h264-crf0-444 (lossless but RGB<->YUV)": {"codec": "libx264", "pix_fmt": "yuv444p", "crf": 0},
}


def roundtrip(frames: np.ndarray, fps: int = 20, **setting: Any) -> tuple[np.ndarray, int]:
    """(T, H, W, 3) uint8 -> the same frames written as a dataset's mp4 would be (``VideoFileWriter`` with
    ``setting``) and decoded by the data loader's decoder; and the file's bytes."""
    from ..data.video import VideoFileWriter, decode_frames

    codec = setting.get("codec", "libx264")
    if codec not in av.codecs_available:
        raise RuntimeError(f"this FFmpeg (PyAV {av.__version__}) has no {codec!r} encoder")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.mp4"
        writer = VideoFileWriter(path, fps, frames.shape[1], frames.shape[2], **setting)
        writer.append(frames)
        writer.close()
        decoded = decode_frames(path, [k / fps for k in range(len(frames))], fps, cache=False)
        return decoded, path.stat().st_size


def _chroma(x: np.ndarray) -> np.ndarray:
    """The (Cb, Cr) planes of RGB frames (BT.601, 0-255)."""
    x = x.astype(np.float64)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([-0.168736 * r - 0.331264 * g + 0.5 * b, 0.5 * r - 0.418688 * g - 0.081312 * b], axis=-1)


def fidelity(raw: np.ndarray, decoded: np.ndarray) -> dict[str, float]:
    err = np.abs(decoded.astype(np.int16) - raw.astype(np.int16))
    mse = float((err.astype(np.float64) ** 2).mean())
    return {"psnr_db": round(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)), 2), "mae": round(float(err.mean()), 3),
            "p99": float(np.percentile(err, 99)), "max": int(err.max()),
            "chroma_mae": round(float(np.abs(_chroma(decoded) - _chroma(raw)).mean()), 3)}


def run_codec(tasks: list[str], *, image_size: int = 64, episodes: int = 1, seed: int = 123,
              settings: list[str] | None = None) -> dict[str, Any]:
    from ..sim.generate import rollout_expert

    names = settings or list(SETTINGS)
    bad = [n for n in names if n not in SETTINGS]
    if bad:
        raise ValueError(f"unknown codec setting(s) {bad}; known: {list(SETTINGS)}")
    rows, example = [], None
    for task in tasks:
        eps = [rollout_expert(task, seed=seed + k, image_size=image_size)["episode"] for k in range(episodes)]
        cams = [k.split(".")[-1] for k in eps[0] if k.startswith("observation.images.")]
        for cam in cams:
            raw = np.concatenate([e[f"observation.images.{cam}"] for e in eps])
            for name in names:
                t = time.perf_counter()
                decoded, size = roundtrip(raw, **SETTINGS[name])
                rows.append({"task": task, "camera": cam, "setting": name, **SETTINGS[name],
                             "frames": int(len(raw)), **fidelity(raw, decoded),
                             "bytes_per_frame": round(size / len(raw), 1),
                             "ms_per_frame": round((time.perf_counter() - t) * 1e3 / len(raw), 2)})
                if example is None or (task, cam) == example["key"]:
                    mid = len(raw) // 2
                    example = example or {"key": (task, cam), "raw": raw[mid], "decoded": {}}
                    example["decoded"][name] = decoded[mid]
    return {"benchmark": "codec", "image_size": image_size, "episodes_per_task": episodes, "seed": seed,
            "pyav": av.__version__, "rows": rows, "_example": example}


def format_table(result: dict[str, Any]) -> str:
    lines = ["| task | camera | setting | PSNR (dB) | mean abs err | p99 | chroma mean abs err | bytes/frame |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['task']} | {r['camera']} | {r['setting']} | {r['psnr_db']:.1f} | {r['mae']:.2f} | "
                     f"{r['p99']:.0f} | {r['chroma_mae']:.2f} | {r['bytes_per_frame']:.0f} |")
    return "\n".join(lines)


def write_outputs(result: dict[str, Any], out: str | Path) -> tuple[Path, Path | None]:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = result.pop("_example", None)
    out.write_text(json.dumps(result, indent=1))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return out, None
    names = list(dict.fromkeys(r["setting"] for r in result["rows"]))
    keys = list(dict.fromkeys((r["task"], r["camera"]) for r in result["rows"]))
    fig = plt.figure(figsize=(11, 6.5))
    ax = fig.add_subplot(2, 1, 1)
    width = 0.8 / len(names)
    for i, n in enumerate(names):
        vals = [next(r["psnr_db"] for r in result["rows"] if (r["task"], r["camera"]) == k and r["setting"] == n)
                for k in keys]
        ax.bar(np.arange(len(keys)) + i * width, vals, width, label=n)
    ax.set_xticks(np.arange(len(keys)) + 0.4 - width / 2, [f"{t}\n{c}" for t, c in keys], fontsize=8)
    ax.set_ylabel("PSNR vs raw render (dB)")
    ax.set_title(f"{result['image_size']} px frames through each codec setting (higher is closer to what "
                 "the policy sees at evaluation)", fontsize=9)
    ax.set_ylim(0, 68)
    ax.legend(fontsize=7, loc="upper center", ncol=len(names))
    if example is not None:
        panels = [("raw render", example["raw"])] + list(example["decoded"].items())
        for j, (title, img) in enumerate(panels):
            a = fig.add_subplot(2, len(panels), len(panels) + j + 1)
            a.imshow(img, interpolation="nearest")
            a.set_title(title, fontsize=7)
            a.axis("off")
    fig.tight_layout()
    png = out.with_suffix(".png")
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return out, png


__all__ = ["SETTINGS", "fidelity", "format_table", "roundtrip", "run_codec", "write_outputs"]
