"""Shared fixtures: a small built-in-task dataset written by ``contextvla generate``, and tiny policies.

The tests run in the LeRobot 0.6.1 side environment (``make lerobot``; ``make test-lerobot``).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

# Bitwise checks (a policy saved and reloaded predicts the same bytes) need MKL to compute the same way
# whatever the buffers' memory alignment: on AVX-512 CPUs its default kernels do not (a reloaded pi0 differed
# by 1e-6 with equal weights); conditional numerical reproducibility on the AVX2 path does. Read by MKL when
# it starts, so before torch is imported.
os.environ.setdefault("MKL_CBWR", "AVX2")

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
SIM_ENV = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYOPENGL_PLATFORM": os.environ.get("PYOPENGL_PLATFORM", "egl")}
os.environ.update(SIM_ENV)
torch.set_num_threads(1)

from lerobot.utils.import_utils import register_third_party_plugins  # noqa: E402

register_third_party_plugins()  # as every LeRobot command does: imports lerobot_policy_contextvla


def pytest_configure(config):
    # the plugin's pyproject.toml is this suite's rootdir config, so the main suite's markers are not seen here
    config.addinivalue_line("markers", "slow: runs LeRobot's commands (minutes); still run by make test-lerobot")


def generate(out: Path, task: str = "pick-place", episodes: int = 4, image_size: int = 32) -> Path:
    cmd = [sys.executable, "-m", "contextvla", "generate", "--task", task, "--episodes", str(episodes), "--out",
           str(out), "--workers", "1", "--image-size", str(image_size), "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    return out


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory) -> Path:
    """4 pick-place episodes (160 steps each, 20 fps, cameras front + wrist at 32 px, state 4, action 4)."""
    return generate(tmp_path_factory.mktemp("data") / "pick_place")


def plugin_config(**kw):
    from lerobot_policy_contextvla import ContextVLAConfig

    # the tiny preset with the pick-place instructions' length (bytes tokenizer) and a strided window
    return ContextVLAConfig(**{"preset": "tiny", "max_text_len": 96, "frame_stride": 2, "device": "cpu", **kw})


def lerobot_dataset(root: Path, cfg=None, **kw):
    """LeRobot's own dataset for ``cfg``'s windows (what lerobot-train builds), or plain frames (cfg None)."""
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps

    meta = LeRobotDatasetMetadata("local/" + root.name, root=root)
    dt = resolve_delta_timestamps(cfg, meta) if cfg is not None else None
    return LeRobotDataset("local/" + root.name, root=root, delta_timestamps=dt, **kw)


def make(cfg, root: Path):
    """(policy, preprocessor, postprocessor) as lerobot-train makes them for ``root``."""
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/" + root.name, root=root)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return policy, pre, post


def collate(items: list[dict]) -> dict:
    return torch.utils.data.default_collate(items)
