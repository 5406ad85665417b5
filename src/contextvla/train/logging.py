"""Training progress: a tqdm bar (loss, lr, steps/s, ETA), TensorBoard (default), wandb (optional,
imported only when enabled), ``<run>/metrics.jsonl`` (one record per logged step, the source of
the loss curve) and ``<run>/loss_curve.png`` at the end. Only the main process logs.
"""

from __future__ import annotations

import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

METRICS_NAME = "metrics.jsonl"
CURVE_NAME = "loss_curve.png"


def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    path = Path(run_dir) / METRICS_NAME
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a torn last line after a crash
                continue
    return out


class TrainLogger:
    def __init__(self, run_dir: Path, cfg: Any, *, is_main: bool, total_steps: int, start_step: int = 0,
                 resumed: bool = False):
        self.run_dir, self.cfg, self.is_main = Path(run_dir), cfg, is_main
        self.every = cfg.logging.every
        self.total_steps = total_steps
        self._tb = None
        self._wandb = None
        self._bar = None
        if not is_main:
            return
        path = self.run_dir / METRICS_NAME
        # on resume keep the records up to the checkpoint (later steps are being redone)
        kept = [r for r in read_metrics(self.run_dir) if r.get("step", 0) <= start_step] if resumed else []
        path.write_text("".join(json.dumps(r) + "\n" for r in kept))
        self._metrics = path.open("a")
        if cfg.logging.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.run_dir / "tensorboard"),
                                         purge_step=start_step + 1 if resumed else None)
            except ImportError as e:
                warnings.warn(f"TensorBoard logging is off: {e} (pip install tensorboard, or "
                              "logging.tensorboard=false)")
        if cfg.logging.wandb:
            self._wandb = _init_wandb(self.run_dir, cfg)
        if cfg.logging.progress_bar:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True,
                             mininterval=0.5, file=sys.stderr, desc=cfg.run_name)

    # ------------------------------------------------------------------------------------------
    def log_step(self, step: int, metrics: dict[str, float]) -> None:
        if not self.is_main:
            return
        if self._bar is not None:
            self._bar.update(1)
            self._bar.set_postfix(loss=f"{metrics['loss']:.4g}", lr=f"{metrics['lr']:.3g}",
                                  refresh=False)
        if step % self.every and step != self.total_steps and not metrics.get("skipped"):
            return  # a skipped (NaN/inf) step is always recorded
        record = {"step": step, **{k: float(v) for k, v in metrics.items()}}
        self._metrics.write(json.dumps(record) + "\n")
        self._metrics.flush()
        if self._tb is not None:
            for k, v in metrics.items():
                self._tb.add_scalar(f"train/{k}", v, step)
        if self._wandb is not None:
            self._wandb.log({f"train/{k}": v for k, v in metrics.items()}, step=step)

    def message(self, text: str) -> None:
        if not self.is_main:
            return
        if self._bar is not None:
            self._bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr)

    def close(self) -> None:
        if not self.is_main:
            return
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._wandb is not None:
            self._wandb.finish()
            self._wandb = None
        if getattr(self, "_metrics", None) is not None:
            self._metrics.close()
            self._metrics = None

    def save_loss_curve(self) -> Path | None:
        if not self.is_main or not self.cfg.logging.loss_curve:
            return None
        return plot_loss_curve(self.run_dir)


def plot_loss_curve(run_dir: str | Path, path: str | Path | None = None) -> Path | None:
    """Plot loss (and lr) against step from ``metrics.jsonl``; returns the PNG path (None if no data)."""
    records = [r for r in read_metrics(run_dir) if "loss" in r and math.isfinite(r["loss"])]
    if not records:
        return None
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in records]
    loss = [r["loss"] for r in records]
    smooth, s = [], None
    for v in loss:
        s = v if s is None else 0.9 * s + 0.1 * v
        smooth.append(s)
    fig, (ax, ax_lr) = plt.subplots(2, 1, figsize=(7, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax.plot(steps, loss, alpha=0.35, label="loss")
    ax.plot(steps, smooth, label="loss (EMA 0.9)")
    if min(loss) > 0:
        ax.set_yscale("log")
    ax.set_ylabel("training loss")
    ax.legend()
    ax.grid(alpha=0.3)
    if all("lr" in r for r in records):
        ax_lr.plot(steps, [r["lr"] for r in records], color="tab:green")
    ax_lr.set_ylabel("lr")
    ax_lr.set_xlabel("step")
    ax_lr.grid(alpha=0.3)
    ax.set_title(Path(run_dir).name)
    fig.tight_layout()
    out = Path(path) if path is not None else Path(run_dir) / CURVE_NAME
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _init_wandb(run_dir: Path, cfg: Any):
    try:
        import wandb  # optional dependency
    except ImportError:
        warnings.warn("logging.wandb=true but wandb is not installed (pip install wandb); wandb logging is off")
        return None
    id_path = run_dir / "wandb_id.txt"
    run_id = id_path.read_text().strip() if id_path.is_file() else wandb.util.generate_id()
    id_path.write_text(run_id + "\n")
    return wandb.init(project=cfg.logging.wandb_project, entity=cfg.logging.wandb_entity, name=cfg.run_name,
                      id=run_id, resume="allow", dir=str(run_dir), config=cfg.to_dict())
