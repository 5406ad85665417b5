"""``--policy.init_from=pi0:<dir>``: a tiny random pi0 saved by LeRobot 0.6.1's own PI0Policy
(``scripts/pi0_parity_reference.py``) loads into the plugin, and in ``mode=single`` the plugin's
actions through its LeRobot processors equal LeRobot's pi0 end to end (raw batch, one camera at
another size, normalize -> actions -> un-normalize), as ``scripts/check_pi0_parity.py`` checks for
contextvla itself."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import REPO

TOL = 1e-5


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    overlay = Path(sys.prefix) / "pi0-reference"  # LeRobot's pinned transformers (make lerobot)
    if not overlay.is_dir():
        pytest.skip(f"no {overlay} (LeRobot's pi0 needs transformers<5.6 there; `make lerobot` installs it)")
    out = tmp_path_factory.mktemp("pi0")
    done = subprocess.run([sys.executable, str(REPO / "scripts" / "pi0_parity_reference.py"), str(out)],
                          capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(overlay), "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def tiny_pi0_overrides(d: dict) -> dict:
    gemma = dict(num_hidden_layers=d["depth"], num_attention_heads=d["heads"], num_key_value_heads=d["kv_heads"],
                 head_dim=d["head_dim"])
    return dict(backbone=dict(vision=dict(hidden_size=d["vision_width"], intermediate_size=d["vision_mlp"],
                                          num_hidden_layers=d["vision_layers"], num_attention_heads=d["vision_heads"],
                                          patch_size=d["patch"]),
                              text=dict(hidden_size=d["text_width"], intermediate_size=d["text_mlp"], **gemma),
                              vocab_size=257152),
                expert=dict(hidden_size=d["expert_width"], intermediate_size=d["expert_mlp"], **gemma))


def test_single_mode_matches_lerobot_pi0(reference, tmp_path):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from safetensors.torch import load_file

    from lerobot_policy_contextvla import ContextVLAConfig
    from lerobot_policy_contextvla.modeling_contextvla import ContextVLAPolicy

    info = json.loads((reference / "reference.json").read_text())
    ref = load_file(str(reference / "reference.safetensors"))
    ckpt = reference / "ckpt"
    h = info["dims"]["image"]
    inputs = {f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, h, h)) for c in info["cameras"]}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (info["state_dim"],))
    cfg = ContextVLAConfig(preset="pi0", mode="single", init_from=f"pi0:{ckpt}", overrides=tiny_pi0_overrides(info["dims"]),
                           chunk_size=info["horizon"], n_action_steps=info["horizon"], image_size=[h, h],
                           image_resize="pad", device="cpu", input_features=inputs,
                           output_features={"action": PolicyFeature(FeatureType.ACTION, (info["action_dim"],))})
    policy = ContextVLAPolicy(cfg).eval()
    report = policy.model.load_report
    assert report is not None and not report.skipped  # strict: every pi0 tensor found its place
    # the statistics LeRobot saved with its pi0 (its normalizer step's state file), in this plugin's processors
    # (its whole pipeline is not rebuilt here: its tokenizer step would fetch PaliGemma's tokenizer from the hub)
    steps = json.loads((ckpt / "policy_preprocessor.json").read_text())["steps"]
    state_file = next(s["state_file"] for s in steps if s.get("registry_name") == "normalizer_processor")
    stats: dict = {}
    for key, value in load_file(str(ckpt / state_file)).items():
        feature, stat = key.rsplit(".", 1)
        stats.setdefault(feature, {})[stat] = value
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    cams = info["cameras"]
    batch = {f"observation.images.{c}": ref[f"image.{c}"] for c in cams}
    batch[f"observation.images.{cams[1]}"] = ref["image_other_size"]  # 24x40: resize_with_pad as pi0's
    batch.update({"observation.state": ref["state"], "action": ref["actions"], "task": list(info["tasks"])})
    with torch.no_grad():
        actions = post(policy.predict_action_chunk(pre(dict(batch)), noise=ref["noise"].clone()))
    assert actions.shape == ref["actions_e2e"].shape
    diff = float((actions - ref["actions_e2e"]).abs().max())
    assert diff <= TOL, diff
    # the training loss at LeRobot's noise and time, on LeRobot's normalized batch (same-size images)
    same = {**batch, f"observation.images.{cams[1]}": ref[f"image.{cams[1]}"]}
    loss, _ = policy.forward(pre(dict(same)), noise=ref["noise"], time=ref["time"])
    lerobot_loss = ref["losses_fp32"][..., : info["action_dim"]].mean()
    assert abs(float(loss) - float(lerobot_loss)) <= TOL
    # saved and reloaded the LeRobot way, no pi0 directory needed any more
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    again = ContextVLAPolicy.from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(again.config, pretrained_path=str(tmp_path))
    with torch.no_grad():
        assert torch.equal(post2(again.predict_action_chunk(pre2(dict(batch)), noise=ref["noise"].clone())), actions)
