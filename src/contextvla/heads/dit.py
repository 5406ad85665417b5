"""A GR00T-N1.5-style action head: a DiT cross-attending to the VLM's features, trained by flow matching.

Backbone: the policy's VLM truncated to its first L = ``dit.backbone_layers`` blocks (GR00T N1.5
keeps 12 of Eagle's LLM layers) and frozen by default (``dit.freeze_backbone``). The truncation
is physical (``attach`` drops the later blocks from the backbone), so ``context.py`` and every
other user of ``backbone.layers`` see exactly L blocks, and the config's ``num_layers`` (hence
``past_layers`` in ``full`` mode, and the bound on ``compress_layer``) is L: the context token is
still formed at block n < L.

VL features: ``prefix.hidden`` (the final-normed output of block L-1 over [m?, current frame,
text]; in ``full`` mode the past frames reach it through attention) with ``prefix.hidden_valid``.
They go through a LayerNorm and ``dit.vl_self_attn_layers`` self-attention blocks (padded
positions are never attended to), then the DiT.

DiT (``dit.num_layers`` blocks, width ``dit.hidden_size``): each block is adaLN (LayerNorm whose
scale/shift come from the timestep embedding) -> attention -> residual, LayerNorm -> GELU MLP ->
residual. Even blocks cross-attend to the VL features WITH the VL padding mask (the reference
DiT ignores it, pitfall 9), odd blocks self-attend over the action-side sequence
``[state token, dit.num_future_tokens learned tokens, H action tokens]``. Output: adaLN-modulated
final norm -> linear -> per-embodiment action decoder, read at the H action tokens.

Embodiments: state encoder, action encoder and action decoder are banks of per-embodiment
linear layers (``dit.num_embodiments``); the batch key ``embodiment_id`` (B,) selects them
(default ``dit.embodiment_id`` for every sample).

Flow convention (GR00T, OPPOSITE to pi0/openpi, pitfall 1): t = 0 is noise, t = 1 the data;
t = (0.999 - Beta(1.5, 1)) / 0.999, x_t = (1 - t) noise + t actions, target v = actions - noise;
the DiT sees t discretized to ``int(t * dit.timestep_buckets)``. Sampling: ``dit.num_inference_steps``
Euler steps x += v / steps at t = 0, 1/steps, ... from pure noise at t = 0.

Real-time chunking (``predict(..., guide=...)``, ``heads/rtc.py``): GR00T's convention is the
RTC paper's (tau = t, v = actions - noise), so each Euler step uses the guided velocity as the
paper writes it; only the time the DiT sees is bucketed, the guidance uses the continuous t.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ContextVLAConfig
from ..context import Prefix
from . import rtc
from .base import ActionHead, per_sample

log = logging.getLogger(__name__)
TIME_FEATURES = 256


def timestep_features(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) (discretized) timesteps -> (B, dim) [cos | sin] features at geometric frequencies."""
    half = dim // 2
    freq = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / max(half, 1))
    angle = t.float()[:, None] * freq[None]
    out = torch.cat([torch.cos(angle), torch.sin(angle)], dim=-1)
    return F.pad(out, (0, dim - 2 * half))


