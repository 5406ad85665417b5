"""Asynchronous chunk execution (inference/realtime.py): the history stays exact while a chunk is
computed, the schedule is the documented one, RTC gets the right left-over, threads are released."""

import threading
import time

import pytest
import torch

from contextvla import ContextVLAPolicy
from contextvla.heads.rtc import RTCInputs
from contextvla.inference import RealTimeRunner, StreamingPolicy
from helpers import fixed_noise

STEPS = 14


def make(cfg, mode="contextvla", **kw):
    torch.manual_seed(0)
    return ContextVLAPolicy(cfg.replace(mode=mode, num_frames=4, frame_stride=2, n_action_steps=3, **kw)).eval()


def episode(cfg, steps=STEPS, seed=0):
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_size
    obs = []
    for _ in range(steps):
        o = {f"observation.images.{c}": torch.rand(1, 3, h, w, generator=g) for c in cfg.cameras}
        o["observation.state"] = torch.randn(1, cfg.state_dim, generator=g)
        o["task"] = ["pick up the red cube"]
        obs.append(o)
    return obs, [fixed_noise(cfg, 1, seed=100 + i) for i in range(steps)]


def reference(policy, obs, noise):
    """select_action's actions, and for every chunk it computed: (step, window pixels, batch)."""
    calls = []
    real = policy.predict_action_chunk

    def spy(batch, **kw):
        calls.append(batch)
        return real(batch, **kw)

    policy.reset()
    policy.predict_action_chunk = spy
    try:
        actions, steps = [], []
        for t, (o, n) in enumerate(zip(obs, noise)):
            if not policy._queue:
                steps.append(t)
            actions.append(policy.select_action(o, noise=n))
    finally:
        del policy.predict_action_chunk
    policy.reset()
    return actions, dict(zip(steps, calls))


def window_pixels(obs, window, key="observation.images.front"):
    return torch.stack([obs[max(s, 0)][key][0] for s in window])


def slow_decode(monkeypatch, policy, seconds):
    real = policy.decode

    def decode(*a, **kw):
        time.sleep(seconds)
        return real(*a, **kw)

    monkeypatch.setattr(policy, "decode", decode)


def run(runner, obs, noise):
    runner.reset()
    return [runner.select_action(o, noise=n) for o, n in zip(obs, noise)]


