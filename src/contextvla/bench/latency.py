"""Inference latency per policy call: ``single``, ``full``, ``contextvla`` and ``mem``, without and with the cache.

All rows run in one process on the same weights (the modes differ only in the config, so every
row is a view of one policy sharing its modules), with warm-up, fixed threads and the rows
interleaved rep by rep (a slow moment on a shared machine hits every row alike). Rows:

- ``single``: one frame (pi0's cost), ``predict_action_chunk``;
- ``full``: all frames through all blocks, ``predict_action_chunk``;
- ``contextvla``: compression at block n, uncached ``predict_action_chunk``;
- ``contextvla+cache``: ``inference.StreamingPolicy`` over an episode (a frame every control step,
  a call every ``n_action_steps``): the critical path of the call only; the past's preparation
  (its frames' image tokens, ``encode_past``) is measured separately (``prepare_*``);
- ``mem``: MEM-style video memory (all frames through the vision tower's space-time layers, the
  current frame's tokens to the VLM), uncached ``predict_action_chunk``;
- ``mem+cache``: the same through ``StreamingPolicy``: the critical path is the vision tower on the
  current frame attending to the past frames' cached keys/values, then single's VLM path; the
  past's preparation (its frames' features, ``memory_path.memory_past``) is off the path.
  Backbones without a SigLIP tower (Qwen2.5-VL) skip the two ``mem`` rows (``skipped_rows``).

A phase breakdown (vision tower, past frames through blocks < past_layers, current frame + text
through blocks < n and >= n, expert denoising) says where each row's time goes.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from .. import context, memory_path
from ..config import ContextVLAConfig
from ..history import FrameHistory
from ..modes import CURRENT, JOINT, MEMORY, SPLIT
from .common import (  # noqa: F401
    DTYPES,
    bar_chart,
    bench_config,
    build_policy,
    machine_info,
    shared_view,
    summarize,
    sync,
    synthetic_fast_tokenizer,
)

ROWS = ("single", "full", "contextvla", "contextvla+cache", "mem", "mem+cache")
OPTIONAL_ROWS = ("full+cache", "full_causal", "full_causal+cache", "drop")
ROW_MODES = {  # what each row computes (context.BLOCK_RULES), written into every result
    "single": "single: the current frame only, the backbone's own attention",
    "full": "full: all frames through every block with the backbone's own attention (PaliGemma: bidirectional "
            "over all frames and the text, so its past cannot be cached)",
    "full_causal": "full_causal: all frames through every block under the paper's causal rule (cacheable)",
    "contextvla": "contextvla: causal rule in blocks < n, context token, the backbone's own attention from n on",
    "drop": "drop: as contextvla, the past discarded at block n without a context token",
    "mem": "mem: MEM-style video memory, every mem_temporal_every-th vision layer attends across frames per patch; "
           "only the current frame's tokens reach the VLM (single's path)",
}
PAPER_TABLE5_MS = {"full": 227.2, "contextvla": 129.9, "contextvla+cache": 96.3,
                   "_note": "ContextVLA paper, Table 5: pi0, 8 frames, one A100"}
TASK = "pick up the red cube and place it in the bowl"  # 47 tokens with the bytes tokenizer (pi0 pads to 48)


# ----------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------
def _frame_obs(cfg: ContextVLAConfig, b: int, g: torch.Generator) -> dict[str, Any]:
    h, w = cfg.image_size
    obs: dict[str, Any] = {f"observation.images.{c}": torch.rand(b, 3, h, w, generator=g) for c in cfg.cameras}
    obs["observation.state"] = torch.randn(b, cfg.state_dim, generator=g)
    obs["task"] = [TASK] * b
    return obs


def _window_batch(cfg: ContextVLAConfig, frames: FrameHistory, obs: dict[str, Any]) -> dict[str, Any]:
    """The uncached policy's multi-frame batch for the current step of ``frames`` (raw observations)."""
    items, pads = frames.window()
    batch = {k: v for k, v in obs.items() if not k.startswith("observation.images.")}
    b = len(obs["task"])
    for c in cfg.cameras:
        key = f"observation.images.{c}"
        batch[key] = torch.stack([it[key] for it in items], dim=1)
        batch[key + "_is_pad"] = torch.tensor(pads, dtype=torch.bool).expand(b, -1)
    return batch


