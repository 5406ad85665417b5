"""mp4 writing for evaluation videos (PyAV, H.264 / yuv420p, playable everywhere).

:class:`VideoWriter` takes uint8 (H, W, 3) frames one at a time; :func:`write_mp4` writes a
whole list. Odd frame sizes are padded by one black row/column (yuv420p needs even sizes).
:func:`tile_cameras` puts several camera views of one observation side by side; :func:`view_frame`
makes the frame people watch: the cameras rendered at a watchable size (``env.render_view`` when
the env has it, else the observation upscaled), with the step and the task's progress written on it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..io_keys import IMAGE_PREFIX


def _even(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)))
    return frame


class VideoWriter:
    """Incremental mp4 writer: ``with VideoWriter(path, fps) as w: w.add(frame)``."""

    def __init__(self, path: str | Path, fps: float, codec: str = "libx264", crf: int = 23):
        import av  # PyAV; imported here so importing contextvla.eval does not load FFmpeg

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self._av = av
        self._container = av.open(str(self.path), mode="w")
        rate = Fraction(fps).limit_denominator(1000)
        try:
            self._stream = self._container.add_stream(codec, rate=rate)
            if codec == "libx264":
                self._stream.options = {"crf": str(crf), "preset": "veryfast"}
        except Exception:  # an FFmpeg build without libx264: fall back to MPEG-4 part 2
            self._stream = self._container.add_stream("mpeg4", rate=rate)
        self._stream.pix_fmt = "yuv420p"
        self._size: tuple[int, int] | None = None
        self.frames = 0

    def add(self, frame: np.ndarray) -> None:
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"VideoWriter: expected uint8 (H, W, 3) frames, got {frame.dtype} {frame.shape}")
        frame = _even(np.ascontiguousarray(frame))
        h, w = frame.shape[:2]
        if self._size is None:
            self._size = (h, w)
            self._stream.height, self._stream.width = h, w
        elif (h, w) != self._size:
            raise ValueError(f"VideoWriter: frame size changed from {self._size} to {(h, w)}")
        vf = self._av.VideoFrame.from_ndarray(frame, format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._container is None:
            return
        if self.frames:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        self._container = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_mp4(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> Path:
    """Write uint8 (H, W, 3) frames to an mp4 file; returns the path."""
    with VideoWriter(path, fps) as w:
        for f in frames:
            w.add(f)
    return Path(path)


def tile_cameras(obs: Mapping[str, np.ndarray], cameras: Sequence[str]) -> np.ndarray:
    """The given cameras' uint8 (H, W, 3) images of an env observation, side by side.

    Views of different heights are bottom-padded to the tallest one.
    """
    views = [np.asarray(obs[IMAGE_PREFIX + c]) for c in cameras]
    if len(views) == 1:
        return views[0]
    h = max(v.shape[0] for v in views)
    views = [np.pad(v, ((0, h - v.shape[0]), (0, 0), (0, 0))) if v.shape[0] < h else v for v in views]
    return np.concatenate(views, axis=1)


def read_mp4(path: str | Path) -> np.ndarray:
    """Decode an mp4 back to uint8 (T, H, W, 3) (used by tests and for quick inspection)."""
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def view_frame(env, obs: Mapping[str, np.ndarray], info: Mapping, cameras: Sequence[str], step: int,
               size: int | None) -> np.ndarray:
    """The video frame of one control step. ``size``: height of each camera view in pixels (None or 0:
    the observation as the policy sees it, no text). The policy's observation is never changed."""
    if not size:
        return tile_cameras(obs, cameras)
    if hasattr(env, "render_view"):
        views = [np.asarray(env.render_view(c, size)) for c in cameras]
    else:  # an env without a larger view: the observation, upscaled (nearest) to at least ``size``
        views = []
        for c in cameras:
            v = np.asarray(obs[IMAGE_PREFIX + c])
            k = max(1, -(-size // v.shape[0]))
            views.append(v.repeat(k, axis=0).repeat(k, axis=1))
    frame = tile_cameras({IMAGE_PREFIX + c: v for c, v in zip(cameras, views)}, cameras)
    progress = env.progress_text(dict(info)) if hasattr(env, "progress_text") else (
        f"partial {'yes' if info.get('partial_success') else 'no'}  success {'yes' if info.get('success') else 'no'}")
    return annotate(frame, [f"step {step}", progress])


def annotate(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """``lines`` written in a dark band above ``frame`` (uint8 (H, W, 3))."""
    from PIL import Image, ImageDraw, ImageFont

    h, w = frame.shape[:2]
    font_px = max(10, min(18, w // 40))
    try:
        font = ImageFont.load_default(size=font_px)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    band = (font_px + 4) * len(lines) + 4
    canvas = Image.new("RGB", (w, h + band), (20, 20, 20))
    canvas.paste(Image.fromarray(np.ascontiguousarray(frame)), (0, band))
    draw = ImageDraw.Draw(canvas)
    for i, line in enumerate(lines):
        draw.text((6, 3 + i * (font_px + 4)), line, fill=(240, 240, 240), font=font)
    return np.asarray(canvas)
