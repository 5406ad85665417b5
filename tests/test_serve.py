"""The openpi-compatible policy server, driven by the real openpi-client over loopback."""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
import urllib.error
import urllib.request
from contextlib import contextmanager

import numpy as np
import pytest
import torch

pytest.importorskip("websockets")
pytest.importorskip("msgpack")
websocket_client_policy = pytest.importorskip("openpi_client.websocket_client_policy")
from openpi_client import action_chunk_broker, msgpack_numpy  # noqa: E402
from websockets.exceptions import ConnectionClosed, InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402

from contextvla import ContextVLAConfig, ContextVLAPolicy  # noqa: E402
from contextvla.serve import ObservationError, ObservationMapping, PolicyServer, convert_observation  # noqa: E402
from contextvla.serve import server as server_mod  # noqa: E402
from contextvla.serve.mapping import flatten  # noqa: E402

pytestmark = [pytest.mark.timeout(120),
              # openpi-client 0.1.2 calls websockets' connect() outside a context manager
              pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")]

STATS = {
    "observation.state": {"mean": [0.1, -0.2, 0.3, 0.0], "std": [1.0, 2.0, 0.5, 1.5]},
    "action": {"mean": [1.0, -1.0, 0.5], "std": [0.5, 0.25, 2.0]},
}
PROMPT = "pick up the red cube"


@pytest.fixture(scope="module", autouse=True)
def one_intra_op_thread():
    # The server runs several inferences at once (worker threads) next to the test's own reference
    # runs; with 2 intra-op threads each, the cores are oversubscribed and OpenMP's spinning makes
    # every call ~10x slower on a busy 2-core machine. Restored for the other test modules.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return ContextVLAPolicy(ContextVLAConfig.from_preset("tiny"), STATS).eval()


@contextmanager
def serving(policy, **kw):
    kw.setdefault("seed", 0)
    srv = PolicyServer(policy, host="127.0.0.1", port=0, **kw).start()
    try:
        yield srv
    finally:
        srv.stop()


def client(srv, **kw):
    return websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port, **kw)


def episode(cfg, steps, seed):
    """Per-step raw frames as a robot would send them: uint8 HWC images, float state."""
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    return [{"front": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
             "wrist": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
             "state": rng.normal(size=cfg.state_dim).astype(np.float32)} for _ in range(steps)]


def openpi_obs(frame, prompt=PROMPT):
    # openpi LIBERO-style keys; the wrist view goes CHW to exercise both layouts
    return {"observation/image": frame["front"], "observation/wrist_image": np.ascontiguousarray(
        frame["wrist"].transpose(2, 0, 1)), "observation/state": frame["state"], "prompt": prompt}


def local_obs(frame, prompt=PROMPT):
    def img(a):
        return torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255.0

    return {"observation.images.front": img(frame["front"]), "observation.images.wrist": img(frame["wrist"]),
            "observation.state": torch.from_numpy(frame["state"])[None], "task": [prompt]}


def local_run(policy, frames, seed=0, prompt=PROMPT):
    """The reference: the policy's own history + uncached predict_action_chunk, same noise stream."""
    cfg = policy.config
    policy.reset()
    g = torch.Generator().manual_seed(seed)
    out = []
    for f in frames:
        batch = policy.push_observation(local_obs(f, prompt))
        noise = torch.randn((1, cfg.action_horizon, cfg.max_action_dim), generator=g)
        out.append(policy.predict_action_chunk(batch, noise=noise)[0].numpy())
    policy.reset()
    return out


CACHE_MODES = [pytest.param(False, id="uncached"),
               pytest.param(True, id="cached", marks=pytest.mark.skipif(
                   server_mod._streaming_class() is None, reason="contextvla.inference.StreamingPolicy not built"))]


# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("use_cache", CACHE_MODES)
def test_openpi_client_episode_matches_local_run(policy, use_cache):
    cfg = policy.config
    frames = episode(cfg, 7, seed=1)  # > num_frames: the window slides
    ref = local_run(policy, frames)
    with serving(policy, use_cache=use_cache) as srv:
        c = client(srv)
        md = c.get_server_metadata()
        assert md["cameras"] == ["front", "wrist"] and md["image_size"] == [32, 32]
        assert (md["num_frames"], md["frame_stride"], md["action_dim"], md["action_horizon"],
                md["n_action_steps"]) == (4, 1, 3, 8, 4)
        assert md["history"] == "server" and md["streaming_cache"] == use_cache and "conventions" in md
        for i, f in enumerate(frames):
            r = c.infer(openpi_obs(f))
            assert r["actions"].shape == (8, 3) and r["actions"].dtype == np.float32
            np.testing.assert_allclose(r["actions"], ref[i], atol=1e-5, rtol=0)
            assert r["frames_seen"] == i + 1
            assert r["server_timing"]["infer_ms"] > 0 and "queue_ms" in r["server_timing"]
            if i:
                assert "prev_total_ms" in r["server_timing"]
        # an explicit reset starts a new episode (history and noise stream)
        r = c.infer({**openpi_obs(frames[0]), "reset": True})
        np.testing.assert_allclose(r["actions"], ref[0], atol=1e-5, rtol=0)
        assert r["reset"] and r["frames_seen"] == 1
        # a bare reset, then our own keys (identity mapping) give the same episode again
        assert c.infer({"reset": True})["actions"] is None
        own = {f"observation.images.{k}": frames[0][k] for k in ("front", "wrist")}
        r = c.infer({**own, "observation.state": frames[0]["state"], "task": PROMPT})
        np.testing.assert_allclose(r["actions"], ref[0], atol=1e-5, rtol=0)
        # a new connection is a new episode
        np.testing.assert_allclose(client(srv).infer(openpi_obs(frames[0]))["actions"], ref[0], atol=1e-5, rtol=0)
    assert policy._history.steps == 0  # the server never used the policy's own (shared) history


def test_concurrent_clients_have_isolated_histories(policy):
    n_clients, steps = 8, 5
    eps = [episode(policy.config, steps, seed=100 + k) for k in range(n_clients)]
    results: dict[int, list[np.ndarray]] = {}
    errors: list[BaseException] = []
    with serving(policy, workers=2) as srv:
        clients = [client(srv) for _ in range(n_clients)]
        barrier = threading.Barrier(n_clients)

        def drive(k):
            try:
                barrier.wait(timeout=30)
                results[k] = [clients[k].infer(openpi_obs(f))["actions"] for f in eps[k]]
            except BaseException as e:  # noqa: BLE001
                errors.append(e)

        threads = [threading.Thread(target=drive, args=(k,)) for k in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=90)
    assert not errors, errors
    assert all(not t.is_alive() for t in threads)
    for k in range(n_clients):
        ref = local_run(policy, eps[k])
        for got, want in zip(results[k], ref):
            np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert not np.allclose(results[0][-1], results[1][-1])


