"""The analytic memory model against what autograd really saves, and against the built policy's
parameters: exact weight bytes and trainable counts, activations within a few percent."""

import copy

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy
from contextvla.bench.memory_model import REGIMES, SavedTensors, Setup, estimate, history_curve
from contextvla.text import tokenize_prompts
from contextvla.train.config import TrainConfig, resolve_dict
from contextvla.train.setup import prepare_for_training
from helpers import random_batch

pytest.importorskip("peft")


def measured(preset, regime, precision, mode, batch=2, checkpointing=False):
    cfg = ContextVLAConfig.from_preset(preset, mode=mode, num_frames=1 if mode == "single" else 4, compress_layer=2,
                                       tokenizer="bytes",
                                       normalization={"observation.state": "identity", "action": "identity"})
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg).train()
    tc = TrainConfig.from_dict(resolve_dict({"precision": precision, "gradient_checkpointing": checkpointing,
                                             **copy.deepcopy(REGIMES[regime])}))
    prepare_for_training(policy, tc, precision)
    data = random_batch(cfg, batch, seed=0)
    text = int(tokenize_prompts(policy.tokenizer, data["task"], cfg.max_text_len)[1].shape[1])
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"), SavedTensors(policy) as saved:
        loss, _ = policy(data)
    loss.backward()
    lora = {"backbone": {"rank": tc.lora.backbone.rank, "targets": tc.lora.backbone.target_modules},
            "expert": {"rank": tc.lora.expert.rank, "targets": tc.lora.expert.target_modules}}
    est = estimate(Setup(cfg, regime=regime, batch=batch, precision=precision, device="cpu", text_tokens=text,
                         lora=lora, checkpointing=checkpointing))
    return policy, saved.bytes, est


@pytest.mark.parametrize("precision", ["bf16", "fp32"])
@pytest.mark.parametrize("regime", sorted(REGIMES))
def test_activations_weights_and_trainable_counts(regime, precision):
    for mode in ("single", "full", "full_causal", "contextvla", "drop"):  # joint pass, split with and without m
        policy, saved, est = measured("tiny", regime, precision, mode)
        assert est["weights"] == sum(p.numel() * p.element_size() for p in policy.parameters()), mode
        assert est["trainable"] == sum(p.numel() for p in policy.parameters() if p.requires_grad), mode
        assert est["saved_in_forward"] == pytest.approx(saved, rel=0.03), (mode, saved, est["saved_in_forward"])


def test_second_width_and_what_checkpointing_removes():
    _, saved, est = measured("small", "lora", "bf16", "full")
    assert est["saved_in_forward"] == pytest.approx(saved, rel=0.03)
    # checkpointed, the blocks' saved tensors are held by torch.utils.checkpoint (not counted here): the model's
    # activations fall to the block inputs and kept keys, a small fraction of the uncheckpointed total
    ckpt = estimate(Setup(est_config("small"), regime="lora", batch=2, checkpointing=True))
    plain = estimate(Setup(est_config("small"), regime="lora", batch=2))
    assert ckpt["activations"] < 0.35 * plain["activations"]


def est_config(preset):
    return ContextVLAConfig.from_preset(preset, mode="full", num_frames=4, tokenizer="bytes")


def test_pi0_dimensions_structure():
    """At pi0 dimensions: parameters as the released model (~3.3B), LoRA trains openpi's share, and
    ContextVLA's activations grow far slower with history than full attention over every frame."""
    cfg = ContextVLAConfig.from_preset("pi0", tokenizer="bytes")
    full = estimate(Setup(cfg.replace(mode="full"), regime="full-ft"))
    assert 3.2e9 < full["params"] < 3.4e9
    lora = estimate(Setup(cfg.replace(mode="contextvla"), regime="lora-frozen-vision"))
    assert lora["trainable"] < 0.02 * lora["params"]
    curve = history_curve(cfg, regime="lora", checkpointing=False)
    growth_full = curve["full"][-1] - curve["full"][0]
    growth_ctx = curve["contextvla"][-1] - curve["contextvla"][0]
    assert curve["full"][0] == curve["contextvla"][0]  # 1 frame = single for both
    assert growth_ctx < 0.5 * growth_full
    with pytest.raises(NotImplementedError, match="flow"):
        estimate(Setup(cfg.replace(action_head="dit"), regime="lora"))
