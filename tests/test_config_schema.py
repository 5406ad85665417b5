"""One config system: the builder and merge rule of ``contextvla.schema`` shared by the policy config and
the train config, the head sub-configs (validated for their head only) and old flat config.json files."""

import json
from pathlib import Path

import pytest

from contextvla.config import ContextVLAConfig, DiTConfig, FastConfig
from contextvla.heads.configs import nest_flat_keys
from contextvla.schema import ConfigError, build, merge
from contextvla.train.config import TrainConfig, load_config

OLD = Path(__file__).parent / "fixtures" / "old_configs"
# config.json files written by the code before the head sub-configs (flat fast_* / dit_* keys), and
# how that code built them
OLD_CASES = {
    "tiny_flow": ("tiny", {}),
    "tiny_dit": ("tiny", dict(action_head="dit", dit_freeze_backbone=False, mode="full")),
    "small_fast": ("small", dict(action_head="fast", fast_tokenizer="runs/fast_tok", fast_constrained_decoding=True)),
    "qwen_3b": ("qwen_3b", {}),
    "demo_mem": ("demo", dict(mode="mem")),
}


@pytest.mark.parametrize("name", sorted(OLD_CASES))
def test_old_flat_config_json_loads_to_the_same_config(name, tmp_path):
    raw = json.loads((OLD / f"{name}.json").read_text())
    assert any(k.startswith(("fast_", "dit_")) for k in raw) and "dit" not in raw  # the old layout
    cfg = ContextVLAConfig.from_json(OLD / f"{name}.json")
    preset, overrides = OLD_CASES[name]
    assert cfg == ContextVLAConfig.from_preset(preset, **overrides)
    # every old key has the same value under its new place
    new = cfg.to_dict()
    for k, v in raw.items():
        head, _, rest = k.partition("_")
        got = new[head][rest] if head in ("fast", "dit") and rest in new[head] else new[k]
        assert json.loads(json.dumps(got)) == v, k
    # and the new layout round-trips
    cfg.to_json(tmp_path / "c.json")
    assert ContextVLAConfig.from_json(tmp_path / "c.json") == cfg


def test_head_fields_are_validated_for_their_head_only():
    flow = ContextVLAConfig.from_preset("tiny", dit_num_heads=0, fast_max_decode_len=0)  # not the flow head's
    assert flow.dit.num_heads == 0 and flow.fast.max_decode_len == 0
    with pytest.raises(ValueError, match=r"dit\.num_heads=0 must be >= 1"):
        flow.replace(action_head="dit")
    with pytest.raises(ValueError, match=r"fast\.max_decode_len=0 must be >= 1"):
        flow.replace(action_head="fast")
    with pytest.raises(ValueError, match=r"dit\.hidden_size=30 is not a multiple of dit\.num_heads=4"):
        ContextVLAConfig.from_preset("tiny", action_head="dit", dit={"hidden_size": 30, "num_heads": 4})
    # nested and flat spellings are the same field; both at once is refused
    a = ContextVLAConfig.from_preset("tiny", dit={"backbone_layers": 2})
    assert a == ContextVLAConfig.from_preset("tiny", dit_backbone_layers=2) and a.dit == DiTConfig(
        **{**ContextVLAConfig.from_preset("tiny").dit.__dict__, "backbone_layers": 2})
    with pytest.raises(ValueError, match="both given"):
        ContextVLAConfig.from_preset("tiny", dit={"backbone_layers": 2}, dit_backbone_layers=3)
    assert nest_flat_keys({"fast_tokenizer": "t", "fast_nope": 1}) == {"fast": {"tokenizer": "t"}, "fast_nope": 1}
    with pytest.raises(ValueError, match="unknown config field 'fast_nope'"):
        ContextVLAConfig.from_preset("tiny", fast_nope=1)
    assert isinstance(ContextVLAConfig().fast, FastConfig)


def test_one_merge_rule():
    base = {"a": {"b": 1, "c": [1, 2]}, "normalization": {"observation.state": "mean_std", "action": "mean_std"}}
    over = {"a": {"c": [3]}, "normalization": {"action": "quantile"}, "new": {"x": 1}}
    out = merge(base, over)
    assert out is base
    assert out == {"a": {"b": 1, "c": [3]}, "normalization": {"action": "quantile"}, "new": {"x": 1}}
    over["new"]["x"] = 2  # values are copied
    assert base["new"] == {"x": 1}
    with pytest.raises(ConfigError, match=r"unknown config field 'a\.d'"):
        merge({"a": {"b": 1}}, {"a": {"d": 2}}, strict=True)
    # the policy config and the train config merge by it: normalization is one value in both
    cfg = ContextVLAConfig.from_preset("tiny").replace(normalization={"action": "identity"})
    assert cfg.normalization == {"action": "identity"}
    train = load_config(preset="pi0-fast",
                        overrides=["policy.fast_tokenizer=/x", "policy.normalization.action=mean_std"])
    assert train.policy["normalization"] == {"action": "mean_std"}
    assert train.policy_config().normalization == {"action": "mean_std"}


def test_one_builder_for_both_configs():
    # the policy config coerces like the train config (YAML / JSON spellings) and names the bad key
    d = ContextVLAConfig.from_preset("tiny").to_dict()
    assert ContextVLAConfig.from_dict({**d, "num_frames": "2", "image_size": [32, 32]}).num_frames == 2
    with pytest.raises(ConfigError, match="num_frames: expected an integer, got 'two'"):
        ContextVLAConfig.from_dict({**d, "num_frames": "two"})
    with pytest.raises(ConfigError, match=r"dit\.num_heads: expected an integer"):
        ContextVLAConfig.from_dict({**d, "dit": {**d["dit"], "num_heads": 2.5}})
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) \['backbone\.vision\.nope'\]"):
        ContextVLAConfig.from_dict({**d, "backbone": {**d["backbone"], "vision": {"nope": 1}}})
    with pytest.raises(ConfigError, match=r"unknown config key\(s\) \['optimizer\.lrr'\]"):
        build(TrainConfig, {"optimizer": {"lrr": 1}})


def test_train_layers_spell_head_fields_either_way():
    # the groot preset writes policy.dit = {...}; a flat dotted override of one of its fields merges into it
    cfg = load_config(preset="groot", overrides=["policy.dit_freeze_backbone=false", "policy_preset=tiny",
                                                 "policy.dit.backbone_layers=3"])
    assert cfg.policy["dit"] == {"backbone_layers": 3, "freeze_backbone": False}
    assert cfg.policy_config().dit.freeze_backbone is False and cfg.policy_config().num_layers == 3
    with pytest.raises(ConfigError, match=r"policy \(the overrides\).*both given"):
        load_config(preset="tiny", overrides=["policy.dit_num_heads=2", "policy.dit.num_heads=4"])
