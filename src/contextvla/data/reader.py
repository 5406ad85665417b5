"""Reading LeRobot v3.0 datasets: metadata (:class:`DatasetMeta`) and frame access (:class:`LeRobotDataset`).

``root_or_repo`` is a local directory or a Hugging Face hub dataset id (``owner/name``); a hub id is
downloaded with ``huggingface_hub.snapshot_download`` (revision tag ``v3.0`` when it exists).

:class:`LeRobotDataset` follows LeRobot's ``delta_timestamps`` semantics: for a key with offsets
``d``, frame ``t`` gets rows ``clamp(t + d, episode_start, episode_end - 1)`` and a
``<key>_is_pad`` mask that is True where ``t + d`` fell outside the episode. Video keys are
decoded once per key per item (one seek, then forward), see :mod:`.video`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from . import format as fmt
from .indexing import clamp_window
from .video import decode_frames

_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def resolve_root(root_or_repo: str | Path, revision: str | None = None,
                 allow_patterns: Sequence[str] | None = None) -> Path:
    """A local dataset directory for ``root_or_repo`` (downloading a hub dataset when needed)."""
    path = Path(root_or_repo).expanduser()
    if path.exists() or not _REPO_ID.match(str(root_or_repo)) or str(root_or_repo).startswith((".", "/", "~")):
        if not path.exists():
            raise FileNotFoundError(f"dataset path does not exist: {path}")
        return path
    return _download(str(root_or_repo), revision, allow_patterns)


def _download(repo_id: str, revision: str | None, allow_patterns: Sequence[str] | None) -> Path:
    try:
        from huggingface_hub import snapshot_download
        from huggingface_hub.errors import RevisionNotFoundError
    except ImportError as e:  # pragma: no cover - huggingface_hub comes with transformers
        raise FileNotFoundError(f"{repo_id!r} is not a local path and huggingface_hub is not installed") from e
    patterns = list(allow_patterns) if allow_patterns is not None else None
    revisions = [revision] if revision is not None else [fmt.CODEBASE_VERSION, None]
    last: Exception | None = None
    for rev in revisions:
        try:
            return Path(snapshot_download(repo_id, repo_type="dataset", revision=rev, allow_patterns=patterns))
        except RevisionNotFoundError as e:  # no v3.0 tag: fall back to the default branch
            last = e
        except Exception as e:
            raise FileNotFoundError(
                f"{repo_id!r} is not a local path and could not be downloaded from the hub: {e}") from e
    raise FileNotFoundError(f"hub dataset {repo_id!r} has no revision {revisions}: {last}")


def _read_parquet_dir(directory: Path, columns: Sequence[str] | None = None,
                      paths: Sequence[Path] | None = None) -> pa.Table:
    paths = sorted(directory.glob("chunk-*/file-*.parquet")) if paths is None else sorted(paths)
    if not paths:
        raise FileNotFoundError(f"no parquet files in {directory} (expected chunk-NNN/file-NNN.parquet)")
    tables = [pq.read_table(p, columns=list(columns) if columns is not None else None, memory_map=True)
              for p in paths]
    return pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]


def column_to_numpy(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """A parquet column as numpy: scalars -> (N,), fixed/variable lists of numbers -> (N, n)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    typ = col.type
    if pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ) or pa.types.is_large_list(typ):
        n = len(col)
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(n, -1) if n else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False)