def test_malformed_input_gets_an_error_and_the_connection_survives(policy):
    frames = episode(policy.config, 2, seed=3)
    ref = local_run(policy, frames)
    with serving(policy) as srv:
        c = client(srv)
        good = openpi_obs(frames[0])
        bad_cases = {
            "missing camera": ({k: v for k, v in good.items() if k != "observation/wrist_image"},
                               "missing image for camera 'wrist'"),
            "wrong shape": ({**good, "observation/image": np.zeros((16, 16, 3), np.uint8)},
                            r"observation/image: expected uint8 \(32, 32, 3\) \(HWC\) or \(3, 32, 32\) \(CHW\), "
                            r"got shape \(16, 16, 3\)"),
            "wrong dtype": ({**good, "observation/image": np.zeros((32, 32, 3), np.int64)}, "dtype uint8"),
            "state dim": ({**good, "observation/state": np.zeros(7, np.float32)},
                          r"observation/state: expected shape \(4,\) \(state_dim\), got \(7,\)"),
            "nan state": ({**good, "observation/state": np.full(4, np.nan, np.float32)}, "NaN"),
            "no prompt": ({k: v for k, v in good.items() if k != "prompt"}, "missing prompt"),
        }
        for obs, pattern in bad_cases.values():
            with pytest.raises(RuntimeError, match=pattern):
                c.infer(obs)
        # the errors left the episode untouched: the first good frame is still step 0
        np.testing.assert_allclose(c.infer(good)["actions"], ref[0], atol=1e-5, rtol=0)
        np.testing.assert_allclose(c.infer(openpi_obs(frames[1]))["actions"], ref[1], atol=1e-5, rtol=0)
        # not msgpack / not a dict / a text frame / a hostile dtype, on a raw websocket
        with connect(srv.url, compression=None) as ws:
            msgpack_numpy.unpackb(ws.recv())
            for payload, pattern in [(b"\xc1garbage", "not valid msgpack"), (msgpack_numpy.packb([1, 2]), "a dict"),
                                     ("hello", "text frame"),
                                     (msgpack_numpy.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8,
                                                                 b"dtype": "|O", b"shape": [1]}}), "not accepted")]:
                ws.send(payload)
                reply = ws.recv()
                assert isinstance(reply, str) and "invalid observation" in reply, reply
                assert pattern in reply, reply
        # the dict error format: infer returns {"error": ...} instead of raising
    with serving(policy, error_format="dict") as srv:
        c = client(srv)
        r = c.infer({"observation/image": np.zeros((32, 32), np.uint8)})
        assert "actions" not in r and r["error_type"] == "ObservationError" and "observation/image" in r["error"]
        np.testing.assert_allclose(c.infer(good)["actions"], ref[0], atol=1e-5, rtol=0)


def test_api_key(policy):
    frames = episode(policy.config, 1, seed=4)
    with serving(policy, api_key="s3cret") as srv:
        for kw in ({}, {"api_key": "wrong"}):
            with pytest.raises(InvalidStatus) as e:
                client(srv, **kw)
            assert e.value.response.status_code == 401
        assert client(srv, api_key="s3cret").infer(openpi_obs(frames[0]))["actions"].shape == (8, 3)
        url = f"http://127.0.0.1:{srv.port}"
        with urllib.request.urlopen(url + "/healthz", timeout=10) as r:  # liveness needs no key
            assert r.status == 200
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(url + "/metadata", timeout=10)
        e.value.close()
        assert e.value.code == 401
        req = urllib.request.Request(url + "/metadata", headers={"Authorization": "Api-Key s3cret"})
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.headers.get_all("Content-Type") == ["application/json"]
            assert json.loads(r.read())["cameras"] == ["front", "wrist"]


def test_oversized_message_is_refused_and_others_keep_working(policy):
    frames = episode(policy.config, 1, seed=5)
    with serving(policy, max_message_bytes=64 * 1024) as srv:
        big, small = client(srv), client(srv)
        with pytest.raises(ConnectionClosed) as e:
            big.infer({**openpi_obs(frames[0]), "junk": np.zeros(200_000, np.uint8)})
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009
        assert small.infer(openpi_obs(frames[0]))["actions"].shape == (8, 3)
        assert client(srv).infer(openpi_obs(frames[0]))["actions"].shape == (8, 3)


def test_healthz_and_a_slow_client_does_not_block_others(policy, monkeypatch):
    frames = episode(policy.config, 3, seed=6)
    release = threading.Event()
    original = server_mod.Session.step

    def step(self, batch, **kw):
        if batch["task"] == ["slow"]:
            release.wait(30)
        return original(self, batch, **kw)

    monkeypatch.setattr(server_mod.Session, "step", step)
    with serving(policy, workers=2) as srv:
        slow, fast = client(srv), client(srv)
        done = []
        t = threading.Thread(target=lambda: done.append(slow.infer(openpi_obs(frames[0], prompt="slow"))))
        t.start()
        time.sleep(0.2)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=10) as r:
            assert r.status == 200 and r.read() == b"OK\n"
        for f in frames:  # served while the slow client's inference is still blocked
            assert fast.infer(openpi_obs(f))["actions"].shape == (8, 3)
        client(srv).get_server_metadata()  # new handshakes too
        assert not done
        release.set()
        t.join(30)
        assert done and done[0]["actions"].shape == (8, 3)


