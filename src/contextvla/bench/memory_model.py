"""An analytic model of training memory: weights, gradients, AdamW states and activations.

Peak memory of a training step, on any device (bytes)::

    peak = W + O + max( forward end:   A_saved + C_autocast + X_block,
                        backward, at segment k (last to first):
                                       sum_{j<=k} A_j + sum_{j>=k} G_j + X_k,
                        optimizer step: G + T_opt )

- ``W``: the weights as stored (trainable fp32; frozen in ``frozen_dtype``, normalization
  layers fp32; see ``adapters.cast_for_training``); ``G``: fp32 gradients of the trainable
  parameters, allocated as backward reaches them; ``O``: AdamW's two fp32 moments
  (from the second step on; the first step allocates them).
- ``A``: the tensors autograd saves for backward, per *segment* (one block of one token stream:
  the vision tower's layers, the past frames through blocks < n, the current frame + text through
  every block, the action expert). Per token per block the saved bytes are closed forms in the
  width ``D``, MLP width ``F``, heads ``H`` x ``d``, kv heads ``Hk``, compute bytes ``c`` (2 under
  bf16 autocast, 4 in fp32) and the stream's dtype ``s`` (the residual stream is fp32 when the
  block's weights are fp32, bf16 when they are stored in bf16) -- see :func:`decoder_block` and
  :func:`siglip_layer`; attention adds the keys it attends over (``S`` per query block: past keys
  concatenated in) and the float mask bias SDPA derives from our bool mask (``L x S x c``). A
  block whose weights are frozen and through which no gradient flows saves nothing (the VLM of
  ``expert-only``; a frozen vision tower). Under autocast the bf16 copies of fp32 weights are
  cached during the forward (``C_autocast``) and saved by every matmul for its backward.
- Gradient checkpointing: a block saves only its input (and keeps the keys / values the later
  streams attend to); in backward it is recomputed, so ``X_k`` adds one block's activations.
- ``X``: transient working memory at a block (the gradients of its largest intermediates);
  ``T_opt``: the optimizer step's temporaries (CUDA foreach AdamW: one fp32 copy of every
  trainable parameter; CPU: of the largest one).

``tests/test_memory_model.py`` checks the per-block forms and the whole-policy activation
total against the bytes autograd actually saves (:class:`SavedTensors`), exactly, on small
configurations; ``contextvla bench train`` compares the predicted peak with measured peaks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

GB = 1024 ** 3
REGIMES = {  # train-config overrides of each fine-tuning regime (what `bench train --regimes` runs)
    "full-ft": {},
    "lora": {"lora": {"enabled": True}},
    "lora-frozen-vision": {"lora": {"enabled": True}, "freeze": {"vision_tower": True}},
    "expert-only": {"train_expert_only": True},
}


# ----------------------------------------------------------------------------------------------
# exact counts of what autograd saves (for validating the model)
# ----------------------------------------------------------------------------------------------
class SavedTensors:
    """``with SavedTensors(model) as s: loss = model(batch)`` -> ``s.bytes``: bytes of the distinct
    storages autograd saved for backward, parameters excluded (the activation memory). Storages
    are keyed by address: one freed during the forward and a later one at its address count once,
    so with checkpointing, where some saved storages are freed before the forward ends, the count
    varies from call to call (``small``, one configuration: 0.49-0.62 MiB over six calls);
    uncheckpointed it matches the model within 3% (tests/test_memory_model.py)."""

    def __init__(self, module: torch.nn.Module | None = None):
        self._params = {p.untyped_storage().data_ptr() for p in module.parameters()} if module is not None else set()
        self._seen: dict[int, int] = {}
        self._ctx = torch.autograd.graph.saved_tensors_hooks(self._pack, lambda t: t)

    def _pack(self, t: torch.Tensor) -> torch.Tensor:
        storage = t.untyped_storage()
        ptr = storage.data_ptr()
        if ptr and ptr not in self._params:
            self._seen[ptr] = max(self._seen.get(ptr, 0), storage.nbytes())
        return t

    @property
    def bytes(self) -> int:
        return sum(self._seen.values())

    def __enter__(self) -> SavedTensors:
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._ctx.__exit__(*exc)


# ----------------------------------------------------------------------------------------------
# per-block closed forms (bytes saved per block for L tokens attending S keys)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Decoder:
    width: int
    mlp: int
    heads: int
    kv_heads: int
    head_dim: int

    @property
    def matrix_params(self) -> int:
        d, q, kv = self.width, self.heads * self.head_dim, self.kv_heads * self.head_dim
        return d * q * 2 + d * kv * 2 + 3 * d * self.mlp


def lora_params(dec: Decoder, rank: int, targets: Sequence[str]) -> int:
    d, q, kv, f = dec.width, dec.heads * dec.head_dim, dec.kv_heads * dec.head_dim, dec.mlp
    shapes = {"q_proj": (d, q), "k_proj": (d, kv), "v_proj": (d, kv), "o_proj": (q, d), "gate_proj": (d, f),
              "up_proj": (d, f), "down_proj": (f, d)}
    return sum(rank * (shapes[t][0] + shapes[t][1]) for t in targets)


QKV = frozenset({"q_proj", "k_proj", "v_proj"})


def decoder_block(dec: Decoder, batch: int, tokens: int, keys: int, kind: str, c: int, s: int, rank: int = 0,
                  targets: Sequence[str] = (), post_attention: bool = True) -> int:
    """Bytes a Gemma block saves for ``batch`` x ``tokens`` queries over ``keys`` keys each (own
    keys included), weight copies excluded (see :func:`weight_copies`).

    kind: ``train`` (trainable weights), ``lora`` (frozen weights + adapters on ``targets``),
    ``frozen`` (frozen, gradients flow through), ``none`` (nothing requires grad). ``c``: compute
    bytes (2 = bf16 autocast); ``s``: the residual stream's bytes. ``post_attention=False``: the
    block's o_proj / MLP output reaches no loss (the last block of a stream nobody reads)."""
    if kind == "none":
        return 0
    d, f, h = dec.width, dec.mlp, dec.heads
    q, kv = h * dec.head_dim, dec.kv_heads * dec.head_dim
    lora = frozenset(targets) if kind == "lora" else frozenset()
    norm = 4 * d + 4 * d * (kind == "train") + 4  # RMSNorm: fp32 input copy, normalized x (if its weight trains), rsqrt
    if kind == "train":
        lin_attn = (1 if s == c else 3) * c * d  # q/k/v read the norm output (under autocast: one cast per Linear)
        lin_mlp = (1 if s == c else 2) * c * d
        mlp = 4 * c * f  # gate, up, gelu(gate), gelu * up
    else:
        lin_attn = s * d * bool(lora & QKV)  # the LoRA A's read the norm output; frozen Linears save nothing
        lin_mlp = s * d * bool(lora & {"gate_proj", "up_proj"})
        mlp = 3 * c * f + c * f * ("down_proj" in lora)
    attn = c * (2 * tokens * q + 2 * keys * kv) + 4 * h * tokens + c * tokens * keys  # q, k, v, out, lse, mask bias
    pre = tokens * (norm + lin_attn + c * rank * len(lora & QKV)) + attn
    post = tokens * (norm + lin_mlp + mlp + c * rank * len(lora - QKV))  # LoRA A outputs ride along
    return batch * (pre + (post if post_attention else 0))


