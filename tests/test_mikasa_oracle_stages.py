"""The oracle side process runs the benchmark's planner script and ManiSkill's replay_trajectory inside
itself (``contextvla.mikasa.oracle``): the parts of that which need no benchmark. The stages themselves,
against the real benchmark: tests/test_mikasa_side.py (``test_oracle_demonstration``)."""

import json
import subprocess
import sys

import pytest

from contextvla.mikasa import oracle, records


def test_the_conversion_source_env_is_made_without_cameras(tmp_path):
    meta = tmp_path / "trajectory.json"
    kwargs = {"obs_mode": "rgb", "control_mode": "pd_joint_pos", "render_mode": "rgb_array", "sim_backend": "cpu"}
    episodes = [{"episode_id": 0, "reset_kwargs": {"seed": 3}, "elapsed_steps": 169}]
    meta.write_text(json.dumps({"env_info": {"env_id": "SeqOfColors3-VLA-v0", "env_kwargs": kwargs,
                                             "max_episode_steps": 400}, "episodes": episodes}))
    oracle._source_env_without_cameras(meta)
    data = json.loads(meta.read_text())
    assert data["env_info"]["env_kwargs"] == {**kwargs, "obs_mode": "none"}  # nothing else changed
    assert data["env_info"]["max_episode_steps"] == 400 and data["episodes"] == episodes


def test_a_benchmark_entry_point_that_exits_non_zero_is_a_failure_naming_it():
    oracle._call_main("the oracle", lambda: None)
    oracle._call_main("the oracle", lambda: sys.exit(0))
    with pytest.raises(RuntimeError, match=r"the oracle \(planner script\) exited with status 2"):
        oracle._call_main("the oracle (planner script)", lambda: sys.exit(2))
    with pytest.raises(ValueError, match="bad seed"):  # its own errors pass through as they are
        oracle._call_main("the oracle", lambda: (_ for _ in ()).throw(ValueError("bad seed")))


def _run(code: str) -> tuple[int, list[dict]]:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    recs = [r for r in (records.parse(line) for line in proc.stdout.splitlines()) if r is not None]
    return proc.returncode, recs


def test_a_stage_in_time_heartbeats_and_a_stage_past_its_timeout_fails_its_seed_and_ends_the_process():
    rc, recs = _run("import time\nfrom contextvla.mikasa import oracle, records\n"
                    "with oracle._Watchdog('SeqOfColors3-VLA-v0', 7, 'the oracle', timeout=30, heartbeat=0.1):\n"
                    "    time.sleep(0.5)\n"
                    "records.emit('done')\n")
    assert rc == 0 and recs[-1] == {"kind": "done"}
    beats = [r for r in recs if r["kind"] == "step"]
    assert beats and all(r["seed"] == 7 and r["what"] == "the oracle" for r in beats)
    assert not [r for r in recs if r["kind"] == "episode"]

    rc, recs = _run("import time\nfrom contextvla.mikasa import oracle\n"
                    "with oracle._Watchdog('SeqOfColors3-VLA-v0', 7, 'the oracle', timeout=1.0, heartbeat=0.2):\n"
                    "    time.sleep(60)\n"
                    "print('not reached')\n")
    assert rc == records.RESTART_EXIT
    assert recs[-1] == {"kind": "episode", "env_id": "SeqOfColors3-VLA-v0", "seed": 7, "success": False,
                        "stage": "the oracle", "error": "the oracle ran past 1 s"}


FAKE_SIDE = '''
import os, sys
from pathlib import Path
from contextvla.mikasa import records
marker = Path(os.environ["FAKE_MARKER"])
for seed in map(int, sys.argv[1:]):
    records.emit("episode", seed=seed, success=True, pid=os.getpid())
    if seed == 1 and not marker.exists():  # the record of its item printed, then it cannot go on
        marker.touch()
        os._exit(records.RESTART_EXIT)
records.emit("done")
'''


def test_a_side_process_that_asks_for_a_restart_between_items_fails_none_of_them(fake_side, tmp_path):
    from contextvla.mikasa import runner

    (tmp_path / "fake_restarting_side.py").write_text(FAKE_SIDE)
    fake_side.setenv("PYTHONPATH", f"{tmp_path}{':' + __import__('os').environ.get('PYTHONPATH', '')}")
    fake_side.setenv("FAKE_MARKER", str(tmp_path / "restarted"))
    recs = runner.supervise([0, 1, 2, 3], lambda left: [*map(str, left)], module="fake_restarting_side",
                            item_of=lambda r: r.get("seed"), idle_timeout=60,
                            fail=lambda s, why: {"kind": "episode", "seed": s, "success": False, "error": why})
    assert [r["seed"] for r in recs] == [0, 1, 2, 3] and all(r["success"] for r in recs)
    assert recs[1]["pid"] != recs[2]["pid"] and recs[2]["pid"] == recs[3]["pid"]  # a fresh process took 2 and 3


def test_episodes_are_written_whole_or_not_at_all(tmp_path):
    import numpy as np

    path = tmp_path / "seed_3.npz"
    oracle._write_atomic(path, np.savez, front=np.zeros((2, 4, 4, 3), np.uint8), seed=np.array(3))
    with np.load(path) as z:
        assert int(z["seed"]) == 3 and z["front"].shape == (2, 4, 4, 3)

    def killed(f, **kw):  # the process dies while writing
        f.write(b"PK\x03\x04 half an archive")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        oracle._write_atomic(tmp_path / "seed_4.npz", killed)
    assert sorted(p.name for p in tmp_path.glob("seed_*.npz")) == ["seed_3.npz"]  # nothing a rerun would reuse
