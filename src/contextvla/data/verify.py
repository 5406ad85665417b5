"""``contextvla dataset verify``: every problem of a LeRobot v3.0 dataset, in one pass.

Nothing stops at the first problem: each check records what it finds (file, episode, frame, key,
what is wrong) and the next one runs. Two levels:

- **cheap** (the default, and what ``contextvla train`` runs before it builds the model):
  ``meta/info.json`` (version, fps, features), ``meta/episodes`` (columns; episode indices 0..N-1
  without gaps or duplicates; lengths, row ranges and video time ranges that agree), the totals in
  ``info.json`` against the files, ``meta/tasks.parquet``, every data parquet file (a column per
  feature with the declared dtype and width, NaN/inf values, each episode's rows: count,
  ``frame_index`` 0..L-1, contiguous ``index``, timestamps on the fps grid, task indices), and every
  video file (present, opens, frame size and fps as declared, long enough for its episodes, and the
  byte size our writer recorded). Reads the parquet files and each video's header, decodes nothing.
- **deep** (``--deep``): also decodes every frame of every video (frames missing, decode errors,
  frames FFmpeg flags as corrupt) and compares each file's sha256 with the one our writer recorded.

What cannot be detected: damaged video bytes that still decode. In a test with 8 random bytes
overwritten at 300 places of an h264 mp4, 72% gave a decode error or a frame FFmpeg flags as corrupt,
9% changed nothing visible, and 19% decoded without any error into wrong pixels. Only a checksum
catches those: datasets written by :class:`~contextvla.data.LeRobotWriter` record each file's size and
sha256 in ``info.json`` (``contextvla.files``), which the deep level checks; datasets written by other
tools (LeRobot's) have no checksum, and there such damage is invisible to any reader.

:func:`verify_dataset` returns a :class:`~.verify_report.Report`; ``report.errors`` decides the exit
code, ``report.bad_episodes()`` what ``dataset.skip_bad_episodes=true`` drops.
"""

from __future__ import annotations

import json
import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from . import format as fmt
from .reader import column_to_numpy
from .verify_report import Problem, Report, format_ranges
from .video import probe, scan_frames

TS_TOLERANCE_S = 1e-4  # the reader's default: a timestamp further off the fps grid is not decodable
_REHASH = " (changed on purpose? delete contextvla.files from meta/info.json)"
CORE_EPISODE_COLUMNS = ("episode_index", "length", "dataset_from_index", "dataset_to_index")
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")