def weight_copies(dec: Decoder, kind: str, c: int, rank: int = 0, targets: Sequence[str] = ()) -> int:
    """Bytes of the bf16 copies autocast makes of a block's fp32 weights (matmuls save them)."""
    if c != 2:
        return 0
    if kind == "train":
        return 2 * dec.matrix_params
    if kind == "lora":
        return 2 * lora_params(dec, rank, targets)
    return 0


@dataclass(frozen=True)
class Vision:
    width: int
    mlp: int
    heads: int
    layers: int
    patch: int
    channels: int = 3


def siglip_layer(v: Vision, tokens: int, kind: str, c: int) -> int:
    """Bytes a SigLIP encoder layer saves for ``tokens`` tokens (LayerNorms, attention without a
    mask, GELU-tanh MLP), weight copies excluded; kind ``train`` / ``frozen`` / ``none``."""
    if kind == "none":
        return 0
    d, f = v.width, v.mlp
    norms = 2 * (4 * d + 8)  # input, mean, rstd
    lin = 8 * d if kind == "train" else 0  # q/k/v and fc1 read the LayerNorm outputs (bf16: one cast per Linear)
    attn = 4 * c * d + 4 * v.heads
    mlp = c * f * (2 if kind == "train" else 1)  # gelu input (and fc2's input if fc2 trains)
    return tokens * (norms + lin + attn + mlp)


