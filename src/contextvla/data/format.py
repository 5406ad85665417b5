"""The LeRobot v3.0 dataset layout: paths, constants, ``meta/info.json``, parquet schemas.

A v3.0 dataset directory looks like::

    meta/info.json                                   codebase_version, fps, features, totals, path templates
    meta/stats.json                                  {feature: {min, max, mean, std, count, q01, ..., q99}}
    meta/tasks.parquet                               one row per task: task (string, the pandas index), task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode (lengths, file locations, per-episode stats)
    data/chunk-000/file-000.parquet                  one row per frame; many episodes per file
    videos/<video_key>/chunk-000/file-000.mp4        one video stream per camera; many episodes per file,
                                                     episode e starts at ``videos/<key>/from_timestamp``

Everything LeRobot's reader relies on is reproduced here exactly (key names, dtypes, path
templates). We implement the format with pyarrow + PyAV instead of depending on ``lerobot``
(see ``shared/design/ml-stack.md``: no maintained reader installs beside torch 2.13 / transformers 5).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa

from ..io_keys import ACTION_KEY, IMAGE_PREFIX, STATE_KEY  # noqa: F401  (re-exported: the keys, defined once)

CODEBASE_VERSION = "v3.0"
SUPPORTED_VERSIONS = ("v3.0",)

DEFAULT_CHUNK_SIZE = 1000  # files per chunk directory
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
DATA_DIR = "data"
VIDEO_DIR = "videos"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
DATA_PATH = DATA_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = VIDEO_DIR + "/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"

# Columns every data file carries, appended after the user features (LeRobot's DEFAULT_FEATURES).
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# The key LeRobot does not read, under which we keep our own metadata (conventions, writer).
EXTRA_KEY = "contextvla"

NUMERIC_DTYPES = {
    "float32": pa.float32(),
    "float64": pa.float64(),
    "float16": pa.float16(),
    "int64": pa.int64(),
    "int32": pa.int32(),
    "int16": pa.int16(),
    "int8": pa.int8(),
    "uint8": pa.uint8(),
    "bool": pa.bool_(),
}


class DatasetFormatError(ValueError):
    """The dataset on disk is not a LeRobot v3.0 dataset we can read (or is inconsistent)."""


class SampleError(RuntimeError):
    """Loading one item failed; the message names the item, its episode and frame, and its files.

    Raised from a DataLoader worker it reaches the training process as the same type, with the
    message (the attributes are kept only in the process that raised it)."""

    def __init__(self, message: str, *, index: int | None = None, episode: int | None = None,
                 frame: int | None = None, files: list[str] | None = None):
        super().__init__(message)
        self.index, self.episode, self.frame, self.files = index, episode, frame, list(files or [])

    def __reduce__(self):  # picklable with its attributes (DataLoader workers, multiprocessing)
        return (_rebuild_sample_error, (str(self), self.index, self.episode, self.frame, self.files))


def _rebuild_sample_error(message, index, episode, frame, files) -> SampleError:
    return SampleError(message, index=index, episode=episode, frame=frame, files=files)


def chunk_file(index: int, chunks_size: int) -> tuple[int, int]:
    """(chunk_index, file_index) of the ``index``-th file of a kind (files fill chunks in order)."""
    return index // chunks_size, index % chunks_size


def data_path(info: Mapping[str, Any], chunk_index: int, file_index: int) -> str:
    return info.get("data_path", DATA_PATH).format(chunk_index=chunk_index, file_index=file_index)


def video_path(info: Mapping[str, Any], video_key: str, chunk_index: int, file_index: int) -> str:
    template = info.get("video_path") or VIDEO_PATH
    return template.format(video_key=video_key, chunk_index=chunk_index, file_index=file_index)


def video_keys(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    return [k for k, ft in features.items() if ft.get("dtype") == "video"]


def camera_keys(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Camera features: ``video`` (mp4) and ``image`` (PNG bytes inside the data parquet)."""
    return [k for k, ft in features.items() if ft.get("dtype") in ("video", "image")]


