"""Training step time and peak memory: ``single``, ``full``, ``contextvla`` at n in {1, 2, 4} and ``mem``.

One step = forward + backward + AdamW step (+ zero_grad), on a fixed random batch; the median
over ``steps`` timed steps after ``warmup``. On CPU the configurations' steps are timed in one
process, round-robin (``timing="interleaved"``: on a shared machine the ratios stay meaningful);
on CUDA each configuration is timed alone. Peak memory always comes from a fresh subprocess per
configuration (``python -m contextvla.bench.train_step --child SPEC``), so that it is its own:

- CPU: peak resident set size during the steps (Linux: ``VmHWM`` after resetting it through
  ``/proc/self/clear_refs`` just before the first step; elsewhere ``getrusage`` max RSS), and
  its increase over the RSS before the first step (weights, data and the policy are built
  then): gradients, AdamW state and activations.
- CUDA: ``torch.cuda.max_memory_allocated`` during the steps, and its increase over the memory
  allocated before the first step.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from .latency import bench_config, bar_chart, build_policy, machine_info, summarize, sync

MARK = "CONTEXTVLA_TRAIN_RESULT "


def train_rows(compress_layers: Sequence[int] = (1, 2, 4)) -> list[dict[str, Any]]:
    rows = [{"name": "single", "mode": "single"}, {"name": "full", "mode": "full"}]
    rows += [{"name": f"contextvla-n{n}", "mode": "contextvla", "compress_layer": n} for n in compress_layers]
    return rows + [{"name": "mem", "mode": "mem"}]  # MEM-style video memory in the vision tower


# ----------------------------------------------------------------------------------------------
# memory probes (no psutil)
# ----------------------------------------------------------------------------------------------
def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets the peak RSS (VmHWM) to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def _peak_rss_mb(reset_ok: bool) -> float:
    if reset_ok:
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) / 1024
        except (OSError, ValueError):
            pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024


# ----------------------------------------------------------------------------------------------
# one configuration
# ----------------------------------------------------------------------------------------------
def _batch(cfg: Any, b: int, seed: int) -> dict[str, Any]:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    t = cfg.num_frames
    batch: dict[str, Any] = {f"observation.images.{c}": torch.rand(b, t, 3, h, w, generator=g) for c in cfg.cameras}
    batch["observation.state"] = torch.randn(b, cfg.state_dim, generator=g)
    batch["action"] = torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g)
    batch["task"] = ["pick up the red cube and place it in the bowl"] * b
    return batch


def _setup(spec: dict[str, Any]):
    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    frames = 1 if spec["mode"] == "single" else spec["frames"]
    cfg = bench_config(spec["preset"], mode=spec["mode"], frames=frames, views=spec["views"],
                       head=spec.get("head", "flow"), compress_layer=spec.get("compress_layer"),
                       **spec.get("overrides", {}))
    policy = build_policy(cfg, spec.get("device", "cpu"), spec.get("dtype", "float32"), spec.get("seed", 0)).train()
    batch = _batch(cfg, spec["batch"], spec.get("seed", 0) + 1)
    return cfg, policy, batch, torch.optim.AdamW(policy.parameters(), lr=1e-4)


def _step(policy: Any, batch: dict[str, Any], opt: torch.optim.Optimizer, device: str) -> tuple[float, float]:
    t = time.perf_counter()
    loss, _ = policy(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    sync(device)
    return (time.perf_counter() - t) * 1e3, float(loss.detach())


def _describe(spec: dict[str, Any], cfg: Any, policy: Any) -> dict[str, Any]:
    return dict(name=spec.get("name", spec["mode"]), mode=spec["mode"], compress_layer=cfg.compress_layer,
                num_frames=cfg.num_frames, past_layers=cfg.past_layers,
                params=sum(p.numel() for p in policy.parameters()), torch_threads=torch.get_num_threads())


def measure(spec: dict[str, Any]) -> dict[str, Any]:
    """Time ``spec["steps"]`` training steps of one configuration, and its peak memory, in this process."""
    device = spec.get("device", "cpu")
    cfg, policy, batch, opt = _setup(spec)
    on_cuda = torch.device(device).type == "cuda"
    gc.collect()
    rss_before = _rss_mb()
    reset_ok = _reset_peak_rss()
    if on_cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        cuda_before = torch.cuda.memory_allocated(device)
    times, loss = [], float("nan")
    for i in range(spec["warmup"] + spec["steps"]):
        ms, loss = _step(policy, batch, opt, device)
        if i >= spec["warmup"]:
            times.append(ms)
    out = summarize(times)
    out.update(_describe(spec, cfg, policy), final_loss=loss, timing="isolated")
    peak = _peak_rss_mb(reset_ok)
    out["peak_rss_mb"] = peak
    out["rss_before_mb"] = rss_before
    out["rss_delta_mb"] = None if rss_before is None else peak - rss_before
    out["rss_peak_since"] = "first step" if reset_ok else "process start"
    if on_cuda:
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        out["cuda_delta_mb"] = out["cuda_peak_mb"] - cuda_before / 2**20
    return out


def measure_interleaved(specs: Sequence[dict[str, Any]], steps: int, warmup: int) -> dict[str, dict[str, Any]]:
    """Step times of several configurations in one process, round-robin (a slow moment on a shared
    machine hits every configuration alike, so their ratios stay meaningful)."""
    built = {s["name"]: (s, *_setup(s)) for s in specs}
    times: dict[str, list[float]] = {k: [] for k in built}
    for i in range(warmup + steps):
        for name, (spec, cfg, policy, batch, opt) in built.items():
            ms, _ = _step(policy, batch, opt, spec.get("device", "cpu"))
            if i >= warmup:
                times[name].append(ms)
    return {name: dict(summarize(times[name]), **_describe(spec, cfg, policy), timing="interleaved")
            for name, (spec, cfg, policy, batch, opt) in built.items()}


def _child(spec: dict[str, Any], timeout: float) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "contextvla.bench.train_step", "--child", json.dumps(spec)]
    env = dict(os.environ)
    if spec.get("threads"):
        env.setdefault("OMP_NUM_THREADS", str(spec["threads"]))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, check=False)
    for line in reversed(proc.stdout.splitlines()):
        if line.startswith(MARK):
            return json.loads(line[len(MARK):])
    tail = (proc.stderr or proc.stdout)[-2000:]
    raise RuntimeError(f"train-step child for {spec['name']} failed (exit {proc.returncode}):\n{tail}")


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------
def run_train(preset: str = "cpu-small", *, frames: int = 8, views: int = 2, batch: int = 8, steps: int = 10,
              warmup: int = 2, threads: int | None = 2, device: str = "cpu", dtype: str = "float32",
              head: str = "flow", compress_layers: Sequence[int] = (1, 2, 4), rows: Sequence[str] | None = None,
              timing: str | None = None, isolate: bool = True, memory_steps: int = 2, timeout: float = 3600.0,
              seed: int = 0, overrides: dict[str, Any] | None = None,
              log: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Step time and peak memory per configuration (``rows``: a subset of the names, default all).

    ``timing="interleaved"`` (default on CPU): step times from all configurations in this process,
    round-robin; peak memory from a short run (``memory_steps``) per configuration in its own
    subprocess (``isolate``, else in this process: approximate). ``timing="isolated"`` (default
    on CUDA, where one process cannot hold every configuration of a large preset): times and
    memory from each configuration's subprocess.
    """
    log = log or (lambda s: None)
    timing = timing or ("isolated" if device.startswith("cuda") else "interleaved")
    if timing not in ("interleaved", "isolated"):
        raise ValueError(f"timing must be 'interleaved' or 'isolated', got {timing!r}")
    num_layers = bench_config(preset, **(overrides or {})).num_layers
    result: dict[str, Any] = {
        "benchmark": "train", "preset": preset, "frames": frames, "views": views, "batch": batch, "steps": steps,
        "warmup": warmup, "threads": threads, "device": device, "dtype": dtype, "head": head, "timing": timing,
        "memory_isolated": isolate, "overrides": overrides or {}, "machine": machine_info(device), "rows": {}, "skipped": {},
    }
    specs = []
    for row in train_rows(compress_layers):
        if rows is not None and row["name"] not in rows:
            continue
        n = row.get("compress_layer")
        if n is not None and not 1 <= n < num_layers:
            result["skipped"][row["name"]] = f"n={n} needs 1 <= n < {num_layers} (the preset's blocks)"
            continue
        if row["mode"] == "mem":
            try:  # a SigLIP tower with at least one space-time layer (not Qwen2.5-VL)
                bench_config(preset, mode="mem", frames=frames, views=views, head=head, **(overrides or {}))
            except ValueError as e:
                result["skipped"][row["name"]] = str(e)
                continue
        specs.append(dict(row, preset=preset, frames=frames, views=views, batch=batch, steps=steps, warmup=warmup,
                          threads=threads, device=device, dtype=dtype, head=head, seed=seed,
                          overrides=overrides or {}))
    timed = {}
    if timing == "interleaved" and specs:
        log(f"  step times: {', '.join(s['name'] for s in specs)} interleaved, {steps} steps of batch {batch}")
        timed = measure_interleaved(specs, steps, warmup)
    for spec in specs:
        if timing == "interleaved":
            spec = dict(spec, steps=memory_steps, warmup=0)
        log(f"  {spec['name']}: {'memory' if timing == 'interleaved' else 'time and memory'}, {spec['steps']} steps "
            f"({'subprocess' if isolate else 'in process'})")
        try:
            row = _child(spec, timeout) if isolate else measure(spec)
        except (RuntimeError, subprocess.TimeoutExpired) as e:  # keep the other rows (and this row's times)
            log(f"  {spec['name']}: {e}")
            result.setdefault("errors", {})[spec["name"]] = str(e)[-2000:]
            row = {}
        if spec["name"] in timed:
            row = {**{k: v for k, v in row.items() if k not in timed[spec["name"]]}, **timed[spec["name"]]}
        result["rows"][spec["name"]] = row
    result["rows"] = {k: v for k, v in result["rows"].items() if v}
    med = {k: v["median_ms"] for k, v in result["rows"].items()}
    if "full" in med:
        result["ratios"] = {k: {"speedup_vs_full": med["full"] / v} for k, v in med.items()}
        mem_key = "cuda_delta_mb" if device.startswith("cuda") else "rss_delta_mb"
        full_mem = result["rows"]["full"].get(mem_key)
        for k, r in result["rows"].items():
            if full_mem and r.get(mem_key):
                result["ratios"][k]["memory_vs_full"] = r[mem_key] / full_mem
        if "contextvla-n2" in med:
            s = result["ratios"]["contextvla-n2"]["speedup_vs_full"]
            result["targets"] = {"n2_speedup_vs_full >= 3": {"value": s, "met": s >= 3.0}}
    return result