def siglip_matrix_params(v: Vision) -> int:
    return 4 * v.width ** 2 + 2 * v.width * v.mlp


# ----------------------------------------------------------------------------------------------
# the policy as segments
# ----------------------------------------------------------------------------------------------
@dataclass
class Segment:
    name: str
    saved: int  # bytes autograd keeps for this segment's backward
    grads: int = 0  # fp32 gradient bytes allocated when backward reaches it
    transient: int = 0  # working memory while backward processes it
    count: int = 1  # identical consecutive segments
    unreachable: int = 0  # saved in forward, freed when the forward returns (outputs no loss reads)


@dataclass
class Setup:
    """What :func:`estimate` needs: the policy config and how it is trained."""

    config: Any  # ContextVLAConfig (flow head)
    regime: str = "lora"  # a key of REGIMES
    batch: int = 1
    checkpointing: bool = False
    precision: str = "bf16"  # bf16 (autocast, frozen weights bf16) | fp32
    device: str = "cuda"  # cuda: foreach AdamW temporaries; cpu: per-tensor
    lora: dict[str, dict[str, Any]] = field(default_factory=lambda: {
        "backbone": {"rank": 16, "targets": ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj",
                                             "down_proj"]},
        "expert": {"rank": 32, "targets": ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj",
                                           "down_proj"]}})
    text_tokens: int | None = None  # default: the config's max_text_len (prompts are padded to it)


def _decoder(g: Any) -> Decoder:
    return Decoder(g.hidden_size, g.intermediate_size, g.num_attention_heads, g.num_key_value_heads, g.head_dim)


def _vision(v: Any) -> Vision:
    return Vision(v.hidden_size, v.intermediate_size, v.num_attention_heads, v.num_hidden_layers, v.patch_size)


def parameter_counts(cfg: Any) -> dict[str, dict[str, int]]:
    """Parameters by part from the config alone (PaliGemma backbone, flow head): ``matrix`` (stored
    in the frozen dtype when frozen) and ``norm`` (normalization layers: always fp32)."""
    v, t, e = cfg.backbone.vision, cfg.backbone.text, cfg.expert
    dv, dt, de = v.hidden_size, t.hidden_size, e.hidden_size
    vis = _vision(v)
    vision = {"matrix": v.num_hidden_layers * (siglip_matrix_params(vis) + 4 * dv + v.intermediate_size + dv)
              + 3 * v.patch_size ** 2 * dv + dv + cfg.tokens_per_view * dv,
              "norm": v.num_hidden_layers * 4 * dv + 2 * dv}
    projector = {"matrix": dv * dt + dt, "norm": 0}
    lm = {"matrix": t.num_hidden_layers * _decoder(t).matrix_params + cfg.backbone.vocab_size * dt,
          "norm": (2 * t.num_hidden_layers + 1) * dt}
    expert = {"matrix": e.num_hidden_layers * _decoder(e).matrix_params, "norm": (2 * e.num_hidden_layers + 1) * de}
    a, st = cfg.max_action_dim, cfg.max_state_dim
    projections = {"matrix": st * de + de + a * de + de + 2 * de * de + de + de * de + de + de * a + a, "norm": 0}
    return {"vision": vision, "projector": projector, "language_model": lm, "expert": expert,
            "projections": projections}


