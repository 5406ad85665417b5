"""``LeRobotWriter``: write datasets in the LeRobot v3.0 layout, one whole episode at a time.

>>> w = LeRobotWriter(root, fps=20, features={
...     "observation.images.front": {"dtype": "video", "shape": [96, 96, 3]},
...     "observation.state": {"dtype": "float32", "shape": [4]},
...     "action": {"dtype": "float32", "shape": [3]}}, robot_type="sim", conventions={"gripper": "+1=close"})
>>> w.add_episode({"observation.images.front": frames_uint8, "observation.state": s, "action": a}, task="push")
>>> w.finalize()

Episodes are appended to shared files (many episodes per data parquet and per camera mp4; a new
file starts when one reaches ``data_files_size_in_mb`` / ``video_files_size_in_mb``). Frame
timestamps are exactly ``frame_index / fps``. Per-episode statistics go to ``meta/episodes``;
dataset statistics (one streaming pass, see :mod:`.stats`) to ``meta/stats.json``. Several
generator processes can produce episodes in parallel and hand them to one writer process; the
writer itself is serialized with a lock, so threads may share it too.
"""

from __future__ import annotations

import dataclasses
import shutil
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import format as fmt
from .stats import RunningStats, array_stats, histogram_stats, image_histogram, sample_frame_indices, to_jsonable
from .video import DEFAULT_CODEC, DEFAULT_GOP, DEFAULT_PIX_FMT, VideoFileWriter, probe

MB = 1024 * 1024


