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


@pytest.mark.parametrize("batch_window_ms", [None, 5.0], ids=["one-by-one", "batching"])
def test_short_soak_keeps_every_reply_and_no_resource(tmp_path, batch_window_ms):
    from contextvla.bench import soak

    r = soak.run_soak(minutes=0.5, clients=8, infer_every=5, disconnect_every_s=8.0, malformed_every_s=4.0,
                      warmup_s=3.0, in_process=True, seed=1, batch_window_ms=batch_window_ms)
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


def test_request_id_is_echoed_in_every_kind_of_reply():
    import numpy as np
    import torch
    from openpi_client import msgpack_numpy, websocket_client_policy

    from contextvla import ContextVLAConfig, ContextVLAPolicy
    from contextvla.serve import PolicyServer

    torch.manual_seed(0)
    cfg = ContextVLAConfig.from_preset("tiny", normalization={"observation.state": "identity", "action": "identity"})
    policy = ContextVLAPolicy(cfg, load_backbone_weights=False)
    h, w = cfg.image_size
    obs = {"observation/image": np.zeros((h, w, 3), np.uint8), "observation/wrist_image": np.zeros((h, w, 3), np.uint8),
           "observation/state": np.zeros(cfg.state_dim, np.float32), "prompt": "pick"}
    for error_format in ("text", "dict"):
        with PolicyServer(policy, port=0, seed=0, error_format=error_format) as srv:
            client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
            assert client.infer({**obs, "request_id": "a-1"})["request_id"] == "a-1"
            assert client.infer({**obs, "request_id": 7, "infer": False})["request_id"] == 7
            assert client.infer({"reset": True, "request_id": "r"})["request_id"] == "r"
            assert "request_id" not in client.infer(obs)
            bad = {**obs, "observation/state": np.full(cfg.state_dim, np.nan, np.float32), "request_id": "b-2"}
            broken = {**obs, "request_id": "b-3",
                      "observation/state": {b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4", b"shape": [4]}}
            for msg, rid in ((bad, "b-2"), (broken, "b-3")):
                client._ws.send(msgpack_numpy.Packer().pack(msg))
                reply = client._ws.recv(timeout=60)
                if error_format == "text":
                    assert reply.startswith("invalid observation") and reply.endswith(f"(request_id {rid!r})")
                else:
                    assert msgpack_numpy.unpackb(reply)["request_id"] == rid
            assert client.infer({**obs, "request_id": "c-4"})["request_id"] == "c-4"  # the connection works on
            client._ws.close()