TRAINABLE_PARTS = {"full-ft": ("vision", "projector", "language_model", "expert", "projections"),
                   "lora": ("vision", "projector", "projections"),
                   "lora-frozen-vision": ("projector", "projections"),
                   "expert-only": ("expert", "projections")}


def _lora_on(s: Setup) -> bool:
    return s.regime in ("lora", "lora-frozen-vision")


def weights_and_trainable(s: Setup) -> dict[str, Any]:
    """Stored weight bytes and trainable parameter counts of a setup."""
    cfg = s.config
    counts = parameter_counts(cfg)
    train = TRAINABLE_PARTS[s.regime]
    adapters = {}
    if _lora_on(s):
        t, e = cfg.backbone.text, cfg.expert
        adapters["backbone"] = t.num_hidden_layers * lora_params(_decoder(t), s.lora["backbone"]["rank"],
                                                                 s.lora["backbone"]["targets"])
        adapters["expert"] = e.num_hidden_layers * lora_params(_decoder(e), s.lora["expert"]["rank"],
                                                               s.lora["expert"]["targets"])
    low = 2 if s.precision == "bf16" else 4
    n_trainable = sum(sum(counts[p].values()) for p in train) + sum(adapters.values())
    frozen = [p for p in counts if p not in train]
    weights = 4 * n_trainable + sum(low * counts[p]["matrix"] + 4 * counts[p]["norm"] for p in frozen)
    v, t, e = cfg.backbone.vision, cfg.backbone.text, cfg.expert
    largest = {"vision": v.hidden_size * v.intermediate_size, "projector": v.hidden_size * t.hidden_size,
               "language_model": cfg.backbone.vocab_size * t.hidden_size, "expert": e.hidden_size * e.intermediate_size,
               "projections": 2 * e.hidden_size ** 2}
    return {"params": {k: sum(v.values()) for k, v in counts.items()}, "trainable_parts": list(train),
            "adapters": adapters, "n_trainable": n_trainable, "weights": weights,
            "largest_trainable": max(largest[p] for p in train)}