class DatasetMeta:
    """``meta/`` of a LeRobot v3.0 dataset: info, episodes, tasks, stats, conventions."""

    def __init__(self, root_or_repo: str | Path, revision: str | None = None):
        self.root = resolve_root(root_or_repo, revision, allow_patterns=["meta/*"])
        self.repo_id = None if Path(root_or_repo).expanduser().exists() else str(root_or_repo)
        self.info = fmt.load_info(self.root)
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        self.fps = int(self.info["fps"])
        episodes_dir = self.root / fmt.EPISODES_DIR
        if not episodes_dir.is_dir():
            raise FileNotFoundError(f"{self.root}: {fmt.EPISODES_DIR}/ is missing")
        table = _read_parquet_dir(episodes_dir)
        cols = [c for c in table.column_names if not c.startswith("stats/")]
        self.episodes: dict[str, Any] = {}
        for c in cols:
            col = table.column(c)
            self.episodes[c] = col.to_pylist() if c == "tasks" else column_to_numpy(col)
        order = np.argsort(self.episodes["episode_index"], kind="stable")
        self.episodes = {k: ([v[i] for i in order] if isinstance(v, list) else v[order])
                         for k, v in self.episodes.items()}
        self._episode_table = table
        self.tasks = self._load_tasks()
        stats_path = self.root / fmt.STATS_PATH
        self.stats: dict[str, dict[str, list]] = json.loads(stats_path.read_text()) if stats_path.is_file() else {}

    def _load_tasks(self) -> list[str]:
        path = self.root / fmt.TASKS_PATH
        if not path.is_file():
            if self.info.get("total_tasks", 0):
                raise FileNotFoundError(f"{self.root}: {fmt.TASKS_PATH} is missing")
            return []
        table = pq.read_table(path)
        str_cols = [c for c in table.column_names if pa.types.is_string(table.schema.field(c).type)
                    or pa.types.is_large_string(table.schema.field(c).type)]
        if "task_index" not in table.column_names or not str_cols:
            raise fmt.DatasetFormatError(f"{path}: expected a task string column and a task_index column, "
                                         f"found {table.column_names}")
        col = "task" if "task" in str_cols else str_cols[0]
        index = table.column("task_index").to_pylist()
        names = table.column(col).to_pylist()
        tasks = [""] * (max(index) + 1 if index else 0)
        for i, name in zip(index, names):
            tasks[i] = name
        return tasks

    # ------------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.episodes["episode_index"])

    @property
    def num_frames(self) -> int:
        return int(self.info.get("total_frames", int(np.sum(self.episodes["length"]))))

    @property
    def video_keys(self) -> list[str]:
        return fmt.video_keys(self.features)

    @property
    def camera_keys(self) -> list[str]:
        """Video and image features."""
        return fmt.camera_keys(self.features)

    @property
    def cameras(self) -> list[str]:
        """Camera names (camera keys without the ``observation.images.`` prefix)."""
        return [fmt.camera_name(k) for k in self.camera_keys]

    @property
    def conventions(self) -> dict[str, Any]:
        return dict((self.info.get(fmt.EXTRA_KEY) or {}).get("conventions") or {})

    @property
    def robot_type(self) -> str | None:
        return self.info.get("robot_type")

    def camera_key(self, camera: str) -> str:
        """The dataset's feature key of a camera name (``front`` or ``observation.images.front``)."""
        for key in self.camera_keys:
            if camera in (key, fmt.camera_name(key)):
                return key
        raise ValueError(f"camera {camera!r} is not in the dataset {self.root}; available cameras: {self.cameras}")

    def feature(self, key: str) -> dict[str, Any]:
        if key not in self.features:
            raise ValueError(f"feature {key!r} is not in the dataset {self.root}; available features: "
                             f"{sorted(self.features)}")
        return self.features[key]

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(int(s) for s in self.feature(key)["shape"])

    def image_size(self, camera: str) -> tuple[int, int]:
        h, w = self.shape(self.camera_key(camera))[:2]
        return h, w

    def episode_stats(self, episode_index: int) -> dict[str, dict[str, list]]:
        """Per-episode statistics stored in ``meta/episodes`` (``stats/<feature>/<stat>`` columns)."""
        pos = np.nonzero(column_to_numpy(self._episode_table.column("episode_index")) == episode_index)[0]
        if not len(pos):
            raise IndexError(f"episode {episode_index} is not in the dataset ({self.num_episodes} episodes)")
        row = self._episode_table.slice(int(pos[0]), 1).to_pylist()[0]
        out: dict[str, dict[str, list]] = {}
        for name, value in row.items():
            if name.startswith("stats/"):
                key, _, stat = name[len("stats/"):].rpartition("/")
                out.setdefault(key, {})[stat] = value
        return out

    def video_file(self, video_key: str, episode_index: int) -> Path:
        ep = self.episode_row(episode_index)
        return self.root / fmt.video_path(self.info, video_key, int(ep[f"videos/{video_key}/chunk_index"]),
                                          int(ep[f"videos/{video_key}/file_index"]))

    def episode_row(self, episode_index: int) -> dict[str, Any]:
        i = int(episode_index)
        if not 0 <= i < self.num_episodes or int(self.episodes["episode_index"][i]) != i:
            pos = np.nonzero(self.episodes["episode_index"] == i)[0]
            if not len(pos):
                raise IndexError(f"episode {episode_index} is not in the dataset ({self.num_episodes} episodes)")
            i = int(pos[0])
        return {k: v[i] for k, v in self.episodes.items()}

    def __repr__(self) -> str:
        return (f"DatasetMeta(root={str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames}, "
                f"fps={self.fps}, cameras={self.cameras})")