def _random_batch(cfg: ContextVLAConfig, b: int, seed: int) -> dict[str, Any]:
    g = torch.Generator().manual_seed(seed)
    hist = FrameHistory(cfg.num_frames, 1)
    for _ in range(cfg.num_frames):
        obs = _frame_obs(cfg, b, g)
        hist.push(obs)
    return _window_batch(cfg, hist, obs)


# ----------------------------------------------------------------------------------------------
# rows: each is a callable doing one policy call and returning (critical ms, preparation ms | None)
# ----------------------------------------------------------------------------------------------
class UncachedRow:
    def __init__(self, policy: Any, batch: dict[str, Any], noise: torch.Tensor):
        self.policy, self.batch, self.noise = policy, batch, noise

    def __call__(self) -> tuple[float, None]:
        t = time.perf_counter()
        self.policy.predict_action_chunk(self.batch, noise=self.noise)
        sync(self.noise.device)
        return (time.perf_counter() - t) * 1e3, None


class CachedRow:
    """An episode through ``StreamingPolicy``: a frame every control step, a call every n_action_steps."""

    def __init__(self, policy: Any, b: int, noise: torch.Tensor, seed: int, background: bool = False):
        from ..inference import StreamingPolicy

        self.cfg = policy.config
        self.policy = policy
        self.stream = StreamingPolicy(policy, background=background)
        self.noise = noise
        self.g = torch.Generator().manual_seed(seed)
        self.b = b
        self.raw = FrameHistory(self.cfg.num_frames, self.cfg.frame_stride)  # for the exactness check
        self.hits = 0
        self.last: tuple[dict[str, Any], torch.Tensor] | None = None

    def __call__(self) -> tuple[float, float]:
        n = self.cfg.n_action_steps if self.stream.steps else 1
        for _ in range(n - 1):  # the steps executing the previous chunk: frames arrive, no call
            obs = _frame_obs(self.cfg, self.b, self.g)
            self.raw.push(obs)
            self.stream.push_observation(obs)
        self.stream.prepare()  # the robot is still executing the chunk: let the preparation finish
        obs = _frame_obs(self.cfg, self.b, self.g)
        self.raw.push(obs)
        chunk = self.stream.predict_chunk(obs, noise=self.noise)
        timings = self.stream.timings
        self.hits += bool(timings["cache_hit"])
        self.last = (_window_batch(self.cfg, self.raw, obs), chunk)
        return timings["critical_ms"], timings["prepare_ms"]

    def max_abs_diff(self) -> float:
        """Cached vs uncached actions for the last call's window, same noise."""
        batch, chunk = self.last
        ref = self.policy.predict_action_chunk(batch, noise=self.noise)
        return float((ref.float() - chunk.float()).abs().max())


def interleave(rows: dict[str, Callable[[], tuple[float, float | None]]], reps: int, warmup: int,
               log: Callable[[str], None] | None = None) -> dict[str, dict[str, list[float]]]:
    """Run the rows round-robin: ``warmup`` untimed rounds, then ``reps`` timed ones."""
    out = {name: {"ms": [], "prepare_ms": []} for name in rows}
    for r in range(warmup + reps):
        for name, row in rows.items():
            ms, prep = row()
            if r >= warmup:
                out[name]["ms"].append(ms)
                if prep is not None:
                    out[name]["prepare_ms"].append(prep)
        if log and (r + 1) % 5 == 0:
            log(f"  round {r + 1}/{warmup + reps}")
    return out


# ----------------------------------------------------------------------------------------------
# phases
# ----------------------------------------------------------------------------------------------
def _timer(device: torch.device) -> Callable[[], float]:
    def now() -> float:
        sync(device)
        return time.perf_counter()
    return now


