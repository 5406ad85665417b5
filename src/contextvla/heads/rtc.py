"""Real-time chunking (RTC): training-free guided inpainting of the next action chunk.

Reference: K. Black, M. Y. Galliker, S. Levine, "Real-Time Execution of Action Chunking Flow
Policies" (2025, arXiv:2506.07339), Sec. 4. A chunk is requested while the previous one keeps
executing. By the time the new chunk A (H actions; index 0 = the step of its observation) is
available, ``d`` steps have passed (the inference delay), and those ``d`` actions were taken
from the previous chunk. The previous chunk's actions that overlap the new one (its "left-over",
``Y``) are used as an inpainting target: the first ``d`` are frozen (weight 1), the rest of the
overlap gets a decaying weight, the actions after the overlap are free.

The paper's flow convention: tau = 0 is noise, tau = 1 the data, A^tau = tau A + (1 - tau) eps,
v(A^tau, o, tau) ~ A - eps, Euler A^(tau + 1/n) = A^tau + v / n. The equations implemented here
(equation numbers of arXiv v1):

- one-step estimate of the final chunk (Eq. 3)::

      A1_hat = A^tau + (1 - tau) v(A^tau, o, tau)

- guided velocity, pseudo-inverse guidance for flows (Eq. 2, with r_tau^2 of Eq. 4)::

      v_guided = v + min(beta, (1 - tau) / (tau r_tau^2)) (Y - A1_hat)^T diag(W) dA1_hat/dA^tau
      r_tau^2  = (1 - tau)^2 / (tau^2 + (1 - tau)^2)

  i.e. the weight is min(beta, (tau^2 + (1 - tau)^2) / (tau (1 - tau))): unbounded at both ends
  (tau = 0 and tau -> 1), 2 at tau = 1/2; ``beta`` (``max_guidance_weight``, 5 in the paper's
  simulated benchmark) clips it. The vector-Jacobian product is one backward pass through the
  action decoder per denoising step.

- soft prefix mask over the chunk (Eq. 5), with ``s`` the execution horizon (actions of the
  previous chunk executed between its start and this request, so the left-over has H - s
  actions)::

      W_i = 1                                   i < d
      W_i = c_i (e^{c_i} - 1) / (e - 1)         d <= i < H - s,   c_i = (H - s - i) / (H - s - d + 1)
      W_i = 0                                   i >= H - s

  ``schedule`` also offers ``"linear"`` (W_i = c_i), ``"ones"`` (1 over the whole overlap) and
  ``"zeros"`` (1 for the first d only: the paper's hard-masking ablation).

Mapping onto the heads' conventions (each head converts, this module works in the paper's):

- flow head (openpi / pi0): t = 1 is noise, t = 0 the data, x_t = t eps + (1 - t) A and the
  expert predicts u = eps - A, Euler x += dt u with dt = -1/n. So tau = 1 - t, A^tau = x_t and
  v = -u: A1_hat = x_t - t u, and the guided u is -v_guided.
- DiT head (GR00T N1.5): t = 0 is noise, t = 1 the data, x_t = (1 - t) eps + t A, v = A - eps:
  exactly the paper's convention (tau = t), used as is.
- FAST head: not a flow, so there is no guidance; see ``contextvla.heads.fast`` for why
  prefix-conditioned decoding of committed actions is not well defined for FAST tokens.

Guidance only reads the left-over actions given with the call (``RTCInputs``): nothing is kept
in the model between calls. Targets and weights cover the normalized, padded action space; the
padded action dimensions (``max_action_dim > action_dim``) and the steps after the left-over get
weight 0.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

SCHEDULES = ("exp", "linear", "ones", "zeros")
DEFAULT_MAX_GUIDANCE_WEIGHT = 5.0


@dataclass(frozen=True)
class RTCInputs:
    """What a caller gives ``predict_action_chunk(..., rtc=...)`` (raw, un-normalized actions).

    - ``prev_chunk_left_over``: (B, L, action_dim) (or (L, action_dim) for B = 1) the actions of
      the previous chunk from the step of this request's observation on: entry 0 is the action
      executed at that step. Its first ``inference_delay`` entries must be what the robot will
      actually execute while this chunk is computed (pad with the action it holds if the previous
      chunk runs out). ``None`` (or L = 0): nothing to inpaint, plain sampling.
    - ``inference_delay`` d: control steps between the observation and the moment the new chunk is
      used (its first d actions are frozen to the left-over's).
    - ``execution_horizon`` s: actions of the previous chunk executed before this request; the
      soft mask ends at H - s. Default H - L (the left-over is everything that was not executed).
    - ``max_guidance_weight`` (beta) and ``schedule`` (see the module doc).
    """

    prev_chunk_left_over: Any = None
    inference_delay: int = 0
    execution_horizon: int | None = None
    max_guidance_weight: float = DEFAULT_MAX_GUIDANCE_WEIGHT
    schedule: str = "exp"


@dataclass(frozen=True)
class RTCGuide:
    """The head-level form: normalized target (B, H, A) and weights (B or 1, H, A), A = max_action_dim."""

    target: torch.Tensor
    weights: torch.Tensor
    max_guidance_weight: float


def prefix_weights(horizon: int, inference_delay: int, execution_horizon: int, schedule: str = "exp") -> torch.Tensor:
    """(H,) soft-mask weights W_i of Eq. 5 (``schedule="exp"``) or one of the ablation schedules."""
    h, d, s = int(horizon), int(inference_delay), int(execution_horizon)
    if schedule not in SCHEDULES:
        raise ValueError(f"RTC schedule {schedule!r} is not one of {SCHEDULES}")
    if not 0 <= d <= h - s or s < 0:
        raise ValueError(f"RTC needs 0 <= inference_delay <= H - execution_horizon; got inference_delay={d}, "
                         f"execution_horizon={s}, H={h}")
    end = h - s  # the overlap with the previous chunk: indices < H - s
    i = torch.arange(h, dtype=torch.float64)
    w = torch.zeros(h, dtype=torch.float64)
    if schedule == "zeros":
        w[:d] = 1.0
    elif schedule == "ones":
        w[:end] = 1.0
    else:
        c = (end - i) / (end - d + 1)
        soft = c if schedule == "linear" else c * torch.expm1(c) / (math.e - 1.0)
        w = torch.where(i < d, torch.ones_like(w), torch.where(i < end, soft, torch.zeros_like(w)))
    return w.to(torch.float32)


def guidance_weight(tau: float, max_guidance_weight: float) -> float:
    """min(beta, (1 - tau) / (tau r_tau^2)) with r_tau^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2) (Eqs. 2, 4)."""
    if max_guidance_weight <= 0:
        raise ValueError(f"max_guidance_weight={max_guidance_weight} must be > 0")
    if tau <= 0.0 or tau >= 1.0:  # the unclipped weight is infinite at both ends
        return float(max_guidance_weight)
    r2 = (1.0 - tau) ** 2 / (tau ** 2 + (1.0 - tau) ** 2)
    return float(min(max_guidance_weight, (1.0 - tau) / (tau * r2)))


def guided_velocity(velocity: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, tau: float,
                    guide: RTCGuide) -> torch.Tensor:
    """v_guided (paper convention) at A^tau = ``x`` from ``velocity(x) -> v``, with one vector-Jacobian product.

    Works under ``torch.no_grad()`` and ``torch.inference_mode()`` callers: gradients are enabled
    here, for ``x`` only (whatever ``velocity`` closes over must be usable by autograd: see
    ``autograd_safe``)."""
    with torch.inference_mode(False), torch.enable_grad():
        y = x.detach().clone().requires_grad_(True)
        v = velocity(y)
        a1 = y + (1.0 - tau) * v
        err = (guide.target - a1.detach()) * guide.weights
        (vjp,) = torch.autograd.grad(a1, y, grad_outputs=err)
    return v.detach() + guidance_weight(tau, guide.max_guidance_weight) * vjp


def autograd_safe(obj: Any) -> Any:
    """A copy of ``obj`` (tensor, dataclass, list/tuple/dict of them) whose inference-mode tensors are
    cloned into normal tensors, which autograd may save for the backward pass of ``guided_velocity``
    (an evaluation loop under ``torch.inference_mode()`` builds the prefix as inference tensors)."""
    if isinstance(obj, torch.Tensor):
        if obj.is_inference():
            with torch.inference_mode(False):
                return obj.clone()
        return obj
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: autograd_safe(getattr(obj, f.name))
                                           for f in dataclasses.fields(obj) if f.init})
    if isinstance(obj, (list, tuple)):
        return type(obj)(autograd_safe(v) for v in obj)
    if isinstance(obj, dict):
        return {k: autograd_safe(v) for k, v in obj.items()}
    return obj


def make_guide(rtc: RTCInputs, *, batch: int, horizon: int, action_dim: int, max_action_dim: int,
               normalize: Callable[[torch.Tensor], torch.Tensor], device: torch.device) -> RTCGuide | None:
    """Check ``rtc`` and build the head-level guide (None: nothing to inpaint, plain sampling).

    ``normalize`` maps raw (..., action_dim) actions to the policy's normalized space."""
    if not isinstance(rtc, RTCInputs):
        raise TypeError(f"rtc must be an RTCInputs, got {type(rtc).__name__}")
    d = rtc.inference_delay
    if isinstance(d, bool) or not isinstance(d, int) or d < 0:
        raise ValueError(f"rtc.inference_delay must be an int >= 0, got {d!r}")
    if rtc.schedule not in SCHEDULES:
        raise ValueError(f"rtc.schedule {rtc.schedule!r} is not one of {SCHEDULES}")
    if not (isinstance(rtc.max_guidance_weight, (int, float)) and rtc.max_guidance_weight > 0):
        raise ValueError(f"rtc.max_guidance_weight must be > 0, got {rtc.max_guidance_weight!r}")
    if rtc.prev_chunk_left_over is None:
        return None
    y = torch.as_tensor(rtc.prev_chunk_left_over)
    if y.ndim == 2 and batch == 1:
        y = y[None]
    if y.ndim != 3 or y.shape[0] != batch or y.shape[2] != action_dim:
        raise ValueError(f"rtc.prev_chunk_left_over: expected shape (B, L, action_dim) = ({batch}, L, {action_dim}), "
                         f"got {tuple(torch.as_tensor(rtc.prev_chunk_left_over).shape)}")
    left = y.shape[1]
    if left > horizon:
        raise ValueError(f"rtc.prev_chunk_left_over has {left} steps, more than the chunk (action_horizon={horizon})")
    if left == 0:
        return None
    y = y.to(device, torch.float32)
    if not torch.isfinite(y).all():
        raise ValueError("rtc.prev_chunk_left_over contains NaN or inf")
    if d > left:
        raise ValueError(f"rtc.inference_delay={d} is longer than prev_chunk_left_over ({left} steps): the frozen "
                         "prefix must hold the actions executed during the delay (pad it with the action the robot "
                         "holds when the previous chunk runs out)")
    s = horizon - left if rtc.execution_horizon is None else rtc.execution_horizon
    if isinstance(s, bool) or not isinstance(s, int) or s < horizon - left or s > horizon - d:
        raise ValueError(f"rtc.execution_horizon={s!r} must be an int in [H - L, H - inference_delay] = "
                         f"[{horizon - left}, {horizon - d}] (H={horizon}, L={left} left-over steps)")
    target = torch.zeros(batch, horizon, max_action_dim, device=device)
    target[:, :left, :action_dim] = normalize(y)
    weights = torch.zeros(1, horizon, max_action_dim, device=device)
    weights[0, :, :action_dim] = prefix_weights(horizon, d, s, rtc.schedule).to(device)[:, None]
    return RTCGuide(target=target, weights=weights, max_guidance_weight=float(rtc.max_guidance_weight))