def segments(s: Setup) -> tuple[list[Segment], int]:
    """The step's segments in forward order (backward visits them in reverse), and the forward's
    transient working memory."""
    cfg, b = s.config, s.batch
    ckpt = s.checkpointing
    c = 2 if s.precision == "bf16" else 4
    train = TRAINABLE_PARTS[s.regime]
    lora = _lora_on(s)
    v, t, e = cfg.backbone.vision, cfg.backbone.text, cfg.expert
    vis, dec_b, dec_e = _vision(v), _decoder(t), _decoder(e)
    n_layers, n_past = cfg.num_layers, cfg.past_layers
    frames = cfg.input_frames
    views, patches = len(cfg.cameras), cfg.tokens_per_view
    text = s.text_tokens if s.text_tokens is not None else cfg.max_text_len
    l_past = (frames - 1) * views * patches if n_past else 0
    l_cur = views * patches + text
    l_after = l_cur + (1 if cfg.mode_spec.context_token and n_past < n_layers else 0)
    l_exp = 1 + cfg.action_horizon
    segs: list[Segment] = []
    forward_work = 0

    # --- vision tower (b * frames * views images of `patches` tokens) ------------------------
    if "vision" in train:
        tokens = b * frames * views * patches
        full = siglip_layer(vis, tokens, "train", c) + 2 * siglip_matrix_params(vis) * (c == 2)
        saved = tokens * 4 * v.hidden_size if ckpt else full  # checkpointed: the fp32 layer input
        pixels = b * frames * views * 3 * cfg.image_size[0] * cfg.image_size[1] * c
        conv = 3 * v.patch_size ** 2 * v.hidden_size
        segs.append(Segment("vision patch embedding", pixels + 2 * conv * (c == 2), 4 * conv))
        segs.append(Segment("vision layer", saved, 4 * siglip_matrix_params(vis),
                            full * ckpt + _grad_work(tokens, v.hidden_size, v.intermediate_size, c),
                            v.num_hidden_layers))
        segs.append(Segment("vision post-norm", tokens * (4 * v.hidden_size + 8)))
    if "projector" in train and "vision" in train:
        proj = v.hidden_size * t.hidden_size
        segs.append(Segment("projector", b * frames * views * patches * c * v.hidden_size + 2 * proj * (c == 2),
                            4 * proj))

    # --- the VLM decoder --------------------------------------------------------------------
    kind = "train" if "language_model" in train else ("lora" if lora else "none")
    stream = 4 if kind == "train" or s.precision != "bf16" else 2  # fp32 weights keep an fp32 residual stream
    rank, targets = (s.lora["backbone"]["rank"], s.lora["backbone"]["targets"]) if lora else (0, ())
    grads = 4 * dec_b.matrix_params if kind == "train" else 4 * lora_params(dec_b, rank, targets) if lora else 0
    copies = weight_copies(dec_b, kind, c, rank, targets)

    def block(name: str, tokens: int, keys: int, last: bool, layer_grads: int, layer_copies: int) -> None:
        nonlocal forward_work
        full = decoder_block(dec_b, b, tokens, keys, kind, c, stream, rank, targets)
        reached = decoder_block(dec_b, b, tokens, keys, kind, c, stream, rank, targets, post_attention=not last)
        work = _grad_work(b * tokens, t.hidden_size, t.intermediate_size, c) if kind != "none" else 0
        if ckpt and kind != "none":
            segs.append(Segment(name, b * tokens * stream * t.hidden_size, layer_grads, work + full))
        else:
            segs.append(Segment(name, reached + layer_copies, layer_grads, work, unreachable=full - reached))
        forward_work = max(forward_work, b * tokens * (3 * c * t.intermediate_size + 4 * t.hidden_size)
                           + b * tokens * keys * c)

    def rope(name: str, tokens: int, head_dim: int, nbytes: int) -> None:  # cos and sin, shared by a stream's blocks
        segs.append(Segment(f"rotary cos/sin, {name}", 2 * b * tokens * head_dim * nbytes))

    plan = backbone_blocks(cfg, l_past, l_cur, l_after)
    if kind != "none":
        for stream_name, tokens in plan["ropes"]:
            rope(stream_name, tokens, dec_b.head_dim, stream)
    # forward order; backward reaches the blocks in reverse: a layer's gradients are allocated at its last
    # block in forward order (the current stream), its weight copies are freed at its first (the past stream)
    first_use = {}
    for j, (_, layer, _, _, _) in enumerate(plan["blocks"]):
        first_use.setdefault(layer, j)
    last_use = {layer: j for j, (_, layer, *_rest) in enumerate(plan["blocks"])}
    for j, (name, layer, tokens, keys, last) in enumerate(plan["blocks"]):
        block(name, tokens, keys, last, layer_grads=grads if last_use[layer] == j else 0,
              layer_copies=copies if first_use[layer] == j else 0)
    if kind != "none" and not ckpt:  # the final norm's output reaches no loss (the flow head reads keys / values)
        segs[-1].unreachable += b * plan["final_tokens"] * (4 * t.hidden_size * (2 if kind == "train" else 1) + 4)
    if ckpt and kind != "none":  # checkpointed blocks keep the keys / values later streams attend
        keep = stream * 2 * dec_b.kv_heads * dec_b.head_dim * b * sum(plan["kept_keys"])
        segs.append(Segment("kept keys / values", keep))

    # --- the action expert: 1 state + H action tokens over [prefix keys at layer i, own] -------
    e_kind = "train" if "expert" in train else "lora" if lora else "frozen"
    e_rank, e_targets = (s.lora["expert"]["rank"], s.lora["expert"]["targets"]) if lora else (0, ())
    e_grads = 4 * dec_e.matrix_params if e_kind == "train" else 4 * lora_params(dec_e, e_rank, e_targets)
    e_stream = 4 if e_kind == "train" or s.precision != "bf16" else 2  # the suffix is cast to the expert's weight dtype
    kv_e = dec_e.kv_heads * dec_e.head_dim
    rope("expert", l_exp, dec_e.head_dim, e_stream)
    for i in range(n_layers):
        pk = plan["prefix_keys"][i]
        full = decoder_block(dec_e, b, l_exp, pk + l_exp, e_kind, c, e_stream, e_rank, e_targets)
        full_copies = full + weight_copies(dec_e, e_kind, c, e_rank, e_targets)
        work = _grad_work(b * l_exp, e.hidden_size, e.intermediate_size, c)
        if ckpt:
            own_prefix = c * 2 * kv_e * b * pk * (kind == "none")  # expert-only: its closures keep the prefix keys
            segs.append(Segment(f"expert block {i}", b * l_exp * e_stream * e.hidden_size + own_prefix, e_grads,
                                work + full))
        else:
            segs.append(Segment(f"expert block {i}", full_copies, e_grads, work))
    w, a, h = e.hidden_size, cfg.max_action_dim, cfg.action_horizon
    # action_in_proj, the time MLP (cat, silu), the final norm, action_out_proj; their weight copies under autocast
    io = b * (h * (c * a + 4 * c * w + c * w) + l_exp * (4 * w * (2 if e_kind == "train" else 1) + 4)
              + c * cfg.max_state_dim)
    io += 2 * (a * w + 3 * w * w + w * a + cfg.max_state_dim * w) * (c == 2)
    segs.append(Segment("expert input / output projections", io, 4 * (3 * w * w + 2 * a * w)))
    return segs, forward_work


