"""The plugin policy computes what contextvla computes: loss, chunks and per-step actions through
LeRobot's processors equal contextvla's own policy (normalization inside, lerobot style) on the
same weights, raw batch and noise; save/load through LeRobot's layout keeps the actions."""

from __future__ import annotations

import torch
from conftest import collate, lerobot_dataset, make, plugin_config

from contextvla import ContextVLAPolicy as CorePolicy

IDX = [0, 3, 170, 300]


def core_twin(policy, stats):
    """contextvla's own policy on the plugin's weights, normalizing itself as LeRobot's steps do."""
    cfg = policy.model.config.replace(normalization={"observation.state": "mean_std", "action": "mean_std"},
                                      normalization_style="lerobot")
    core = CorePolicy(cfg, {k: {n: list(map(float, v.flatten())) for n, v in stats[k].items()} for k in
                            ("observation.state", "action")}, load_backbone_weights=False)
    core.load_state_dict(policy.model.state_dict(), strict=True)
    return core.eval()


def raw_batch(ds, idx):
    batch = collate([ds[i] for i in idx])
    ours = dict(batch)
    ours["observation.state"] = batch["observation.state"][:, -1]
    return batch, ours


def test_loss_and_chunks_equal_contextvla(dataset_dir):
    cfg = plugin_config()
    ds = lerobot_dataset(dataset_dir, cfg)
    policy, pre, post = make(cfg, dataset_dir)
    assert type(policy).__module__ == "lerobot_policy_contextvla.modeling_contextvla"
    core = core_twin(policy, ds.meta.stats)
    batch, ours = raw_batch(ds, IDX)
    b = len(IDX)
    noise = torch.randn(b, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
    time = torch.rand(b, generator=torch.Generator().manual_seed(1))
    loss, _ = policy.forward(pre(dict(batch)), noise=noise, time=time)
    ref, _ = core(ours, noise=noise, time=time)
    assert torch.equal(loss, ref), (float(loss), float(ref))
    policy.eval()
    chunk = policy.predict_action_chunk(pre(dict(batch)), noise=noise)
    actions = post(chunk)
    assert actions.shape == (b, cfg.chunk_size, 4)
    assert torch.equal(actions, core.predict_action_chunk(ours, noise=noise))


def control_steps(ds, episode_rows):
    for i in episode_rows:
        item = ds[i]
        yield {"observation.images.front": item["observation.images.front"][None],
               "observation.images.wrist": item["observation.images.wrist"][None],
               "observation.state": item["observation.state"][None], "task": item["task"]}


def test_select_action_streams_like_contextvla(dataset_dir):
    cfg = plugin_config(n_action_steps=3)
    plain = lerobot_dataset(dataset_dir)  # one frame per step, as a robot delivers them
    policy, pre, post = make(cfg, dataset_dir)
    policy.eval()
    core = core_twin(policy, plain.meta.stats)
    uncached = make(plugin_config(n_action_steps=3, streaming=False), dataset_dir)[0].eval()
    uncached.load_state_dict(policy.state_dict())
    worst = 0.0
    for p in (policy, uncached, core):
        p.reset()
    for t, obs in enumerate(control_steps(plain, range(160, 175))):
        torch.manual_seed(t)
        a = post(policy.select_action(pre(dict(obs))))
        torch.manual_seed(t)
        u = post(uncached.select_action(pre(dict(obs))))
        torch.manual_seed(t)
        c = core.select_action({**obs, "task": [obs["task"]]})
        assert torch.equal(u, c), t  # the same code path: bit for bit
        worst = max(worst, float((a - c).abs().max()))
    assert worst <= 1e-5, worst  # the cached past: the same actions to float rounding
    assert policy.stream.timings.get("cache_hit") is not None


def test_save_and_load_lerobot_layout(dataset_dir, tmp_path):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = plugin_config()
    ds = lerobot_dataset(dataset_dir, cfg)
    policy, pre, post = make(cfg, dataset_dir)
    policy.eval()
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded_cfg = PreTrainedConfig.from_pretrained(tmp_path)
    assert loaded_cfg.type == "contextvla" and loaded_cfg.core["cameras"] == ["front", "wrist"]
    again = get_policy_class("contextvla").from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(loaded_cfg, pretrained_path=str(tmp_path))
    batch, _ = raw_batch(ds, IDX)
    noise = torch.randn(len(IDX), cfg.chunk_size, cfg.max_action_dim)
    a = post(policy.predict_action_chunk(pre(dict(batch)), noise=noise))
    b = post2(again.predict_action_chunk(pre2(dict(batch)), noise=noise))
    assert torch.equal(a, b)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "config.json", "model.safetensors", "policy_postprocessor.json",
        "policy_postprocessor_step_0_unnormalizer_processor.safetensors", "policy_preprocessor.json",
        "policy_preprocessor_step_3_normalizer_processor.safetensors"]