def numeric_keys(features: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Features stored as parquet columns that have statistics (everything but video/image/strings)."""
    return [k for k, ft in features.items() if ft.get("dtype") in NUMERIC_DTYPES]


def camera_name(video_key: str) -> str:
    """``observation.images.front`` -> ``front`` (other keys are returned unchanged)."""
    return video_key[len(IMAGE_PREFIX):] if video_key.startswith(IMAGE_PREFIX) else video_key


def arrow_type(feature: Mapping[str, Any]) -> pa.DataType:
    """The parquet column type LeRobot (via ``datasets``) uses for a non-video feature.

    shape (1,) -> a scalar ``Value``; shape (n,) -> a fixed-size list (``Sequence(length=n)``).
    """
    dtype = feature.get("dtype")
    if dtype not in NUMERIC_DTYPES:
        raise DatasetFormatError(f"feature dtype {dtype!r} is not supported in data files (supported: "
                                 f"{sorted(NUMERIC_DTYPES)} and 'video')")
    shape = tuple(feature.get("shape", (1,)))
    if shape == (1,):
        return NUMERIC_DTYPES[dtype]
    if len(shape) == 1:
        return pa.list_(NUMERIC_DTYPES[dtype], int(shape[0]))
    raise DatasetFormatError(f"feature shape {shape} is not supported (only (1,) and (n,) for non-video features)")


def data_schema(features: Mapping[str, Mapping[str, Any]]) -> pa.Schema:
    return pa.schema([(k, arrow_type(ft)) for k, ft in features.items() if ft.get("dtype") != "video"])


def video_feature_info(height: int, width: int, fps: int, codec: str = "h264", pix_fmt: str = "yuv420p") -> dict:
    """The ``info`` block LeRobot keeps per video feature (what its ``get_video_info`` probes)."""
    return {
        "video.height": int(height),
        "video.width": int(width),
        "video.codec": codec,
        "video.pix_fmt": pix_fmt,
        "video.is_depth_map": False,
        "video.fps": int(fps),
        "video.channels": 3,
        "has_audio": False,
    }


def new_info(
    fps: int,
    features: Mapping[str, Mapping[str, Any]],
    robot_type: str | None = None,
    chunks_size: int = DEFAULT_CHUNK_SIZE,
    data_files_size_in_mb: int = DEFAULT_DATA_FILE_SIZE_IN_MB,
    video_files_size_in_mb: int = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
) -> dict[str, Any]:
    """An ``info.json`` dict with zero totals, key order as LeRobot writes it."""
    has_video = bool(video_keys(features))
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": 0,
        "total_frames": 0,
        "total_tasks": 0,
        "chunks_size": int(chunks_size),
        "data_files_size_in_mb": int(data_files_size_in_mb),
        "video_files_size_in_mb": int(video_files_size_in_mb),
        "fps": int(fps),
        "splits": {},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if has_video else None,
        "features": {k: dict(v) for k, v in features.items()},
    }


def write_json(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=4, ensure_ascii=False) + "\n")
    tmp.replace(path)


def load_info(root: Path) -> dict[str, Any]:
    """Read and validate ``meta/info.json`` (clear errors for a missing file or an unsupported version)."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"dataset path does not exist: {root}")
    if not root.is_dir():
        raise FileNotFoundError(f"dataset path is not a directory: {root}")
    path = root / INFO_PATH
    if not path.is_file():
        raise FileNotFoundError(
            f"{root} is not a LeRobot dataset: {INFO_PATH} is missing "
            f"(expected the LeRobot {CODEBASE_VERSION} layout: meta/info.json, meta/episodes/, data/, videos/)"
        )
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetFormatError(f"{path} is not valid JSON: {e}") from e
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        hint = ""
        if isinstance(version, str) and version.startswith("v2"):
            hint = (" Convert it with LeRobot's converter "
                    "(python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=...).")
        raise DatasetFormatError(
            f"{path}: codebase_version {version!r} is not supported; supported versions: "
            f"{list(SUPPORTED_VERSIONS)}.{hint}"
        )
    for key in ("fps", "features"):
        if key not in info:
            raise DatasetFormatError(f"{path} has no {key!r} entry")
    return info


def pandas_index_metadata(index_name: str, index_type: str, columns: list[tuple[str, str]]) -> bytes:
    """The ``pandas`` schema metadata that makes ``pandas.read_parquet`` restore a named index.

    LeRobot writes ``meta/tasks.parquet`` with ``DataFrame.to_parquet`` (index = task string) and
    reads it back with ``pandas.read_parquet``; without this metadata the task strings would come
    back as an ordinary column. The layout follows Arrow's documented pandas metadata spec.
    ``columns``: (name, pandas_type) of the ordinary columns (numpy_type = pandas_type for numbers).
    """
    def col(name: str, pandas_type: str) -> dict:
        numpy_type = "object" if pandas_type == "unicode" else pandas_type
        return {"name": name, "field_name": name, "pandas_type": pandas_type, "numpy_type": numpy_type,
                "metadata": None}

    meta = {
        "index_columns": [index_name],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [col(n, t) for n, t in columns] + [col(index_name, index_type)],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return json.dumps(meta).encode()


def column_type_problem(actual: pa.DataType, feature: dict[str, Any]) -> str | None:
    """Why a parquet column type does not hold ``feature`` (None when it does)."""
    want = NUMERIC_DTYPES[feature["dtype"]]
    shape = list(feature.get("shape", [1]))
    declared = f"info.json declares {feature['dtype']} {shape}"
    if pa.types.is_fixed_size_list(actual) or pa.types.is_list(actual) or pa.types.is_large_list(actual):
        if actual.value_type != want:
            return f"{declared}, the column holds lists of {actual.value_type}"
        if pa.types.is_fixed_size_list(actual) and actual.list_size != shape[0]:
            return f"{declared}, the column holds lists of {actual.list_size}"
        return None
    if shape != [1]:
        return f"{declared}, the column holds scalars of {actual}"
    return None if actual == want else f"{declared}, the column holds {actual}"


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_checksums(root: str | Path) -> dict[str, dict[str, Any]]:
    """``{relative path: {"bytes", "sha256"}}`` of the data and video files (stored by the writer)."""
    root = Path(root)
    out = {}
    for p in sorted([*(root / DATA_DIR).glob("chunk-*/file-*.parquet"),
                     *(root / VIDEO_DIR).glob("*/chunk-*/file-*.mp4")]):
        out[str(p.relative_to(root))] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
    return out
