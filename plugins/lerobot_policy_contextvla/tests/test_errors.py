"""Wrong inputs through LeRobot's path get contextvla's own error (the same message), plus what a
LeRobot user should change."""

from __future__ import annotations

import pytest
from conftest import collate, lerobot_dataset, make, plugin_config
from test_policy import core_twin


def errors(policy, core, pre, batch):
    """(the plugin's message, contextvla's message) for the same raw batch."""
    ours = dict(batch)
    if ours["observation.state"].ndim == 3:
        ours["observation.state"] = ours["observation.state"][:, -1]
    with pytest.raises(ValueError) as theirs:
        policy.forward(pre(dict(batch)))
    with pytest.raises(ValueError) as mine:
        core(ours)
    return str(theirs.value), str(mine.value)


@pytest.fixture(scope="module")
def setup(dataset_dir):
    cfg = plugin_config()
    policy, pre, _ = make(cfg, dataset_dir)
    core = core_twin(policy, lerobot_dataset(dataset_dir).meta.stats)
    return cfg, policy, pre, core


def test_missing_camera(dataset_dir, setup):
    cfg, policy, pre, core = setup
    batch = collate([lerobot_dataset(dataset_dir, cfg)[i] for i in (0, 9)])
    del batch["observation.images.wrist"], batch["observation.images.wrist_is_pad"]
    plugin, ours = errors(policy, core, pre, batch)
    assert ours.startswith("batch is missing 'observation.images.wrist' (policy cameras ['front', 'wrist']")
    assert plugin.startswith(ours) and "--rename_map" in plugin


def test_wrong_window_length(dataset_dir, setup):
    cfg, policy, pre, core = setup
    other = plugin_config(num_frames=3)  # a dataset built for another window
    assert other.observation_delta_indices == [-4, -2, 0] != cfg.observation_delta_indices
    batch = collate([lerobot_dataset(dataset_dir, other)[i] for i in (0, 9)])
    plugin, ours = errors(policy, core, pre, batch)
    assert ours == "observation.images.front: expected shape (B, T, C, H, W) = (2, 4, 3, 32, 32), got (2, 3, 3, 32, 32)" \
        " (image_resize='pad' fits other sizes)"
    assert plugin.startswith(ours) and "holds 3 frames, the policy reads 4" in plugin and "[-6, -4, -2, 0]" in plugin


def test_dataset_without_history_frames(dataset_dir, setup):
    _, policy, pre, core = setup
    batch = collate([lerobot_dataset(dataset_dir)[i] for i in (0, 9)])  # no delta_timestamps: single frames
    assert batch["observation.images.front"].shape == (2, 3, 32, 32) and "observation.images.front_is_pad" not in batch
    plugin, ours = errors(policy, core, pre, batch)
    assert ours.startswith("observation.images.front: expected shape (B, T, C, H, W) = (2, 4, 3, 32, 32), got (2, 3, 32, 32)")
    assert plugin.startswith(ours) and "needs the history window" in plugin and "delta_timestamps" in plugin


def test_wrong_image_size_at_make_policy(dataset_dir):
    with pytest.raises(ValueError, match=r"observation.images.front: the dataset's images are \(3, 32, 32\) \(C, H, W\), "
                                         r"the policy takes \(64, 64\); set --policy.image_size=\[32,32\]"):
        make(plugin_config(image_size=[64, 64]), dataset_dir)


def test_select_action_needs_one_frame(dataset_dir, setup):
    cfg, policy, pre, core = setup
    item = lerobot_dataset(dataset_dir, cfg)[5]
    obs = {k: item[k][None] for k in ("observation.images.front", "observation.images.wrist")}
    obs.update({"observation.state": item["observation.state"][-1][None], "task": item["task"]})
    policy.eval().reset()
    with pytest.raises(ValueError, match=r"observation.images.front: expected one frame per sample \(B, C, H, W\)"):
        policy.select_action(pre(obs))
