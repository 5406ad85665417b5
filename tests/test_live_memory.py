"""The live-tensor peak (the CPU counterpart of ``torch.cuda.max_memory_allocated``), the memory
model checked against it, and the checkpointing bug it exposed (a frozen vision tower recomputed
and back-propagated through)."""

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy
from contextvla.bench import train_step
from contextvla.bench.live_memory import LiveTensorPeak, resident_bytes, resident_tensors
from contextvla.train.config import TrainConfig, resolve_dict
from contextvla.train.setup import prepare_for_training
from helpers import random_batch


def test_live_peak_counts_storages_alive_at_once():
    kept = torch.zeros(1000)
    with LiveTensorPeak(ignore=[kept]) as live:
        a = torch.empty(1000)              # 4000 B
        b = torch.empty(500)               # 2000 B -> 6000 alive
        view = a.view(10, 100)             # a view: no new storage
        kept.add_(1)                       # in place on an ignored tensor: nothing new
        del a, view                        # a's storage freed -> 2000
        c = torch.empty(250, dtype=torch.float64)  # 2000 B -> 4000
    assert live.peak == 6000
    assert live.live == 4000
    del b, c
    assert live.live == 0


def test_live_peak_sees_backward_and_resident_bytes_are_distinct_storages():
    lin = torch.nn.Linear(64, 64)
    x = torch.randn(8, 64)
    opt = torch.optim.SGD(lin.parameters(), lr=0.1)
    held = resident_tensors(lin, opt, {"x": x, "note": "text"})
    assert resident_bytes(held + [x, x[:2]]) == (64 * 64 + 64 + 8 * 64) * 4
    with LiveTensorPeak(ignore=held) as live:
        lin(x).square().sum().backward()
    grads = (64 * 64 + 64) * 4
    assert live.live == grads  # the .grad tensors the step leaves
    assert live.peak >= grads + 8 * 64 * 4  # the activations existed while backward made the grads


def _tiny_policy(checkpointing: bool):
    cfg = ContextVLAConfig.from_preset("tiny", mode="contextvla", num_frames=4, compress_layer=2, tokenizer="bytes",
                                       normalization={"observation.state": "identity", "action": "identity"})
    torch.manual_seed(0)
    policy = ContextVLAPolicy(cfg).train()
    tc = TrainConfig.from_dict(resolve_dict({"freeze": {"vision_tower": True},
                                             "gradient_checkpointing": checkpointing}))
    prepare_for_training(policy, tc, "fp32")
    return cfg, policy


def test_checkpointing_does_not_backpropagate_through_a_frozen_vision_tower():
    """Hugging Face's gradient checkpointing makes every input embedding's output require grad; with
    the vision tower frozen that recomputed SigLIP in backward and held its activations for nothing."""
    peaks = {}
    for checkpointing in (False, True):
        cfg, policy = _tiny_policy(checkpointing)
        seen = []
        tower = policy.backbone.vlm.model.vision_tower
        handle = tower.register_forward_hook(lambda m, i, out: seen.append(out.last_hidden_state.requires_grad))
        batch = random_batch(cfg, 2, seed=0)
        with LiveTensorPeak(ignore=resident_tensors(policy, None, batch)) as live:
            loss, _ = policy(batch)
            loss.backward()
        handle.remove()
        assert seen and not any(seen), checkpointing
        peaks[checkpointing] = live.peak
    assert peaks[True] < peaks[False]


@pytest.mark.slow
def test_memory_model_against_live_tensors_at_a_second_width():
    """The analytic model (which fills the GPU table) against the measured live-tensor peak of whole
    training steps at the ``small`` preset: regimes x {full, contextvla} x checkpointing."""
    pytest.importorskip("peft")
    res = train_step.run_train("small", frames=4, batch=1, steps=1, warmup=1, compress_layers=[2],
                               regimes=["full-ft", "lora", "expert-only"], checkpointing=[False, True],
                               isolate=False, dtype="bfloat16", rows=["full", "contextvla-n2"], log=None)
    assert len(res["rows"]) == 12
    for name, row in res["rows"].items():
        ratio = row["tensor_step_peak_mb"] / row["model_step_peak_mb"]
        # measured 0.88-1.08 when written (the checkpointed LoRA rows over-predicted, expert-only's under)
        assert 0.8 < ratio < 1.15, (name, ratio)
    assert res["ratios"]["lora/contextvla-n2"]["tensor_memory_vs_full"] < 0.9  # measured 0.77


def test_counting_saved_bytes_does_not_change_the_measured_peak():
    """Autograd's saved-tensor hooks (how the saved bytes are counted) change what non-reentrant
    checkpointing frees: on tiny, a checkpointed step held 1.5x the live tensors under them. The
    bench counts them in a forward of its own, so the measured step is the trainer's."""
    spec = dict(name="t", mode="full", regime="lora-frozen-vision", checkpointing=True, preset="tiny", frames=4,
                views=2, batch=1, steps=1, warmup=1, dtype="float32", compress_layer=2)
    counted = train_step.measure({**spec, "count_saved": True})
    plain = train_step.measure(spec)
    assert counted["saved_in_forward_mb"] > 0 and "saved_in_forward_mb" not in plain
    assert counted["tensor_step_peak_mb"] == plain["tensor_step_peak_mb"]