@pytest.mark.parametrize("threaded", [True, False])
@pytest.mark.parametrize("mode", ["contextvla", "full", "single"])
def test_zero_delay_equals_select_action(tiny_config, mode, threaded):
    """Same frames, same noise: every request saw select_action's window, and the actions are equal."""
    policy = make(tiny_config, mode)
    obs, noise = episode(policy.config)
    ref_actions, ref_calls = reference(policy, obs, noise)
    with RealTimeRunner(policy, strategy="naive", delay_steps=0, threaded=threaded, background=threaded) as runner:
        out = run(runner, obs, noise)
        assert [r["step"] for r in runner.requests] == sorted(ref_calls) == [0, 3, 6, 9, 12]
        for r in runner.requests:
            batch = ref_calls[r["step"]]
            assert torch.equal(window_pixels(obs, r["window"]), batch["observation.images.front"][0])
            assert [s < 0 for s in r["window"]] == batch["observation.images.front_is_pad"][0].tolist()
        assert runner.stats["starved_steps"] == 0 and runner.stats["delays"] == [0] * 4
    for a, b in zip(out, ref_actions, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


@pytest.mark.parametrize("strategy", ["naive", "rtc"])
def test_delayed_chunks_see_exact_windows_while_frames_keep_arriving(tiny_config, monkeypatch, strategy):
    """Threaded, delay 2: frames are pushed while the job runs (its decode is slowed down), yet each
    chunk equals the uncached policy's on the reference window; the old chunk runs during the delay."""
    policy = make(tiny_config)
    obs, noise = episode(policy.config)
    _, ref_calls = reference(policy, obs, noise)
    stream = StreamingPolicy(policy, background=True)
    seen = []
    begin = stream.begin_chunk

    def spy(o, **kw):
        seen.append(kw["rtc"])
        return begin(o, **kw)

    monkeypatch.setattr(stream, "begin_chunk", spy)
    slow_decode(monkeypatch, policy, 0.05)
    d, h = 2, policy.config.action_horizon
    with RealTimeRunner(stream, strategy=strategy, delay_steps=d, threaded=True) as runner:
        out = run(runner, obs, noise)
        reqs = runner.requests
        assert [r["step"] for r in reqs] == [0, 3, 6, 9, 12]
        assert [r.get("installed_at") for r in reqs] == [0, 5, 8, 11, None][:len(reqs) - 1] + [reqs[-1].get(
            "installed_at")]
        for i, r in enumerate(reqs[:-1]):
            rtc = seen[i]
            if strategy == "rtc" and i > 0:
                prev = reqs[i - 1]
                left = prev["chunk"][:, r["step"] - prev["step"]:]
                assert rtc.inference_delay == d and torch.equal(rtc.prev_chunk_left_over, left)
                assert left.shape[1] == h - 3
            else:
                assert rtc is None
            want = policy.predict_action_chunk(ref_calls[r["step"]], noise=noise[r["step"]], rtc=rtc)
            torch.testing.assert_close(r["chunk"], want, atol=1e-5, rtol=0)
        # the schedule: steps 0-4 from chunk 0, step 5 = chunk 1's action 2, ...; switches at 5, 8, 11
        chunks = {r["step"]: r["chunk"] for r in reqs if "chunk" in r}
        expected = [chunks[0][:, t] for t in range(5)] + [chunks[3][:, t - 3] for t in range(5, 8)] + \
                   [chunks[6][:, t - 6] for t in range(8, 11)] + [chunks[9][:, t - 9] for t in range(11, 14)]
        for a, b in zip(out, expected, strict=True):
            assert torch.equal(a, b)
        assert runner.stats["switch_steps"] == [5, 8, 11] and runner.stats["delays"] == [2, 2, 2]
        assert [r["cache_hit"] for r in reqs[:4]] == [False, True, True, True]
    # the simulated delay (computed at request time, applied d steps later) gives the same episode
    monkeypatch.undo()
    with RealTimeRunner(policy, strategy=strategy, delay_steps=d, threaded=False) as sim:
        for a, b in zip(run(sim, obs, noise), out, strict=True):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_a_delay_longer_than_the_left_over_holds_and_rtc_freezes_the_hold(tiny_config):
    policy = make(tiny_config)  # H = 8, n_action_steps = 3
    obs, noise = episode(policy.config, steps=20)
    d = 7
    with RealTimeRunner(policy, strategy="rtc", delay_steps=d, threaded=False) as runner:
        seen = []
        begin = runner.stream.begin_chunk
        runner.stream.begin_chunk = lambda o, **kw: seen.append(kw["rtc"]) or begin(o, **kw)
        out = run(runner, obs, noise)
        reqs = runner.requests
        # one request in flight: at 0 (waited for), 3, then whenever the previous one arrived (10, 17)
        assert [r["step"] for r in reqs] == [0, 3, 10, 17]
        c0, c1 = reqs[0]["chunk"], reqs[1]["chunk"]
        assert all(torch.equal(out[t], c0[:, 7]) for t in (7, 8, 9))  # chunk 0 ran out at step 8: held
        assert torch.equal(out[10], c1[:, 7])
        assert runner.stats["starved_steps"] == 2 + 6 + 2  # steps 8-9, 11-16, 18-19
        # each call's past was prepared off the path, also for the calls at the arrival steps 10 and 17
        assert [r["cache_hit"] for r in reqs[:3]] == [False, True, True]
        rtc = seen[2]  # at step 10: chunk 1's last action (index 7), then the hold up to the delay
        assert rtc.inference_delay == d and rtc.prev_chunk_left_over.shape[1] == d
        assert torch.equal(rtc.prev_chunk_left_over, c1[:, 7:8].expand(-1, d, -1))


def test_real_delays_are_measured_and_planned_for(tiny_config, monkeypatch):
    """delay_steps=None: a chunk is installed at the first control step after it finished; RTC plans
    for the largest delay seen so far."""
    policy = make(tiny_config)
    obs, noise = episode(policy.config, steps=30)
    slow_decode(monkeypatch, policy, 0.1)
    with RealTimeRunner(policy, strategy="rtc", threaded=True) as runner:
        runner.reset()
        for o, n in zip(obs, noise):
            runner.select_action(o, noise=n)
            time.sleep(0.03)  # the control period
        reqs = [r for r in runner.requests if "delay" in r]
        planned, delays = [r["inference_delay"] for r in reqs], [r["delay"] for r in reqs[1:]]
        assert len(delays) >= 2 and all(x >= 1 for x in delays)
        assert planned[0] is None and planned[1] == 0  # nothing measured yet (no fps declared)
        for i in range(2, len(reqs)):  # a request is made once the previous chunk arrived
            assert planned[i] == max(delays[: i - 1])
        assert runner.tracker.estimate_steps() == max(delays)
        assert runner.tracker.estimate_steps(fps=1000.0) >= 100  # >= 0.1 s of latency at 1 kHz


def test_close_leaves_no_threads_and_reset_drops_the_running_chunk(tiny_config, monkeypatch):
    def ours():
        return [t for t in threading.enumerate() if t.name.startswith(("contextvla-realtime", "contextvla-prepare"))]

    before = set(ours())
    policy = make(tiny_config)
    obs, noise = episode(policy.config, steps=6)
    slow_decode(monkeypatch, policy, 0.05)
    runner = RealTimeRunner(policy, strategy="naive", threaded=True, background=True)
    for o, n in zip(obs[:4], noise[:4]):
        runner.select_action(o, noise=n)
    assert set(ours()) - before  # its inference thread and the stream's preparation worker
    runner.reset()  # a request was in flight at step 3: finished and dropped, not installed later
    assert runner.requests == [] and runner.stream.steps == 0
    runner.select_action(obs[0], noise=noise[0])
    assert [r["step"] for r in runner.requests] == [0]
    runner.close()
    for t in set(ours()) - before:
        t.join(timeout=5)
    assert not (set(ours()) - before)


def test_errors_are_raised_where_they_matter(tiny_config, monkeypatch):
    policy = make(tiny_config)
    obs, noise = episode(policy.config, steps=5)
    with pytest.raises(ValueError, match="strategy must be one of"):
        RealTimeRunner(policy, strategy="ensemble")
    with pytest.raises(ValueError, match="threaded=False needs delay_steps"):
        RealTimeRunner(policy, strategy="naive", threaded=False)
    with RealTimeRunner(policy, strategy="naive", delay_steps=1) as runner:
        runner.select_action(obs[0], noise=noise[0])
        monkeypatch.setattr(policy, "decode", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("boom")))
        runner.select_action(obs[1])
        runner.select_action(obs[2])
        runner.select_action(obs[3])  # the request at step 3 fails in the thread ...
        with pytest.raises(RuntimeError, match="boom"):
            runner.select_action(obs[4])  # ... and is raised where its chunk was due
    assert RTCInputs(None).inference_delay == 0
