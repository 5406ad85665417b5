"""Training step time and peak memory: ``single``, ``full``, ``contextvla`` at n in {1, 2, 4} and
``mem``,
optionally crossed with fine-tuning regimes (``full-ft``, ``lora``, ``lora-frozen-vision``,
``expert-only``) and gradient checkpointing off / on.

One step = zero_grad + forward + backward + AdamW step, on a fixed random batch, prepared as the
trainer prepares a run (``train.setup.prepare_for_training``: LoRA, freezing, storage dtypes,
checkpointing): ``dtype="bfloat16"`` is the trainer's bf16 (autocast, trainable weights fp32,
frozen weights bf16), ``"float32"`` plain fp32. The median over ``steps`` timed steps after
``warmup``. Each row also records the analytic model's prediction (``memory_model.estimate``)
and, with ``count_saved``, the bytes autograd saved in a training forward (run before the
measured steps: its hooks change what checkpointing frees). On CPU the configurations' steps are timed in one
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
import contextlib
import gc
import json
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from .common import bench_config, machine_info, summarize, sync
from .live_memory import LiveTensorPeak, resident_bytes, resident_tensors
from .memory_model import REGIMES, SavedTensors, Setup, estimate
from .train_report import add_ratios

MARK = "CONTEXTVLA_TRAIN_RESULT "


def train_rows(compress_layers: Sequence[int] = (1, 2, 4), regimes: Sequence[str] | None = None,
               checkpointing: Sequence[bool] = (False,)) -> list[dict[str, Any]]:
    """Row specs. Without ``regimes`` the names are the modes (a full fine-tune); with them,
    ``<regime>/<mode>[+ckpt]``."""
    modes = [{"name": "single", "mode": "single"}, {"name": "full", "mode": "full"}]
    modes += [{"name": f"contextvla-n{n}", "mode": "contextvla", "compress_layer": n} for n in compress_layers]
    modes += [{"name": "mem", "mode": "mem"}]  # MEM-style video memory in the vision tower
    if regimes is None:
        return [dict(m, regime="full-ft", checkpointing=bool(checkpointing[0])) for m in modes]
    unknown = [r for r in regimes if r not in REGIMES]
    if unknown:
        raise ValueError(f"unknown regime(s) {unknown}; known: {sorted(REGIMES)}")
    return [dict(m, name=f"{r}/{m['name']}" + ("+ckpt" if ck else ""), regime=r, checkpointing=bool(ck))
            for r in regimes for m in modes for ck in checkpointing]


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
TASK = "pick up the red cube and place it in the bowl"


def _batch(cfg: Any, b: int, seed: int) -> dict[str, Any]:
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    t = cfg.num_frames
    batch: dict[str, Any] = {f"observation.images.{c}": torch.rand(b, t, 3, h, w, generator=g) for c in cfg.cameras}
    batch["observation.state"] = torch.randn(b, cfg.state_dim, generator=g)
    batch["action"] = torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g)
    batch["task"] = [TASK] * b
    return batch


def _precision(dtype: str) -> str:
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"bench train: dtype={dtype!r}; training runs in float32 or bfloat16 (autocast)")
    return "bf16" if dtype == "bfloat16" else "fp32"


def build_training_policy(cfg: Any, device: str, dtype: str, seed: int) -> Any:
    """Random weights on ``device``, created in bf16 when training in bf16 (so that weights frozen in bf16
    never exist in fp32: pi0's 2.9B-parameter VLM would need 12 GB for that); floating buffers stay fp32.
    ``prepare_for_training`` then makes the trainable weights fp32."""
    from ..policy import ContextVLAPolicy

    torch.manual_seed(seed)
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16 if dtype == "bfloat16" else torch.float32)
    try:
        with torch.device(device):
            policy = ContextVLAPolicy(cfg, load_backbone_weights=False)
    finally:
        torch.set_default_dtype(default)
    for buf in policy.buffers():
        if buf.is_floating_point():
            buf.data = buf.data.float()
    return policy


def train_config(spec: dict[str, Any]) -> Any:
    """The TrainConfig of a row: its regime's overrides, precision and gradient checkpointing."""
    import copy

    from ..train.config import TrainConfig, resolve_dict

    return TrainConfig.from_dict(resolve_dict({"precision": _precision(spec.get("dtype", "float32")),
                                               "gradient_checkpointing": bool(spec.get("checkpointing")),
                                               **copy.deepcopy(REGIMES[spec.get("regime", "full-ft")])}))


def _setup(spec: dict[str, Any]):
    from ..train.setup import prepare_for_training

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    frames = 1 if spec["mode"] == "single" else spec["frames"]
    cfg = bench_config(spec["preset"], mode=spec["mode"], frames=frames, views=spec["views"],
                       head=spec.get("head", "flow"), compress_layer=spec.get("compress_layer"),
                       **spec.get("overrides", {}))
    dtype = spec.get("dtype", "float32")
    policy = build_training_policy(cfg, spec.get("device", "cpu"), dtype, spec.get("seed", 0)).train()
    tc = train_config(spec)
    prepare_for_training(policy, tc, tc.precision)
    batch = _batch(cfg, spec["batch"], spec.get("seed", 0) + 1)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    return cfg, policy, batch, opt


def _saved_in_forward(policy: Any, batch: dict[str, Any], device: str, bf16: bool) -> int:
    """Bytes autograd saves in one training forward (no backward, no step)."""
    with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16), \
            SavedTensors(policy) as counter:
        loss, _ = policy(batch)
    del loss
    return counter.bytes


