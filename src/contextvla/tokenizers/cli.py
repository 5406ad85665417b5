"""``contextvla fit-fast``: fit a FAST action tokenizer on a LeRobot v3 dataset's action chunks.

Reads ``data/*/*.parquet`` (columns ``episode_index``, the action column, and ``frame_index``
if present, for ordering) directly with pyarrow, normalizes each frame with
``meta/stats.json`` exactly as the policy will (``contextvla.normalize.Normalizer`` in float32:
``--norm`` quantile, the pi0-FAST choice, or mean_std / identity, and ``--norm-style`` openpi or
lerobot, i.e. the policy's ``normalization["action"]`` and ``normalization_style``), cuts one
chunk of ``--action-horizon`` frames starting at every ``--stride``-th frame of every episode
(chunks running past the episode end repeat its last action, as LeRobot's delta_timestamps
padding does), fits, saves the tokenizer to ``--out`` and writes ``--out/fit_report.json`` with
the compression ratio and the round-trip error. The tokenizer records the normalization it was
fitted under, and a pi0-FAST policy whose normalization differs refuses it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .fast import FASTTokenizer

NORMS = ("quantile", "mean_std", "identity")
STYLES = ("openpi", "lerobot")  # contextvla.normalize's normalization_style
REPORT_FILE = "fit_report.json"
# Peak memory of HF tokenizers' BpeTrainer, measured here: ~115 bytes per coefficient (N*H*D), linear in N.
BPE_BYTES_PER_COEFFICIENT = 120


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="LeRobot v3 dataset root (holds data/ and meta/)")
    parser.add_argument("--action-horizon", type=int, required=True, help="chunk length H")
    parser.add_argument("--vocab-size", type=int, default=1024, help="BPE vocabulary size (default 1024)")
    parser.add_argument("--scale", type=float, default=10.0, help="DCT coefficient scale before rounding (default 10)")
    parser.add_argument("--out", required=True, help="directory for tokenizer.json, fast_config.json, fit_report.json")
    parser.add_argument("--max-chunks", type=int, default=None,
                        help="fit on a random subset of at most N chunks (BPE training needs ~120 bytes per "
                             "coefficient: N*H*D*120 B; default: all chunks)")
    parser.add_argument("--norm", choices=NORMS, default="quantile",
                        help="action normalization, the policy's normalization['action'] (default quantile)")
    parser.add_argument("--norm-style", choices=STYLES, default="openpi",
                        help="where eps enters, the policy's normalization_style (default openpi)")
    parser.add_argument("--action-key", default="action", help="action column in the parquet files (default 'action')")
    parser.add_argument("--stride", type=int, default=1, help="frames between chunk starts (default 1: every frame)")
    parser.add_argument("--eval-chunks", type=int, default=2000,
                        help="chunks (of the fitted ones) to measure round-trip error on (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="seed for the --max-chunks / --eval-chunks subsets")


# ---------------------------------------------------------------------------- dataset reading
def _column_to_array(column: Any, name: str) -> np.ndarray:
    """A pyarrow column of fixed- or variable-size lists (or scalars) -> (N, D) float64."""
    import pyarrow as pa

    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    if pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        if arr.null_count:
            raise ValueError(f"column {name!r} has {arr.null_count} null rows")
        values = arr.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
        if n == 0:
            return values.reshape(0, 0)
        if values.size % n:
            raise ValueError(f"column {name!r}: rows have different lengths")
        out = values.reshape(n, values.size // n)
        if not pa.types.is_fixed_size_list(arr.type):
            lengths = arr.value_lengths().to_numpy(zero_copy_only=False)
            if np.any(lengths != out.shape[1]):
                raise ValueError(f"column {name!r}: rows have different lengths "
                                 f"({int(lengths.min())}..{int(lengths.max())})")
        return out
    return arr.to_numpy(zero_copy_only=False).astype(np.float64).reshape(n, 1)


def read_actions(dataset: str | Path, action_key: str = "action") -> tuple[np.ndarray, np.ndarray]:
    """All frames' actions ``(T, D)`` and episode indices ``(T,)``, grouped by episode in frame order."""
    import pyarrow.parquet as pq

    root = Path(dataset)
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no parquet files under {root / 'data'} (expected data/chunk-*/file-*.parquet)")
    actions, episodes, frames = [], [], []
    have_frame_index = True
    for f in files:
        names = pq.read_schema(f).names
        if action_key not in names or "episode_index" not in names:
            raise ValueError(f"{f}: needs columns {action_key!r} and 'episode_index'; has {names}")
        cols = [action_key, "episode_index"] + (["frame_index"] if "frame_index" in names else [])
        have_frame_index &= "frame_index" in names
        table = pq.read_table(f, columns=cols)
        actions.append(_column_to_array(table.column(action_key), action_key))
        episodes.append(table.column("episode_index").to_numpy().astype(np.int64))
        if "frame_index" in names:
            frames.append(table.column("frame_index").to_numpy().astype(np.int64))
    dims = {a.shape[1] for a in actions if len(a)}
    if len(dims) > 1:
        raise ValueError(f"action dimension differs between files: {sorted(dims)}")
    act = np.concatenate(actions)
    if len(act) == 0:
        raise ValueError(f"{root}: the dataset has no frames")
    ep = np.concatenate(episodes)
    # Within an episode: frame_index order when every file has it, else file / row order.
    fr = np.concatenate(frames) if have_frame_index else np.arange(len(act))
    order = np.lexsort((fr, ep))
    return act[order], ep[order]


