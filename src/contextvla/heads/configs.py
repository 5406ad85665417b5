"""The head-specific parts of ``ContextVLAConfig``: one typed sub-config per head that has fields of
its own (``cfg.fast`` for ``action_head="fast"``, ``cfg.dit`` for ``action_head="dit"``; the flow head
uses the shared ``expert`` and ``num_inference_steps``).

``ContextVLAConfig.validate`` checks the sub-config of the head it runs only (``problems``), so a
flow config never fails on DiT fields. A config carries every sub-config (its defaults, or a
preset's values), so that ``cfg.replace(action_head="dit")`` finds them.

Flat keys: configs written before the sub-configs spelled these fields ``fast_<name>`` /
``dit_<name>`` at the top level (``dit_backbone_layers``). Those keys are still read everywhere a
dict becomes a config (``from_dict`` / ``from_json``, ``replace`` / ``from_preset`` overrides, a train
config's ``policy:`` overrides): ``nest_flat_keys`` moves them into their sub-config first.

Torch-free, imports nothing of ours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

FAST_FALLBACKS = ("hold", "zeros", "raise")


@dataclass
class FastConfig:
    """The pi0-FAST head (``heads/fast.py``)."""

    tokenizer: str | None = None  # directory of a fitted FAST tokenizer (`contextvla fit-fast`)
    max_decode_len: int = 256  # most tokens greedy decoding generates (FAST tokens + end marker)
    skip_tokens: int = 128  # FAST token t -> backbone id vocab_size - 1 - skip_tokens - t
    decode_fallback: str = "hold"  # invalid decode -> "hold" | "zeros" | "raise" (flagged, never silent)
    constrained_decoding: bool = False  # mask greedy decoding to sequences that always decode

    def problems(self, cfg: Any) -> list[str]:
        out = []
        if self.tokenizer is not None and not isinstance(self.tokenizer, str):
            out.append(f"fast.tokenizer must be a directory path (str) or None, got {self.tokenizer!r}")
        if self.max_decode_len < 1:
            out.append(f"fast.max_decode_len={self.max_decode_len} must be >= 1")
        if not 0 <= self.skip_tokens < cfg.backbone.vocab_size:
            out.append(f"fast.skip_tokens={self.skip_tokens} must be in [0, vocab_size={cfg.backbone.vocab_size})")
        if self.decode_fallback not in FAST_FALLBACKS:
            out.append(f"fast.decode_fallback={self.decode_fallback!r} is not one of {FAST_FALLBACKS}")
        return out


@dataclass
class DiTConfig:
    """The GR00T-style DiT head (``heads/dit.py``)."""

    backbone_layers: int | None = None  # L: backbone blocks kept (None = all); GR00T N1.5 keeps 12
    freeze_backbone: bool = True  # GR00T N1.5 trains only the head
    hidden_size: int = 1536  # DiT width (GR00T: 32 heads x 48)
    num_layers: int = 16  # DiT blocks: even ones cross-attend to the VL features, odd ones self-attend
    num_heads: int = 32  # heads of the DiT and of the VL self-attention stack
    vl_self_attn_layers: int = 4  # self-attention blocks over the VL features before the DiT (0 = none)
    num_future_tokens: int = 32  # learned tokens between the state token and the action tokens
    num_embodiments: int = 1  # size of the per-embodiment state/action encoder bank
    embodiment_id: int = 0  # embodiment used when a batch carries no "embodiment_id"
    num_inference_steps: int = 4  # Euler steps from t=0 (noise) to t=1
    timestep_buckets: int = 1000  # t is discretized to int(t * buckets) for the DiT's conditioning

    def problems(self, cfg: Any) -> list[str]:
        out = []
        n_blocks = cfg.backbone.text.num_hidden_layers
        if self.backbone_layers is not None and not 1 <= self.backbone_layers <= n_blocks:
            out.append(f"dit.backbone_layers={self.backbone_layers} must be in [1, {n_blocks}] (or None for all)")
        for name in ("hidden_size", "num_layers", "num_heads", "num_embodiments", "num_inference_steps",
                     "timestep_buckets"):
            if getattr(self, name) < 1:
                out.append(f"dit.{name}={getattr(self, name)} must be >= 1")
        if self.vl_self_attn_layers < 0 or self.num_future_tokens < 0:
            out.append("dit.vl_self_attn_layers and dit.num_future_tokens must be >= 0")
        if out:
            return out
        if self.hidden_size % self.num_heads:
            out.append(f"dit.hidden_size={self.hidden_size} is not a multiple of dit.num_heads={self.num_heads}")
        if self.vl_self_attn_layers and cfg.backbone.text.hidden_size % self.num_heads:
            out.append(f"the VL self-attention runs at the backbone width {cfg.backbone.text.hidden_size}, which is "
                       f"not a multiple of dit.num_heads={self.num_heads}")
        if not 0 <= self.embodiment_id < self.num_embodiments:
            out.append(f"dit.embodiment_id={self.embodiment_id} must be in [0, dit.num_embodiments="
                       f"{self.num_embodiments})")
        return out


# the ContextVLAConfig field of each head that has one (the field's name is also its flat-key prefix)
HEAD_CONFIGS: dict[str, type] = {"fast": FastConfig, "dit": DiTConfig}


def nest_flat_keys(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` (a config dict or overrides) with the flat head keys moved into their sub-config:
    ``{"dit_backbone_layers": 3}`` -> ``{"dit": {"backbone_layers": 3}}``. Keys that name no
    sub-config field stay where they are (and are refused as unknown fields). A new dict; ``d``
    is not changed."""
    out = dict(d)
    for head, cls in HEAD_CONFIGS.items():
        names = cls.__dataclass_fields__
        moved = {k[len(head) + 1:]: out.pop(k) for k in list(out)
                 if k.startswith(head + "_") and k[len(head) + 1:] in names}
        if not moved:
            continue
        nested = out.get(head)
        if nested is None:
            out[head] = moved
            continue
        if not isinstance(nested, dict):
            raise ValueError(f"{head}: expected a mapping, got {nested!r}")
        both = sorted(set(moved) & set(nested))
        if both:
            raise ValueError(f"{[f'{head}_{k}' for k in both]} and {[f'{head}.{k}' for k in both]} both given; "
                             "use one spelling")
        out[head] = {**nested, **moved}
    return out