def _step(policy: Any, batch: dict[str, Any], opt: torch.optim.Optimizer, device: str, bf16: bool,
          live: LiveTensorPeak | None = None) -> tuple[float, float]:
    """One step as the trainer runs it: gradients freed after the previous step, autocast forward;
    ``live`` (if given) watches the whole step."""
    t = time.perf_counter()
    with live if live is not None else contextlib.nullcontext():
        opt.zero_grad(set_to_none=True)
        with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
            loss, _ = policy(batch)
        loss.backward()
        opt.step()
        sync(device)
    return (time.perf_counter() - t) * 1e3, float(loss.detach())


def _describe(spec: dict[str, Any], cfg: Any, policy: Any) -> dict[str, Any]:
    return dict(name=spec.get("name", spec["mode"]), mode=spec["mode"], compress_layer=cfg.compress_layer,
                num_frames=cfg.num_frames, past_layers=cfg.past_layers, regime=spec.get("regime", "full-ft"),
                checkpointing=bool(spec.get("checkpointing")), batch=spec["batch"],
                params=sum(p.numel() for p in policy.parameters()),
                trainable=sum(p.numel() for p in policy.parameters() if p.requires_grad),
                weight_mb=sum(p.numel() * p.element_size() for p in policy.parameters()) / 2**20,
                torch_threads=torch.get_num_threads())


def predicted(spec: dict[str, Any], cfg: Any) -> dict[str, Any]:
    """The analytic model's numbers for this row (MB), or the reason it has none."""
    from ..text import make_tokenizer, tokenize_prompts

    tc = train_config(spec)
    lora = {part: {"rank": getattr(tc.lora, part).rank, "targets": getattr(tc.lora, part).target_modules}
            for part in ("backbone", "expert")}
    text = int(tokenize_prompts(make_tokenizer(cfg.tokenizer), [TASK], cfg.max_text_len)[1].shape[1])
    device = "cuda" if str(spec.get("device", "cpu")).startswith("cuda") else "cpu"
    try:
        est = estimate(Setup(cfg, regime=spec.get("regime", "full-ft"), batch=spec["batch"],
                             checkpointing=bool(spec.get("checkpointing")), precision=tc.precision, device=device,
                             lora=lora, text_tokens=text))
    except NotImplementedError as e:
        return {"model_note": str(e)}
    mb = 2 ** 20
    return {"model_peak_mb": est["peak"] / mb, "model_weights_mb": est["weights"] / mb,
            "model_activations_mb": est["activations"] / mb, "model_saved_in_forward_mb": est["saved_in_forward"] / mb,
            "model_step_peak_mb": est["phases"][est["peak_phase"]] / mb,  # above the weights and AdamW's moments
            "model_peak_phase": est["peak_phase"]}


