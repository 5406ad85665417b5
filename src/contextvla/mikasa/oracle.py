"""[MIKASA side] Demonstrations from the benchmark's motion-planning oracles, one raw .npz per episode.

    .side/mikasa/bin/python -m contextvla.mikasa.oracle SeqOfColors3-VLA-v0 --seeds 0 1 2 --out DIR [--image-size 64]

The benchmark's own pipeline (``vla/dataset_collectors/get_mikasa_robo_datasets_motion_planning.py``),
step by step, with its own pieces:

1. **plan**: the oracle script for the env (the collector's ``planner_script_for_env``), run as the
   collector runs it (``--env-id --seed --save-trajectory 1 --save-video 0 --trajectory-dir ...``):
   mplib motion planning in ``pd_joint_pos``, recorded by ManiSkill's ``RecordEpisode`` (.h5 + .json).
   The script fixes ``obs_mode="rgb"``, so it renders its 128 px cameras whatever we ask.
2. **convert**: ManiSkill's ``replay_trajectory`` to ``pd_ee_delta_pose`` with ``--obs-mode none``
   (physics only), as the collector does; its ``--num-procs`` / ``--discard-timeout`` flags are left
   out: mani_skill 3.0.1 has no ``--num-procs`` and crashes on ``--discard-timeout`` (an
   ``UnboundLocalError`` in ``replay_cpu_sim``), the collector's own fallback drops it too.
3. **check** without rendering: the converted actions (clipped to [-1, 1], as the collector does)
   replayed from ``reset(seed)`` in a state-only env until ``success``; a replay that never
   succeeds is no demonstration (the collector drops those too).
4. **render**: the same actions replayed in the benchmark's own env (``side_env.BenchmarkEnv``, the
   evaluation's wrapper chain) rendering both cameras at ``--image-size``, stopping at the first
   success, as the collector's ``_rollout_pd_ee_episode``. The physical state of every step is
   compared with step 3's (``state_max_diff``): rendering does not change the trajectory if it is 0.

The converted actions are kept (``DIR/<env_id>/actions/seed_<seed>.npy``): steps 1-2 are the
expensive ones, and a later run (another image size, a crash in step 4) starts from step 3.
Each seed ends with one ``episode`` record (``success``, ``length``, ``path``, ``stage`` where it
failed, ``error``, seconds per stage); a successful one writes ``DIR/<env_id>/seed_<seed>.npz``
with ``front`` / ``wrist`` uint8 (T, H, W, 3), ``state`` (T, 7), ``action`` (T, 7), ``reward``,
``success`` (T,), ``task``, ``env_id``, ``seed``, ``image_size``, ``state_max_diff``: frame t is the
observation the action t was taken from (LeRobot's convention).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import runpy
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from . import catalog, records


def planner_script(env_id: str) -> Path:
    from mikasa_robo_suite.vla.dataset_collectors import get_mikasa_robo_datasets_motion_planning as collector

    return Path(collector.planner_script_for_env(env_id))


class _Watchdog:
    """A stage run inside this process: heartbeat records while it runs; past ``timeout`` the seed's
    failure record is printed and the process ends (the supervisor goes on with the seeds left)."""

    def __init__(self, env_id: str, seed: int, what: str, timeout: float, heartbeat: float = 20.0):
        self.env_id, self.seed, self.what, self.timeout, self.heartbeat = env_id, seed, what, timeout, heartbeat
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(self.heartbeat):
            t = time.monotonic() - t0
            if t > self.timeout:
                records.emit("episode", env_id=self.env_id, seed=self.seed, success=False, stage=self.what,
                             error=f"{self.what} ran past {self.timeout:.0f} s")
                os._exit(records.RESTART_EXIT)  # the supervisor goes on with the seeds left
            records.emit("step", env_id=self.env_id, seed=self.seed, what=self.what, t=round(t))

    def __enter__(self) -> _Watchdog:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


@contextlib.contextmanager
def _argv(argv: list[str]):
    saved = sys.argv
    sys.argv = argv
    try:
        yield
    finally:
        sys.argv = saved


def _call_main(what: str, fn) -> None:
    """Run a benchmark entry point in this process; a non-zero ``SystemExit`` is a failure naming ``what``."""
    try:
        fn()
    except SystemExit as e:
        if e.code not in (None, 0):
            raise RuntimeError(f"{what} exited with status {e.code} (its output is in the demos log)") from None


def plan(env_id: str, seed: int, work: Path, timeout: float) -> Path:
    script = planner_script(env_id)
    argv = [str(script), "--env-id", env_id, "--seed", str(seed), "--save-trajectory", "1", "--save-video", "0",
            "--trajectory-dir", str(work), "--trajectory-name", "trajectory"]
    what = "the oracle (planner script)"
    with _Watchdog(env_id, seed, what, timeout), _argv(argv):
        _call_main(what, lambda: runpy.run_path(str(script), run_name="__main__"))
    h5 = work / "trajectory.h5"
    if not h5.is_file():
        raise RuntimeError("the oracle wrote no trajectory.h5")
    return h5


def _source_env_without_cameras(meta: Path) -> None:
    """The recorded env kwargs say ``obs_mode="rgb"`` (the oracle script fixes it), so replay_trajectory's source
    env would render both 128 px cameras at every step of the conversion (~80% of its time) for observations
    it never reads: the conversion follows the joint targets and reads the end-effector pose from the physics.
    Rendering changes no physics state (``state_max_diff``), so the source env is made without cameras; the
    converted actions are bitwise those of the rendering replay (checked on recorded seeds, docs/mikasa.md)."""
    data = json.loads(meta.read_text())
    data["env_info"]["env_kwargs"]["obs_mode"] = "none"
    meta.write_text(json.dumps(data))


def convert(env_id: str, seed: int, raw_h5: Path, timeout: float) -> np.ndarray:
    import h5py
    import mikasa_robo_suite.vla.memory_envs  # noqa: F401 (registers the env ids)
    from mani_skill.trajectory import replay_trajectory

    what = "ManiSkill's replay_trajectory (pd_joint_pos -> pd_ee_delta_pose)"
    _source_env_without_cameras(raw_h5.with_suffix(".json"))
    args = replay_trajectory.parse_args(["--traj-path", str(raw_h5), "--target-control-mode", catalog.CONTROL_MODE,
                                         "--obs-mode", "none", "--save-traj", "--allow-failure"])
    with _Watchdog(env_id, seed, what, timeout):
        _call_main(what, lambda: replay_trajectory.main(args))
    out = raw_h5.with_name(f"{raw_h5.stem}.none.{catalog.CONTROL_MODE}.physx_cpu.h5")
    if not out.is_file():
        raise RuntimeError(f"replay_trajectory wrote no {out.name}")
    with h5py.File(out, "r") as f:
        trajs = sorted((k for k in f if k.startswith("traj_")), key=lambda k: int(k.split("_")[-1]))
        if not trajs:
            raise RuntimeError(f"{out.name} holds no trajectory")
        actions = np.asarray(f[trajs[-1]]["actions"], dtype=np.float32)
    if actions.ndim != 2 or actions.shape[1] != catalog.ACTION_DIM:
        raise RuntimeError(f"converted actions have shape {actions.shape}, expected (T, {catalog.ACTION_DIM})")
    return np.clip(actions, -1.0, 1.0)


def replay(env, seed: int, actions: np.ndarray, *, frames: bool) -> dict:
    """Step ``actions`` from ``reset(seed)`` until the first success; what happened at each step."""
    obs, info = env.reset(seed)
    out: dict = {"state": [], "phys": [], "front": [], "wrist": [], "reward": [], "success": []}
    for a in actions:
        if frames:
            out["front"].append(obs["observation.images.front"])
            out["wrist"].append(obs["observation.images.wrist"])
            out["state"].append(obs["observation.state"])
        obs, reward, terminated, truncated, info = env.step(a)
        out["phys"].append(env.state_dict()["state"])
        out["reward"].append(reward)
        out["success"].append(info["success_step"])
        if info["success_step"] or terminated or truncated:
            break
    out["task"] = obs["task"]
    out["reached"] = bool(info["success"])
    return out


def _write_atomic(path: Path, save, *args, **kwargs) -> None:
    """``save(file, ...)`` into a hidden part file, then renamed: a process killed mid-write leaves no
    truncated episode for a later run to reuse (those glob ``seed_*.npz`` / ``seed_*.npy``)."""
    part = path.with_name(f".{path.name}.part")
    with open(part, "wb") as f:
        save(f, *args, **kwargs)
    os.replace(part, path)


def planned_actions(env_id: str, seed: int, out_dir: Path, timeouts: dict, rec: dict) -> np.ndarray:
    """Steps 1-2, or their result kept from an earlier run (``DIR/<env_id>/actions/seed_<seed>.npy``)."""
    cache = out_dir / env_id / "actions" / f"seed_{seed}.npy"
    if cache.is_file():
        rec["seconds"]["cached_actions"] = str(cache)
        return np.load(cache)
    work = Path(tempfile.mkdtemp(prefix=f"mikasa_{env_id}_{seed}_"))
    try:
        t = time.perf_counter()
        raw = plan(env_id, seed, work, timeouts["plan"])
        rec["seconds"]["plan"] = round(time.perf_counter() - t, 1)
        rec["stage"] = "convert"
        t = time.perf_counter()
        actions = convert(env_id, seed, raw, timeouts["convert"])
        rec["seconds"]["convert"] = round(time.perf_counter() - t, 1)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cache.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(cache, np.save, actions)
    return actions


def make_demo(env_id: str, seed: int, out_dir: Path, envs: dict, timeouts: dict) -> dict:
    rec: dict = {"env_id": env_id, "seed": seed, "success": False, "stage": "plan", "seconds": {}}
    try:
        actions = planned_actions(env_id, seed, out_dir, timeouts, rec)
        rec["stage"] = "check"
        t = time.perf_counter()
        dry = replay(envs["state"], seed, actions, frames=False)
        rec["seconds"]["check"] = round(time.perf_counter() - t, 1)
        if not dry["reached"]:
            raise RuntimeError(f"the converted actions ({len(actions)} steps) never reach success without rendering")
        rec["stage"] = "render"
        t = time.perf_counter()
        wet = replay(envs["rgb"], seed, actions[: len(dry["phys"])], frames=True)
        rec["seconds"]["render"] = round(time.perf_counter() - t, 1)
        n = len(wet["phys"])
        diff = float(np.abs(np.stack(wet["phys"]) - np.stack(dry["phys"][:n])).max()) if n == len(dry["phys"]) \
            else float("inf")
        rec["state_max_diff"] = diff
        if not wet["reached"]:
            raise RuntimeError(f"rendered replay missed success (state max diff {diff:g} vs the state-only replay)")
        path = out_dir / env_id / f"seed_{seed}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_atomic(path, np.savez, front=np.stack(wet["front"]), wrist=np.stack(wet["wrist"]),
                 state=np.stack(wet["state"]).astype(np.float32), action=actions[:n].astype(np.float32),
                 reward=np.asarray(wet["reward"], np.float32), success=np.asarray(wet["success"], bool),
                 task=np.array(wet["task"]), env_id=np.array(env_id), seed=np.array(seed, np.int64),
                 image_size=np.array(envs["image_size"]), state_max_diff=np.array(diff))
        rec.update(success=True, stage="done", length=n, path=str(path), task=wet["task"])
    except Exception as e:  # noqa: BLE001 - this seed's failure is its record
        rec["error"] = records.short_error(e)
    return rec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m contextvla.mikasa.oracle", description=__doc__.splitlines()[0])
    p.add_argument("env_id")
    p.add_argument("--seeds", type=int, nargs="+", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--image-size", type=int, default=catalog.BENCHMARK_IMAGE_SIZE)
    p.add_argument("--plan-timeout", type=float, default=900.0)
    p.add_argument("--convert-timeout", type=float, default=1200.0)
    args = p.parse_args(argv)
    from .side_env import BenchmarkEnv, quiet_libraries

    quiet_libraries()
    if not catalog.has_oracle(args.env_id):
        records.emit("env_error", env_id=args.env_id, error=f"{args.env_id} has no motion-planning oracle in "
                     "mikasa-robo-suite (contextvla.mikasa.catalog.ORACLE_IDS lists those that do)")
        records.emit("done")
        return 0
    try:
        envs = {"state": BenchmarkEnv(args.env_id, obs_mode="state"),
                "rgb": BenchmarkEnv(args.env_id, image_size=args.image_size), "image_size": args.image_size}
    except Exception as e:  # noqa: BLE001
        records.emit("env_error", env_id=args.env_id, error=records.short_error(e))
        records.emit("done")
        return 0
    records.emit("env", **envs["rgb"].describe())
    timeouts = {"plan": args.plan_timeout, "convert": args.convert_timeout}
    for seed in args.seeds:
        records.emit("episode", **make_demo(args.env_id, seed, args.out, envs, timeouts))
    for key in ("state", "rgb"):
        envs[key].close()
    records.emit("done")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