def phases_of(policy: Any, batch: dict[str, Any], noise: torch.Tensor, split_at: int,
              cached_past: Any = None) -> dict[str, float]:
    """One call split into phases (ms). ``cached_past``: the streaming call (past precomputed: a
    ``context.PastCache``, or for mode="mem" the vision tower's ``TemporalCache``). For mem, ``vision``
    is the current frame's whole tower (features + space-time layers attending to the past) plus the
    past frames' features, and ``past_blocks`` the past frames through the tower's space-time layers."""
    cfg, bb = policy.config, policy.backbone
    now = _timer(noise.device)
    marks: dict[str, float] = {}
    layer = bb.layers[split_at] if 0 < split_at < len(bb.layers) else None

    def mark(*_: Any) -> None:  # a pre-hook must return None (a value would replace the input)
        marks.setdefault("split", now())

    hook = layer.input_layernorm.register_forward_pre_hook(mark) if layer is not None else None
    try:
        with torch.no_grad():
            t0 = now()
            obs = policy.prepare_observation(batch)
            t1 = now()
            how = context.plan(bb, cfg)
            current, past, window, vision_ms, past_ms = _vision_and_past(policy, how, obs, cached_past, now)
            marks.clear()
            t3 = now()
            text = bb.embed_text(obs["text_ids"])
            # joint: the past sees the present, one sequence (its past blocks are in the current columns)
            prefix = context.encode_call(bb, cfg, how, current, past, text, obs["text_valid"], window=window,
                                         frame_pad=obs["frame_pad"])
            t4 = now()
            policy.decode(prefix, obs["state"], noise)
            t5 = now()
    finally:
        if hook is not None:
            hook.remove()
    split = marks.get("split", t4)
    return {"inputs_ms": (t1 - t0) * 1e3, "vision_ms": vision_ms, "past_blocks_ms": past_ms,
            "current_blocks_lt_n_ms": (split - t3) * 1e3, "current_blocks_ge_n_ms": (t4 - split) * 1e3,
            "expert_ms": (t5 - t4) * 1e3, "total_ms": (t5 - t0) * 1e3}


def _vision_and_past(policy: Any, how: Any, obs: dict[str, Any], cached_past: Any, now: Callable[[], float]):
    """The vision tower and the past's work of one call (the first three stages of ``context.encode``):
    (the current frame's image tokens, the past, the window for the joint path, vision ms, past ms)."""
    cfg, bb = policy.config, policy.backbone
    images, pad = obs["images"], obs["frame_pad"]
    if cached_past is not None or how.path == CURRENT:
        images = images[:, -1:]
    t = now()
    feats = context.embed_window(bb, cfg, how, images)
    t_feats = now()
    past = cached_past
    if cached_past is None and how.path in (SPLIT, MEMORY):
        past = context.prepare_past(bb, cfg, how, feats[:, :-1], pad[:, :-1])
    t_past = now()
    current = context.current_tokens(bb, cfg, how, feats[:, -1], past)  # mem: the current frame's space-time layers
    window = feats if how.path == JOINT else None
    return current, past, window, (t_feats - t + now() - t_past) * 1e3, (t_past - t_feats) * 1e3


