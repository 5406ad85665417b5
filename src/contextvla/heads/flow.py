"""pi0's action decoder: a Gemma "action expert" sharing attention with the VLM, trained by flow matching.

Per layer i, the expert's tokens (one state token + H noisy-action tokens) attend to the prefix
keys/values of backbone layer i (whatever ``context.py`` left there: all frames below the
compress layer, the compressed sequence above it) and to each other; the prefix never attends
to them. Mask rules (pi0): the state token sees the prefix and itself; action tokens see the
prefix, the state token and every action token (bidirectional block).

Flow convention (openpi): t ~ Beta(1.5, 1) * 0.999 + 0.001, x_t = t * noise + (1 - t) * actions,
the expert predicts u = noise - actions; sampling integrates dx/dt = u from t = 1 (pure noise) to
t = 0 with ``num_inference_steps`` Euler steps. The prefix is computed once and reused (read-only)
by every step.

Real-time chunking (``predict(..., guide=...)``, ``heads/rtc.py``): each Euler step uses the
guided velocity of Black et al. 2025 in this convention: tau = 1 - t, v = -u, so the one-step
estimate of the actions is x_t - t u and the step is x += dt * (-v_guided). Without a guide the
sampling loop is the plain one, unchanged.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from transformers import GemmaConfig as HFGemmaConfig
from transformers import GemmaModel

from ..backbones.blocks import as_blocks
from ..config import ContextVLAConfig
from ..context import Prefix, run_suffix
from . import rtc
from .base import ActionHead, per_sample


def sinusoidal_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """(B,) times in [0, 1] -> (B, dim) [sin | cos] features with periods spaced geometrically."""
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.to(torch.float64)[:, None] * (2.0 * math.pi / period)[None, :]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1).to(torch.float32)


def expert_config(cfg: ContextVLAConfig) -> HFGemmaConfig:
    e = cfg.expert
    return HFGemmaConfig(
        hidden_size=e.hidden_size, intermediate_size=e.intermediate_size, num_hidden_layers=e.num_hidden_layers,
        num_attention_heads=e.num_attention_heads, num_key_value_heads=e.num_key_value_heads, head_dim=e.head_dim,
        rope_theta=e.rope_theta, rms_norm_eps=e.rms_norm_eps, vocab_size=8, hidden_activation="gelu_pytorch_tanh",
    )


class FlowHead(ActionHead):
    name = "flow"
    supports_rtc = True

    def __init__(self, cfg: ContextVLAConfig):
        super().__init__(cfg)
        w = cfg.expert.hidden_size
        self.expert = GemmaModel(expert_config(cfg))
        self.expert.embed_tokens = None  # the expert embeds nothing: its inputs are projections below
        as_blocks(self.expert.layers)  # one module call per block (backbones/blocks.py)
        self.state_proj = nn.Linear(cfg.max_state_dim, w)
        self.action_in_proj = nn.Linear(cfg.max_action_dim, w)
        self.action_time_mlp_in = nn.Linear(2 * w, w)
        self.action_time_mlp_out = nn.Linear(w, w)
        self.action_out_proj = nn.Linear(w, cfg.max_action_dim)

    # ------------------------------------------------------------------------------------------
    def _suffix(self, state: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """[state token, action tokens] in the projections' dtype (float32 under the bf16 rules, as in
        pi0), cast to the expert's dtype."""
        w = self.cfg.expert.hidden_size
        dtype = self.state_proj.weight.dtype
        state_tok = per_sample(self.state_proj, state.to(dtype))[:, None]
        act = self.action_in_proj(x_t.to(dtype))
        temb = sinusoidal_embedding(t, w).to(dtype)[:, None].expand(-1, act.shape[1], -1)
        act = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(torch.cat([act, temb], dim=-1))))
        return torch.cat([state_tok, act], dim=1).to(self.expert.layers[0].self_attn.q_proj.weight.dtype)

    def _self_mask(self, batch: int, device: torch.device) -> torch.Tensor:
        n = 1 + self.cfg.action_horizon
        mask = torch.ones(n, n, dtype=torch.bool, device=device)
        mask[0, 1:] = False  # the state token does not see the actions
        return mask[None].expand(batch, -1, -1)

    def prompts(self, tasks: list[str], state: torch.Tensor) -> list[str]:
        """pi0 reads the bare instruction; the state enters as the expert's state token."""
        return list(tasks)

    def suffix_layers(self, backbone: nn.Module) -> nn.ModuleList:
        """The expert's blocks: block i attends to backbone block i's prefix keys/values."""
        return self.expert.layers

    def lora_module(self) -> nn.Module:
        return self.expert

    def velocity(self, backbone, prefix: Prefix, state: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor,
                 checkpoint: bool = False) -> torch.Tensor:
        """Predicted u = noise - actions for noisy actions x_t (B, H, A) at time t (B,)."""
        h = self._suffix(state, x_t, t)
        b, n = h.shape[:2]
        positions = prefix.next_position[:, None] + torch.arange(n, device=h.device)[None]
        h, _ = run_suffix(self.expert.layers, backbone.rotary, prefix, h, positions, self._self_mask(b, h.device),
                          checkpoint=checkpoint)
        return self.action_out_proj(self.expert.norm(h)[:, 1:].to(self.action_out_proj.weight.dtype)).float()

    # ------------------------------------------------------------------------------------------
    def loss(self, backbone, prefix: Prefix, state: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor,
             noise: torch.Tensor | None = None, t: torch.Tensor | None = None,
             checkpoint: bool = False) -> torch.Tensor:
        """Masked flow-matching MSE. actions/mask: (B, H, A); mask is 1 for real (step, dim) entries."""
        b = actions.shape[0]
        if noise is None:
            noise = torch.randn_like(actions)
        if t is None:
            t = torch.distributions.Beta(1.5, 1.0).sample((b,)).to(actions.device) * 0.999 + 0.001
        tt = t[:, None, None]
        x_t = tt * noise + (1.0 - tt) * actions
        u = noise - actions
        err = (self.velocity(backbone, prefix, state, x_t, t, checkpoint=checkpoint) - u) ** 2
        return (err * mask).sum() / mask.sum().clamp(min=1.0)

    @torch.no_grad()
    def predict(self, backbone, prefix: Prefix, state: torch.Tensor, noise: torch.Tensor | None = None,
                steps: int | None = None, guide: rtc.RTCGuide | None = None) -> torch.Tensor:
        """Normalized actions (B, H, max_action_dim) by Euler integration from ``noise`` at t = 1.

        ``guide``: real-time chunking (inpaint toward ``guide.target`` under ``guide.weights``)."""
        shape = (state.shape[0], self.cfg.action_horizon, self.cfg.max_action_dim)
        if noise is None:
            noise = torch.randn(shape, device=state.device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise: expected shape (B, H, max_action_dim) = {shape}, got {tuple(noise.shape)}")
        steps = steps or self.cfg.num_inference_steps
        x = noise.to(state.device, torch.float32)
        dt = -1.0 / steps
        if guide is not None:
            prefix, state = rtc.autograd_safe(prefix), rtc.autograd_safe(state)
        for i in range(steps):
            t = torch.full((x.shape[0],), 1.0 + i * dt, device=x.device)
            if guide is None:
                u = self.velocity(backbone, prefix, state, x, t)
            else:  # paper convention: tau = 1 - t = i / steps, v = -u
                u = -rtc.guided_velocity(lambda y, t=t: -self.velocity(backbone, prefix, state, y, t), x,
                                         i / steps, guide)
            x = x + dt * u
        return x
