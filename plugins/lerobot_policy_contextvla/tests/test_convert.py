"""Weights both ways: a LeRobot-layout checkpoint converted for contextvla, and a contextvla
checkpoint converted for LeRobot's --policy.path, give identical actions for identical inputs and noise."""

from __future__ import annotations

import pytest
import torch
from conftest import collate, lerobot_dataset, make, plugin_config

from contextvla import ContextVLAConfig as CoreConfig
from contextvla import ContextVLAPolicy as CorePolicy
from lerobot_policy_contextvla.convert import InexactConversion, main, to_contextvla, to_lerobot

IDX = [0, 2, 161, 477]


def raw(ds):
    batch = collate([ds[i] for i in IDX])
    ours = dict(batch)
    ours["observation.state"] = batch["observation.state"][:, -1]
    return batch, ours


def save_lerobot(policy, pre, post, d):
    policy.save_pretrained(d)
    pre.save_pretrained(d)
    post.save_pretrained(d)
    return d


def lerobot_from(d):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(d)
    policy = get_policy_class(cfg.type).from_pretrained(d)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(d))
    return policy, pre, post


def test_lerobot_checkpoint_to_contextvla(dataset_dir, tmp_path):
    cfg = plugin_config()
    ds = lerobot_dataset(dataset_dir, cfg)
    policy, pre, post = make(cfg, dataset_dir)
    torch.manual_seed(3)
    with torch.no_grad():  # not the init values: every tensor matters
        for p in policy.parameters():
            p.add_(0.02 * torch.randn_like(p))
    src = save_lerobot(policy.eval(), pre, post, tmp_path / "lerobot")
    assert main(["to-contextvla", str(src), str(tmp_path / "cv")]) == 0
    core = CorePolicy.from_pretrained(tmp_path / "cv").eval()
    assert core.config.normalization_style == "lerobot" and core.config.normalization["action"] == "mean_std"
    batch, ours = raw(ds)
    noise = torch.randn(len(IDX), cfg.chunk_size, cfg.max_action_dim)
    assert torch.equal(core.predict_action_chunk(ours, noise=noise),
                       post(policy.predict_action_chunk(pre(dict(batch)), noise=noise)))


@pytest.mark.parametrize("style", ["openpi", "lerobot"])
def test_contextvla_checkpoint_to_lerobot(dataset_dir, tmp_path, style):
    cfg = CoreConfig.from_preset("tiny", cameras=["front", "wrist"], state_dim=4, action_dim=4, max_text_len=96,
                                 frame_stride=2, normalization_style=style)
    ds = lerobot_dataset(dataset_dir, plugin_config())
    stats = {k: {n: list(map(float, v.flatten())) for n, v in ds.meta.stats[k].items()}
             for k in ("observation.state", "action")}
    torch.manual_seed(4)
    core = CorePolicy(cfg, stats, load_backbone_weights=False).eval()
    core.save_pretrained(tmp_path / "cv")
    to_lerobot(tmp_path / "cv", tmp_path / "lr")
    policy, pre, post = lerobot_from(tmp_path / "lr")
    batch, ours = raw(ds)
    noise = torch.randn(len(IDX), cfg.action_horizon, cfg.max_action_dim)
    assert torch.equal(post(policy.predict_action_chunk(pre(dict(batch)), noise=noise)),
                       core.predict_action_chunk(ours, noise=noise))


def test_inexact_conversion_is_refused(tmp_path):
    cfg = CoreConfig.from_preset("tiny", normalization={"observation.state": "quantile", "action": "quantile"})
    stats = {k: {"q01": [-1.0] * d, "q99": [1.0] * d} for k, d in (("observation.state", 4), ("action", 3))}
    CorePolicy(cfg, stats, load_backbone_weights=False).save_pretrained(tmp_path / "cv")
    with pytest.raises(InexactConversion, match="openpi-style quantile"):
        to_lerobot(tmp_path / "cv", tmp_path / "lr")
    assert main(["to-contextvla", str(tmp_path / "cv"), str(tmp_path / "x")]) == 2  # not a LeRobot directory
