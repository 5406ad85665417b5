"""Demonstrations from MIKASA's own motion-planning oracles, as one LeRobot v3 dataset (``contextvla mikasa
demos``, and the campaign's first stage).

``make_demos(env_ids, episodes, out)`` runs the oracle side process (``oracle.py`` in the side env,
supervised by ``runner``: a hang or crash becomes a failed seed) on seeds ``seed`` onwards until
``episodes`` succeed per env id or ``max_attempts`` seeds were tried, keeps the raw episodes
(``raw``, default ``OUT.raw``) and writes them with ``convert.write_dataset``. Raw episodes kept
from an earlier run are reused (the same seed gives the same episode), so an interrupted run goes on
from where it stopped. With several env ids the dataset interleaves them (env 1 episode 0, env 2
episode 0, ...).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path


class DemoError(RuntimeError):
    """Demonstrations could not be made (``code``: the CLI's exit status, 2 for bad input)."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def _oracle_batch(env_id: str, seeds: list[int], raw: Path, image_size: int,
                  idle_timeout: float) -> tuple[list[dict], str | None]:
    """Run the oracle side process on ``seeds``: (one record per seed, the env error that stopped it)."""
    from . import runner

    stopped: list[str] = []

    def abort(rec):
        if rec["kind"] == "env_error":
            stopped.append(rec["error"])
            return rec["error"]
        return None

    def show(rec):
        if rec["kind"] != "episode":
            return
        if rec.get("success"):
            print(f"{env_id} seed {rec['seed']}: ok, {rec['length']} steps, seconds {rec['seconds']}, "
                  f"render vs state-only replay: max state diff {rec['state_max_diff']:g}", flush=True)
        else:
            print(f"{env_id} seed {rec['seed']}: failed at {rec.get('stage')}: {rec.get('error')}", flush=True)

    recs = runner.supervise(
        seeds, lambda left: [env_id, "--seeds", *map(str, left), "--out", str(raw), "--image-size",
                             str(image_size)], module="oracle", idle_timeout=idle_timeout,
        item_of=lambda r: r.get("seed") if r["kind"] == "episode" else None, abort=abort,
        fail=lambda s, why: {"kind": "episode", "env_id": env_id, "seed": s, "success": False, "error": why},
        log=raw / f"{env_id}.log", on_record=show)
    return recs, (stopped[0] if stopped else None)


def _seed_of(path: Path) -> int:
    return int(path.stem.split("_")[1])


def raw_dir(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".raw")


def make_demos(env_ids: Sequence[str], episodes: int, out: str | Path, *, seed: int = 0,
               max_attempts: int | None = None, image_size: int = 64, raw: str | Path | None = None,
               overwrite: bool = False, idle_timeout: float = 600.0, pix_fmt: str | None = None) -> Path:
    """``episodes`` successful oracle demonstrations per env id -> the LeRobot v3 dataset ``out``."""
    from . import catalog
    from .convert import PIX_FMT, write_dataset

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise DemoError(f"{out} exists (pass --overwrite)", code=2)
    raw = Path(raw) if raw is not None else raw_dir(out)
    paths: dict[str, list[Path]] = {}
    for env_id in env_ids:
        if not catalog.has_oracle(env_id):
            raise DemoError(f"{env_id} has no motion-planning oracle; these do: {', '.join(catalog.ORACLE_IDS)}",
                            code=2)
        catalog.check_env_id(env_id)
        budget = max_attempts or 2 * episodes
        # raw episodes kept from an earlier run (the same seeds give the same episodes) are reused
        have = sorted((p for p in (raw / env_id).glob("seed_*.npz") if _seed_of(p) >= seed), key=_seed_of)
        have = have[:episodes]
        next_seed = _seed_of(have[-1]) + 1 if have else seed
        tried, t0, last_error = 0, time.perf_counter(), None
        while len(have) < episodes and tried < budget:
            seeds = list(range(next_seed, next_seed + min(episodes - len(have), budget - tried)))
            next_seed, tried = next_seed + len(seeds), tried + len(seeds)
            recs, stopped = _oracle_batch(env_id, seeds, raw, image_size, idle_timeout)
            have += [Path(r["path"]) for r in recs if r.get("success")]
            last_error = stopped or next((r.get("error") for r in reversed(recs) if not r.get("success")), last_error)
            if stopped:
                break
        print(f"{env_id}: {len(have)}/{episodes} demonstrations ({tried} new seeds tried, "
              f"{time.perf_counter() - t0:.0f} s)")
        if len(have) < episodes:
            raise DemoError(f"{env_id}: only {len(have)} of {episodes} demonstrations (last failure: {last_error})")
        paths[env_id] = have
    order = [p for group in zip(*paths.values()) for p in group]  # interleaved: env 1 ep 0, env 2 ep 0, ...
    written = write_dataset(order, out, overwrite=overwrite, pix_fmt=pix_fmt or PIX_FMT)
    print(f"wrote {len(order)} episodes to {written} (LeRobot v3; raw episodes in {raw})")
    return written