def backbone_blocks(cfg: Any, l_past: int, l_cur: int, l_after: int) -> dict[str, Any]:
    """The decoder blocks a step runs, as ``context.py`` runs them (PaliGemma: bidirectional
    native attention): (name, layer, tokens, keys, last-of-its-stream) in forward order, the
    streams' rotary tables, the keys each layer leaves to the expert, and the keys checkpointed
    blocks keep alive."""
    from ..modes import JOINT, plan

    n_layers, n_past = cfg.num_layers, cfg.past_layers
    blocks, ropes, kept = [], [], []
    if l_past and plan(cfg, "bidirectional").path == JOINT:  # `full`: one joint sequence through every block
        joint = l_past + l_cur
        ropes.append(("joint", joint))
        blocks = [(f"all frames + text, block {i}", i, joint, joint, i == n_layers - 1) for i in range(n_layers)]
        return {"blocks": blocks, "ropes": ropes, "prefix_keys": [joint] * n_layers, "final_tokens": joint,
                "kept_keys": [joint] * n_layers}
    if l_past:  # the past on its own through blocks < n_past (its output feeds only the context token)
        ropes.append(("past frames", l_past))
        blocks += [(f"past frames, block {i}", i, l_past, l_past, i == n_past - 1 and cfg.mode != "contextvla")
                   for i in range(n_past)]
        kept += [l_past] * n_past
    ropes.append(("current", l_cur))
    if 0 < n_past < n_layers and l_past:
        ropes.append(("current after n", l_after))
    prefix_keys = []
    for i in range(n_layers):
        with_past = i < n_past and l_past > 0
        tokens = l_cur if (i < n_past or not l_past) else l_after
        keys = l_past + l_cur if with_past else tokens
        blocks.append((f"current, block {i}", i, tokens, keys, i == n_layers - 1))
        prefix_keys.append(keys)
        kept.append(keys)
    return {"blocks": blocks, "ropes": ropes, "prefix_keys": prefix_keys,
            "final_tokens": l_after if l_past else l_cur, "kept_keys": kept}