def normalize_actions(actions: np.ndarray, stats: dict[str, Any] | None, mode: str,
                      style: str = "openpi") -> np.ndarray:
    """Per-frame normalization with LeRobot stats of the action feature: ``contextvla.normalize`` itself,
    in float32 as the policy computes it (``prepare_actions``), so the tokenizer is fitted on the very
    numbers the pi0-FAST head encodes. Returns float64 (the tokenizer's input type)."""
    import torch

    from ..io_keys import ACTION_KEY
    from ..normalize import Normalizer

    if style not in STYLES:
        raise ValueError(f"normalization style must be one of {STYLES}, got {style!r}")
    if mode == "identity":
        return actions.astype(np.float64)
    if stats is None:
        raise ValueError(f"normalization {mode!r} needs action stats (meta/stats.json)")
    need = ("q01", "q99") if mode == "quantile" else ("mean", "std")
    missing = [k for k in need if k not in stats]
    if missing:
        raise ValueError(f"action stats lack {missing}, needed by --norm {mode}")
    d = actions.shape[1]
    sizes = {np.asarray(stats[k]).size for k in need}
    if sizes != {d}:
        raise ValueError(f"action stats have {sorted(sizes)} values per statistic, actions have {d} dimensions")
    norm = Normalizer({ACTION_KEY: mode}, {ACTION_KEY: {k: stats[k] for k in need}}, dims={ACTION_KEY: d}, style=style)
    x = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    return norm.normalize(ACTION_KEY, x).double().numpy()


def load_action_stats(dataset: str | Path, action_key: str = "action") -> dict[str, Any]:
    path = Path(dataset) / "meta" / "stats.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (needed for --norm quantile / mean_std; or pass --norm identity)")
    data = json.loads(path.read_text())
    data = data.get("norm_stats", data)  # openpi layout
    for key in (action_key, "actions" if action_key == "action" else action_key):
        if key in data:
            return data[key]
    raise ValueError(f"{path} has no stats for {action_key!r}; keys: {sorted(data)}")


def chunk_starts(episodes: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Chunk start rows and their episode's end row (exclusive), for every ``stride``-th frame of each episode."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    bounds = np.flatnonzero(np.diff(episodes)) + 1
    begins = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [len(episodes)]])
    starts = [np.arange(b, e, stride) for b, e in zip(begins, ends)]
    stops = [np.full(len(s), e) for s, e in zip(starts, ends)]
    return np.concatenate(starts), np.concatenate(stops)


def build_chunks(actions: np.ndarray, starts: np.ndarray, stops: np.ndarray, horizon: int) -> np.ndarray:
    """``(N, H, D)`` chunks ``actions[s : s + H]``, rows past the episode end repeating its last action."""
    idx = np.minimum(starts[:, None] + np.arange(horizon)[None, :], stops[:, None] - 1)
    return actions[idx]


def load_action_chunks(
    dataset: str | Path,
    action_horizon: int,
    *,
    norm: str = "quantile",
    style: str = "openpi",
    max_chunks: int | None = None,
    stride: int = 1,
    seed: int = 0,
    action_key: str = "action",
) -> np.ndarray:
    """Normalized action chunks ``(N, H, D)`` of a LeRobot v3 dataset (see the module docstring)."""
    if action_horizon < 1:
        raise ValueError(f"action horizon must be >= 1, got {action_horizon}")
    if norm not in NORMS:
        raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
    actions, episodes = read_actions(dataset, action_key)
    stats = load_action_stats(dataset, action_key) if norm != "identity" else None
    actions = normalize_actions(actions, stats, norm, style)
    starts, stops = chunk_starts(episodes, stride)
    if max_chunks is not None:
        if max_chunks < 1:
            raise ValueError(f"max_chunks must be >= 1, got {max_chunks}")
        if len(starts) > max_chunks:
            pick = np.sort(np.random.default_rng(seed).choice(len(starts), size=max_chunks, replace=False))
            starts, stops = starts[pick], stops[pick]
    return build_chunks(actions, starts, stops, action_horizon)


