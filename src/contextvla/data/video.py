"""MP4 video encode/decode with PyAV, the container LeRobot datasets store cameras in.

LeRobot's writer encodes AV1 by default (``libsvtav1``, yuv420p, a keyframe every 2 frames); other
tools and older datasets also use h264. Decoding takes whatever codec the mp4 holds (PyAV's FFmpeg
decoders: AV1 through libdav1d, h264, ...), so LeRobot's files are read as they are. Our writer
encodes h264 by default (``libx264``, crf 20, yuv420p, the same 2-frame GOP);
``LeRobotWriter(video_codec="libsvtav1")`` writes AV1 as LeRobot does (crf 30, SVT preset 12).

Encoding: :class:`VideoFileWriter` appends whole episodes to one open mp4 per camera; frame ``i``
of the file gets pts ``i`` in a ``1/fps`` time base, so an episode that starts at file frame ``s``
has ``from_timestamp = s / fps`` exactly, and its frame ``k`` is at ``(s + k) / fps``.

Decoding: :func:`decode_frames` serves one window per call with ONE seek: it seeks to the
keyframe at or before the first requested timestamp and decodes forward until the last one,
converting only the frames that were asked for. Containers stay open in a small per-process LRU
cache (re-opened after a fork, so DataLoader workers never share a demuxer).
:data:`COUNTERS` counts opens, seeks and decoded frames (used by the tests and the benchmark).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

DEFAULT_CODEC = "libx264"
DEFAULT_PIX_FMT = "yuv420p"
DEFAULT_GOP = 2  # keyframe every 2 frames, as LeRobot: a random window costs < 1 extra decoded frame
# quality / speed per encoder when the caller gives none: ours for h264; LeRobot's own for AV1
# (lerobot.configs.video.VideoEncoderConfig: crf 30, SVT-AV1 preset 12), so AV1 files match its writer's
CODEC_DEFAULTS: dict[str, dict[str, str]] = {"libx264": {"crf": "20", "preset": "veryfast"},
                                             "libsvtav1": {"crf": "30", "preset": "12"}}

COUNTERS = {"opens": 0, "seeks": 0, "decoded_frames": 0, "windows": 0}


def reset_counters() -> None:
    for k in COUNTERS:
        COUNTERS[k] = 0


class VideoFileWriter:
    """One mp4 file being written: frames are appended episode by episode."""

    def __init__(self, path: str | Path, fps: int, height: int, width: int, *, codec: str = DEFAULT_CODEC,
                 pix_fmt: str = DEFAULT_PIX_FMT, gop: int = DEFAULT_GOP, crf: int | None = None,
                 preset: str | int | None = None, threads: int | None = None):
        if height % 2 or width % 2:
            raise ValueError(f"{pix_fmt} video needs even image sizes; got {height}x{width} for {path}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.height, self.width = int(height), int(width)
        self.num_frames = 0
        options = {"g": str(gop), "bf": "0"}
        options.update(CODEC_DEFAULTS.get("libx264" if codec == "h264" else codec, {}))
        options.update({k: str(v) for k, v in (("crf", crf), ("preset", preset)) if v is not None})
        if threads is not None:
            options["threads"] = str(threads)
        self._container = av.open(str(self.path), mode="w")
        self._stream = self._container.add_stream(codec, rate=self.fps, options=options)
        self._stream.width, self._stream.height = self.width, self.height
        self._stream.pix_fmt = pix_fmt
        self._stream.time_base = Fraction(1, self.fps)
        self._time_base = Fraction(1, self.fps)

    def append(self, frames: np.ndarray) -> tuple[int, int]:
        """Encode uint8 frames (T, H, W, 3); returns the [start, end) frame range they got in the file."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[1:] != (self.height, self.width, 3) or frames.dtype != np.uint8:
            raise ValueError(f"expected uint8 frames (T, {self.height}, {self.width}, 3) for {self.path}, "
                             f"got {frames.dtype} {frames.shape}")
        start = self.num_frames
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.num_frames
            frame.time_base = self._time_base
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
            self.num_frames += 1
        return start, self.num_frames

    def size_bytes(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        if self._container is None:
            return
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        self._container = None


def probe(path: str | Path) -> dict:
    """Stream facts of an mp4 (what LeRobot records in a video feature's ``info``)."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        duration = float(s.duration * s.time_base) if s.duration is not None else float(c.duration / av.time_base)
        return {"height": s.height, "width": s.width, "codec": s.codec.canonical_name, "pix_fmt": s.pix_fmt,
                "fps": int(s.base_rate), "frames": s.frames, "duration": duration}


class _Decoder:
    def __init__(self, path: str):
        self.container = av.open(path)
        self.stream = self.container.streams.video[0]
        # single-threaded decoding and conversion: no FFmpeg thread pools, which would deadlock
        # in DataLoader workers forked from a process that already decoded (and batches of
        # small frames gain nothing from them; parallelism comes from the workers).
        self.stream.codec_context.thread_count = 1
        self.time_base = self.stream.time_base
        COUNTERS["opens"] += 1

    def close(self) -> None:
        self.container.close()


class _DecoderCache:
    """Per-process LRU of open containers."""

    def __init__(self, max_size: int = 16):
        self.max_size = max_size
        self._pid = os.getpid()
        self._items: OrderedDict[str, _Decoder] = OrderedDict()
        self._orphans: list[_Decoder] = []  # inherited through fork; kept alive, never touched

    def get(self, path: str) -> _Decoder:
        if os.getpid() != self._pid:  # forked: never reuse (nor close) the parent's demuxers
            self._orphans.extend(self._items.values())
            self._items = OrderedDict()
            self._pid = os.getpid()
        dec = self._items.pop(path, None)
        if dec is None:
            dec = _Decoder(path)
        self._items[path] = dec
        while len(self._items) > self.max_size:
            _, old = self._items.popitem(last=False)
            old.close()
        return dec

    def clear(self) -> None:
        for dec in self._items.values():
            dec.close()
        self._items.clear()


_CACHE = _DecoderCache()


def clear_cache() -> None:
    _CACHE.clear()


def decode_frames(path: str | Path, timestamps: Sequence[float], fps: int, tolerance_s: float = 1e-4,
                  size: tuple[int, int] | None = None, cache: bool = True) -> np.ndarray:
    """Frames of ``path`` at ``timestamps`` (seconds in the file), uint8 (N, H, W, 3), in query order.

    One seek (to the keyframe at or before ``min(timestamps)``), then decode forward to
    ``max(timestamps)``. Duplicate timestamps (padding) are decoded once. ``size=(h, w)``
    resizes while converting. Raises if a requested frame is missing or off by more than
    ``tolerance_s``.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"video file missing: {path}")
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.size == 0:
        raise ValueError("no timestamps requested")
    wanted = np.rint(ts * fps).astype(np.int64)  # frame numbers in the file
    if np.abs(wanted / fps - ts).max() > tolerance_s:
        raise ValueError(f"timestamps {ts.tolist()} are not on the {fps} fps frame grid of {path}")
    targets = np.unique(wanted)
    first, last = int(targets[0]), int(targets[-1])
    dec = _CACHE.get(path) if cache else _Decoder(path)
    try:
        out = _decode_range(dec, path, targets, first, last, fps, tolerance_s, size)
    except Exception:
        if cache:  # drop a decoder left in an unknown state
            _CACHE._items.pop(path, None)
        dec.close()
        raise
    if not cache:
        dec.close()
    COUNTERS["windows"] += 1
    return np.stack([out[int(w)] for w in wanted])