def phase_table(views: dict[str, Any], batch: dict[str, Any], noise: torch.Tensor, reps: int) -> dict[str, Any]:
    split = views["contextvla"].config.compress_layer
    ctx = views["contextvla"]
    obs = ctx.prepare_observation(batch)
    emb = context.embed_frames(ctx.backbone, obs["images"])
    with torch.no_grad():
        cached = context.encode_past(ctx.backbone, ctx.config, emb[:, :-1], obs["frame_pad"][:, :-1])
    single_batch = _last_frame(batch)
    cases = {"single": (views["single"], single_batch, None), "full": (views["full"], batch, None),
             "contextvla": (ctx, batch, None), "contextvla+cache": (ctx, batch, cached)}
    if "mem" in views:
        mem = views["mem"]
        feats = memory_path.memory_features(mem.backbone, mem.config, obs["images"][:, :-1])
        with torch.no_grad():
            mem_past = memory_path.memory_past(mem.backbone, mem.config, feats, obs["frame_pad"][:, :-1])
        cases.update({"mem": (mem, batch, None), "mem+cache": (mem, batch, mem_past)})
    samples: dict[str, list[dict[str, float]]] = {k: [] for k in cases}
    for _ in range(reps):
        for name, (pol, bt, past) in cases.items():
            samples[name].append(phases_of(pol, bt, noise, split, past))
    out: dict[str, Any] = {}
    for name, rows in samples.items():
        out[name] = {k: sorted(r[k] for r in rows)[len(rows) // 2] for k in rows[0]}
    out["_note"] = (f"medians of {reps}; blocks split at n={split}; contextvla+cache's past_blocks are off the path "
                    "(prepared before the call); expert = all denoising steps; mem: vision = the current frame's "
                    "whole tower (+ the past frames' features), past_blocks = the past frames through the tower's "
                    "space-time layers (off the path for mem+cache)")
    return out


def _last_frame(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: (v[:, -1:] if k.startswith("observation.images.") else v) for k, v in batch.items()}


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------
def run_latency(preset: str = "cpu-small", *, frames: int = 8, views: int = 2, reps: int = 20, warmup: int = 3,
                threads: int | None = 2, device: str = "cpu", dtype: str = "float32", heads: Sequence[str] = ("flow",),
                batch_size: int = 1, compress_layer: int | None = None, background: bool = False,
                extra_rows: Sequence[str] = (), phases: bool = True, phase_reps: int | None = None, seed: int = 0,
                overrides: dict[str, Any] | None = None, log: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Median / p90 ms per policy call for each row and head; see the module docstring.

    ``overrides``: further config fields (``ContextVLAConfig.replace`` style, nested as dicts)."""
    log = log or (lambda s: None)
    if threads:
        torch.set_num_threads(threads)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError("--device cuda but torch.cuda.is_available() is False")
    if preset == "pi0" and not device.startswith("cuda"):
        warnings.warn("the pi0 preset (PaliGemma-3B + 300M expert dims) on a CPU takes many seconds per call; "
                      "use --device cuda, or fewer --reps", stacklevel=2)
    unknown = set(extra_rows) - set(OPTIONAL_ROWS)
    if unknown:
        raise ValueError(f"unknown extra rows {sorted(unknown)}; known: {OPTIONAL_ROWS}")
    result: dict[str, Any] = {
        "benchmark": "latency", "preset": preset, "frames": frames, "views": views, "batch_size": batch_size,
        "device": device, "dtype": dtype, "threads": torch.get_num_threads(), "reps": reps, "warmup": warmup,
        "background": background, "overrides": overrides or {}, "rows": list(ROWS) + list(extra_rows), "heads": {},
        "paper_table5_ms": PAPER_TABLE5_MS, "machine": machine_info(device),
    }
    for head in heads:
        try:
            cfg = bench_config(preset, frames=frames, views=views, head=head, compress_layer=compress_layer,
                               **(overrides or {}))
            base = build_policy(cfg, device, dtype, seed)
        except (ValueError, ImportError, NotImplementedError) as e:
            log(f"head {head!r}: skipped ({e})")
            result["heads"][head] = {"error": f"{type(e).__name__}: {e}"}
            continue
        result["heads"][head] = _bench_head(base, cfg, batch_size, reps, warmup, background, extra_rows,
                                            phases, phase_reps, seed, log)
        del base
    return result


def _bench_head(base: Any, cfg: ContextVLAConfig, b: int, reps: int, warmup: int, background: bool,
                extra_rows: Sequence[str], phases: bool, phase_reps: int | None, seed: int,
                log: Callable[[str], None]) -> dict[str, Any]:
    device = base.device
    views = {"single": shared_view(base, mode="single", num_frames=1), "full": shared_view(base, mode="full"),
             "full_causal": shared_view(base, mode="full_causal"), "contextvla": base,
             "drop": shared_view(base, mode="drop")}
    skipped_rows: dict[str, str] = {}
    try:  # mode="mem" needs a SigLIP tower: Qwen2.5-VL presets skip its rows
        views["mem"] = shared_view(base, mode="mem")
    except ValueError as e:
        skipped_rows.update({"mem": str(e), "mem+cache": str(e)})
    batch = _random_batch(cfg, b, seed + 1)
    noise = torch.randn(b, cfg.action_horizon, cfg.max_action_dim, generator=torch.Generator().manual_seed(seed + 2))
    noise = noise.to(device)
    rows: dict[str, Any] = {
        "single": UncachedRow(views["single"], _last_frame(batch), noise),
        "full": UncachedRow(views["full"], batch, noise),
        "contextvla": UncachedRow(base, batch, noise),
        "contextvla+cache": CachedRow(base, b, noise, seed + 3, background),
    }
    if "mem" in views:
        rows["mem"] = UncachedRow(views["mem"], batch, noise)
        rows["mem+cache"] = CachedRow(views["mem"], b, noise, seed + 3, background)
    for name in extra_rows:
        mode, cached = name.removesuffix("+cache"), name.endswith("+cache")
        rows[name] = (CachedRow(views[mode], b, noise, seed + 3, background) if cached
                      else UncachedRow(views[mode], batch, noise))
    log(f"{cfg.preset} / {cfg.action_head}: {cfg.num_frames} frames x {len(cfg.cameras)} views, "
        f"{context.frame_tokens(cfg)} tokens per frame, n={cfg.compress_layer} of {cfg.num_layers} blocks, "
        f"{reps} reps after {warmup} warm-up")
    raw = interleave(rows, reps, warmup, log)
    out: dict[str, Any] = {"config": {
        "num_frames": cfg.num_frames, "cameras": list(cfg.cameras), "image_size": list(cfg.image_size),
        "tokens_per_frame": context.frame_tokens(cfg), "compress_layer": cfg.compress_layer,
        "num_layers": cfg.num_layers, "frame_stride": cfg.frame_stride, "n_action_steps": cfg.n_action_steps,
        "vision_layers": cfg.backbone.vision.num_hidden_layers,
        "mem_temporal_layers": views["mem"].config.mem_temporal_layers if "mem" in views else None,
        "action_horizon": cfg.action_horizon, "num_inference_steps": cfg.num_inference_steps,
        "params": sum(p.numel() for p in base.parameters())},
        "row_modes": {name: ROW_MODES[name.removesuffix("+cache")] + (
            "; +cache: inference.StreamingPolicy (past prepared off the critical path)" if name.endswith("+cache")
            else "") for name in rows},
        "rows": {}, "skipped_rows": skipped_rows}
    for name, r in raw.items():
        row = summarize(r["ms"])
        if r["prepare_ms"]:
            prep = summarize(r["prepare_ms"])
            row.update(prepare_median_ms=prep["median_ms"], prepare_p90_ms=prep["p90_ms"])
        if isinstance(rows[name], CachedRow):
            row["past_cached"] = rows[name].stream.caches_past
            row["cache_hits"] = rows[name].hits
            row["calls"] = warmup + reps
            row["max_abs_diff_vs_uncached"] = rows[name].max_abs_diff()
            rows[name].stream.close()
        out["rows"][name] = row
    med = {k: v["median_ms"] for k, v in out["rows"].items()}
    out["ratios"] = {k: {"speedup_vs_full": med["full"] / v, "vs_single": v / med["single"]} for k, v in med.items()}
    cache = out["ratios"]["contextvla+cache"]
    out["targets"] = {
        "cache_speedup_vs_full >= 3": {"value": cache["speedup_vs_full"], "met": cache["speedup_vs_full"] >= 3.0},
        "cache_vs_single <= 1.15": {"value": cache["vs_single"], "met": cache["vs_single"] <= 1.15},
    }
    if phases:
        log("  phase breakdown")
        ph = out["phases"] = phase_table(views, batch, noise, phase_reps or max(5, reps // 2))
        prefix = {k: v["total_ms"] - v["expert_ms"] for k, v in ph.items() if not k.startswith("_")}
        out["phase_ratios"] = {
            "prefix_speedup_vs_full": {k: prefix["full"] / v for k, v in prefix.items()},
            "expert_share": {k: ph[k]["expert_ms"] / ph[k]["total_ms"] for k in prefix},
            "_note": "prefix = everything before the head (inputs, vision tower, backbone blocks); "
                     "expert_share = head time / call time",
        }
    return out


# ----------------------------------------------------------------------------------------------
# output
# ----------------------------------------------------------------------------------------------
def format_table(result: dict[str, Any]) -> str:
    lines = []
    for head, res in result["heads"].items():
        lines.append(f"latency per policy call: preset {result['preset']}, head {head}, {result['frames']} frames x "
                     f"{result['views']} views, batch {result['batch_size']}, {result['device']} {result['dtype']}, "
                     f"{result['threads']} threads, {result['reps']} reps")
        if "error" in res:
            lines.append(f"  skipped: {res['error']}")
            continue
        lines.append(f"  {'row':<18} {'median ms':>10} {'p90 ms':>9} {'speedup vs full':>16} {'x single':>9} "
                     f"{'prep ms':>9}")
        for name, row in res["rows"].items():
            ratio = res["ratios"][name]
            prep = row.get("prepare_median_ms")
            lines.append(f"  {name:<18} {row['median_ms']:>10.1f} {row['p90_ms']:>9.1f} "
                         f"{ratio['speedup_vs_full']:>15.2f}x {ratio['vs_single']:>8.2f}x "
                         f"{'' if prep is None else f'{prep:.1f}':>9}")
        for name in ("contextvla+cache", "mem+cache"):
            if name in res["rows"]:
                cache = res["rows"][name]
                lines.append(f"  {name}: {cache['cache_hits']}/{cache['calls']} calls hit the prepared past; "
                             f"max |cached - uncached| = {cache['max_abs_diff_vs_uncached']:.2e}")
        for name, why in res.get("skipped_rows", {}).items():
            lines.append(f"  {name}: skipped ({why})")
        for name, t in res["targets"].items():
            lines.append(f"  target {name}: {t['value']:.2f} ({'met' if t['met'] else 'MISSED'})")
        if "phases" in res:
            keys = [k for k in res["phases"]["single"] if k != "total_ms"]
            lines.append("  phases (ms): " + " | ".join(k.replace("_ms", "") for k in keys))
            for name, ph in res["phases"].items():
                if not name.startswith("_"):
                    lines.append(f"    {name:<18} " + " ".join(f"{ph[k]:>8.1f}" for k in keys))
            pr = res["phase_ratios"]
            lines.append("  prefix (all but the head) speedup vs full: " + ", ".join(
                f"{k} {v:.2f}x" for k, v in pr["prefix_speedup_vs_full"].items()))
            lines.append("  head share of the call: "
                         + ", ".join(f"{k} {v:.0%}" for k, v in pr["expert_share"].items()))
    lines.append("paper (Table 5, pi0 on an A100): full 227.2 / contextvla 129.9 / contextvla+cache 96.3 ms")
    return "\n".join(lines)


def write_outputs(result: dict[str, Any], out: str | Path) -> tuple[Path, Path | None]:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    png = None
    heads = [(h, r) for h, r in result["heads"].items() if "rows" in r]
    if heads:
        labels, vals, errs = [], [], []
        for head, res in heads:
            for name, row in res["rows"].items():
                labels.append(name if len(heads) == 1 else f"{head}:{name}")
                vals.append(row["median_ms"])
                errs.append(row["p90_ms"] - row["median_ms"])
        png = bar_chart(out.with_suffix(".png"), f"latency per call, {result['preset']} ({result['device']} "
                        f"{result['dtype']}); bars: median, whiskers: p90", labels, vals, [[0] * len(errs), errs])
    return out, png
