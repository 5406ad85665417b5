"""MIKASA-Robo-VLA for real, in its side environment (``make mikasa``; ``CONTEXTVLA_MIKASA_ENV`` moves it).

Without it every test here skips and says so (CI does not build it). With it:

- one test per benchmark env id: created, reset on the first evaluation seed and stepped through the
  benchmark's own wrapper chain (one shared side process, ~10-40 s per id on 2 cores: the group takes
  tens of minutes, it is marked ``slow``); an id listed in ``catalog.NOT_OFFLINE`` must fail with its
  listed reason, so a table that goes stale fails too;
- the conventions we declare, measured (gripper sign, image orientation; tests/mikasa_side_checks.py);
- one evaluation through ``contextvla serve`` and the real client (a tiny random policy, 2 episodes);
- an oracle demonstration per family with an oracle: 3-7 CPU minutes each, so only with
  ``CONTEXTVLA_MIKASA_DEMO_TESTS=1``.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest

from contextvla import side_envs
from contextvla.mikasa import catalog, runner

ROOT = Path(__file__).resolve().parent.parent
PY = side_envs.mikasa_env() / "bin" / "python"
pytestmark = [pytest.mark.slow, pytest.mark.mikasa,
              pytest.mark.skipif(not PY.is_file(), reason=f"no MIKASA side environment at {side_envs.mikasa_env()} "
                                 f"(build it with `make mikasa`, or set {side_envs.MIKASA_VAR})")]
DEMO_TESTS = os.environ.get("CONTEXTVLA_MIKASA_DEMO_TESTS") == "1"
ORACLE_FAMILY_IDS = sorted({catalog.family(i): i for i in reversed(catalog.offline_ids(catalog.ORACLE_IDS))}.values())


@pytest.fixture(scope="module")
def probes():
    recs = runner.supervise(list(catalog.BENCHMARK_IDS), lambda left: [*left, "--steps", "2", "--image-size", "32"],
                            module="probe", idle_timeout=300,
                            item_of=lambda r: r.get("env_id") if r["kind"] == "probe" else None,
                            fail=lambda i, why: {"kind": "probe", "env_id": i, "status": "error", "error": why})
    return {r["env_id"]: r for r in recs}


@pytest.mark.parametrize("env_id", catalog.BENCHMARK_IDS)
def test_env_id_creates_resets_and_steps(probes, env_id):
    rec = probes[env_id]
    if env_id in catalog.NOT_OFFLINE:
        assert rec["status"] == "error", f"{env_id} now runs offline: remove it from catalog.NOT_OFFLINE"
        assert catalog.NOT_OFFLINE_SIGNATURES[env_id] in rec["error"], rec["error"]
        return
    assert rec["status"] == "ok", f"{env_id} failed at {rec.get('stage')}: {rec.get('error')}"
    assert rec["max_episode_steps"] > 0 and rec["control_hz"] == catalog.CONTROL_HZ
    assert set(catalog.CAMERAS.values()) <= set(rec["sensors"])
    assert rec["task"] and len(rec["state0"]) == catalog.STATE_DIM


def test_declared_conventions_hold():
    done = subprocess.run([str(PY), str(ROOT / "tests" / "mikasa_side_checks.py"), "RememberColor3-VLA-v0"],
                          capture_output=True, text=True, timeout=900,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    r = json.loads(done.stdout.strip().splitlines()[-1])
    opening = r["gripper_opening"]  # reset, after gripper -1, after gripper +1
    assert opening[0] > 0.07 and opening[1] < 0.01 and opening[2] > 0.07, opening  # +1 = open
    assert r["front_equals_rgbd_render"]
    near = abs(r["depth_at_hand"] - r["hand_cam_z"]) < 0.08
    assert near, r
    assert abs(r["depth_flipped_ud"] - r["hand_cam_z"]) > 0.1 and abs(r["depth_flipped_lr"] - r["hand_cam_z"]) > 0.1, r
    assert r["depth_top_rows"] > r["depth_bottom_rows"]  # looking down at the table: the far side at the top


def test_evaluation_through_the_server(tmp_path):
    from contextvla import ContextVLAConfig, ContextVLAPolicy
    from contextvla.mikasa.evaluate import evaluate_env

    conv = {k: v for k, v in catalog.conventions().items()
            if k in ("image_orientation", "gripper", "action_space", "fps")}
    cfg = ContextVLAConfig.from_preset("tiny", state_dim=7, action_dim=7, max_state_dim=8, max_action_dim=8,
                                       max_text_len=128, normalization={"observation.state": "identity",
                                                                        "action": "identity"}, conventions=conv)
    ContextVLAPolicy(cfg).save_pretrained(tmp_path / "ckpt")
    res = evaluate_env(tmp_path / "ckpt", "RememberColor3-VLA-v0", episodes=2, out_dir=tmp_path / "eval", videos=1)
    assert not res.env_info["episode_errors"], res.env_info["episode_errors"]
    assert [e.seed for e in res.episodes] == [catalog.START_SEED, catalog.START_SEED + 1]
    assert all(e.length == res.env_info["max_episode_steps"] or e.terminated for e in res.episodes)
    assert res.episodes[0].policy_calls >= res.episodes[0].length // cfg.n_action_steps
    assert (tmp_path / "eval" / "results.json").is_file() and (tmp_path / "eval" / res.episodes[0].video).is_file()


@pytest.mark.skipif(not DEMO_TESTS, reason="an oracle demonstration costs 3-7 CPU minutes per family: "
                                           "set CONTEXTVLA_MIKASA_DEMO_TESTS=1")
@pytest.mark.parametrize("env_id", ORACLE_FAMILY_IDS)
def test_oracle_demonstration(env_id, tmp_path):
    import numpy as np

    recs = runner.supervise([0], lambda left: [env_id, "--seeds", *map(str, left), "--out", str(tmp_path),
                                                "--image-size", "32"], module="oracle", idle_timeout=900,
                            item_of=lambda r: r.get("seed") if r["kind"] == "episode" else None,
                            fail=lambda s, why: {"kind": "episode", "seed": s, "success": False, "error": why})
    rec = recs[0]
    assert rec["success"], f"{env_id} seed 0 failed at {rec.get('stage')}: {rec.get('error')}"
    assert rec["state_max_diff"] == 0.0  # rendering does not change the trajectory
    with np.load(rec["path"]) as z:
        assert z["front"].shape == (rec["length"], 32, 32, 3) and z["action"].shape == (rec["length"], 7)
        assert z["success"][-1] and not z["success"][:-1].any()