# ---------------------------------------------------------------------------- evaluation
def round_trip_report(tok: FASTTokenizer, chunks: np.ndarray) -> dict[str, Any]:
    """Compression and round-trip error of ``tok`` on ``chunks`` (normalized units)."""
    ids = tok.encode(chunks)
    lengths = np.array([len(s) for s in ids])
    decoded, ok = tok.decode_batch(ids, on_error="zeros")
    err = decoded - chunks
    l2 = np.sqrt((err**2).sum(axis=(1, 2)))
    clipped = int(tok.out_of_range(chunks).sum())
    return {
        "chunks": int(len(chunks)),
        "compression_ratio": float(tok.num_coefficients / lengths.mean()),
        "tokens_per_chunk": {"mean": float(lengths.mean()), "min": int(lengths.min()), "max": int(lengths.max())},
        "decode_failures": int((~ok).sum()),
        "clipped_chunks": clipped,
        "round_trip": {
            "max_abs_error": float(np.abs(err).max()),
            "mean_abs_error": float(np.abs(err).mean()),
            "rmse": float(np.sqrt((err**2).mean())),
            "max_chunk_l2_error": float(l2.max()),
            "chunk_l2_error_bound": tok.error_bound,
        },
    }


def run(args: argparse.Namespace) -> int:
    t0 = time.time()
    try:
        chunks = load_action_chunks(
            args.dataset,
            args.action_horizon,
            norm=args.norm,
            style=args.norm_style,
            max_chunks=args.max_chunks,
            stride=args.stride,
            seed=args.seed,
            action_key=args.action_key,
        )
        t_load = time.time() - t0
        need_gb = chunks.size * BPE_BYTES_PER_COEFFICIENT / 1e9
        if need_gb > 4:
            print(f"fit-fast: note: BPE training on {len(chunks)} chunks needs about {need_gb:.0f} GB of memory; "
                  "--max-chunks bounds it", file=sys.stderr)
        tok = FASTTokenizer.fit(chunks, vocab_size=args.vocab_size, scale=args.scale,
                                normalization={"mode": args.norm, "style": args.norm_style})
    except (FileNotFoundError, ValueError) as e:
        print(f"fit-fast: error: {e}", file=sys.stderr)
        return 1
    t_fit = time.time() - t0 - t_load
    out = tok.save(args.out)

    rng = np.random.default_rng(args.seed)
    n_eval = min(len(chunks), max(1, args.eval_chunks))
    sample = chunks[np.sort(rng.choice(len(chunks), size=n_eval, replace=False))] if n_eval < len(chunks) else chunks
    evaluation = round_trip_report(tok, sample)
    report = {
        "dataset": str(Path(args.dataset).resolve()),
        "out": str(out.resolve()),
        "action_key": args.action_key,
        "norm": args.norm,
        "norm_style": args.norm_style,
        "stride": args.stride,
        "fit_chunks": int(len(chunks)),
        "tokenizer": tok.config(),
        "evaluation": {"on": "a random subset of the fitted chunks", **evaluation},
        "seconds": {"load": round(t_load, 3), "fit": round(t_fit, 3), "total": round(time.time() - t0, 3)},
    }
    (out / REPORT_FILE).write_text(json.dumps(report, indent=2) + "\n")
    rt = evaluation["round_trip"]
    print(f"fit-fast: {tok}")
    print(f"  fitted on {len(chunks)} chunks of shape {chunks.shape[1:]} ({args.norm} normalization, "
          f"{args.norm_style} style) in {t_fit:.1f}s")
    print(f"  compression ratio {evaluation['compression_ratio']:.2f} "
          f"({evaluation['tokens_per_chunk']['mean']:.1f} tokens per chunk of {tok.num_coefficients} values)")
    print(f"  round trip on {evaluation['chunks']} chunks: max abs error {rt['max_abs_error']:.4f}, "
          f"rmse {rt['rmse']:.4f}, max chunk L2 {rt['max_chunk_l2_error']:.4f} "
          f"(bound {rt['chunk_l2_error_bound']:.4f})")
    print(f"  saved to {out} ({REPORT_FILE})")
    return 0