def format_table(result: dict[str, Any]) -> str:
    cuda = result["device"].startswith("cuda")
    mem = "cuda_delta_mb" if cuda else "rss_delta_mb"
    peak = "cuda_peak_mb" if cuda else "peak_rss_mb"
    lines = [f"training step (forward + backward + AdamW): preset {result['preset']}, {result['frames']} frames x "
             f"{result['views']} views, batch {result['batch']}, {result['device']} {result['dtype']}, "
             f"{result['threads']} threads, median of {result['steps']} ({result['timing']})",
             f"  {'row':<16} {'median ms':>10} {'p90 ms':>9} {'speedup vs full':>16} {'peak MB':>9} {'delta MB':>9}"]
    for name, r in result["rows"].items():
        sp = result.get("ratios", {}).get(name, {}).get("speedup_vs_full")
        lines.append(f"  {name:<16} {r['median_ms']:>10.1f} {r['p90_ms']:>9.1f} "
                     f"{'' if sp is None else f'{sp:.2f}x':>16} {r.get(peak) or float('nan'):>9.0f} "
                     f"{r.get(mem) if r.get(mem) is not None else float('nan'):>9.0f}")
    for name, why in result["skipped"].items():
        lines.append(f"  {name:<16} skipped: {why}")
    for name, t in result.get("targets", {}).items():
        lines.append(f"  target {name}: {t['value']:.2f} ({'met' if t['met'] else 'MISSED'})")
    return "\n".join(lines)


def write_outputs(result: dict[str, Any], out: str | Path) -> tuple[Path, Path | None]:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if not result["rows"]:
        return out, None
    cuda = result["device"].startswith("cuda")
    mem = "cuda_delta_mb" if cuda else "rss_delta_mb"
    names = list(result["rows"])
    png = bar_chart(out.with_suffix(".png"), f"train step, {result['preset']} batch {result['batch']} "
                    f"({result['device']} {result['dtype']}); median", names,
                    [result["rows"][k]["median_ms"] for k in names],
                    second={"title": "peak memory increase during training", "ylabel": "MB",
                            "values": [result["rows"][k].get(mem) for k in names]})
    return out, png


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="internal: one train-step benchmark configuration (JSON spec)")
    p.add_argument("--child", required=True, help="JSON spec")
    args = p.parse_args(argv)
    print(MARK + json.dumps(measure(json.loads(args.child))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