def test_client_side_history_and_action_chunk_broker(policy):
    cfg = policy.config
    frames = episode(cfg, 4, seed=7)
    pad = np.array([True, True, False, False])
    window = [frames[0], frames[0], frames[0], frames[1]]  # episode step 1: two padded slots + step 0 + step 1
    obs = {"observation/image": np.stack([f["front"] for f in window]),
           "observation/image_is_pad": pad,
           "observation/wrist_image": np.stack([f["wrist"] for f in window]),
           "observation/wrist_image_is_pad": pad,
           "observation/state": frames[1]["state"], "prompt": PROMPT}
    batch = {f"observation.images.{c}": torch.from_numpy(np.stack([f[c] for f in window])).permute(0, 3, 1, 2)[None]
             .float() / 255 for c in ("front", "wrist")}
    batch.update({f"observation.images.{c}_is_pad": torch.from_numpy(pad)[None] for c in ("front", "wrist")})
    batch["observation.state"] = torch.from_numpy(frames[1]["state"])[None]
    batch["task"] = [PROMPT]
    noise = torch.randn((1, cfg.action_horizon, cfg.max_action_dim), generator=torch.Generator().manual_seed(0))
    ref = policy.predict_action_chunk(batch, noise=noise)[0].numpy()
    with serving(policy, history="client") as srv:
        c = client(srv)
        assert c.get_server_metadata()["history"] == "client"
        np.testing.assert_allclose(c.infer(obs)["actions"], ref, atol=1e-5, rtol=0)
        with pytest.raises(RuntimeError, match="leading axis"):
            c.infer(openpi_obs(frames[0]))
        # with client-side history the chunk broker is harmless: one action per call
        broker = action_chunk_broker.ActionChunkBroker(client(srv), action_horizon=cfg.n_action_steps)
        for k in range(cfg.n_action_steps):
            np.testing.assert_allclose(broker.infer(obs)["actions"], ref[k], atol=1e-5, rtol=0)


