"""Train presets: the paper's appendix table (ContextVLA, "Hyperparameter details of training in
simulated robotic tasks") plus small CPU presets.

=====================  ==================  ==================  ==================
                       pi0 + ContextVLA    pi0-FAST + CVLA     GR00T N1.5 + CVLA
=====================  ==================  ==================  ==================
optimizer              AdamW               AdamW               AdamW
betas                  0.9, 0.95           0.9, 0.95           0.95, 0.999
weight decay           1e-10               1e-10               1e-5
learning rate          2.5e-5              2.5e-5              1e-4
scheduler              cosine decay        cosine decay        cosine decay
warmup iterations      1000                1000                3000
batch size             32                  32                  32
iterations (sim)       60000               30000               60000
iterations (real)      30000               -                   30000
=====================  ==================  ==================  ==================

Choices the table leaves open, taken from the anchors: the cosine decays to 10 % of the peak for
the pi0 family (openpi's ``CosineDecaySchedule``: 2.5e-5 -> 2.5e-6) and to 0 for GR00T (the
Hugging Face cosine schedule GR00T trains with); gradients are clipped at norm 1.0 (both);
pi0-FAST normalizes with quantiles (openpi). The ``groot`` preset trains the DiT head
(``action_head="dit"``, first 12 backbone blocks) on a frozen backbone. ``real`` variants use the
real-world iteration counts.

A preset's ``policy`` entries are merged into the run's ``policy`` overrides, which count as set by
the user; so no preset sets ``cameras``, ``state_dim``, ``action_dim`` or ``max_*_dim``: those come from
the dataset (:mod:`contextvla.data.features`) unless the user sets them.

Fine-tuning pi0 on one 24 GB GPU: ``pi0-lora`` adds LoRA adapters (openpi's ``gemma_2b_lora`` /
``gemma_300m_lora``: rank 16 / 32 on every attention and MLP projection of the VLM / the expert,
whose own weights freeze; the SigLIP tower and the state / action projections train, as in
openpi) with gradient checkpointing; ``pi0-expert-only`` freezes the whole VLM and trains the
action expert and projections (LeRobot's ``train_expert_only``). Under bf16 precision the frozen
weights are stored in bf16 (``frozen_dtype=auto``). Both keep the pi0 optimizer and schedule.
Memory of each, modelled (and how the model is checked): docs/finetuning.md, "Fine-tuning memory at pi0's dimensions".

``tiny`` and ``cpu-small`` are for tests and CPU demos: the ``tiny`` / ``small`` policy presets,
fp32, and a schedule short enough to finish in seconds / minutes.
"""

from __future__ import annotations

import copy
from typing import Any

_PI0: dict[str, Any] = dict(
    policy_preset="pi0",
    steps=60000,
    batch_size=32,
    grad_clip_norm=1.0,
    precision="auto",
    optimizer=dict(name="adamw", lr=2.5e-5, betas=[0.9, 0.95], weight_decay=1e-10),
    scheduler=dict(name="cosine", warmup_steps=1000, min_lr_ratio=0.1),
    checkpoint=dict(every=5000, keep_last=3),
    logging=dict(every=50),
    dataset=dict(num_workers=8),
)


def _pi0() -> dict[str, Any]:
    return copy.deepcopy(_PI0)


def _pi0_fast() -> dict[str, Any]:
    d = _pi0()
    d["steps"] = 30000
    d["policy"] = dict(action_head="fast",
                       normalization={"observation.state": "quantile", "action": "quantile"})
    return d


def _pi0_lora() -> dict[str, Any]:
    d = _pi0()
    d["lora"] = dict(enabled=True)  # the LoRAConfig defaults are openpi's
    d["gradient_checkpointing"] = True
    return d


def _pi0_expert_only() -> dict[str, Any]:
    d = _pi0()
    d["train_expert_only"] = True
    return d


def _groot() -> dict[str, Any]:
    d = _pi0()
    d["optimizer"] = dict(name="adamw", lr=1e-4, betas=[0.95, 0.999], weight_decay=1e-5)
    d["scheduler"] = dict(name="cosine", warmup_steps=3000, min_lr_ratio=0.0)
    d["policy"] = dict(action_head="dit", dit=dict(backbone_layers=12, freeze_backbone=True))
    d["freeze"] = dict(backbone=True)
    return d


def _real(base) -> Any:
    def f() -> dict[str, Any]:
        d = base()
        d["steps"] = 30000
        return d

    return f


def _cpu_small() -> dict[str, Any]:
    # The `small` policy (a few M parameters, 64 px, 8 frames, 2 cameras) on 2 CPU cores.
    return dict(
        policy_preset="cpu-small",
        steps=2000,
        batch_size=16,
        grad_clip_norm=1.0,
        precision="fp32",
        device="cpu",
        optimizer=dict(name="adamw", lr=3e-4, betas=[0.9, 0.95], weight_decay=1e-4),
        scheduler=dict(name="cosine", warmup_steps=100, min_lr_ratio=0.1),
        checkpoint=dict(every=500, keep_last=2),
        logging=dict(every=10),
        dataset=dict(num_workers=2),
    )


def _cpu_demo() -> dict[str, Any]:
    # The quickstart: the ~1M-parameter `demo` policy on a CPU. Threads come from the environment
    # (OMP_NUM_THREADS; `contextvla demo` sets it); frames are decoded once and kept in memory
    # (120 demos at 64 px, 2 cameras: ~0.9 GB), so the loader runs in the training process.
    return dict(
        policy_preset="demo",
        steps=2500,
        batch_size=32,
        grad_clip_norm=1.0,
        precision="fp32",
        device="cpu",
        optimizer=dict(name="adamw", lr=1e-3, betas=[0.9, 0.95], weight_decay=1e-4),
        scheduler=dict(name="cosine", warmup_steps=200, min_lr_ratio=0.05),
        checkpoint=dict(every=1000, keep_last=1),
        logging=dict(every=25),
        dataset=dict(num_workers=0, cache_frames=True),
    )


def _cpu_deep() -> dict[str, Any]:
    # `cpu-demo`'s recipe on the `deep` policy (12 blocks, n = 2: pi0's depth ratio at CPU scale).
    d = _cpu_demo()
    d["policy_preset"] = "deep"
    return d


def _tiny() -> dict[str, Any]:
    # Seconds on a CPU: for tests and smoke runs.
    return dict(
        policy_preset="tiny",
        steps=20,
        batch_size=4,
        grad_clip_norm=1.0,
        precision="fp32",
        device="cpu",
        optimizer=dict(name="adamw", lr=1e-3, betas=[0.9, 0.95], weight_decay=1e-4),
        scheduler=dict(name="cosine", warmup_steps=5, min_lr_ratio=0.1),
        checkpoint=dict(every=10, keep_last=2),
        logging=dict(every=1),
        dataset=dict(num_workers=0),
    )


TRAIN_PRESETS = {
    "pi0": _pi0,
    "pi0-real": _real(_pi0),
    "pi0-lora": _pi0_lora,
    "pi0-expert-only": _pi0_expert_only,
    "pi0-fast": _pi0_fast,
    "groot": _groot,
    "groot-real": _real(_groot),
    "cpu-small": _cpu_small,
    "cpu-demo": _cpu_demo,
    "cpu-deep": _cpu_deep,
    "tiny": _tiny,
}


def preset_overrides(name: str) -> dict[str, Any]:
    """The overrides a train preset applies on the :class:`~.config.TrainConfig` defaults."""
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown train preset {name!r}; known: {sorted(TRAIN_PRESETS)}")
    return TRAIN_PRESETS[name]()
