"""Dataset/policy metadata checks and clear errors for bad datasets."""

import json
import shutil

import numpy as np
import pytest

from contextvla.config import ContextVLAConfig
from contextvla.data import (
    DatasetFormatError,
    DatasetMeta,
    LeRobotDataset,
    LeRobotWriter,
    MultiFrameDataset,
    check_compatible,
    compatibility_problems,
)
from contextvla.data.bench import loader_throughput

CONV = {"image_orientation": "upright", "gripper": "+1=close", "action_space": "ee_pos_abs"}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("compat") / "ds"
    rng = np.random.default_rng(0)
    features = {"observation.images.front": {"dtype": "video", "shape": [32, 32, 3]},
                "observation.images.wrist": {"dtype": "video", "shape": [32, 32, 3]},
                "observation.state": {"dtype": "float32", "shape": [4]},
                "action": {"dtype": "float32", "shape": [3]}}
    with LeRobotWriter(root, fps=10, features=features, conventions=CONV) as w:
        for _ in range(2):
            n = 12
            w.add_episode({"observation.images.front": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
                           "observation.images.wrist": rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8),
                           "observation.state": rng.normal(size=(n, 4)).astype(np.float32),
                           "action": rng.normal(size=(n, 3)).astype(np.float32)}, task="t")
    return root


def tiny(**overrides):
    return ContextVLAConfig.from_preset("tiny", **overrides)  # cameras front/wrist, 32x32, state 4, action 3


def test_compatible_policy_passes_and_builds_dataset(root):
    cfg = tiny(conventions=dict(CONV, fps=10))
    check_compatible(DatasetMeta(root), cfg)
    ds = MultiFrameDataset.for_policy(root, cfg)
    item = ds[5]
    assert item["observation.images.front"].shape == (cfg.num_frames, 3, 32, 32)
    assert item["action"].shape == (cfg.action_horizon, 3)
    assert ds.cameras == ["front", "wrist"]
    # a policy config as a plain dict works too
    check_compatible(root, cfg.to_dict())


@pytest.mark.parametrize("overrides,pattern", [
    (dict(cameras=["front", "top"]),
     r"cameras: policy camera 'top' is not in the dataset; dataset cameras: \['front', 'wrist'\]"),
    (dict(image_size=[64, 64], backbone=dict(vision=dict(patch_size=8))),
     r"image_size of 'observation.images.front': dataset \(32, 32\), policy \(64, 64\)"),
    (dict(state_dim=5), r"observation.state dim: dataset 4, policy state_dim=5"),
    (dict(action_dim=2), r"action dim: dataset 3, policy action_dim=2"),
    (dict(conventions=dict(fps=20)), r"fps: dataset 10, policy 20"),
    (dict(conventions=dict(gripper="+1=open")), r"conventions.gripper: dataset '\+1=close', policy '\+1=open'"),
    (dict(conventions=dict(image_orientation="rot180")),
     r"conventions.image_orientation: dataset 'upright', policy 'rot180'"),
    (dict(conventions=dict(action_space="ee_delta")),
     r"conventions.action_space: dataset 'ee_pos_abs', policy 'ee_delta'"),
    (dict(normalization={"observation.state": "quantile", "observation.velocity": "mean_std"}),
     r"normalization\['observation.velocity'\]='mean_std': the dataset has no stats for 'observation.velocity'"),
])
def test_incompatible_policy_errors_name_the_key(root, overrides, pattern):
    with pytest.raises(ValueError, match=pattern):
        check_compatible(root, tiny(**overrides))
    with pytest.raises(ValueError, match=pattern):
        MultiFrameDataset.for_policy(root, tiny(**overrides))


def test_fps_error_suggests_matching_stride(root):
    msg = " ".join(compatibility_problems(root, tiny(frame_stride=1, conventions=dict(fps=5))))
    assert "frame_stride=2 at 10 fps would match" in msg


def test_resize_images_skips_size_check(root):
    cfg = tiny(image_size=[16, 16])
    with pytest.raises(ValueError, match="image_size"):
        check_compatible(root, cfg)
    ds = MultiFrameDataset.for_policy(root, cfg, resize_images=True)
    assert ds[0]["observation.images.wrist"].shape[-2:] == (16, 16)


def test_missing_stats_entry(root, tmp_path):
    copy = tmp_path / "nostats"
    shutil.copytree(root, copy)
    stats = json.loads((copy / "meta/stats.json").read_text())
    del stats["action"]["q99"]
    (copy / "meta/stats.json").write_text(json.dumps(stats))
    with pytest.raises(ValueError,
                       match=r"normalization\['action'\]='quantile': dataset stats for 'action' lack \['q99'\]"):
        check_compatible(copy, tiny(normalization={"action": "quantile"}))
    check_compatible(copy, tiny(normalization={"action": "mean_std"}))


def test_bad_paths_and_files(root, tmp_path):
    with pytest.raises(FileNotFoundError, match="dataset path does not exist"):
        MultiFrameDataset(tmp_path / "nope", num_frames=2)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="meta/info.json is missing"):
        DatasetMeta(tmp_path / "empty")
    old = tmp_path / "old"
    shutil.copytree(root, old)
    info = json.loads((old / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (old / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetFormatError,
                       match=r"codebase_version 'v2.1' is not supported; supported versions: \['v3.0'\]"):
        DatasetMeta(old)
    novid = tmp_path / "novid"
    shutil.copytree(root, novid)
    (novid / "videos/observation.images.wrist/chunk-000/file-000.mp4").unlink()
    with pytest.raises(FileNotFoundError, match="video file missing for 'observation.images.wrist'"):
        MultiFrameDataset(novid, num_frames=2)
    MultiFrameDataset(novid, num_frames=2, cameras=["front"])  # the other camera is fine
    with pytest.raises(ValueError, match=r"feature 'observation.velocity' is not in the dataset"):
        LeRobotDataset(root, keys=["observation.velocity"])
    with pytest.raises(ValueError, match=r"feature 'observation.effort' is not in the dataset"):
        MultiFrameDataset(root, num_frames=2, state_key="observation.effort")


def test_loader_benchmark_returns_json_dict(root):
    res = loader_throughput(root, num_workers=0, batch_size=2, num_batches=2, warmup_batches=1, num_frames=8,
                            action_horizon=4)
    json.dumps(res)
    assert res["samples_per_s"] > 0 and res["cameras"] == ["front", "wrist"] and res["num_frames"] == 8
    assert res["seeks_per_window"] == 1.0