@pytest.mark.parametrize("use_cache", CACHE_MODES)
def test_push_only_frames_and_skipped_frame_warning(policy, use_cache):
    frames = episode(policy.config, 6, seed=8)
    with serving(policy, use_cache=use_cache) as srv:
        c = client(srv)
        # every frame reaches the server, actions asked for only every n_action_steps frames
        for i, f in enumerate(frames):
            want = i % policy.config.n_action_steps == 0
            r = c.infer({**openpi_obs(f), "infer": want, "frame_index": i})
            assert "warning" not in r
            if want:
                # the noise stream advances only on chunks: chunk j uses draw j
                np.testing.assert_allclose(r["actions"], local_run_chunks(policy, frames, i, i // 4), atol=1e-5)
            else:
                assert r["actions"] is None and r["frames_seen"] == i + 1
        c2 = client(srv)
        assert "warning" not in c2.infer({**openpi_obs(frames[0]), "frame_index": 0})
        r = c2.infer({**openpi_obs(frames[4]), "frame_index": 4})  # what ActionChunkBroker would do
        assert "ActionChunkBroker" in r["warning"]
        r = c2.infer({**openpi_obs(frames[0]), "frame_index": 0})
        assert "without 'reset'" in r["warning"]
        with pytest.raises(RuntimeError, match="frame_index"):
            c2.infer({**openpi_obs(frames[0]), "frame_index": "x"})


def local_run_chunks(policy, frames, upto, draw):
    """Chunk at step ``upto`` of an episode (all frames pushed) using the ``draw``-th noise sample."""
    cfg = policy.config
    policy.reset()
    g = torch.Generator().manual_seed(0)
    noises = [torch.randn((1, cfg.action_horizon, cfg.max_action_dim), generator=g) for _ in range(draw + 1)]
    for f in frames[: upto + 1]:
        batch = policy.push_observation(local_obs(f))
    out = policy.predict_action_chunk(batch, noise=noises[draw])[0].numpy()
    policy.reset()
    return out


# ----------------------------------------------------------------------------------------------
def test_mapping_file_nesting_and_validation(tmp_path):
    cams = ("front", "wrist")
    m = ObservationMapping.from_dict({"images": {"images/cam_high": "front", "observation/wrist_image_left": "wrist"},
                                      "state": ["observation/joint_position", "observation/gripper_position"],
                                      "prompt": "instruction"}, cams)
    img = np.arange(32 * 32 * 3, dtype=np.uint8).reshape(32, 32, 3)
    raw = {"images": {"cam_high": img}, "observation/wrist_image_left": img.transpose(2, 0, 1).copy(),
           "observation/joint_position": np.ones(3), "observation/gripper_position": np.array([0.5]),
           "instruction": np.str_("stack")}
    b = convert_observation(flatten(raw), m, image_size=(32, 32), state_dim=4, frames=None)
    assert b["observation.images.front"].shape == (1, 3, 32, 32)
    assert torch.equal(b["observation.images.front"], b["observation.images.wrist"])  # HWC == CHW
    assert float(b["observation.images.front"].max()) <= 1.0
    assert b["observation.state"].tolist() == [[1.0, 1.0, 1.0, 0.5]] and b["task"] == ["stack"]
    with pytest.raises(ObservationError, match=r"joint_position \+ observation/gripper_position: expected shape "
                                               r"\(4,\) \(state_dim\), got \(5,\) \(3 \+ 2\)"):
        convert_observation(flatten({**raw, "observation/gripper_position": np.ones(2)}), m, image_size=(32, 32),
                            state_dim=4, frames=None)
    with pytest.raises(ObservationError, match="all map to camera 'front'"):
        convert_observation(flatten({**raw, "observation/image": img}), m, image_size=(32, 32), state_dim=4,
                            frames=None)
    with pytest.raises(ValueError, match="not a policy camera"):
        ObservationMapping.from_dict({"images": {"a": "nope"}}, cams)
    with pytest.raises(ValueError, match=r"no incoming key feeds camera\(s\) \['wrist'\]"):
        ObservationMapping.from_dict({"images": {"a": "front"}, "defaults": False, "state": "s", "prompt": "p"}, cams)
    (tmp_path / "m.json").write_text('{"images": {"cam": "front"}, "oops": 1}')
    with pytest.raises(ValueError, match="unknown field"):
        ObservationMapping.from_json(tmp_path / "m.json", cams)
    d = ObservationMapping.default(cams, default_prompt="do it")
    b = convert_observation({"observation.images.front": img, "observation.images.wrist": img,
                             "observation.state": [0, 0, 0, 0]}, d, image_size=(32, 32), state_dim=4, frames=None)
    assert b["task"] == ["do it"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_serves_a_checkpoint_until_sigterm(policy, tmp_path, monkeypatch):
    """``contextvla serve`` end to end, in this process: the real argument parsing, checkpoint loading,
    API key from the environment, warm-up, serve_forever and its SIGTERM handler (graceful exit, rc 0)."""
    from contextvla.cli import main

    policy.save_pretrained(tmp_path / "ckpt")
    port = _free_port()
    monkeypatch.setenv("CONTEXTVLA_API_KEY", "k")
    frames = episode(policy.config, 2, seed=9)
    ref = local_run(policy, frames)
    got, errors = [], []

    def drive():
        try:
            deadline = time.time() + 60
            while True:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                        if r.status == 200:
                            break
                except OSError:
                    pass
                if time.time() > deadline:
                    raise TimeoutError("server did not come up")
                time.sleep(0.1)
            c = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="k")
            got.extend(c.infer(openpi_obs(f))["actions"] for f in frames)
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
        finally:
            os.kill(os.getpid(), signal.SIGTERM)  # handled by serve_forever: graceful shutdown

    t = threading.Thread(target=drive)
    t.start()
    rc = main(["serve", "--checkpoint", str(tmp_path / "ckpt"), "--port", str(port), "--seed", "0",
               "--workers", "1", "--log-level", "WARNING"])
    t.join(30)
    assert rc == 0 and not errors, errors
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("use_cache", CACHE_MODES)
def test_rtc_field_runs_real_time_chunking_and_old_clients_are_unaffected(policy, use_cache):
    from contextvla.heads.rtc import RTCInputs

    cfg = policy.config
    frames = episode(cfg, 6, seed=11)
    left = np.random.default_rng(0).normal(size=(cfg.action_horizon - 4, cfg.action_dim)).astype(np.float32)
    # the reference: the policy's own history, RTC on the frames where the client asks for it
    policy.reset()
    g = torch.Generator().manual_seed(0)
    ref = []
    for i, f in enumerate(frames):
        batch = policy.push_observation(local_obs(f))
        noise = torch.randn((1, cfg.action_horizon, cfg.max_action_dim), generator=g)
        rtc = RTCInputs(torch.from_numpy(left), 2) if i % 2 else None
        ref.append(policy.predict_action_chunk(batch, noise=noise, rtc=rtc)[0].numpy())
    policy.reset()
    plain = local_run(policy, frames)
    with serving(policy, use_cache=use_cache) as srv:
        c = client(srv)
        md = c.get_server_metadata()
        assert md["rtc"]["supported"] and "rtc" in md["control_keys"]
        for i, f in enumerate(frames):
            obs = openpi_obs(f)
            if i % 2:
                obs["rtc"] = {"prev_chunk_left_over": left, "inference_delay": 2}
            r = c.infer(obs)
            np.testing.assert_allclose(r["actions"], ref[i], atol=1e-5, rtol=0)
            assert ("rtc" in r) == bool(i % 2)
            if i % 2:
                assert r["rtc"] == {"inference_delay": 2, "left_over_steps": cfg.action_horizon - 4}
                assert not np.allclose(r["actions"], plain[i], atol=1e-4)  # the guidance changed the chunk
        # a malformed field is refused by name; the episode goes on untouched
        good = openpi_obs(frames[0])
        for bad, pattern in [({"prev_chunk_left_over": left}, "needs 'prev_chunk_left_over'"),
                             ({"prev_chunk_left_over": left, "inference_delay": 2.5},
                              "inference_delay: expected an int"),
                             ({"prev_chunk_left_over": left[:, :2], "inference_delay": 1}, r"expected shape \(B, L"),
                             ({"prev_chunk_left_over": left, "inference_delay": 9}, "longer than prev_chunk_left_over"),
                             ({"prev_chunk_left_over": left, "inference_delay": 1, "beta": 3}, "unknown field"),
                             ([1, 2], "expected a dict")]:
            with pytest.raises(RuntimeError, match=pattern):
                c.infer({**good, "rtc": bad})
        r = c.infer({**good, "reset": True})
        np.testing.assert_allclose(r["actions"], plain[0], atol=1e-5, rtol=0)
        assert r["frames_seen"] == 1
        # an openpi client that knows nothing of it gets the plain episode on another connection
        old = client(srv)
        for i, f in enumerate(frames[:3]):
            r = old.infer(openpi_obs(f))
            np.testing.assert_allclose(r["actions"], plain[i], atol=1e-5, rtol=0)
            assert "rtc" not in r


def test_the_worker_pool_is_started_whole_so_the_thread_count_stays_flat(policy):
    """All --workers threads exist once the server is up (a pool that grew under load looked like a leak)."""
    import threading

    with serving(policy, workers=3):
        names = [t.name for t in threading.enumerate() if t.name.startswith("contextvla-infer")]
        assert len(names) == 3, names