class LeRobotDataset(Dataset):
    """Frame-indexed access to a LeRobot v3.0 dataset, with LeRobot's ``delta_indices`` windows.

    Args:
        root_or_repo: local directory or hub id.
        delta_indices: ``{key: [offsets in frames]}`` (e.g. ``{"action": [0, 1, 2]}``); keys absent
            are returned at the current frame only (video keys as (C, H, W), numbers as (n,)).
        delta_timestamps: the same in seconds (LeRobot's argument); converted with the dataset fps.
        keys: features to return (default: all); video keys are decoded only when listed.
        episodes: restrict to these episode indices.
        image_size: ``(h, w)`` to resize frames to while decoding (default: stored size).
        cache_frames: keep every decoded video frame in memory (uint8), one sequential decode
            per episode and camera on first use; later windows are array slices. For small
            datasets on CPU-bound machines, where decoding would cost as much as the training step
            (``frame_cache_bytes`` says how much memory the full cache takes, per process).
    """

    def __init__(self, root_or_repo: str | Path, *, delta_indices: Mapping[str, Sequence[int]] | None = None,
                 delta_timestamps: Mapping[str, Sequence[float]] | None = None, keys: Iterable[str] | None = None,
                 episodes: Sequence[int] | None = None, image_size: tuple[int, int] | None = None,
                 tolerance_s: float = 1e-4, revision: str | None = None, meta: DatasetMeta | None = None,
                 cache_frames: bool = False):
        self.meta = meta if meta is not None else DatasetMeta(root_or_repo, revision)
        self.cache_frames = bool(cache_frames)
        self._frame_cache: dict[tuple[str, int], np.ndarray] = {}
        self.root = self.meta.root
        self.fps = self.meta.fps
        self.tolerance_s = tolerance_s
        self.image_size = tuple(image_size) if image_size is not None else None
        supported = set(fmt.numeric_keys(self.meta.features)) | set(self.meta.camera_keys)
        self.keys = list(keys) if keys is not None else [k for k in self.meta.features if k in supported]
        for key in self.keys:
            if self.meta.feature(key).get("dtype") not in ("video", "image") and key not in supported:
                raise ValueError(f"feature {key!r} has dtype {self.meta.features[key].get('dtype')!r}, which "
                                 f"LeRobotDataset does not return (numeric, video and image features only)")
        self.delta_indices: dict[str, list[int]] = {k: [int(d) for d in v] for k, v in (delta_indices or {}).items()}
        for key, deltas in (delta_timestamps or {}).items():
            idx = [int(round(d * self.fps)) for d in deltas]
            off = [abs(d * self.fps - i) / self.fps for d, i in zip(deltas, idx)]
            if max(off, default=0) > tolerance_s:
                raise ValueError(f"delta_timestamps[{key!r}]={list(deltas)} are not multiples of 1/{self.fps} s")
            self.delta_indices[key] = idx
        for key in self.delta_indices:
            self.meta.feature(key)
            if key not in self.keys:
                self.keys.append(key)
        self.video_keys = [k for k in self.keys if k in self.meta.video_keys]
        if self.meta.repo_id is not None:  # hub dataset: fetch the data and the videos we need
            resolve_root(self.meta.repo_id, revision,
                         allow_patterns=["meta/*", "data/*", *[f"videos/{k}/*" for k in self.video_keys]])
        self._check_videos()
        self._load_data(episodes)

    def _check_videos(self) -> None:
        for key in self.video_keys:
            for col in ("chunk_index", "file_index", "from_timestamp"):
                if f"videos/{key}/{col}" not in self.meta.episodes:
                    raise fmt.DatasetFormatError(f"{self.root}: meta/episodes has no 'videos/{key}/{col}' column")

    def _load_data(self, episodes: Sequence[int] | None) -> None:
        meta = self.meta
        numeric = [k for k in self.keys if k not in meta.camera_keys]
        image_keys = [k for k in self.keys if meta.features[k].get("dtype") == "image"]
        needed = list(dict.fromkeys(numeric + ["index", "episode_index", "frame_index", "timestamp", "task_index"]))
        data_dir = self.root / fmt.DATA_DIR
        # a subset of episodes reads only its own files (a damaged file of a skipped episode is never opened)
        files = self._data_files(episodes) if episodes is not None else None
        try:
            table = _read_parquet_dir(data_dir, columns=needed, paths=files)
        except (pa.ArrowInvalid, KeyError) as e:
            raise fmt.DatasetFormatError(f"{data_dir}: could not read columns {needed}: {e}") from e
        index = column_to_numpy(table.column("index")).astype(np.int64)
        order = np.argsort(index, kind="stable")
        if not np.all(order == np.arange(len(order))):
            table = table.take(pa.array(order))
            index = index[order]
        self._index = index
        # writable copies (the arrow buffers are read-only); shared copy-on-write with forked workers
        self._columns = {k: np.array(column_to_numpy(table.column(k))) for k in needed}
        self._images = {}  # image (PNG-in-parquet) features: the encoded bytes per row
        if image_keys:
            images = _read_parquet_dir(data_dir, columns=["index", *image_keys], paths=files)
            images = images.take(pa.array(np.argsort(column_to_numpy(images.column("index")), kind="stable")))
            for k in image_keys:
                col = images.column(k).combine_chunks()
                self._images[k] = col.field("bytes") if pa.types.is_struct(col.type) else col
        ep_col = self._columns["episode_index"]
        # episode boundaries in row space, from meta/episodes (checked against the data)
        eps = meta.episodes
        starts = np.searchsorted(index, eps["dataset_from_index"].astype(np.int64))
        lengths = (eps["dataset_to_index"] - eps["dataset_from_index"]).astype(np.int64)
        self._ep_start = {int(e): int(s) for e, s in zip(eps["episode_index"], starts)}
        self._ep_end = {int(e): int(s + n) for e, s, n in zip(eps["episode_index"], starts, lengths)}
        self._ep_pos = {int(e): i for i, e in enumerate(eps["episode_index"])}
        selected = list(map(int, eps["episode_index"])) if episodes is None else [int(e) for e in episodes]
        rows = []
        for e in selected:
            if e not in self._ep_start:
                raise ValueError(f"episode {e} is not in the dataset ({meta.num_episodes} episodes)")
            s, t = self._ep_start[e], self._ep_end[e]
            if t > len(index) or not np.all(ep_col[s:t] == e) or (t > s and index[t - 1] - index[s] != t - s - 1):
                raise fmt.DatasetFormatError(f"{self.root}: rows of episode {e} in data/ do not match "
                                             f"meta/episodes (dataset_from_index/dataset_to_index)")
            rows.append(np.arange(s, t, dtype=np.int64))
        self.episodes = selected
        self._rows = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        self._video_from = {k: np.asarray(eps[f"videos/{k}/from_timestamp"], dtype=np.float64)
                            for k in self.video_keys}
        self._video_path: dict[tuple[str, int], Path] = {}
        for key in self.video_keys:
            for e in selected:
                path = meta.video_file(key, e)
                if not path.is_file():
                    raise FileNotFoundError(f"video file missing for {key!r}, episode {e}: {path}")
                self._video_path[key, e] = path

    def _data_files(self, episodes: Sequence[int]) -> list[Path] | None:
        """The data files holding ``episodes`` (None when meta/episodes does not say)."""
        eps = self.meta.episodes
        if "data/chunk_index" not in eps or "data/file_index" not in eps:
            return None
        want = {int(e) for e in episodes}
        files = {(int(c), int(f)) for e, c, f in zip(eps["episode_index"], eps["data/chunk_index"],
                                                    eps["data/file_index"]) if int(e) in want}
        return [self.root / fmt.data_path(self.meta.info, c, f) for c, f in sorted(files)] or None

    def sample_files(self, row: int) -> list[str]:
        """The files an item at data row ``row`` reads (its data file and its videos)."""
        ep = int(self._columns["episode_index"][row])
        out = []
        files = self._data_files([ep])
        if files:
            out.append(str(files[0]))
        out += [str(self._video_path[k, ep]) for k in self.video_keys if (k, ep) in self._video_path]
        return out

    # ------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._rows)

    def episode_bounds(self, episode_index: int) -> tuple[int, int]:
        """[start, end) rows of an episode."""
        return self._ep_start[int(episode_index)], self._ep_end[int(episode_index)]

    def window(self, row: int, deltas: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Rows for offsets ``deltas`` around ``row``, clamped to its episode, and the pad mask."""
        ep = int(self._columns["episode_index"][row])
        return clamp_window(row, deltas, *self.episode_bounds(ep))

    def decode(self, key: str, rows: np.ndarray) -> np.ndarray:
        """uint8 frames (N, H, W, 3) of camera ``key`` at data ``rows`` (all in one episode).

        Video: one seek, then decode forward. Image features: decode the PNG/JPEG bytes."""
        rows = np.asarray(rows, dtype=np.int64)
        if key in self._images:
            return self._decode_images(key, rows)
        ep = int(self._columns["episode_index"][rows[0]])
        if self.cache_frames:
            start, end = self.episode_bounds(ep)
            if rows.min() < start or rows.max() >= end:
                raise ValueError(f"rows {rows.tolist()} are not all in episode {ep} (rows {start}..{end - 1})")
            frames = self._frame_cache.get((key, ep))
            if frames is None:
                frames = self._decode_video(key, ep, np.arange(start, end))
                self._frame_cache[key, ep] = frames
            return frames[rows - start]
        return self._decode_video(key, ep, rows)

    def _decode_video(self, key: str, ep: int, rows: np.ndarray) -> np.ndarray:
        from_ts = self._video_from[key][self._ep_pos[ep]]
        ts = from_ts + self._columns["timestamp"][rows].astype(np.float64)
        path = self._video_path[key, ep]
        return decode_frames(path, ts, self.fps, tolerance_s=self.tolerance_s, size=self.image_size)

    @property
    def frame_cache_bytes(self) -> int:
        """Memory the full ``cache_frames`` cache takes (all selected episodes and cameras)."""
        total = 0
        for key in self.video_keys:
            h, w = self.image_size if self.image_size is not None else self.meta.shape(key)[:2]
            total += len(self._rows) * int(h) * int(w) * 3
        return total

    def _decode_images(self, key: str, rows: np.ndarray) -> np.ndarray:
        try:
            from PIL import Image
        except ImportError as e:  # pragma: no cover
            raise ImportError(f"feature {key!r} stores images in parquet; reading them needs pillow") from e
        import io

        out = {}
        for r in np.unique(rows):
            img = Image.open(io.BytesIO(self._images[key][int(r)].as_py())).convert("RGB")
            if self.image_size is not None:
                img = img.resize((self.image_size[1], self.image_size[0]), Image.BILINEAR)
            out[int(r)] = np.asarray(img)
        return np.stack([out[int(r)] for r in rows])

    def _value(self, key: str, rows: np.ndarray | int) -> torch.Tensor:
        arr = self._columns[key][rows]
        shape = tuple(self.meta.features[key].get("shape", (1,)))
        if shape != (1,) and np.ndim(rows) == 0:
            arr = np.asarray(arr).reshape(shape)
        return torch.as_tensor(np.array(arr))

    @staticmethod
    def frames_to_tensor(frames: np.ndarray) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> float32 (N, 3, H, W) in [0, 1]."""
        # numpy, single-threaded: torch's intra-op pool only adds contention for arrays this small
        out = np.empty((frames.shape[0], frames.shape[3], frames.shape[1], frames.shape[2]), dtype=np.float32)
        np.divide(frames.transpose(0, 3, 1, 2), np.float32(255.0), out=out, dtype=np.float32)
        return torch.from_numpy(out)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not -len(self) <= idx < len(self):
            raise IndexError(f"index {idx} out of range for a dataset of {len(self)} frames")
        row = int(self._rows[idx])
        item: dict[str, Any] = {}
        for key in self.keys:
            deltas = self.delta_indices.get(key)
            rows, pad = self.window(row, deltas) if deltas is not None else (np.array([row]), None)
            if key in self.meta.camera_keys:
                frames = self.frames_to_tensor(self.decode(key, rows))
                item[key] = frames if deltas is not None else frames[0]
            elif deltas is not None:
                item[key] = self._value(key, rows)
            else:
                item[key] = self._value(key, row)
            if pad is not None:
                item[f"{key}_is_pad"] = torch.from_numpy(pad)
        for key in ("index", "episode_index", "frame_index", "task_index"):
            item[key] = torch.tensor(int(self._columns[key][row]), dtype=torch.int64)
        item["timestamp"] = torch.tensor(float(self._columns["timestamp"][row]), dtype=torch.float32)
        item["task"] = self.meta.tasks[int(self._columns["task_index"][row])]
        return item


def worker_count() -> int:
    """A sensible default number of DataLoader workers on this machine."""
    return max(0, min(8, (os.cpu_count() or 1) - 1))
