"""The named policy presets (``ContextVLAConfig.from_preset(name, **overrides)``).

Each preset is a function returning a plain dict of overrides on the ``ContextVLAConfig`` defaults
(JSON-shaped, nested like ``to_dict()``: the head fields under ``fast`` / ``dit``), so a preset is
data that ``config.py`` merges and validates. Imports nothing.
"""

from __future__ import annotations

from typing import Any


def _tiny() -> dict[str, Any]:
    # Seconds on a CPU; for tests. 4 backbone blocks so that n=2 splits them in half.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, patch_size=8),
            text=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=2,
                      num_key_value_heads=1, head_dim=16),
            vocab_size=1024,
        ),
        expert=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=4, num_attention_heads=2,
                    num_key_value_heads=1, head_dim=16),
        num_frames=4,
        mem_temporal_every=1,  # the 2-layer tower: both layers are space-time layers (the cache holds two)
        cameras=["front", "wrist"],
        image_size=[32, 32],
        state_dim=4,
        action_dim=3,
        max_state_dim=8,
        max_action_dim=8,
        action_horizon=8,
        n_action_steps=4,
        num_inference_steps=4,
        max_text_len=48,
        # heads: pi0-FAST (a tokenizer must still be named) and a 3-of-4-block DiT (n=2 < L=3)
        fast=dict(max_decode_len=40),
        dit=dict(backbone_layers=3, hidden_size=32, num_layers=2, num_heads=2, vl_self_attn_layers=1,
                 num_future_tokens=4, num_embodiments=2),
    )


def _small() -> dict[str, Any]:
    # A few million parameters, 64 px images with 16 px patches (16 tokens per view): trains on 2 CPU cores.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
                        patch_size=16),
            text=dict(hidden_size=128, intermediate_size=512, num_hidden_layers=6, num_attention_heads=4,
                      num_key_value_heads=1, head_dim=32),
            vocab_size=1024,
        ),
        expert=dict(hidden_size=96, intermediate_size=384, num_hidden_layers=6, num_attention_heads=4,
                    num_key_value_heads=1, head_dim=32),
        num_frames=8,
        frame_stride=2,
        mem_temporal_every=1,  # a 2-layer vision tower: the reference's 4 would give no space-time layer
        cameras=["front", "wrist"],
        image_size=[64, 64],
        state_dim=4,
        action_dim=4,
        max_state_dim=8,
        max_action_dim=8,
        action_horizon=10,
        n_action_steps=5,
        num_inference_steps=10,
        max_text_len=48,
        # heads: trained from scratch here, so the DiT head trains its (4-of-6-block) backbone too
        fast=dict(max_decode_len=64),
        dit=dict(backbone_layers=4, freeze_backbone=False, hidden_size=96, num_layers=4, num_heads=4,
                 vl_self_attn_layers=1, num_future_tokens=8),
    )


def _demo() -> dict[str, Any]:
    # The quickstart policy (~1M parameters): trains in minutes on 2 CPU cores. 64 px images with
    # 16 px patches, 4 backbone blocks (n = 2), word tokens, 4 frames at stride 4 (0.6 s of history).
    # Measured on pnp-twice (120 demos, 3000 steps, batch 32, 20 episodes): a vision tower of width
    # 64 / 1 layer reached B in 12/20 and finished 9/20 (its failures: the first grasp); width 128 /
    # 2 layers (this preset) 20/20 and 19/20, with the handover check at 19/20.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=128, intermediate_size=256, num_hidden_layers=2, num_attention_heads=2,
                        patch_size=16),
            text=dict(hidden_size=96, intermediate_size=192, num_hidden_layers=4, num_attention_heads=2,
                      num_key_value_heads=1, head_dim=48),
            vocab_size=1024,
        ),
        expert=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=2,
                    num_key_value_heads=1, head_dim=48),
        num_frames=4,
        frame_stride=4,
        compress_layer=2,
        # mode="mem": the 2-layer vision tower's both layers attend across frames (the reference's 4 would give
        # none; 2 would give one, the last, and no temporal mixing among the past frames themselves)
        mem_temporal_every=1,
        cameras=["front", "wrist"],
        image_size=[64, 64],
        state_dim=4,
        action_dim=4,
        max_state_dim=4,
        max_action_dim=4,
        action_horizon=10,
        n_action_steps=5,
        num_inference_steps=10,
        tokenizer="words",
        max_text_len=32,
    )