class CategoryLinear(nn.Module):
    """One linear layer per embodiment: y = x W[e] + b[e] (initialized like ``nn.Linear``: U(+-1/sqrt(d_in)))."""

    def __init__(self, categories: int, d_in: int, d_out: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)
        self.weight = nn.Parameter(torch.empty(categories, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(categories, d_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:  # x (B, L, d_in), cat (B,)
        return torch.bmm(x, self.weight[cat]) + self.bias[cat][:, None]


class CategoryMLP(nn.Module):
    def __init__(self, categories: int, d_in: int, hidden: int, d_out: int):
        super().__init__()
        self.fc1 = CategoryLinear(categories, d_in, hidden)
        self.fc2 = CategoryLinear(categories, hidden, d_out)

    def forward(self, x: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(x, cat)), cat)


class ActionEncoder(nn.Module):
    """Noisy actions + timestep -> tokens: W3(swish(W2([W1 a, tau(t)]))), per embodiment."""

    def __init__(self, categories: int, action_dim: int, width: int):
        super().__init__()
        self.width = width
        self.w1 = CategoryLinear(categories, action_dim, width)
        self.w2 = CategoryLinear(categories, 2 * width, width)
        self.w3 = CategoryLinear(categories, width, width)

    def forward(self, x: torch.Tensor, t_bucket: torch.Tensor, cat: torch.Tensor) -> torch.Tensor:
        a = self.w1(x, cat)
        tau = timestep_features(t_bucket, self.width).to(a.dtype)[:, None].expand(-1, a.shape[1], -1)
        return self.w3(F.silu(self.w2(torch.cat([a, tau], dim=-1), cat)), cat)


class Attention(nn.Module):
    """Multi-head attention; ``key_valid`` (B, Lk) masks out padded keys."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(kv_dim or dim, dim)
        self.v = nn.Linear(kv_dim or dim, dim)
        self.o = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None,
                key_valid: torch.Tensor | None = None) -> torch.Tensor:
        ctx = x if ctx is None else ctx
        b, lq, dim = x.shape

        def split(y: torch.Tensor) -> torch.Tensor:
            return y.view(b, y.shape[1], self.heads, -1).transpose(1, 2)

        mask = None if key_valid is None else key_valid[:, None, None, :]
        out = F.scaled_dot_product_attention(split(self.q(x)), split(self.k(ctx)), split(self.v(ctx)), attn_mask=mask)
        return self.o(out.transpose(1, 2).reshape(b, lq, dim))


def feed_forward(dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Linear(4 * dim, dim))


class SelfAttentionBlock(nn.Module):
    """Pre-LN transformer block over the VL features (padded keys masked)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.ff = feed_forward(dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), key_valid=valid)
        return x + self.ff(self.norm2(x))


class DiTBlock(nn.Module):
    """adaLN(temb) -> cross-attention (to the VL features, masked) or self-attention -> LN -> MLP."""

    def __init__(self, dim: int, heads: int, cross_dim: int | None):
        super().__init__()
        self.cross = cross_dim is not None
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ada = nn.Linear(dim, 2 * dim)
        self.attn = Attention(dim, heads, kv_dim=cross_dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = feed_forward(dim)

    def forward(self, x: torch.Tensor, temb: torch.Tensor, vl: torch.Tensor, vl_valid: torch.Tensor) -> torch.Tensor:
        scale, shift = per_sample(self.ada, F.silu(temb)).chunk(2, dim=-1)
        y = self.norm1(x) * (1 + scale[:, None]) + shift[:, None]
        x = x + (self.attn(y, vl, vl_valid) if self.cross else self.attn(y))
        return x + self.ff(self.norm2(x))


class DiTHead(ActionHead):
    name = "dit"
    batch_keys = ("embodiment_id",)
    supports_rtc = True

    def __init__(self, cfg: ContextVLAConfig):
        super().__init__(cfg)
        w, heads, cats = cfg.dit.hidden_size, cfg.dit.num_heads, cfg.dit.num_embodiments
        vl = cfg.backbone.text.hidden_size
        self.vl_norm = nn.LayerNorm(vl)
        self.vl_blocks = nn.ModuleList(SelfAttentionBlock(vl, heads) for _ in range(cfg.dit.vl_self_attn_layers))
        self.state_encoder = CategoryMLP(cats, cfg.max_state_dim, w, w)
        self.action_encoder = ActionEncoder(cats, cfg.max_action_dim, w)
        self.action_decoder = CategoryMLP(cats, w, w, cfg.max_action_dim)
        self.future_tokens = nn.Parameter(torch.randn(cfg.dit.num_future_tokens, w) * 0.02)
        self.action_positions = nn.Parameter(torch.randn(cfg.action_horizon, w) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(TIME_FEATURES, w), nn.SiLU(), nn.Linear(w, w))
        self.blocks = nn.ModuleList(DiTBlock(w, heads, vl if i % 2 == 0 else None) for i in range(cfg.dit.num_layers))
        self.out_norm = nn.LayerNorm(w, elementwise_affine=False)
        self.out_ada = nn.Linear(w, 2 * w)
        self.out_proj = nn.Linear(w, w)

    # ------------------------------------------------------------------------------------------
    # policy hooks
    # ------------------------------------------------------------------------------------------
    def attach(self, backbone: nn.Module) -> None:
        """Truncate the backbone to its first L blocks and freeze it (``dit.freeze_backbone``)."""
        keep = self.cfg.num_layers
        if len(backbone.layers) < keep:
            raise ValueError(f"backbone has {len(backbone.layers)} blocks, dit.backbone_layers={keep}")
        if len(backbone.layers) > keep:
            backbone.truncate(keep)
            if len(backbone.layers) != keep:
                raise RuntimeError(f"could not truncate the backbone to {keep} blocks")
        if self.cfg.dit.freeze_backbone:
            backbone.requires_grad_(False)
            if not self.cfg.backbone.pretrained:
                log.warning("dit.freeze_backbone=True with no pretrained backbone: the DiT head trains on the "
                            "features of a randomly initialized VLM (set dit.freeze_backbone=False to train it)")

    def prompts(self, tasks: list[str], state: torch.Tensor) -> list[str]:
        """The instruction only; the state enters as the DiT's state token."""
        return list(tasks)

    def _embodiment(self, embodiment_id, b: int, device: torch.device) -> torch.Tensor:
        if embodiment_id is None:
            return torch.full((b,), self.cfg.dit.embodiment_id, dtype=torch.long, device=device)
        e = torch.as_tensor(embodiment_id, device=device).long().reshape(-1)
        if e.numel() == 1:
            e = e.expand(b)
        if e.shape != (b,):
            raise ValueError(f"embodiment_id: expected shape ({b},), got {tuple(e.shape)}")
        if bool(((e < 0) | (e >= self.cfg.dit.num_embodiments)).any()):
            raise ValueError(f"embodiment_id {e.tolist()} outside "
                             f"[0, dit.num_embodiments={self.cfg.dit.num_embodiments})")
        return e

    # ------------------------------------------------------------------------------------------
    def vl_features(self, prefix: Prefix) -> tuple[torch.Tensor, torch.Tensor]:
        valid = prefix.hidden_valid
        x = self.vl_norm(prefix.hidden.to(self.vl_norm.weight.dtype))
        for block in self.vl_blocks:
            x = block(x, valid)
        return x, valid

    def velocity(self, backbone, prefix: Prefix, state: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor,
                 embodiment_id=None, vl: tuple[torch.Tensor, torch.Tensor] | None = None,
                 checkpoint: bool = False) -> torch.Tensor:
        """Predicted v = actions - noise (B, H, A) for x_t at continuous time t (B,) in [0, 1]."""
        b = x_t.shape[0]
        cat = self._embodiment(embodiment_id, b, x_t.device)
        vl_x, vl_valid = vl if vl is not None else self.vl_features(prefix)
        dtype = self.future_tokens.dtype
        bucket = (t * self.cfg.dit.timestep_buckets).long()
        temb = per_sample(self.time_mlp, timestep_features(bucket, TIME_FEATURES).to(dtype))
        seq = torch.cat([
            self.state_encoder(state.to(dtype)[:, None], cat),
            self.future_tokens[None].expand(b, -1, -1),
            self.action_encoder(x_t.to(dtype), bucket, cat) + self.action_positions[None],
        ], dim=1)
        for block in self.blocks:
            if checkpoint and torch.is_grad_enabled():
                seq = torch.utils.checkpoint.checkpoint(block, seq, temb, vl_x, vl_valid, use_reentrant=False)
            else:
                seq = block(seq, temb, vl_x, vl_valid)
        shift, scale = per_sample(self.out_ada, F.silu(temb)).chunk(2, dim=-1)
        seq = self.out_proj(self.out_norm(seq) * (1 + scale[:, None]) + shift[:, None])
        return self.action_decoder(seq[:, -self.cfg.action_horizon:], cat).float()

    # ------------------------------------------------------------------------------------------
    def sample_time(self, b: int, device: torch.device) -> torch.Tensor:
        """GR00T: t = (0.999 - Beta(1.5, 1)) / 0.999, more mass near 0 (the noise end). Kept exactly as the
        reference, so t lies in [-0.001 / 0.999, 1] (slightly below 0 when the Beta sample exceeds 0.999)."""
        s = torch.distributions.Beta(1.5, 1.0).sample((b,)).to(device)
        return (0.999 - s) / 0.999

    def loss(self, backbone, prefix: Prefix, state: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor,
             noise: torch.Tensor | None = None, t: torch.Tensor | None = None, checkpoint: bool = False,
             embodiment_id=None) -> torch.Tensor:
        """Masked MSE between the predicted and the true velocity ``actions - noise``."""
        if noise is None:
            noise = torch.randn_like(actions)
        if t is None:
            t = self.sample_time(actions.shape[0], actions.device)
        tt = t[:, None, None]
        x_t = (1.0 - tt) * noise + tt * actions
        v = self.velocity(backbone, prefix, state, x_t, t, embodiment_id, checkpoint=checkpoint)
        err = (v - (actions - noise)) ** 2
        return (err * mask).sum() / mask.sum().clamp(min=1.0)

    @staticmethod
    def integrate(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], noise: torch.Tensor,
                  steps: int) -> torch.Tensor:
        """Euler from t = 0 (noise) to t = 1: x += v(x, t) / steps at t = 0, 1/steps, ..."""
        x = noise.float()
        dt = 1.0 / steps
        for i in range(steps):
            t = torch.full((x.shape[0],), i * dt, device=x.device)
            x = x + dt * velocity(x, t)
        return x

    @torch.no_grad()
    def predict(self, backbone, prefix: Prefix, state: torch.Tensor, noise: torch.Tensor | None = None,
                steps: int | None = None, embodiment_id=None, guide: rtc.RTCGuide | None = None) -> torch.Tensor:
        """Normalized actions (B, H, max_action_dim); ``guide``: real-time chunking (see the module doc)."""
        shape = (state.shape[0], self.cfg.action_horizon, self.cfg.max_action_dim)
        if noise is None:
            noise = torch.randn(shape, device=state.device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise: expected shape (B, H, max_action_dim) = {shape}, got {tuple(noise.shape)}")
        steps = steps or self.cfg.dit.num_inference_steps
        vl = self.vl_features(prefix)  # once for all steps
        if guide is None:
            return self.integrate(lambda x, t: self.velocity(backbone, prefix, state, x, t, embodiment_id, vl=vl),
                                  noise.to(state.device), steps)
        prefix, state, vl = rtc.autograd_safe(prefix), rtc.autograd_safe(state), rtc.autograd_safe(vl)

        def guided(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            tau = float(t[0])  # the same for every row (integrate's grid)
            return rtc.guided_velocity(lambda y: self.velocity(backbone, prefix, state, y, t, embodiment_id, vl=vl),
                                       x, tau, guide)

        return self.integrate(guided, noise.to(state.device), steps)
