"""The worker pool of ``contextvla generate --workers N``: stopping early lets the tasks in flight finish.

``generate_dataset`` stops consuming rollouts once every task has its episodes, with up to 2 x workers
rollouts still running. Terminating the pool then (what ``with Pool(...)`` does) kills workers that
may be sending a result, leaves the result queue's lock held and hangs the pool's shutdown forever; it
hung the test suite once on a loaded machine. The pool is closed and joined instead."""

import multiprocessing
import time
from pathlib import Path


def _rollout(marker_dir: str, i: int) -> dict:  # a stand-in rollout (module level: the spawned workers import it)
    time.sleep(0.3)
    Path(marker_dir, f"{i}.done").touch()
    return {"i": i, "frames": b"x" * 4_000_000}  # large enough that sending it back takes a while


def test_stopping_early_waits_for_the_rollouts_in_flight_and_closes_the_pool(tmp_path):
    from contextvla.sim.generate import _ordered_results

    results = _ordered_results(((str(tmp_path), i) for i in range(40)), workers=2, fn=_rollout)
    assert [next(results)["i"] for _ in range(3)] == [0, 1, 2]  # in submission order
    results.close()  # the caller has what it needs; 4 more were submitted ahead
    done = sorted(int(p.stem) for p in tmp_path.glob("*.done"))
    assert done == list(range(7))  # every submitted rollout ran to its end: none was killed mid-way
    assert multiprocessing.active_children() == []  # and the pool is gone