class LeRobotWriter:
    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        conventions: Mapping[str, Any] | Any | None = None,
        *,
        overwrite: bool = False,
        chunks_size: int = fmt.DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: int = fmt.DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: int = fmt.DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        video_codec: str = DEFAULT_CODEC,
        crf: int | None = None,
        gop: int = DEFAULT_GOP,
        preset: str | int | None = None,
        video_pix_fmt: str = DEFAULT_PIX_FMT,
        extra_metadata: Mapping[str, Any] | None = None,
    ):
        self.root = Path(root)
        if float(fps) != int(fps) or int(fps) <= 0:
            raise ValueError(f"fps must be a positive integer (LeRobot stores it as int), got {fps}")
        self.fps = int(fps)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise FileExistsError(f"{self.root} exists and is not empty (pass overwrite=True to replace it)")
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.features = self._check_features(features)
        self.video_keys = fmt.video_keys(self.features)
        self.numeric_keys = fmt.numeric_keys(self.features)
        self.all_features = {**self.features, **{k: dict(v) for k, v in fmt.DEFAULT_FEATURES.items()}}
        self.schema = fmt.data_schema(self.all_features)
        self.robot_type = robot_type
        self.conventions = _plain_dict(conventions)
        self.extra_metadata = dict(extra_metadata or {})
        self.chunks_size = int(chunks_size)
        self.data_limit = data_files_size_in_mb * MB
        self.video_limit = video_files_size_in_mb * MB
        self.data_files_size_in_mb, self.video_files_size_in_mb = data_files_size_in_mb, video_files_size_in_mb
        self._video_opts = dict(codec=video_codec, crf=crf, gop=gop, preset=preset, pix_fmt=video_pix_fmt)
        self._codec_name = "h264" if video_codec in ("libx264", "h264") else video_codec

        self._lock = threading.Lock()
        self._episodes: list[dict[str, Any]] = []
        self._tasks: dict[str, int] = {}
        self._total_frames = 0
        self._data_file = 0  # running file number (-> chunk/file index)
        self._data_writer: pq.ParquetWriter | None = None
        self._data_frames_in_file = 0
        self._video_file = {k: 0 for k in self.video_keys}
        self._video_writer: dict[str, VideoFileWriter | None] = {k: None for k in self.video_keys}
        self._stats = {k: RunningStats() for k in self.all_features if k in fmt.numeric_keys(self.all_features)}
        self._image_hist = {k: np.zeros((3, 256), dtype=np.int64) for k in self.video_keys}
        self._image_count = {k: 0 for k in self.video_keys}
        self._finalized = False

    # ------------------------------------------------------------------------------------------
    @staticmethod
    def _check_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for key, ft in features.items():
            if key in fmt.DEFAULT_FEATURES:
                raise ValueError(f"feature {key!r} is written by the writer itself; remove it from features")
            ft = dict(ft)
            dtype = ft.get("dtype")
            shape = [int(s) for s in ft.get("shape", [1])]
            if dtype == "video":
                if len(shape) != 3 or shape[2] != 3:
                    raise ValueError(f"video feature {key!r} needs shape [height, width, 3], got {shape}")
                if shape[0] % 2 or shape[1] % 2:
                    raise ValueError(f"video feature {key!r}: yuv420p needs even height and width, got {shape}")
                ft.setdefault("names", ["height", "width", "channels"])
            elif dtype == "image":
                raise ValueError(f"feature {key!r}: dtype 'image' (PNG in parquet) is not supported; use 'video'")
            else:
                fmt.arrow_type({"dtype": dtype, "shape": shape})  # raises for unsupported dtype/shape
                ft.setdefault("names", None)
            ft["shape"] = shape
            out[key] = ft
        if not out:
            raise ValueError("features is empty")
        return out

    # ------------------------------------------------------------------------------------------
    def add_episode(self, episode: Mapping[str, Any], task: str | Sequence[str] | None = None) -> int:
        """Write one whole episode; returns its episode index.

        ``episode`` maps every feature to its T values: video ``uint8 (T, H, W, 3)`` (float in
        [0, 1] is converted), numeric ``(T, n)`` or ``(T,)`` for shape-(1,) features. ``task`` is
        one string for the episode or one per frame (``episode["task"]`` also works).
        """
        with self._lock:
            if self._finalized:
                raise RuntimeError("the writer is finalized")
            return self._add_episode(episode, task)

    def _add_episode(self, episode: Mapping[str, Any], task: str | Sequence[str] | None) -> int:
        episode = dict(episode)
        if task is None:
            task = episode.pop("task", None)
        else:
            episode.pop("task", None)
        missing = sorted(set(self.features) - set(episode))
        extra = sorted(set(episode) - set(self.features))
        if missing or extra:
            raise ValueError(f"episode keys do not match the features: missing {missing}, unexpected {extra}")
        ep_index = len(self._episodes)
        lengths = {k: len(v) for k, v in episode.items()}
        length = next(iter(lengths.values()))
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode {ep_index}: features have different lengths {lengths}")
        if length < 1:
            raise ValueError(f"episode {ep_index} is empty")
        tasks = [task] * length if isinstance(task, str) else list(task) if task is not None else None
        if tasks is None or len(tasks) != length or not all(isinstance(t, str) for t in tasks):
            raise ValueError(f"episode {ep_index}: task must be a string or one string per frame ({length})")

        data = {k: self._check_values(k, episode[k], length, ep_index) for k in self.features}
        for t in tasks:
            self._tasks.setdefault(t, len(self._tasks))
        ep_tasks = list(dict.fromkeys(tasks))
        start = self._total_frames
        frame_index = np.arange(length, dtype=np.int64)
        data["timestamp"] = (frame_index / self.fps).astype(np.float32)
        data["frame_index"] = frame_index
        data["episode_index"] = np.full(length, ep_index, dtype=np.int64)
        data["index"] = np.arange(start, start + length, dtype=np.int64)
        data["task_index"] = np.array([self._tasks[t] for t in tasks], dtype=np.int64)

        record: dict[str, Any] = {"episode_index": ep_index, "tasks": ep_tasks, "length": length}
        record.update(self._write_data(data, length))
        record["dataset_from_index"], record["dataset_to_index"] = start, start + length
        for key in self.video_keys:
            record.update(self._write_video(key, data[key]))

        ep_stats: dict[str, dict[str, np.ndarray]] = {}
        for key in self.all_features:
            if key in self.video_keys:
                frames = data[key][sample_frame_indices(length)]
                hist = image_histogram(frames)
                self._image_hist[key] += hist
                self._image_count[key] += len(frames)
                ep_stats[key] = histogram_stats(hist, len(frames))
            elif key in self._stats:
                values = data[key].reshape(length, -1)
                self._stats[key].update(values)
                ep_stats[key] = array_stats(values)
        for key, st in to_jsonable(ep_stats).items():
            for name, v in st.items():
                record[f"stats/{key}/{name}"] = v
        self._episodes.append(record)
        self._total_frames += length
        return ep_index

    def _check_values(self, key: str, values: Any, length: int, ep_index: int) -> np.ndarray:
        ft = self.features[key]
        arr = np.asarray(values)
        if ft["dtype"] == "video":
            h, w, c = ft["shape"]
            if arr.shape != (length, h, w, c):
                raise ValueError(f"episode {ep_index}: {key!r} has shape {arr.shape}, "
                                 f"expected ({length}, {h}, {w}, {c})")
            if arr.dtype != np.uint8:
                if not np.issubdtype(arr.dtype, np.floating):
                    raise ValueError(f"episode {ep_index}: {key!r} must be uint8 or float in [0, 1], got {arr.dtype}")
                arr = np.clip(np.rint(arr * 255.0), 0, 255).astype(np.uint8)
            return arr
        shape = tuple(ft["shape"])
        if shape == (1,) and arr.shape == (length,):
            arr = arr.reshape(length, 1)
        if arr.shape != (length, *shape):
            raise ValueError(f"episode {ep_index}: {key!r} has shape {arr.shape}, expected ({length}, {shape[0]})")
        dtype = np.dtype(ft["dtype"])
        if np.issubdtype(dtype, np.floating) and not np.isfinite(arr.astype(np.float64)).all():
            bad = np.argwhere(~np.isfinite(arr.astype(np.float64)))[0]
            raise ValueError(f"episode {ep_index}: {key!r} has NaN/inf at frame {int(bad[0])}")
        return arr.astype(dtype, copy=False)

    def _write_data(self, data: Mapping[str, np.ndarray], length: int) -> dict[str, int]:
        columns = []
        for name in self.schema.names:
            typ = self.schema.field(name).type
            values = np.ascontiguousarray(data[name])
            if pa.types.is_fixed_size_list(typ):
                flat = pa.array(values.reshape(-1), type=typ.value_type)
                columns.append(pa.FixedSizeListArray.from_arrays(flat, typ.list_size))
            else:
                columns.append(pa.array(values.reshape(-1), type=typ))
        table = pa.Table.from_arrays(columns, schema=self.schema)
        if self._data_writer is not None and self._data_frames_in_file > 0:
            path = self._data_writer_path
            size = path.stat().st_size if path.exists() else 0
            per_frame = size / self._data_frames_in_file
            if size + per_frame * length >= self.data_limit:
                self._data_writer.close()
                self._data_writer = None
                self._data_file += 1
        chunk, file = fmt.chunk_file(self._data_file, self.chunks_size)
        if self._data_writer is None:
            self._data_writer_path = self.root / fmt.data_path({}, chunk, file)
            self._data_writer_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(self._data_writer_path, self.schema, compression="snappy",
                                                 use_dictionary=True)
            self._data_frames_in_file = 0
        self._data_writer.write_table(table)  # one row group per episode
        self._data_frames_in_file += length
        return {"data/chunk_index": chunk, "data/file_index": file}

    def _write_video(self, key: str, frames: np.ndarray) -> dict[str, Any]:
        writer = self._video_writer[key]
        if writer is not None and writer.num_frames > 0:
            size = writer.size_bytes()
            if size + size / writer.num_frames * len(frames) >= self.video_limit:
                writer.close()
                writer = self._video_writer[key] = None
                self._video_file[key] += 1
        chunk, file = fmt.chunk_file(self._video_file[key], self.chunks_size)
        if writer is None:
            h, w, _ = self.features[key]["shape"]
            path = self.root / fmt.video_path({}, key, chunk, file)
            writer = self._video_writer[key] = VideoFileWriter(path, self.fps, h, w, **self._video_opts)
        start, end = writer.append(frames)
        return {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": start / self.fps,
            f"videos/{key}/to_timestamp": end / self.fps,
        }

    # ------------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def finalize(self) -> Path:
        """Close the files and write meta/info.json, meta/stats.json, meta/episodes/, meta/tasks.parquet."""
        with self._lock:
            if self._finalized:
                return self.root
            if self._data_writer is not None:
                self._data_writer.close()
                self._data_writer = None
            for writer in self._video_writer.values():
                if writer is not None:
                    writer.close()
            self._write_episodes()
            self._write_tasks()
            stats = self.stats()
            fmt.write_json(to_jsonable(stats), self.root / fmt.STATS_PATH)
            fmt.write_json(self._info(), self.root / fmt.INFO_PATH)
            self._finalized = True
            return self.root

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Dataset statistics of everything written so far."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for key in self.all_features:
            if key in self.video_keys and self._image_count[key]:
                out[key] = histogram_stats(self._image_hist[key], self._image_count[key])
            elif key in self._stats and self._stats[key].count:
                out[key] = self._stats[key].result()
        return out

    def _write_episodes(self) -> None:
        if not self._episodes:
            return
        # split the episode table into files of at most data_files_size_in_mb
        table = pa.Table.from_pylist(self._episodes)
        per_row = max(1, table.nbytes // max(1, table.num_rows))
        rows_per_file = max(1, int(self.data_limit // per_row))
        for f, lo in enumerate(range(0, table.num_rows, rows_per_file)):
            chunk, file = fmt.chunk_file(f, self.chunks_size)
            part = table.slice(lo, rows_per_file)
            n = part.num_rows
            part = part.append_column("meta/episodes/chunk_index", pa.array([chunk] * n, pa.int64()))
            part = part.append_column("meta/episodes/file_index", pa.array([file] * n, pa.int64()))
            path = self.root / fmt.EPISODES_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(part, path, compression="snappy")

    def _write_tasks(self) -> None:
        names = sorted(self._tasks, key=self._tasks.get)
        schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())]).with_metadata(
            {b"pandas": fmt.pandas_index_metadata("task", "unicode", [("task_index", "int64")])})
        table = pa.Table.from_arrays([pa.array([self._tasks[n] for n in names], pa.int64()),
                                      pa.array(names, pa.string())], schema=schema)
        path = self.root / fmt.TASKS_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)

    def _info(self) -> dict[str, Any]:
        features = {k: dict(v) for k, v in self.all_features.items()}
        for key in self.video_keys:
            h, w, _ = features[key]["shape"]
            first = self.root / fmt.video_path({}, key, 0, 0)
            if first.exists():
                p = probe(first)
                features[key]["info"] = fmt.video_feature_info(p["height"], p["width"], p["fps"], p["codec"],
                                                               p["pix_fmt"])
            else:
                features[key]["info"] = fmt.video_feature_info(h, w, self.fps, self._codec_name,
                                                               self._video_opts["pix_fmt"])
        info = fmt.new_info(self.fps, features, self.robot_type, self.chunks_size, self.data_files_size_in_mb,
                            self.video_files_size_in_mb)
        info["total_episodes"] = len(self._episodes)
        info["total_frames"] = self._total_frames
        info["total_tasks"] = len(self._tasks)
        info["splits"] = {"train": f"0:{len(self._episodes)}"}
        from .. import __version__

        extra: dict[str, Any] = {"writer": f"contextvla {__version__}", "conventions": self.conventions}
        extra.update(self.extra_metadata)
        extra["files"] = fmt.file_checksums(self.root)  # size + sha256 per data / video file (`dataset verify`)
        info[fmt.EXTRA_KEY] = extra
        return info

    def __enter__(self) -> LeRobotWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.finalize()
        else:  # leave what was written, but close the open files
            if self._data_writer is not None:
                self._data_writer.close()
            for writer in self._video_writer.values():
                if writer is not None:
                    writer.close()


def _plain_dict(conventions: Any) -> dict[str, Any]:
    if conventions is None:
        return {}
    if dataclasses.is_dataclass(conventions):
        conventions = dataclasses.asdict(conventions)
    return {k: v for k, v in dict(conventions).items() if v is not None}
