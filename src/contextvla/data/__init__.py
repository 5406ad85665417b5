"""LeRobot v3.0 datasets: read, write, multi-frame windows, statistics, dataset/policy checks.

We implement the format with pyarrow + PyAV (no ``lerobot`` dependency); datasets written here
follow LeRobot's layout exactly so LeRobot's own reader opens them.
"""

from .compat import check_compatible, compatibility_problems
from .format import CODEBASE_VERSION, SUPPORTED_VERSIONS, DatasetFormatError, SampleError
from .indexing import chunk_deltas, clamp_window, frame_deltas
from .reader import DatasetMeta, LeRobotDataset, resolve_root
from .stats import RunningStats, compute_stats
from .verify import verify_dataset
from .verify_report import Report
from .windows import MultiFrameDataset
from .writer import LeRobotWriter

__all__ = [
    "CODEBASE_VERSION",
    "SUPPORTED_VERSIONS",
    "DatasetFormatError",
    "DatasetMeta",
    "LeRobotDataset",
    "LeRobotWriter",
    "MultiFrameDataset",
    "Report",
    "RunningStats",
    "SampleError",
    "check_compatible",
    "chunk_deltas",
    "clamp_window",
    "compatibility_problems",
    "compute_stats",
    "frame_deltas",
    "resolve_root",
    "verify_dataset",
]