def _decode_range(dec: _Decoder, path: str, targets: np.ndarray, first: int, last: int, fps: int,
                  tolerance_s: float, size: tuple[int, int] | None) -> dict[int, np.ndarray]:
    stream, tb = dec.stream, dec.time_base
    target_set = set(int(t) for t in targets)
    dec.container.seek(int(round(first / fps / tb)), stream=stream, backward=True, any_frame=False)
    COUNTERS["seeks"] += 1
    kwargs = {"format": "rgb24", "threads": 1}
    if size is not None:
        kwargs.update(height=int(size[0]), width=int(size[1]))
    out: dict[int, np.ndarray] = {}
    tb_s = float(tb)
    for frame in dec.container.decode(stream):
        COUNTERS["decoded_frames"] += 1
        if frame.pts is None:
            continue
        t = frame.pts * tb_s
        n = int(round(t * fps))
        if n in target_set and abs(t - n / fps) <= tolerance_s:
            out[n] = frame.to_ndarray(**kwargs)
        if n >= last:
            break
    missing = sorted(target_set - set(out))
    if missing:
        raise ValueError(f"could not decode frames at {[m / fps for m in missing]} s from {path} "
                         f"(tolerance {tolerance_s} s); the file may be truncated or its timestamps off-grid")
    return out


def scan_frames(path: str | Path, fps: int) -> dict:
    """Decode every frame of ``path`` packet by packet, going on past errors (``dataset verify --deep``).

    Returns ``{"seen": frame numbers decoded, "corrupt": those FFmpeg flags as corrupt, "failed":
    {frame number: error} for packets that did not decode, "stopped": the demuxer's error or None}``;
    frame numbers are ``round(pts * fps)`` in the file."""
    seen: set[int] = set()
    corrupt: set[int] = set()
    failed: dict[int, str] = {}
    stopped = None
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.codec_context.thread_count = 1
        tb = float(stream.time_base)
        try:
            for packet in container.demux(stream):
                try:
                    decoded = packet.decode()
                except av.error.FFmpegError as e:
                    if packet.pts is not None:
                        failed[int(round(packet.pts * tb * fps))] = str(e)
                    continue
                for frame in decoded:
                    if frame.pts is not None:
                        n = int(round(frame.pts * tb * fps))
                        seen.add(n)
                        if frame.is_corrupt:
                            corrupt.add(n)
        except av.error.FFmpegError as e:  # the demuxer gave up: the frames after this one are missing
            stopped = str(e)
    return {"seen": seen, "corrupt": corrupt, "failed": failed, "stopped": stopped}
