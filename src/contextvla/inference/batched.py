"""Several robots' calls as one forward: the rows of a batch, each with its own history and cache.

A fleet served by one policy (``serve``'s batching scheduler) has many ``StreamingPolicy``
wrappers sharing one read-only policy. Their calls that arrive together are computed here as
ONE forward: ``compute_jobs(jobs)`` takes the ``ChunkJob`` of each wrapper (``begin_chunk``:
its current frame, its own prepared past, text, state, noise, RTC inputs, hold action) and runs
the stages of ``context.encode`` once over the rows (the current frames through the vision
tower in one call, every row attending only to its own past keys: the pasts are stacked along
the batch dimension, the attention masks are per row), then the head once. ``prepare_pending``
computes the next calls' pasts of several wrappers in one ``prepare_past`` call (``defer=True``
wrappers leave them pending). ``predict_batches`` does the same for whole windows (client-side
history, or no cache): one ``encode`` and one ``decode`` over the concatenated batches.

What makes rows differ from one-by-one calls, and what does not:

- rows never mix: every op is row-wise (a row's keys are its own, masks are (B, q, k)), so a
  row does not depend on the other rows' frames, pasts, noise or prompts, bit for bit
  (tests: ``tests/test_serve_batching.py``);
- a GEMM takes its kernel by shape (MKL: another one for 1-3 rows than for >= 4), so the heads'
  projections of one vector per sample run row by row in eval mode (``heads.base.per_sample``);
  token sequences take one kernel whatever the batch;
- prompts of unequal length would be padded to the longest, and a padded row's reductions
  (softmax over more keys) round differently: rows are grouped by prompt length instead.

With both, batched chunks are bitwise the one-by-one chunks in fp32 (docs/serving.md "Batching").
Rows are grouped by what must be the same across one call: the prompt's token count, a real-time
chunking guide or none (and its ``max_guidance_weight``), a hold action or none, the head's extra
inputs (their keys). Each group is one forward.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from .. import context
from ..heads.rtc import RTCGuide
from ..modes import JOINT
from .streaming import ChunkJob, StreamingPolicy, _Frame

__all__ = ["compute_jobs", "prepare_pending", "predict_batches", "cat_past", "split_past", "group_rows"]


# ----------------------------------------------------------------------------------------------
# batch dimension of the prepared pasts
# ----------------------------------------------------------------------------------------------
def cat_past(pasts: Sequence[Any]) -> Any:
    """Stack the rows of ``PastCache`` / ``TemporalCache`` objects (same layout) along the batch dimension."""
    first = pasts[0]
    if len(pasts) == 1:
        return first
    kv = [(torch.cat([p.kv[i][0] for p in pasts]), torch.cat([p.kv[i][1] for p in pasts]))
          for i in range(len(first.kv))]
    valid = torch.cat([p.valid for p in pasts])
    if isinstance(first, context.PastCache):
        ctx = None if first.context is None else torch.cat([p.context for p in pasts])
        ctx_valid = None if first.context_valid is None else torch.cat([p.context_valid for p in pasts])
        return context.PastCache(kv=kv, valid=valid, frame_ids=first.frame_ids,
                                 hidden=torch.cat([p.hidden for p in pasts]), context=ctx, context_valid=ctx_valid)
    return type(first)(kv=kv, valid=valid)


def split_past(past: Any, sizes: Sequence[int]) -> list[Any]:
    """The inverse of ``cat_past``: ``sizes`` rows each (``TemporalCache`` rows are samples x views)."""
    rows = past.valid.shape[0]
    per = rows // sum(sizes)  # mode="mem": one row per camera view
    out, start = [], 0
    for n in sizes:
        s = slice(start * per, (start + n) * per)
        kv = [(k[s], v[s]) for k, v in past.kv]
        if isinstance(past, context.PastCache):
            out.append(context.PastCache(kv=kv, valid=past.valid[s], frame_ids=past.frame_ids, hidden=past.hidden[s],
                                         context=None if past.context is None else past.context[s],
                                         context_valid=None if past.context_valid is None else past.context_valid[s]))
        else:
            out.append(type(past)(kv=kv, valid=past.valid[s]))
        start += n
    return out


# ----------------------------------------------------------------------------------------------
# frames of several wrappers through the vision tower at once
# ----------------------------------------------------------------------------------------------
def _embed(owner: StreamingPolicy, frames: Sequence[_Frame]) -> None:
    """Image tokens of the frames (of any wrappers sharing ``owner``'s policy) that have none yet, in one
    vision-tower call: each frame's rows are stacked along the batch dimension."""
    todo = [f for f in dict.fromkeys(frames) if f.tokens is None]
    if not todo:
        return
    if len({f.pixels.shape[0] for f in todo}) > 1:  # wrappers of different batch sizes: one call per size
        for b in sorted({f.pixels.shape[0] for f in todo}):
            _embed(owner, [f for f in todo if f.pixels.shape[0] == b])
        return
    pixels = torch.cat([f.pixels for f in todo])[:, None]  # (sum B, 1, V, 3, H, W)
    tokens = context.embed_window(owner.policy.backbone, owner.config, owner.plan, pixels)[:, 0]
    b = todo[0].pixels.shape[0]
    for j, f in enumerate(todo):
        f.tokens, f.ready, f.pixels = tokens[j * b:(j + 1) * b], None, None


def _stack(frames_per_row: Sequence[Sequence[_Frame]]) -> torch.Tensor:
    """(sum B, T, V*P, D): each row's frames, oldest first."""
    return torch.cat([torch.stack([f.tokens for f in frames], dim=1) for frames in frames_per_row])


def _pads(pads_per_row: Sequence[Sequence[bool]], sizes: Sequence[int], device: torch.device) -> torch.Tensor:
    return torch.cat([torch.tensor(p, dtype=torch.bool, device=device).expand(n, -1)
                      for p, n in zip(pads_per_row, sizes)])


def _past_of(owner: StreamingPolicy, items: Sequence[Sequence[_Frame]], pads: Sequence[Sequence[bool]],
             sizes: Sequence[int]) -> Any:
    """One ``prepare_past`` over several rows' past frames (every window has T-1 frames: no padding added)."""
    _embed(owner, [f for row in items for f in row])
    embeds = _stack(items)
    pad = _pads(pads, sizes, embeds.device)
    return context.prepare_past(owner.policy.backbone, owner.config, owner.plan, embeds, pad)


def prepare_pending(streams: Sequence[StreamingPolicy]) -> float:
    """The pasts that ``defer=True`` wrappers left pending, in one batched call; returns its milliseconds."""
    todo = [(s, p) for s in streams if (p := s.take_pending()) is not None]
    if not todo:
        return 0.0
    t = time.perf_counter()
    owner = todo[0][0]
    sizes = [p[0][0].pixels.shape[0] if p[0][0].pixels is not None else p[0][0].tokens.shape[0] for _, p in todo]
    try:
        past = _past_of(owner, [p[0] for _, p in todo], [p[1] for _, p in todo], sizes)
        for (_, p), row in zip(todo, split_past(past, sizes)):
            p[2].set_result(row)
    except Exception as e:  # each wrapper's call then finds the error in its future
        for _, p in todo:
            if not p[2].done():
                p[2].set_exception(e)
        raise
    ms = (time.perf_counter() - t) * 1e3
    for s, _ in todo:
        with s._lock:
            s._prep_ms += ms / len(todo)
    return ms


# ----------------------------------------------------------------------------------------------
# rows that can share one forward
# ----------------------------------------------------------------------------------------------
def _guide(policy: Any, rtc: Any, device: torch.device) -> RTCGuide | None:
    return None if rtc is None else policy.rtc_guide(rtc, 1, device)


def group_rows(keys: Sequence[Any]) -> list[list[int]]:
    """Indices grouped by equal key, in order of first appearance."""
    groups: dict[Any, list[int]] = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    return list(groups.values())


def _row_key(tokens: int, guide: RTCGuide | None, hold: Any, head_inputs: Mapping[str, Any]) -> tuple:
    extra = tuple(sorted((k, None if torch.is_tensor(v) else repr(v)) for k, v in head_inputs.items()))
    return (tokens, None if guide is None else guide.max_guidance_weight, hold is None, extra)


def _cat_guides(guides: Sequence[RTCGuide | None]) -> RTCGuide | None:
    if guides[0] is None:
        return None
    return RTCGuide(target=torch.cat([g.target for g in guides]),
                    weights=torch.cat([g.weights.expand(g.target.shape[0], -1, -1) for g in guides]),
                    max_guidance_weight=guides[0].max_guidance_weight)


def _cat_text(ids: Sequence[torch.Tensor], valid: Sequence[torch.Tensor],
              pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Prompts of several rows padded to the longest (one length per group: no padding added)."""
    n = max(x.shape[1] for x in ids)
    ids = [torch.nn.functional.pad(x, (0, n - x.shape[1]), value=pad_id) for x in ids]
    valid = [torch.nn.functional.pad(v, (0, n - v.shape[1]), value=False) for v in valid]
    return torch.cat(ids), torch.cat(valid)


def _cat_inputs(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    return {k: (torch.cat([r[k] for r in rows]) if torch.is_tensor(v) else v) for k, v in rows[0].items()}


def _decode(policy: Any, prefix: Any, state: torch.Tensor, noise: torch.Tensor | None, holds: Sequence[Any],
            guides: Sequence[RTCGuide | None], head_inputs: Sequence[Mapping[str, Any]]) -> torch.Tensor:
    extra = _cat_inputs(head_inputs)
    guide = _cat_guides(guides)
    if guide is not None:
        extra["guide"] = guide
    hold = None if holds[0] is None else torch.cat([torch.as_tensor(h) for h in holds])
    return policy.decode(prefix, state, noise, hold_action=hold, **extra)


def _split(x: torch.Tensor, sizes: Sequence[int]) -> list[torch.Tensor]:
    return list(torch.split(x, list(sizes)))


# ----------------------------------------------------------------------------------------------
# the calls
# ----------------------------------------------------------------------------------------------
def compute_jobs(jobs: Sequence[ChunkJob]) -> list[torch.Tensor]:
    """The chunks (B_i, H, action_dim) of ``ChunkJob``s of wrappers sharing one policy and config, one
    forward per group of compatible rows (see the module doc); sets each wrapper's ``timings``."""
    if not jobs:
        return []
    owner = jobs[0].owner
    for j in jobs:
        if j.owner.policy is not owner.policy or j.owner.config != owner.config:
            raise ValueError("compute_jobs: the jobs' wrappers must share one policy and config")
        if j.noise is None:
            raise ValueError("compute_jobs: every job needs its noise (the row's own draw)")
    t0 = time.perf_counter()
    policy = owner.policy
    guides = [_guide(policy, j.rtc, j.state.device) for j in jobs]
    out: list[torch.Tensor | None] = [None] * len(jobs)
    forward_rows = [0] * len(jobs)
    for idx in group_rows([_row_key(j.ids.shape[1], g, j.hold_action, j.head_inputs) for g, j in zip(guides, jobs)]):
        group = [jobs[i] for i in idx]
        chunks = _compute_group(owner, group, [guides[i] for i in idx])
        for i, c in zip(idx, chunks):
            out[i], forward_rows[i] = c, len(idx)
    ms = (time.perf_counter() - t0) * 1e3
    for j, rows in zip(jobs, forward_rows):
        with j.owner._lock:
            prep, j.owner._prep_ms = j.owner._prep_ms, 0.0
        j.owner.timings = {"critical_ms": (time.perf_counter() - j.t0) * 1e3, "waited_ms": 0.0, "prepare_ms": prep,
                           "cache_hit": j.prepared is not None if owner.plan.uses_past and owner.caches_past else None,
                           "past_cached": owner.caches_past, "step": j.step, "batch_ms": ms, "batch_rows": len(jobs),
                           "forward_rows": rows}
    return out  # type: ignore[return-value]


def _compute_group(owner: StreamingPolicy, jobs: Sequence[ChunkJob],
                   guides: Sequence[RTCGuide | None]) -> list[torch.Tensor]:
    policy, cfg, bb, how = owner.policy, owner.config, owner.policy.backbone, owner.plan
    sizes = [j.state.shape[0] for j in jobs]
    ids, valid = _cat_text([j.ids for j in jobs], [j.valid for j in jobs], policy.tokenizer.pad_id)
    text = bb.embed_text(ids)
    window = pad = past = current = None
    if how.path == JOINT:
        _embed(owner, [f for j in jobs for f in j.items])
        window = _stack([j.items for j in jobs])
        pad = _pads([j.pads for j in jobs], sizes, window.device)
    else:
        _embed(owner, [j.frame for j in jobs])
        if how.uses_past:
            pending = [j.owner for j in jobs if j.prepared is not None and not j.prepared.future.done()]
            if pending:  # deferred pasts no batch has prepared yet: together, now
                prepare_pending(pending)
            rows: list[Any] = [j.prepared.future.result() if j.prepared is not None else None for j in jobs]
            miss = [i for i, r in enumerate(rows) if r is None]
            if miss:  # no prepared past (first call, a call at an unexpected step): on the path, batched
                computed = _past_of(owner, [jobs[i].items[:-1] for i in miss], [jobs[i].pads[:-1] for i in miss],
                                    [sizes[i] for i in miss])
                for i, r in zip(miss, split_past(computed, [sizes[i] for i in miss])):
                    rows[i] = r
            past = cat_past(rows)
        current = context.current_tokens(bb, cfg, how, torch.cat([j.frame.tokens for j in jobs]), past)
    prefix = context.encode_call(bb, cfg, how, current, past, text, valid, window=window, frame_pad=pad)
    state = torch.cat([j.state for j in jobs])
    noise = torch.cat([j.noise for j in jobs])
    chunk = _decode(policy, prefix, state, noise, [j.hold_action for j in jobs], guides, [j.head_inputs for j in jobs])
    return _split(chunk, sizes)


def predict_batches(policy: Any, batches: Sequence[Mapping[str, Any]], noises: Sequence[torch.Tensor],
                    rtcs: Sequence[Any] | None = None) -> list[torch.Tensor]:
    """Whole-window batches (what ``policy.predict_action_chunk`` takes, e.g. client-side history), one
    ``encode`` + ``decode`` per group of compatible rows; row i's chunk from row i's ``noises[i]``."""
    rtcs = list(rtcs) if rtcs is not None else [None] * len(batches)
    obs = [policy.prepare_observation(b) for b in batches]
    guides = [_guide(policy, r, o["state"].device) for r, o in zip(rtcs, obs)]
    out: list[torch.Tensor | None] = [None] * len(batches)
    for idx in group_rows([_row_key(o["text_ids"].shape[1], g, None, o["head_inputs"]) for g, o in zip(guides, obs)]):
        group = [obs[i] for i in idx]
        sizes = [o["state"].shape[0] for o in group]
        ids, valid = _cat_text([o["text_ids"] for o in group], [o["text_valid"] for o in group],
                               policy.tokenizer.pad_id)
        joined = {"images": torch.cat([o["images"] for o in group]),
                  "frame_pad": torch.cat([o["frame_pad"] for o in group]),
                  "text_ids": ids, "text_valid": valid}
        prefix = policy.encode(joined)
        chunk = _decode(policy, prefix, torch.cat([o["state"] for o in group]),
                        torch.cat([noises[i].to(group[0]["state"].device) for i in idx]), [None] * len(idx),
                        [guides[i] for i in idx], [o["head_inputs"] for o in group])
        for i, c in zip(idx, _split(chunk, sizes)):
            out[i] = c
    return out  # type: ignore[return-value]