def _deep() -> dict[str, Any]:
    # The `demo` policy with pi0's shape: a deeper, narrower VLM (12 blocks of width 64 instead of 4 of
    # 96) and an expert as deep, with n = 2, so the past frames reach 2 of 12 blocks directly (pi0:
    # 2 of 18; demo: 2 of 4) and the other 10 know the past only through the context token. Same
    # vision tower, images, chunks and tokenizer as `demo`. Measured with 1 thread, batch 32, 8 frames
    # x 2 views (`contextvla bench train --preset deep ...`): a contextvla n=2 train step 0.83 s vs
    # 1.08 s for `demo` (its 4 blocks put half of the network on all 8 frames); full 1.77 s vs 1.58 s.
    d = _demo()
    d["backbone"]["text"] = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=12, num_attention_heads=2,
                                 num_key_value_heads=1, head_dim=32)
    d["expert"] = dict(hidden_size=48, intermediate_size=96, num_hidden_layers=12, num_attention_heads=2,
                       num_key_value_heads=1, head_dim=32)
    return d


def _pi0() -> dict[str, Any]:
    # The real pi0 dimensions: PaliGemma-3B/224 (SigLIP so400m/14 + Gemma 2B) and the Gemma 300M action expert.
    return dict(
        backbone=dict(
            vision=dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                        patch_size=14),
            text=dict(hidden_size=2048, intermediate_size=16384, num_hidden_layers=18, num_attention_heads=8,
                      num_key_value_heads=1, head_dim=256),
            vocab_size=257152,
        ),
        expert=dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=18, num_attention_heads=8,
                    num_key_value_heads=1, head_dim=256),
        num_frames=8,
        cameras=["base_0_rgb", "left_wrist_0_rgb"],
        image_size=[224, 224],
        state_dim=8,
        action_dim=7,
        max_state_dim=32,
        max_action_dim=32,
        action_horizon=50,
        n_action_steps=50,
        num_inference_steps=10,
        tokenizer="google/paligemma-3b-pt-224",
        max_text_len=48,
    )


def _qwen_tiny() -> dict[str, Any]:
    # The tiny preset on a Qwen2.5-VL backbone (random init, seconds on a CPU): 32 px images, 4 px ViT
    # patches merged 2x2 (16 tokens per view), 16 px ViT windows (2x2 merged tokens), 4 decoder blocks.
    d = _tiny()
    d["backbone"] = dict(
        family="qwen2_5_vl",
        vision=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, patch_size=4),
        text=dict(hidden_size=64, intermediate_size=128, num_hidden_layers=4, num_attention_heads=4,
                  num_key_value_heads=2, head_dim=16, rope_theta=1000000.0),
        vocab_size=1024,
        spatial_merge_size=2, temporal_patch_size=2, window_size=16, fullatt_block_indexes=[1],
        mrope_section=[2, 3, 3], tie_word_embeddings=False,
    )
    # the flow expert shares attention with the backbone: same heads / kv heads / head_dim / depth
    d["expert"] = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=4, num_attention_heads=4,
                       num_key_value_heads=2, head_dim=16)
    return d


def _qwen_3b() -> dict[str, Any]:
    # The official ContextVLA model's dimensions: Qwen2.5-VL-3B (ViT 32 blocks w1280, Qwen2 36 blocks w2048,
    # 16 heads / 2 kv heads, head_dim 128, mRoPE (16, 24, 24), rope_theta 1e6) with the vocabulary expanded to
    # 153713 for 2048 FAST tokens (ids 151665..153712, untied lm_head), 8 frames x 3 views, n = 2, LIBERO
    # H = 10, D = 7 (huiwon/ContextVLA-3B-Qwen2.5VL-FAST; load it with backbone.pretrained, see
    # weights/qwen.py). fast.skip_tokens=0 puts our FAST ids on that same range.
    return dict(
        backbone=dict(
            family="qwen2_5_vl",
            vision=dict(hidden_size=1280, intermediate_size=3420, num_hidden_layers=32, num_attention_heads=16,
                        patch_size=14),
            text=dict(hidden_size=2048, intermediate_size=11008, num_hidden_layers=36, num_attention_heads=16,
                      num_key_value_heads=2, head_dim=128, rope_theta=1000000.0, rms_norm_eps=1e-6),
            vocab_size=153713,
            spatial_merge_size=2, temporal_patch_size=2, window_size=112, fullatt_block_indexes=[7, 15, 23, 31],
            mrope_section=[16, 24, 24], tie_word_embeddings=False,
        ),
        expert=dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=36, num_attention_heads=16,
                    num_key_value_heads=2, head_dim=128),
        num_frames=8,
        compress_layer=2,
        cameras=["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"],
        image_size=[224, 224],
        state_dim=8,
        action_dim=7,
        max_state_dim=32,
        max_action_dim=32,
        action_horizon=10,
        n_action_steps=10,
        action_head="fast",
        fast=dict(skip_tokens=0, max_decode_len=256),
        tokenizer="Qwen/Qwen2.5-VL-3B-Instruct",
        max_text_len=64,
        normalization={"observation.state": "quantile", "action": "quantile"},
    )


PRESETS = {"tiny": _tiny, "demo": _demo, "deep": _deep, "small": _small, "cpu-small": _small, "pi0": _pi0,
           "qwen_tiny": _qwen_tiny, "qwen_3b": _qwen_3b}
