"""Multi-frame training samples: frame windows, action chunks and their padding masks.

For the frame at row ``t`` of an episode occupying rows ``[start, end)``:

- frames ``t-(T-1)s, ..., t-s, t`` (``T = num_frames``, ``s = frame_stride``), oldest first;
- the action chunk ``a[t : t+H]``;
- every index is clamped into ``[start, end - 1]`` and ``<key>_is_pad`` is True where it was
  outside, exactly as LeRobot's ``delta_timestamps`` do: the episode's first frame is repeated
  before its start, its last action after its end. Windows never cross into another episode.

Each camera window is decoded with one seek (:func:`.video.decode_frames`). Keys follow
``docs/CONTRACTS.md``; values are raw (normalization happens in the policy).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from . import format as fmt
from .indexing import chunk_deltas, clamp_window, frame_deltas  # noqa: F401  (re-exported)
from .reader import DatasetMeta, LeRobotDataset


class MultiFrameDataset(Dataset):
    """A torch Dataset of multi-frame windows over a LeRobot v3.0 dataset (local dir or hub id).

    Item keys (``docs/CONTRACTS.md``): ``observation.images.<camera>`` float32 (T, 3, H, W) in
    [0, 1] and ``observation.images.<camera>_is_pad`` bool (T,); ``observation.state`` float32
    (S,); ``action`` float32 (H, D) and ``action_is_pad`` bool (H,); ``task`` str; ``index``,
    ``episode_index``, ``frame_index`` int64; ``timestamp`` float32.

    Args:
        cameras: camera names (``front``) or video keys; default all cameras of the dataset.
        episodes: restrict to these episode indices (e.g. a train/validation split).
        image_size: ``(h, w)`` to resize to while decoding (default: the stored size).
        cache_frames: keep decoded frames in memory (see :class:`~.reader.LeRobotDataset`).
    """

    def __init__(self, root_or_repo: str | Path, num_frames: int, frame_stride: int = 1, action_horizon: int = 1,
                 cameras: Sequence[str] | None = None, *, state_key: str | None = fmt.STATE_KEY,
                 action_key: str = fmt.ACTION_KEY, episodes: Sequence[int] | None = None,
                 image_size: tuple[int, int] | None = None, tolerance_s: float = 1e-4,
                 revision: str | None = None, meta: DatasetMeta | None = None, cache_frames: bool = False):
        self.num_frames, self.frame_stride = int(num_frames), int(frame_stride)
        self.action_horizon = int(action_horizon)
        self._frame_deltas = frame_deltas(self.num_frames, self.frame_stride)
        self._chunk_deltas = chunk_deltas(self.action_horizon)
        meta = meta if meta is not None else DatasetMeta(root_or_repo, revision)
        self.meta = meta
        names = list(cameras) if cameras is not None else meta.cameras
        if not names:
            raise ValueError(f"the dataset {meta.root} has no cameras (video features)")
        self.camera_keys = [meta.camera_key(c) for c in names]  # raises naming the available cameras
        self.cameras = [fmt.camera_name(c) for c in names]
        self.state_key, self.action_key = state_key, action_key
        keys = [*self.camera_keys, action_key] + ([state_key] if state_key else [])
        self.base = LeRobotDataset(meta.root, keys=keys, episodes=episodes, image_size=image_size,
                                   tolerance_s=tolerance_s, revision=revision, meta=meta,
                                   cache_frames=cache_frames)
        self.episodes = self.base.episodes

    @classmethod
    def for_policy(cls, root_or_repo: str | Path, policy_config: Any, *, check: bool = True,
                   resize_images: bool = False, **kwargs: Any) -> MultiFrameDataset:
        """A dataset shaped for a policy config (cameras, frames, stride, horizon), checked with
        :func:`.compat.check_compatible` first. ``resize_images=True`` resizes frames to the
        policy's ``image_size`` instead of requiring the dataset to match it."""
        from .compat import as_policy_config, check_compatible

        cfg = as_policy_config(policy_config)
        meta = kwargs.pop("meta", None) or DatasetMeta(root_or_repo, kwargs.get("revision"))
        if check:
            check_compatible(meta, cfg, resize_images=resize_images)
        num_frames = getattr(cfg, "input_frames", cfg.num_frames)
        image_size = tuple(cfg.image_size) if resize_images else None
        return cls(meta.root, num_frames=num_frames, frame_stride=cfg.frame_stride,
                   action_horizon=cfg.action_horizon, cameras=list(cfg.cameras), image_size=image_size,
                   meta=meta, **kwargs)

    # ------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.base)

    @property
    def fps(self) -> int:
        return self.meta.fps

    @property
    def stats(self) -> dict[str, dict[str, list]]:
        return self.meta.stats

    def rows_for(self, idx: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The clamped rows and pad masks an item uses (for inspection and tests)."""
        row = int(self.base._rows[idx])
        start, end = self.base.episode_bounds(int(self.base._columns["episode_index"][row]))
        return {"frames": clamp_window(row, self._frame_deltas, start, end),
                "action": clamp_window(row, self._chunk_deltas, start, end)}

    def sample_info(self, idx: int) -> dict[str, Any]:
        """Where sample ``idx`` comes from: dataset ``index``, ``episode_index``, ``frame_index``, ``files``."""
        base = self.base
        row = int(base._rows[idx])
        cols = base._columns
        return {"sample": int(idx), "index": int(cols["index"][row]), "episode_index": int(cols["episode_index"][row]),
                "frame_index": int(cols["frame_index"][row]), "files": base.sample_files(row)}

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not -len(self) <= idx < len(self):
            raise IndexError(f"index {idx} out of range for a dataset of {len(self)} samples")
        try:
            return self._item(idx)
        except Exception as e:  # name the item: a failure in a DataLoader worker reaches the trainer with this text
            try:
                where = self.sample_info(idx)
            except Exception:  # pragma: no cover - the bookkeeping itself is broken
                raise e from None
            raise fmt.SampleError(
                f"loading sample {where['sample']} (episode {where['episode_index']}, frame {where['frame_index']}, "
                f"dataset index {where['index']}) failed: {type(e).__name__}: {e} "
                f"(files: {', '.join(where['files'])})",
                index=where["index"], episode=where["episode_index"], frame=where["frame_index"],
                files=where["files"]) from e

    def _item(self, idx: int) -> dict[str, Any]:
        base = self.base
        cols = base._columns
        row = int(base._rows[idx])
        ep = int(cols["episode_index"][row])
        start, end = base.episode_bounds(ep)
        item: dict[str, Any] = {}
        frame_rows, frame_pad = clamp_window(row, self._frame_deltas, start, end)
        pad = torch.from_numpy(frame_pad)
        for cam, key in zip(self.cameras, self.camera_keys):
            item[f"{fmt.IMAGE_PREFIX}{cam}"] = base.frames_to_tensor(base.decode(key, frame_rows))
            item[f"{fmt.IMAGE_PREFIX}{cam}_is_pad"] = pad.clone()
        if self.state_key:
            item[fmt.STATE_KEY] = torch.as_tensor(np.asarray(cols[self.state_key][row], dtype=np.float32)).reshape(-1)
        act_rows, act_pad = clamp_window(row, self._chunk_deltas, start, end)
        action = np.asarray(cols[self.action_key][act_rows], dtype=np.float32).reshape(len(act_rows), -1)
        item[fmt.ACTION_KEY] = torch.from_numpy(action)
        item[f"{fmt.ACTION_KEY}_is_pad"] = torch.from_numpy(act_pad)
        item["task"] = self.meta.tasks[int(cols["task_index"][row])]
        item["index"] = torch.tensor(int(cols["index"][row]), dtype=torch.int64)
        item["episode_index"] = torch.tensor(ep, dtype=torch.int64)
        item["frame_index"] = torch.tensor(int(cols["frame_index"][row]), dtype=torch.int64)
        item["timestamp"] = torch.tensor(float(cols["timestamp"][row]), dtype=torch.float32)
        return item

    def __repr__(self) -> str:
        return (f"MultiFrameDataset(root={str(self.meta.root)!r}, samples={len(self)}, cameras={self.cameras}, "
                f"num_frames={self.num_frames}, frame_stride={self.frame_stride}, "
                f"action_horizon={self.action_horizon})")
