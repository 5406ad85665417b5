"""History the LeRobot way: LeRobot's dataset, built from the config's observation_delta_indices,
holds the same frames and pad flags as contextvla's MultiFrameDataset for the same sample (bitwise)."""

from __future__ import annotations

import torch
from conftest import lerobot_dataset, plugin_config

from contextvla.data import MultiFrameDataset


def test_delta_indices_are_the_history_window():
    cfg = plugin_config(num_frames=4, frame_stride=3, chunk_size=8)
    assert cfg.observation_delta_indices == [-9, -6, -3, 0]
    assert cfg.action_delta_indices == list(range(8))
    assert cfg.n_obs_steps == 4
    single = plugin_config(mode="single")
    assert single.observation_delta_indices is None and single.n_obs_steps == 1


def test_lerobot_batch_frames_equal_multiframe_dataset(dataset_dir):
    cfg = plugin_config(num_frames=4, frame_stride=2)
    theirs = lerobot_dataset(dataset_dir, cfg)
    core_cfg = cfg.base_core_config().replace(cameras=["front", "wrist"], state_dim=4, action_dim=4,
                                              max_state_dim=8, max_action_dim=8)
    ours = MultiFrameDataset.for_policy(dataset_dir, core_cfg)
    assert len(theirs) == len(ours) == 640
    # episode starts (padding), a window that just fits, mid-episode, the last frames (action padding), episode 2
    checked_pads = 0
    for idx in (0, 1, 5, 6, 7, 80, 158, 159, 160, 161, 400, 639):
        a, b = theirs[idx], ours[idx]
        for cam in ("front", "wrist"):
            key = f"observation.images.{cam}"
            assert a[key].shape == b[key].shape == (4, 3, 32, 32)
            assert a[key].dtype == b[key].dtype == torch.float32
            assert torch.equal(a[key], b[key]), (idx, key, float((a[key] - b[key]).abs().max()))
            assert torch.equal(a[key + "_is_pad"], b[key + "_is_pad"]), (idx, key)
            checked_pads += int(a[key + "_is_pad"].any())
        assert torch.equal(a["observation.state"][-1], b["observation.state"])  # LeRobot windows the state too
        assert torch.equal(a["action"], b["action"]) and torch.equal(a["action_is_pad"], b["action_is_pad"])
        assert a["task"] == b["task"]
        assert int(a["index"]) == int(b["index"]) and int(a["episode_index"]) == int(b["episode_index"])
    assert checked_pads >= 4  # the episode starts were among them
