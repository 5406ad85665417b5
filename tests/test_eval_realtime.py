"""Evaluation under inference delay (eval/realtime.py, eval/smoothness.py): strategies through the
harness, the deterministic simulated delay, 'auto', the grid outputs and the command line."""

import argparse
import json
import math
from functools import partial

import numpy as np
import pytest
import torch

from contextvla.eval import cli as eval_cli
from contextvla.eval import evaluate, load_policy
from contextvla.eval.grid import realtime_grid
from contextvla.eval.smoothness import action_scale, episode_smoothness, summarize
from test_eval_fakes import LineEnv, make_line_env


def test_smoothness_numbers():
    acts = [np.array([0.0]), np.array([0.0]), np.array([1.0]), np.array([1.0]), np.array([1.0])]
    m = episode_smoothness(acts, switch_steps=[0, 2], scale=np.array([2.0]))  # step 0 (first chunk) is ignored
    assert m["switch_jump_mean"] == m["switch_jump_max"] == pytest.approx(0.5)  # 1.0 over a range of 2
    assert m["step_jump_mean"] == 0.0 and m["chunk_switches"] == 1
    assert m["jerk_mean"] == pytest.approx((1.0 + 0.5) / 2)  # |a3 - 3a2 + 3a1 - a0|, |a4 - 3a3 + 3a2 - a1|
    s = summarize([m, {**m, "switch_jump_mean": 0.1, "switch_jump_max": 0.2, "chunk_switches": 3}])
    assert s["switch_jump_mean"] == pytest.approx((0.5 + 3 * 0.1) / 4) and s["switch_jump_max"] == 0.5
    assert s["switch_jump_episode_max_mean"] == pytest.approx(0.35) and s["chunk_switches"] == 4
    clipped = episode_smoothness([np.array([0.0]), np.array([3.0])], [1], np.array([2.0]), np.array([-1.0]),
                                 np.array([1.0]))
    assert clipped["switch_jump_max"] == pytest.approx(0.5)  # executed: 0 -> 1 (the env clips 3 to 1)
    env = LineEnv()
    assert action_scale(env.action_space, 3).tolist() == [2.0, 2.0, 2.0]
    assert action_scale(None, 2).tolist() == [1.0, 1.0]


@pytest.fixture
def checkpoint(tmp_path, tiny_config):
    from contextvla.policy import ContextVLAPolicy

    torch.manual_seed(0)
    ContextVLAPolicy(tiny_config.replace(n_action_steps=3), load_backbone_weights=False).save_pretrained(
        tmp_path / "ckpt")
    return str(tmp_path / "ckpt")


def line_env():
    return LineEnv(image_size=32, max_episode_steps=12, action_dim=3, state_dim=4)


def key(r):
    return [(e.length, round(e.reward, 6), round(e.switch_jump_mean, 5), e.chunk_switches, e.starved_steps)
            for e in r.episodes]


def test_strategies_through_the_harness(checkpoint, tmp_path):
    env = line_env()
    sync = evaluate(checkpoint, env, episodes=2, seed=3, progress=False, out_dir=tmp_path / "sync")
    naive0 = evaluate(checkpoint, env, episodes=2, seed=3, progress=False, strategy="naive", delay_steps=0)
    assert key(naive0) == key(sync)  # a zero delay is the synchronous execution
    assert [e.chunk_switches for e in sync.episodes] == [3, 3]  # chunks at steps 0, 3, 6, 9
    data = json.loads((tmp_path / "sync" / "results.json").read_text())
    assert data["realtime"]["strategy"] == "sync" and data["smoothness"]["chunk_switches"] == 6
    assert {"switch_jump_mean", "switch_jump_max", "jerk_mean", "step_jump_mean"} <= set(data["smoothness"])

    rtc = evaluate(checkpoint, env, episodes=2, seed=3, progress=False, strategy="rtc", delay_steps=2,
                   out_dir=tmp_path / "rtc")
    assert key(rtc) == key(evaluate(checkpoint, env, episodes=2, seed=3, progress=False, strategy="rtc",
                                    delay_steps=2))  # the simulated delay is deterministic
    data = json.loads((tmp_path / "rtc" / "results.json").read_text())
    assert data["policy_info"]["strategy"] == "rtc" and data["realtime"]["delay_steps"] == 2
    assert data["realtime"]["realized_delay_mean"] == 2.0 and data["realtime"]["starved_steps_mean"] == 0.0
    assert data["replan_latency_ms"]["n_calls"] == 2 * 4  # requests at steps 0, 3, 6, 9
    assert [e.chunk_switches for e in rtc.episodes] == [3, 3]  # installed at 5, 8, 11
    naive = evaluate(checkpoint, env, episodes=2, seed=3, progress=False, strategy="naive", delay_steps=2)
    assert key(naive) != key(rtc)
    with pytest.raises(ValueError, match="strategy 'sync' waits for every chunk"):
        evaluate(checkpoint, env, episodes=1, progress=False, strategy="sync", delay_steps=2)
    with pytest.raises(ValueError, match="needs a checkpoint policy"):
        evaluate("random", env, episodes=1, progress=False, strategy="naive", delay_steps=1)
    # a streaming checkpoint and worker processes give the same episodes
    streaming, _ = load_policy(checkpoint, env=env, streaming=True)
    assert key(evaluate(streaming, env, episodes=2, seed=3, progress=False, strategy="rtc", delay_steps=2)) == key(rtc)