def frame_stack(s: Setup) -> int:
    """The step's frames stacked in fp32 (the forward's first peak: while they are normalized to
    [-1, 1], before the vision tower, three copies exist and nothing is saved yet)."""
    cfg = s.config
    frames = cfg.input_frames
    return s.batch * frames * len(cfg.cameras) * 3 * cfg.image_size[0] * cfg.image_size[1] * 4


def _grad_work(tokens: int, width: int, mlp: int, c: int) -> int:
    """Gradient temporaries while backward runs through one block: the MLP intermediates' grads
    (three of tokens x mlp) and a few fp32 grads of the residual stream."""
    return tokens * (3 * c * mlp + 4 * 4 * width)


def estimate(s: Setup) -> dict[str, Any]:
    """Predicted memory (bytes and GiB) of a steady-state training step (AdamW states allocated)."""
    if s.config.action_head != "flow" or s.config.backbone.family != "paligemma":
        raise NotImplementedError("the memory model covers the PaliGemma backbone with the flow (pi0) head")
    if s.config.mode_spec.vision_memory:  # its space-time vision layers are not modelled: measured rows only
        raise NotImplementedError("the memory model does not cover mode='mem' (the history in the vision tower); "
                                  "use the measured rows or `contextvla bench flops` (saved activations)")
    if s.regime not in REGIMES:
        raise ValueError(f"regime={s.regime!r} is not one of {sorted(REGIMES)}")
    wt = weights_and_trainable(s)
    segs, forward_work = segments(s)
    flat = [seg for seg in segs for _ in range(seg.count)]
    saved = sum(seg.saved for seg in flat)
    trainable = wt["n_trainable"]
    grads, optimizer, weights = 4 * trainable, 8 * trainable, wt["weights"]
    cache = 0
    if s.checkpointing and s.precision == "bf16":  # the autocast cache holds the weight copies until the forward ends
        cache = 2 * (trainable - sum(wt["adapters"].values())) + 2 * sum(wt["adapters"].values())
    forward = max(saved + sum(seg.unreachable for seg in flat) + cache + forward_work, 3 * frame_stack(s))
    remaining, accumulated, backward, where = saved, 0, 0, ""
    for seg in reversed(flat):
        accumulated += seg.grads
        here = remaining + min(accumulated, grads) + seg.transient
        if here > backward:
            backward, where = here, seg.name
        remaining -= seg.saved
    # AdamW's step: CUDA's foreach path makes one fp32 temporary per trainable tensor at once, the CPU's per tensor
    t_opt = 4 * trainable if s.device == "cuda" else 4 * wt["largest_trainable"]
    phases = {"forward": forward, "backward": backward, "optimizer": grads + t_opt}
    peak_phase = max(phases, key=phases.get)
    peak = weights + optimizer + phases[peak_phase]
    return {
        "weights": weights, "gradients": grads, "optimizer": optimizer, "activations": saved,
        "saved_in_forward": saved + sum(seg.unreachable for seg in flat),
        "autocast_cache": cache, "phases": phases, "peak_phase": peak_phase, "backward_peak_at": where,
        "peak": peak, "peak_gib": peak / GB, "trainable": trainable, "params": sum(wt["params"].values()),
        "segments": [dataclasses.asdict(x) for x in segs],
    }


def history_curve(config: Any, modes: Sequence[str] = ("full", "contextvla"), frames: Sequence[int] = (1, 2, 4, 8),
                  key: str = "peak", **setup: Any) -> dict[str, list[float]]:
    """Predicted GiB (``key``: "peak" or "activations") against history length (frames, current
    included; 1 = single) per mode."""
    out: dict[str, list[float]] = {}
    for mode in modes:
        out[mode] = [estimate(Setup(config.replace(mode="single" if f == 1 else mode, num_frames=f),
                                    **setup))[key] / GB for f in frames]
    return out