def measure(spec: dict[str, Any]) -> dict[str, Any]:
    """Time ``spec["steps"]`` training steps of one configuration, and its peak memory, in this process."""
    device = spec.get("device", "cpu")
    bf16 = _precision(spec.get("dtype", "float32")) == "bf16"
    cfg, policy, batch, opt = _setup(spec)
    on_cuda = torch.device(device).type == "cuda"
    saved = None
    if spec.get("count_saved"):  # in a forward of its own: its hooks change what checkpointing frees (measured:
        saved = _saved_in_forward(policy, batch, device, bf16)  # +54% live tensors in a checkpointed step)
    gc.collect()
    rss_before = _rss_mb()
    reset_ok = _reset_peak_rss()
    if on_cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        cuda_before = torch.cuda.memory_allocated(device)
    times, loss = [], float("nan")
    n = spec["warmup"] + spec["steps"]
    live = None
    resident = 0
    for i in range(n):
        if i == n - 1:  # the last step's live tensors (the steady state: AdamW's moments exist from step 2 on)
            held = resident_tensors(policy, opt, batch)
            resident, live = resident_bytes(held), LiveTensorPeak(ignore=held)
            del held
        ms, loss = _step(policy, batch, opt, device, bf16, live)
        if i >= spec["warmup"]:
            times.append(ms)
    out = summarize(times)
    out.update(_describe(spec, cfg, policy), final_loss=loss, timing="isolated")
    peak = _peak_rss_mb(reset_ok)
    out["peak_rss_mb"] = peak
    out["rss_before_mb"] = rss_before
    out["rss_delta_mb"] = None if rss_before is None else peak - rss_before
    out["rss_peak_since"] = "first step" if reset_ok else "process start"
    if saved is not None:
        out["saved_in_forward_mb"] = saved / 2**20
    if live is not None:  # the tensor memory a GPU allocator would provide (no CPU allocator caching)
        out["tensor_resident_mb"] = resident / 2**20
        out["tensor_step_peak_mb"] = live.peak / 2**20
        out["tensor_peak_mb"] = (resident + live.peak) / 2**20
    if on_cuda:
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
        out["cuda_delta_mb"] = out["cuda_peak_mb"] - cuda_before / 2**20
        out["cuda_before_mb"] = cuda_before / 2**20
    out.update(predicted(spec, cfg))
    return out


def measure_interleaved(specs: Sequence[dict[str, Any]], steps: int, warmup: int) -> dict[str, dict[str, Any]]:
    """Step times of several configurations in one process, round-robin (a slow moment on a shared
    machine hits every configuration alike, so their ratios stay meaningful)."""
    built = {s["name"]: (s, *_setup(s)) for s in specs}
    times: dict[str, list[float]] = {k: [] for k in built}
    for i in range(warmup + steps):
        for name, (spec, _cfg, policy, batch, opt) in built.items():
            bf16 = _precision(spec.get("dtype", "float32")) == "bf16"
            ms, _ = _step(policy, batch, opt, spec.get("device", "cpu"), bf16)
            if i >= warmup:
                times[name].append(ms)
    return {name: dict(summarize(times[name]), **_describe(spec, cfg, policy), timing="interleaved")
            for name, (spec, cfg, policy, batch, opt) in built.items()}


