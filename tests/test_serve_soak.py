"""The server soak, short: 8 openpi clients at 10-20 Hz for 30 s with abrupt disconnects and malformed
messages; no reply lost or misrouted, every malformed message answered, the histories intact, and the
process's open file descriptors and threads back to their baseline once everyone has gone. Timings are
reported, not asserted (they depend on the machine)."""

import json

import pytest

pytest.importorskip("websockets")
pytest.importorskip("openpi_client")

pytestmark = [pytest.mark.timeout(400),
              pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")]


def test_short_soak_keeps_every_reply_and_no_resource(tmp_path):
    from contextvla.bench import soak

    r = soak.run_soak(minutes=0.5, clients=8, infer_every=5, disconnect_every_s=8.0, malformed_every_s=4.0,
                      warmup_s=3.0, in_process=True, seed=1)
    out, png = soak.write_outputs(r, tmp_path / "soak.json")
    assert png is not None and png.stat().st_size > 0
    t = r["totals"]
    assert t["disconnects"] >= 4 and t["malformed"] >= 8 and t["abandoned"] >= 1, t  # the faults did happen
    assert t["connections"] > 8 and t["replies"] >= t["requests"] > 0
    failed = [k for k, ok in r["checks"].items() if not ok]
    assert not failed, f"{failed}\n{soak.format_summary(r)}"
    assert r["server"]["end"]["fds"] <= r["server"]["baseline"]["fds"]
    saved = json.loads(out.read_text())
    assert saved["ok"] and len(saved["windows"]) >= 5 and saved["samples"]