def test_delay_auto_is_the_measured_latency_at_the_env_fps(checkpoint):
    r = evaluate(checkpoint, line_env(), episodes=1, seed=0, progress=False, strategy="rtc", delay_steps="auto")
    auto = r.summary()["realtime"]["delay_auto"]
    assert auto["fps"] == 20.0 and auto["latency_ms"] > 0 and auto["calls"] == 5
    assert auto["delay_steps"] == math.ceil(auto["latency_ms"] / 1e3 * 20.0 - 1e-9)
    assert r.summary()["realtime"]["delay_steps"] == auto["delay_steps"]


def test_grid_outputs(checkpoint, tmp_path):
    factory = partial(make_line_env, image_size=32, max_episode_steps=10, action_dim=3, state_dim=4)
    cells = realtime_grid([checkpoint, checkpoint], factory, strategies=["sync", "naive", "rtc"], delays=[0, 2],
                          names=["a", "b"], out_dir=tmp_path, episodes=2, seed=1, progress=False, videos=0)
    assert len(cells) == 2 * (1 + 2 + 2)
    table = (tmp_path / "realtime.md").read_text()
    assert table.count("\n| a |") == 5 and table.count("\n| b |") == 5
    assert "| a | rtc | 2 |" in table and "| a | sync | - |" in table
    assert (tmp_path / "realtime.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = json.loads((tmp_path / "realtime.json").read_text())
    assert {(c["policy"], c["cell"]) for c in stored} >= {("a", "rtc-d2"), ("b", "naive-d0"), ("b", "sync")}
    for cell in ("sync", "naive-d2", "rtc-d0"):
        assert "switch jump mean / max" in (tmp_path / cell / "comparison.md").read_text()
        assert (tmp_path / cell / "a" / "results.json").is_file()


def _args(argv):
    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    return p.parse_args(argv)


@pytest.mark.parametrize("auto_ms", [130.0, 20.0], ids=["auto-equals-explicit", "auto-differs"])
def test_cli_strategies_and_delays_on_a_builtin_task(tmp_path, tiny_config, capsys, monkeypatch, auto_ms):
    """``--delay auto`` next to an explicit delay, whatever the machine measures: the latency is pinned
    (130 ms at 20 Hz = 3 steps, the explicit delay: two cells share a delay; 20 ms = 1 step)."""
    pytest.importorskip("mujoco")
    from contextvla.eval import realtime

    monkeypatch.setattr(realtime, "measure_latency_ms", lambda *a, **k: auto_ms)
    from contextvla.config import ConventionsConfig
    from contextvla.policy import ContextVLAPolicy

    conv = ConventionsConfig(image_orientation="upright", gripper="+1=close", action_space="ee_pos_abs", fps=20)
    cfg = tiny_config.replace(image_size=(64, 64), state_dim=4, action_dim=4, max_state_dim=4, max_action_dim=4,
                              max_text_len=64, conventions=conv)
    torch.manual_seed(0)
    ContextVLAPolicy(cfg).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "out"
    rc = eval_cli.run(_args(["--task", "clench", "--policy", str(tmp_path / "ckpt"), "--episodes", "1",
                             "--max-steps", "10", "--out", str(out), "--videos", "0", "--no-progress",
                             "--strategy", "sync", "--strategy", "rtc", "--delay-steps", "3", "--delay", "auto"]))
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    auto_steps = math.ceil(auto_ms / 1e3 * 20)
    assert "| ckpt | rtc | 3 |" in text and f"| ckpt | rtc | {auto_steps} (auto) |" in text
    assert "| ckpt | sync | - |" in text
    cells = json.loads((out / "realtime.json").read_text())
    assert sorted(c["delay_steps"] for c in cells if c["strategy"] == "rtc") == sorted([3, auto_steps])
    assert (out / "realtime.png").is_file() and (out / "rtc-dauto" / "ckpt" / "results.json").is_file()
    assert eval_cli.run(_args(["--task", "clench", "--policy", str(tmp_path / "ckpt"), "--delay-steps", "2",
                               "--out", str(out), "--no-progress"])) == 2
    assert "applies to --strategy naive / rtc" in capsys.readouterr().err