def measure_sweep(specs: Sequence[dict[str, Any]], log: Callable[[str], None] = print) -> dict[str, dict[str, Any]]:
    """Every row in this process, one policy per regime (the modes, batch sizes and checkpointing of a
    regime change no parameter): for a GPU, where a fresh process per row costs more than the row.
    Per row: ``warmup`` untimed steps, then the peak-memory counter is reset and ``steps`` timed
    steps run (steady state: AdamW's states exist). A row that runs out of memory is recorded as
    such. CUDA's ``max_memory_allocated`` is exact this way; a CPU's peak RSS is not (freed memory
    stays resident), so CPU rows from a sweep carry no RSS numbers."""
    from ..train.setup import set_gradient_checkpointing
    from .common import shared_view

    out: dict[str, dict[str, Any]] = {}
    groups: dict[str, list[dict[str, Any]]] = {}
    for spec in specs:
        groups.setdefault(spec.get("regime", "full-ft"), []).append(spec)
    for regime, group in groups.items():
        first = group[0]
        device = first.get("device", "cpu")
        on_cuda = torch.device(device).type == "cuda"
        bf16 = _precision(first.get("dtype", "float32")) == "bf16"
        log(f"  {regime}: building the policy for {len(group)} rows")
        cfg, policy, _, opt = _setup(dict(first, mode="full"))
        for spec in group:
            view = shared_view(policy, mode=spec["mode"], num_frames=1 if spec["mode"] == "single" else spec["frames"],
                               **({"compress_layer": spec["compress_layer"]} if spec.get("compress_layer") else {}))
            set_gradient_checkpointing(view, bool(spec.get("checkpointing")))
            batch = _batch(view.config, spec["batch"], spec.get("seed", 0) + 1)
            row: dict[str, Any] = {}
            try:
                gc.collect()
                if on_cuda:
                    torch.cuda.empty_cache()
                for _ in range(spec["warmup"]):
                    _step(view, batch, opt, device, bf16)
                if on_cuda:
                    torch.cuda.synchronize(device)
                    torch.cuda.reset_peak_memory_stats(device)
                times = [_step(view, batch, opt, device, bf16)[0] for _ in range(spec["steps"])]
                row = dict(summarize(times), **_describe(spec, view.config, policy), timing="sweep")
                if on_cuda:
                    row["cuda_peak_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
                    row["cuda_reserved_mb"] = torch.cuda.max_memory_reserved(device) / 2**20
                row.update(predicted(spec, view.config))
            except torch.OutOfMemoryError as e:
                row = dict(_describe(spec, view.config, policy), out_of_memory=str(e).splitlines()[0][:300],
                           **predicted(spec, view.config))
            finally:
                opt.zero_grad(set_to_none=True)
                del batch
            log(f"  {spec['name']}: " + (f"{row['median_ms']:.0f} ms" if "median_ms" in row else "out of memory"))
            out[spec["name"]] = row
        del policy, opt
        gc.collect()
        if on_cuda:
            torch.cuda.empty_cache()
    return out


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
def run_train(preset: str = "cpu-small", *, frames: int = 8, views: int = 2, batch: int | Sequence[int] = 8,
              steps: int = 10, warmup: int = 2, threads: int | None = 2, device: str = "cpu", dtype: str = "float32",
              head: str = "flow", compress_layers: Sequence[int] = (1, 2, 4), rows: Sequence[str] | None = None,
              regimes: Sequence[str] | None = None, checkpointing: Sequence[bool] = (False,),
              timing: str | None = None, isolate: bool = True, memory_steps: int = 2, timeout: float = 3600.0,
              count_saved: bool = False, max_predicted_gb: float | None = None, seed: int = 0,
              overrides: dict[str, Any] | None = None, log: Callable[[str], None] | None = print) -> dict[str, Any]:
    """Step time and peak memory per configuration (``rows``: a subset of the names, default all).

    ``regimes`` x modes x ``checkpointing`` x ``batch`` (one or several sizes) give the rows.
    ``timing="interleaved"`` (default on CPU without regimes): step times from all configurations
    in this process, round-robin; peak memory from a short run (``memory_steps``) per
    configuration in its own subprocess (``isolate``, else in this process: approximate).
    ``timing="isolated"`` (default on CUDA and with regimes, where one process cannot hold every
    configuration of a large preset): times and memory from each configuration's subprocess.
    ``timing="sweep"``: every row in this process, one policy per regime (:func:`measure_sweep`: for
    a GPU). ``max_predicted_gb``: skip rows the memory model predicts above it (a shared machine).
    """
    log = log or (lambda s: None)
    timing = timing or ("isolated" if device.startswith("cuda") or regimes else "interleaved")
    if timing not in ("interleaved", "isolated", "sweep"):
        raise ValueError(f"timing must be 'interleaved', 'isolated' or 'sweep', got {timing!r}")
    _precision(dtype)
    batches = [int(batch)] if isinstance(batch, int) else [int(b) for b in batch]
    num_layers = bench_config(preset, **(overrides or {})).num_layers
    result: dict[str, Any] = {
        "benchmark": "train", "preset": preset, "frames": frames, "views": views,
        "batch": batches[0] if len(batches) == 1 else batches, "steps": steps, "warmup": warmup,
        "threads": threads, "device": device, "dtype": dtype,
        "head": head, "timing": timing, "memory_isolated": isolate, "regimes": list(regimes) if regimes else None,
        "checkpointing": [bool(c) for c in checkpointing], "overrides": overrides or {},
        "machine": machine_info(device), "rows": {}, "skipped": {},
    }
    specs = []
    for row in train_rows(compress_layers, regimes, checkpointing):
        for b in batches:
            name = row["name"] + (f"/b{b}" if len(batches) > 1 else "")
            mode_name = row["name"].split("/", 1)[-1].split("+")[0]  # "lora/full+ckpt" -> "full"
            if rows is not None and not {row["name"], name, mode_name} & set(rows):
                continue
            n = row.get("compress_layer")
            if n is not None and not 1 <= n < num_layers:
                result["skipped"][name] = f"n={n} needs 1 <= n < {num_layers} (the preset's blocks)"
                continue
            if row["mode"] == "mem":
                try:  # a SigLIP tower with at least one space-time layer (not Qwen2.5-VL)
                    bench_config(preset, mode="mem", frames=frames, views=views, head=head, **(overrides or {}))
                except ValueError as e:
                    result["skipped"][name] = str(e)
                    continue
            spec = dict(row, name=name, preset=preset, frames=frames, views=views, batch=b, steps=steps,
                        warmup=warmup, threads=threads, device=device, dtype=dtype, head=head, seed=seed,
                        count_saved=count_saved, overrides=overrides or {})
            if max_predicted_gb is not None:
                cfg = bench_config(preset, mode=row["mode"], frames=1 if row["mode"] == "single" else frames,
                                   views=views, head=head, compress_layer=n, **(overrides or {}))
                gb = predicted(spec, cfg).get("model_peak_mb", 0.0) / 1024
                if gb > max_predicted_gb:
                    result["skipped"][name] = (f"the memory model predicts {gb:.1f} GB > --max-predicted-gb "
                                               f"{max_predicted_gb}")
                    continue
            specs.append(spec)
    if timing == "sweep":
        result["rows"] = measure_sweep(specs, log)
        result["memory_isolated"] = False
        add_ratios(result)
        return result
    timed = {}
    if timing == "interleaved" and specs:
        log(f"  step times: {', '.join(s['name'] for s in specs)} interleaved, {steps} steps")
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
    add_ratios(result)
    return result


def _main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="internal: one train-step benchmark configuration (JSON spec)")
    p.add_argument("--child", required=True, help="JSON spec")
    args = p.parse_args(argv)
    print(MARK + json.dumps(measure(json.loads(args.child))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
