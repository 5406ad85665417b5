"""Train config: presets (the paper's appendix table), YAML + dotted overrides, schedule, sharded sampler."""

from pathlib import Path

import pytest

from contextvla.presets import TRAIN_PRESETS
from contextvla.train.config import (
    ConfigError,
    TrainConfig,
    load_config,
    parse_override,
)
from contextvla.train.data import ShardedBatchSampler
from contextvla.train.setup import lr_factor

REPO = Path(__file__).resolve().parents[1]


def test_paper_presets():
    pi0 = load_config(preset="pi0")
    assert (pi0.optimizer.name, pi0.optimizer.betas, pi0.optimizer.weight_decay, pi0.optimizer.lr) == \
        ("adamw", (0.9, 0.95), 1e-10, 2.5e-5)
    assert (pi0.scheduler.name, pi0.scheduler.warmup_steps, pi0.batch_size, pi0.steps) == ("cosine", 1000, 32, 60000)
    assert pi0.policy_preset == "pi0" and pi0.precision == "auto"
    fast = load_config(preset="pi0-fast", overrides=["policy.fast_tokenizer=/x"])
    assert fast.steps == 30000 and fast.optimizer.lr == 2.5e-5 and fast.optimizer.betas == (0.9, 0.95)
    assert fast.policy_config().action_head == "fast"
    assert fast.policy_config().normalization["action"] == "quantile"
    groot = load_config(preset="groot")
    assert (groot.optimizer.betas, groot.optimizer.weight_decay, groot.optimizer.lr) == ((0.95, 0.999), 1e-5, 1e-4)
    assert groot.scheduler.warmup_steps == 3000 and groot.batch_size == 32 and groot.steps == 60000
    assert groot.freeze.backbone and groot.policy_config().action_head == "dit"
    assert load_config(preset="pi0-real").steps == 30000
    small = load_config(preset="cpu-small")
    assert small.precision == "fp32" and small.policy_config().image_size == (64, 64)
    assert {"pi0", "pi0-fast", "groot", "cpu-small", "tiny"} <= set(TRAIN_PRESETS)


def test_yaml_file_and_dotted_overrides(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("preset: tiny\noptimizer:\n  lr: 1e-4\npolicy:\n  num_frames: 2\ndataset:\n  path: /data/x\n")
    cfg = load_config(path, ["optimizer.betas=[0.8, 0.9]", "steps=6e1", "policy.mode=single", "ema.enabled=true",
                             "grad_clip_norm=null"])
    assert cfg.optimizer.lr == 1e-4 and isinstance(cfg.optimizer.lr, float)  # YAML reads "1e-4" as a string
    assert cfg.optimizer.betas == (0.8, 0.9) and cfg.steps == 60 and cfg.ema.enabled and cfg.grad_clip_norm is None
    assert cfg.policy_config().num_frames == 2 and cfg.policy_config().mode == "single"
    assert cfg.name == "exp" and cfg.run_dir() == Path("runs/exp") and cfg.dataset.path == "/data/x"
    # round trip: the saved resolved config loads back to the same config
    cfg.save(tmp_path / "resolved.yaml")
    again = load_config(tmp_path / "resolved.yaml")
    assert again.to_dict() == cfg.to_dict()
    json_path = tmp_path / "c.json"
    cfg.save(json_path)
    assert load_config(json_path).to_dict() == cfg.to_dict()


@pytest.mark.parametrize("override, message", [
    ("optimizer.lrr=1", "optimizer.lrr"),
    ("steps=abc", "steps"),
    ("precision=fp16", "precision"),
    ("policy.num_framez=3", "num_framez"),
    ("batch_size=5", "grad_accum_steps"),
    ("no_equals_sign", "dotted.key=value"),
])
def test_bad_config_is_rejected_clearly(override, message):
    extra = ["grad_accum_steps=2"] if override == "batch_size=5" else []
    with pytest.raises(ConfigError, match=message):
        load_config(preset="tiny", overrides=extra + [override])


def test_batch_splits_across_ranks_not_duplicated():
    cfg = load_config(preset="tiny", overrides=["batch_size=8", "grad_accum_steps=2"])
    assert cfg.per_device_batch(1) == 4 and cfg.per_device_batch(2) == 2 and cfg.per_device_batch(4) == 1
    with pytest.raises(ConfigError, match="multiple of 6"):
        cfg.per_device_batch(3)


def test_lr_schedule_warmup_then_cosine():
    cfg = load_config(preset="tiny", overrides=["steps=110", "scheduler.warmup_steps=10", "scheduler.min_lr_ratio=0.1"])
    assert lr_factor(0, cfg) == pytest.approx(1 / 11)
    assert lr_factor(9, cfg) == pytest.approx(10 / 11)
    assert lr_factor(10, cfg) == pytest.approx(1.0)
    assert lr_factor(60, cfg) == pytest.approx(0.55)
    assert lr_factor(110, cfg) == pytest.approx(0.1) and lr_factor(500, cfg) == pytest.approx(0.1)
    const = TrainConfig.from_dict({**cfg.to_dict(), "scheduler": {**cfg.to_dict()["scheduler"], "name": "constant"}})
    assert lr_factor(100, const) == 1.0


def test_sampler_shards_each_global_batch_and_resumes():
    n, b, world = 23, 3, 2
    samplers = [ShardedBatchSampler(n, b, world, r, seed=7) for r in range(world)]
    per_rank = [list(s) for s in samplers]
    assert len(per_rank[0]) == n // (b * world) == 3
    for pos, (x, y) in enumerate(zip(*per_rank)):
        assert not set(x) & set(y)
        assert x + y == samplers[0].global_indices(pos)
    seen = [i for batch in per_rank[0] + per_rank[1] for i in batch]
    assert len(seen) == len(set(seen))  # no sample twice within an epoch
    # resuming at position 4 (epoch 1, batch 1) yields exactly what an uninterrupted stream yields there
    s = samplers[1]
    s.set_position(4)
    resumed = list(s)
    s.set_position(3)
    assert resumed == list(s)[1:]
    assert ShardedBatchSampler(n, b, world, 0, seed=7).permutation(1).tolist() != samplers[0].permutation(0).tolist()
    with pytest.raises(ValueError, match="fewer than one global micro-batch"):
        ShardedBatchSampler(5, 3, 2, 0)


def test_example_configs_resolve():
    paths = sorted((REPO / "configs").glob("*.yaml"))
    assert {"pi0_libero.yaml", "cpu_small_pnp.yaml"} <= {p.name for p in paths}
    for path in paths:
        cfg = load_config(path)
        assert cfg.dataset.path, path
        cfg.policy_config()


def test_parse_override_nested():
    assert parse_override("a.b.c=[1, 2]") == {"a": {"b": {"c": [1, 2]}}}
    assert parse_override("x=") == {"x": None}
