"""[MIKASA side] Create, reset and step env ids; one ``probe`` record per id.

    .side/mikasa/bin/python -m contextvla.mikasa.probe RememberColor3-VLA-v0 SeqOfColors3-VLA-v0
    .side/mikasa/bin/python -m contextvla.mikasa.probe --all [--steps 3] [--image-size 64]

Per id: the benchmark's env (``side_env.BenchmarkEnv``), ``reset(seed=START_SEED)``, ``--steps``
zero actions, and checks of what the policy would get (two uint8 cameras, a (7,) state, an
instruction). The record: ``status`` (``ok`` / ``error``), the ``stage`` that failed (``make``,
``reset``, ``step``, ``check``), the ``error``, timings, the episode length and the instruction.
``contextvla mikasa probe`` runs this through ``runner`` (a crash or hang of one id becomes its
record, and the remaining ids go on in a fresh process).
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from . import catalog, records


def probe_one(env_id: str, steps: int, image_size: int | None) -> dict:
    from .side_env import BenchmarkEnv

    rec: dict = {"env_id": env_id, "status": "error", "stage": "make"}
    t0 = time.perf_counter()
    env = None
    try:
        env = BenchmarkEnv(env_id, image_size=image_size)
        rec.update(env.describe())
        rec["stage"] = "reset"
        t1 = time.perf_counter()
        obs, info = env.reset(seed=catalog.START_SEED)
        rec["reset_s"] = round(time.perf_counter() - t1, 3)
        rec["stage"] = "step"
        t1 = time.perf_counter()
        for _ in range(steps):
            obs, reward, terminated, truncated, info = env.step(np.zeros(catalog.ACTION_DIM, np.float32))
        rec["step_s"] = round((time.perf_counter() - t1) / max(1, steps), 4)
        rec["stage"] = "check"
        size = image_size or catalog.BENCHMARK_IMAGE_SIZE
        for cam in catalog.CAMERAS:
            img = obs[f"observation.images.{cam}"]
            if img.dtype != np.uint8 or img.shape != (size, size, 3):
                raise AssertionError(f"camera {cam}: {img.dtype} {img.shape}, expected uint8 ({size}, {size}, 3)")
        state = obs["observation.state"]
        if state.shape != (catalog.STATE_DIM,) or not np.all(np.isfinite(state)):
            raise AssertionError(f"state {state.shape} {state}")
        if not obs["task"]:
            raise AssertionError("no language instruction")
        rec.update(status="ok", stage="done", task=obs["task"], state0=state.tolist(), success=info["success"])
    except Exception as e:  # noqa: BLE001 - every failure is this id's record
        rec["error"] = records.short_error(e)
    finally:
        if env is not None:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass
        gc.collect()
    rec["total_s"] = round(time.perf_counter() - t0, 2)
    return rec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m contextvla.mikasa.probe", description=__doc__.splitlines()[0])
    p.add_argument("env_ids", nargs="*")
    p.add_argument("--all", action="store_true", help="every registered *-VLA-v0 id")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--image-size", type=int, default=None, help="render size (default: the benchmark's 128)")
    args = p.parse_args(argv)
    from .side_env import quiet_libraries

    quiet_libraries()
    ids = list(catalog.ENV_IDS) if args.all else args.env_ids
    for env_id in ids:
        records.emit("probe", **probe_one(env_id, args.steps, args.image_size))
    records.emit("done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