class _Check:
    def __init__(self, root: Path, deep: bool, keys: Sequence[str] | None):
        self.root, self.deep = root, deep
        self.keys = set(keys) if keys is not None else None
        self.report = Report(str(root), "deep" if deep else "cheap")
        self.info: dict[str, Any] = {}
        self.fps = 0
        self.episodes: list[dict[str, Any]] = []  # meta/episodes rows, sorted by episode_index
        self.num_tasks: int | None = None

    def add(self, level: str, message: str, **where: Any) -> None:
        if where.get("file") is not None:
            where["file"] = self.rel(where["file"])
        if where.get("episodes") is not None:
            where["episodes"] = sorted(int(e) for e in where["episodes"])
        self.report.problems.append(Problem(level, message, **where))

    def rel(self, path: Path | str) -> str:
        p = Path(path)
        try:
            return str(p.relative_to(self.root))
        except ValueError:
            return str(p)

    def wanted(self, key: str) -> bool:
        return self.keys is None or key in self.keys or key in fmt.DEFAULT_FEATURES

    def recorded(self, path: Path) -> dict[str, Any] | None:
        files = (self.info.get(fmt.EXTRA_KEY) or {}).get("files") or {}
        return files.get(self.rel(path))

    # ------------------------------------------------------------------------------------------
    def run(self) -> Report:
        t0 = time.perf_counter()
        if self._info() and self._episode_table():
            self._tasks()
            self._data()
            self._videos()
            self._stats()
        self.report.episodes = len(self.episodes)
        self.report.frames = int(sum(int(e["length"]) for e in self.episodes))
        self.report.seconds = time.perf_counter() - t0
        return self.report

    def _info(self) -> bool:
        try:
            self.info = fmt.load_info(self.root)
        except (FileNotFoundError, fmt.DatasetFormatError) as e:
            self.add("error", str(e), file=self.root / fmt.INFO_PATH)
            return False
        path = self.root / fmt.INFO_PATH
        fps = self.info.get("fps")
        if not isinstance(fps, (int, float)) or fps <= 0 or float(fps) != int(fps):
            self.add("error", f"fps must be a positive integer, got {fps!r}", file=path)
            return False
        self.fps = int(fps)
        features = self.info.get("features")
        if not isinstance(features, dict) or not features:
            self.add("error", f"'features' must be a non-empty mapping, got {type(features).__name__}", file=path)
            return False
        for key, ft in features.items():
            dtype = ft.get("dtype") if isinstance(ft, dict) else None
            shape = ft.get("shape") if isinstance(ft, dict) else None
            if dtype not in (*fmt.NUMERIC_DTYPES, "video", "image", "string"):
                self.add("error", f"unsupported dtype {dtype!r}", file=path, key=key)
            elif not isinstance(shape, list) or not all(isinstance(s, int) and s > 0 for s in shape):
                self.add("error", f"shape must be a list of positive ints, got {shape!r}", file=path, key=key)
            elif dtype == "video" and (len(shape) != 3 or shape[2] != 3):
                self.add("error", f"a video feature's shape is [height, width, 3], got {shape}", file=path, key=key)
        return True

    def _episode_table(self) -> bool:
        d = self.root / fmt.EPISODES_DIR
        paths = sorted(d.glob("chunk-*/file-*.parquet"))
        if not paths:
            self.add("error", f"no episode metadata ({fmt.EPISODES_DIR}/chunk-NNN/file-NNN.parquet)", file=d)
            return False
        need = list(CORE_EPISODE_COLUMNS) + ["data/chunk_index", "data/file_index"]
        need += [f"videos/{k}/{c}" for k in self.video_keys for c in VIDEO_COLUMNS]
        rows = []
        for p in paths:
            self.report.files_checked += 1
            try:
                names = pq.read_schema(p).names
                missing = [c for c in need if c not in names]
                if missing:
                    self.add("error", f"columns {missing} are missing", file=p)
                if any(c in missing for c in CORE_EPISODE_COLUMNS):
                    continue
                table = pq.read_table(p, columns=[c for c in need if c in names])
            except (OSError, pa.ArrowException) as e:
                self.add("error", f"unreadable episode metadata: {e}", file=p)
                continue
            for row in table.to_pylist():
                row["_file"] = p
                rows.append(row)
        if not rows:
            return False
        info_path = self.root / fmt.INFO_PATH
        count = Counter(int(r["episode_index"]) for r in rows)
        for e, n in sorted(count.items()):
            if n > 1:
                files = sorted({self.rel(r["_file"]) for r in rows if int(r["episode_index"]) == e})
                self.add("error", f"listed {n} times in meta/episodes ({', '.join(files)})", episodes=[e])
        seen = {r["episode_index"]: r for r in rows}
        self.episodes = [seen[e] for e in sorted(seen)]
        gaps = sorted(set(range(max(count) + 1)) - set(count))
        if gaps or min(count) < 0:
            self.add("error", f"episode indices are not 0..{len(count) - 1}: episode(s) {format_ranges(gaps)} "
                     "missing from meta/episodes (LeRobot's reader indexes episodes by position; re-index them)",
                     episodes=None)
        total = self.info.get("total_episodes")
        if total != len(self.episodes):
            self.add("error", f"total_episodes is {total}, meta/episodes lists {len(self.episodes)}", file=info_path)
        frames = sum(int(r["length"]) for r in self.episodes)
        if self.info.get("total_frames") != frames:
            self.add("error", f"total_frames is {self.info.get('total_frames')}, the episodes' lengths add up to "
                     f"{frames}", file=info_path)
        prev_end = 0
        for r in self.episodes:
            e, n, lo, hi = (int(r[c]) for c in CORE_EPISODE_COLUMNS)
            if n < 1 or hi - lo != n:
                self.add("error", f"length {n} but rows dataset_from_index={lo} .. dataset_to_index={hi}",
                         file=r["_file"], episodes=[e])
            elif lo != prev_end:
                self.add("error", f"rows start at {lo}, the previous episode ends at {prev_end} (episodes must "
                         "cover the dataset's rows in order)", file=r["_file"], episodes=[e])
            prev_end = hi
            for k in self.video_keys:
                a, b = r.get(f"videos/{k}/from_timestamp"), r.get(f"videos/{k}/to_timestamp")
                if a is not None and b is not None and abs((b - a) - n / self.fps) > 1e-3:
                    self.add("error", f"video time range {a:.4f}-{b:.4f} s is {b - a:.4f} s, the episode's {n} "
                             f"frames at {self.fps} fps take {n / self.fps:.4f} s", file=r["_file"], episodes=[e],
                             key=k)
        return True

    @property
    def video_keys(self) -> list[str]:
        return [k for k in fmt.video_keys(self.info.get("features", {})) if self.wanted(k)]

    def _tasks(self) -> None:
        path = self.root / fmt.TASKS_PATH
        if not path.is_file():
            self.add("error", "meta/tasks.parquet is missing", file=path)
            return
        self.report.files_checked += 1
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as e:
            self.add("error", f"unreadable: {e}", file=path)
            return
        if "task_index" not in table.column_names:
            self.add("error", f"no task_index column (columns: {table.column_names})", file=path)
            return
        idx = table.column("task_index").to_pylist()
        self.num_tasks = max(idx) + 1 if idx else 0
        if self.info.get("total_tasks") not in (None, len(idx)):
            self.add("error", f"total_tasks is {self.info.get('total_tasks')}, meta/tasks.parquet has {len(idx)}",
                     file=self.root / fmt.INFO_PATH)

    # ------------------------------------------------------------------------------------------
    # data/ parquet files
    # ------------------------------------------------------------------------------------------
    def _data(self) -> None:
        by_file: dict[Path, list[dict[str, Any]]] = defaultdict(list)
        for r in self.episodes:
            if r.get("data/chunk_index") is not None and r.get("data/file_index") is not None:
                p = self.root / fmt.data_path(self.info, int(r["data/chunk_index"]), int(r["data/file_index"]))
                by_file[p].append(r)
        on_disk = set((self.root / fmt.DATA_DIR).glob("chunk-*/file-*.parquet"))
        for p in sorted(on_disk - set(by_file)):
            self.add("warning", "data file not referenced by meta/episodes (ignored by readers)", file=p)
        features = dict(fmt.DEFAULT_FEATURES)
        features.update({k: ft for k, ft in self.info["features"].items()
                         if ft.get("dtype") in fmt.NUMERIC_DTYPES and self.wanted(k)})
        for p in sorted(set(by_file) | on_disk):
            eps = by_file.get(p, [])
            ids = [int(r["episode_index"]) for r in eps]
            if not p.is_file():
                self.add("error", "data file is missing", file=p, episodes=ids)
                continue
            self.report.files_checked += 1
            self._checksum(p, ids)
            self._data_file(p, eps, ids, features)

    def _data_file(self, path: Path, eps: list[dict[str, Any]], ids: list[int], features: dict) -> None:
        try:
            schema = pq.read_schema(path)
        except (OSError, pa.ArrowException) as e:
            self.add("error", f"unreadable parquet file: {e}", file=path, episodes=ids)
            return
        good = []
        for key, ft in features.items():
            if key not in schema.names:
                self.add("error", f"column missing (info.json declares {ft['dtype']} {ft.get('shape')})",
                         file=path, episodes=ids, key=key)
                continue
            why = fmt.column_type_problem(schema.field(key).type, ft)
            if why:
                self.add("error", f"wrong dtype: {why}", file=path, episodes=ids, key=key)
            else:
                good.append(key)
        try:
            table = pq.read_table(path, columns=good)
        except (OSError, pa.ArrowException) as e:
            self.add("error", f"unreadable parquet data: {e}", file=path, episodes=ids)
            return
        cols: dict[str, np.ndarray] = {}
        for key in good:
            col = table.column(key)
            shape = features[key].get("shape", [1])
            if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
                lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
                if len(lengths) and not np.all(lengths == shape[0]):
                    self.add("error", f"rows hold {sorted(set(lengths.tolist()))[:5]} values, info.json declares "
                             f"shape {shape}", file=path, episodes=ids, key=key)
                    continue
            cols[key] = column_to_numpy(col)
        if "episode_index" not in cols:
            return
        ep_col = cols["episode_index"].astype(np.int64)
        known = {int(r["episode_index"]) for r in self.episodes}
        stray = sorted(set(np.unique(ep_col).tolist()) - known)
        if stray:
            self.add("error", f"rows of episode(s) {format_ranges(stray)} that meta/episodes does not list", file=path,
                     episodes=[])
        for r in eps:
            self._episode_rows(path, r, ep_col == int(r["episode_index"]), cols, features)

    def _episode_rows(self, path: Path, r: dict[str, Any], mask: np.ndarray, cols: dict[str, np.ndarray],
                      features: dict) -> None:
        e, n, lo = int(r["episode_index"]), int(r["length"]), int(r["dataset_from_index"])
        where = dict(file=path, episodes=[e])
        got = int(mask.sum())
        if got != n:
            self.add("error", f"{got} rows in this file, meta/episodes says length {n}", **where)
            return
        fi = cols.get("frame_index")
        frames = fi[mask].astype(np.int64) if fi is not None else np.arange(n)
        if fi is not None and not np.array_equal(frames, np.arange(n)):
            bad = int(np.argmax(frames != np.arange(n)))
            self.add("error", f"frame_index is not 0..{n - 1} in order (row {bad} has {frames[bad]})", frame=bad,
                     key="frame_index", **where)
        if "index" in cols:
            idx = cols["index"][mask].astype(np.int64)
            if not np.array_equal(idx, np.arange(lo, lo + n)):
                bad = int(np.argmax(idx != np.arange(lo, lo + n)))
                self.add("error", f"index is not {lo}..{lo + n - 1} (dataset_from_index..): frame {bad} has "
                         f"{idx[bad]}", frame=bad, key="index", **where)
        if "timestamp" in cols:
            off = np.abs(cols["timestamp"][mask].astype(np.float64) - np.arange(n) / self.fps)
            if off.max(initial=0) > TS_TOLERANCE_S:
                bad = int(np.argmax(off > TS_TOLERANCE_S))
                self.add("error", f"timestamp {cols['timestamp'][mask][bad]:.6f} s is not frame {bad} / {self.fps} fps "
                         f"(off by {off[bad]:.2g} s > {TS_TOLERANCE_S} s; video frames are looked up by it)",
                         frame=bad, key="timestamp", **where)
        if "task_index" in cols and self.num_tasks is not None:
            t = cols["task_index"][mask].astype(np.int64)
            if len(t) and (t.min() < 0 or t.max() >= self.num_tasks):
                bad = int(np.argmax((t < 0) | (t >= self.num_tasks)))
                self.add("error", f"task_index {t[bad]} is not in meta/tasks.parquet ({self.num_tasks} tasks)",
                         frame=bad, key="task_index", **where)
        for key, ft in features.items():
            if key not in cols or not ft["dtype"].startswith("float"):
                continue
            v = cols[key][mask].astype(np.float64).reshape(n, -1)
            bad_rows = np.flatnonzero(~np.isfinite(v).all(axis=1))
            if len(bad_rows):
                first = int(bad_rows[0])
                self.add("error", f"NaN/inf in {len(bad_rows)} of {n} rows (first at frame {int(frames[first])}: "
                         f"{np.round(v[first], 4).tolist()})", frame=int(frames[first]), key=key, **where)

    # ------------------------------------------------------------------------------------------
    # videos
    # ------------------------------------------------------------------------------------------
    def _videos(self) -> None:
        for key in self.video_keys:
            by_file: dict[Path, list[dict[str, Any]]] = defaultdict(list)
            for r in self.episodes:
                c, f = r.get(f"videos/{key}/chunk_index"), r.get(f"videos/{key}/file_index")
                if c is not None and f is not None:
                    by_file[self.root / fmt.video_path(self.info, key, int(c), int(f))].append(r)
            for path, eps in sorted(by_file.items()):
                self._video_file(key, path, eps)

    def _video_file(self, key: str, path: Path, eps: list[dict[str, Any]]) -> None:
        import av

        ids = [int(r["episode_index"]) for r in eps]
        where = dict(file=path, key=key)
        if not path.is_file():
            self.add("error", "video file is missing", episodes=ids, **where)
            return
        self.report.files_checked += 1
        self._checksum(path, ids, key)
        h, w = self.info["features"][key]["shape"][:2]
        try:
            facts = probe(path)
        except (av.error.FFmpegError, OSError, IndexError) as e:
            self.add("error", f"cannot open the video ({e}); a truncated mp4 lacks its index (moov atom)",
                     episodes=ids, **where)
            return
        if (facts["height"], facts["width"]) != (h, w):
            self.add("error", f"frames are {facts['height']}x{facts['width']}, info.json declares {h}x{w}",
                     episodes=ids, **where)
        if facts["fps"] and facts["fps"] != self.fps:
            self.add("error", f"the video runs at {facts['fps']} fps, info.json says {self.fps}", episodes=ids, **where)
        available = facts["frames"] / self.fps if facts["frames"] else facts["duration"]
        for r in eps:
            a = float(r[f"videos/{key}/from_timestamp"])
            end = a + int(r["length"]) / self.fps
            if end > available + 0.5 / self.fps:
                first = max(0, int(round((available - a) * self.fps)))
                self.add("error", f"the video holds {available:.3f} s, the episode needs {a:.3f}-{end:.3f} s "
                         f"(frames from {first} on are missing)", episodes=[int(r["episode_index"])], frame=first,
                         **where)
        if self.deep:
            self._decode_all(path, eps, where)

    def _decode_all(self, path: Path, eps: list[dict[str, Any]], where: dict) -> None:
        scan = scan_frames(path, self.fps)
        seen, corrupt, failed = scan["seen"], scan["corrupt"], scan["failed"]
        if scan["stopped"]:
            self.add("error", f"reading the file stopped: {scan['stopped']}",
                     episodes=[int(r["episode_index"]) for r in eps], **where)
        for r in eps:
            e, n = int(r["episode_index"]), int(r["length"])
            start = int(round(float(r[f"videos/{where['key']}/from_timestamp"]) * self.fps))
            frames = range(start, start + n)
            errs = [f - start for f in frames if f in failed]
            if errs:
                self.add("error", f"decode error at frame(s) {format_ranges(errs)}: {failed[errs[0] + start]}",
                         episodes=[e], frame=errs[0], **where)
            bad = [f - start for f in frames if f in corrupt]
            if bad:
                self.add("error", f"frame(s) {format_ranges(bad)} decoded with corrupt data (FFmpeg's corrupt flag; "
                         "the frames after them until the next keyframe may be wrong too)", episodes=[e], frame=bad[0],
                         **where)
            missing = [f - start for f in frames if f not in seen and f not in failed]
            if missing:
                self.add("error", f"frame(s) {format_ranges(missing)} could not be decoded (not in the stream)",
                         episodes=[e], frame=missing[0], **where)

    def _checksum(self, path: Path, ids: list[int], key: str | None = None) -> None:
        rec = self.recorded(path)
        if rec is None:
            return
        size = path.stat().st_size
        if rec.get("bytes") is not None and size != rec["bytes"]:
            self.add("error", f"{size} bytes, the writer recorded {rec['bytes']}: truncated or changed since it was "
                     f"written{_REHASH}", file=path, episodes=ids, key=key)
        elif self.deep and rec.get("sha256") and fmt.sha256_file(path) != rec["sha256"]:
            self.add("error", "sha256 differs from the one recorded when the file was written: its bytes changed "
                     f"(damaged video bytes can decode into wrong pixels without any decode error){_REHASH}",
                     file=path, episodes=ids, key=key)

    def _stats(self) -> None:
        path = self.root / fmt.STATS_PATH
        if not path.is_file():
            self.add("warning", "meta/stats.json is missing (train with dataset.compute_stats=true)", file=path)
            return
        try:
            stats = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            self.add("error", f"not valid JSON: {e}", file=path)
            return
        for key, entry in stats.items():
            if not self.wanted(key) or not isinstance(entry, dict):
                continue
            for name, value in entry.items():
                try:
                    finite = np.isfinite(np.asarray(value, dtype=np.float64)).all()
                except (TypeError, ValueError):
                    finite = False
                if not finite:
                    self.add("warning", f"statistic {name!r} is not finite (normalization would produce NaN)",
                             file=path, key=key)


def verify_dataset(root: str | Path, *, deep: bool = False, keys: Sequence[str] | None = None) -> Report:
    """Check a local dataset; ``keys``: only these features (plus the bookkeeping columns)."""
    return _Check(Path(root), deep, keys).run()
