"""LeRobot's own tools, run as commands: lerobot-train --policy.type=contextvla, its checkpoint in
contextvla's harness next to the same weights through LeRobot's pipeline, a ``contextvla train``
checkpoint with ``lerobot-rollout --policy.path``, and async inference (policy server + robot
client) against the stand-in robot ``contextvla_sim``. Small: a few steps, short episodes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, SIM_ENV

BIN = Path(sys.executable).parent
TASK = "pick up the cube from the red plate and place it on the blue plate"
ENV = {**os.environ, **SIM_ENV, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "src")}


def run(cmd: list[str], timeout: int = 900, ok: bool = True, cwd: Path | None = None) -> subprocess.CompletedProcess:
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=ENV, timeout=timeout, cwd=cwd)
    if ok:
        assert done.returncode == 0, f"{' '.join(map(str, cmd))}\n{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
    return done


@pytest.fixture(scope="module")
def trained(dataset_dir, tmp_path_factory) -> Path:
    """A LeRobot checkpoint written by lerobot-train (tiny preset, 4 steps on the 32 px pick-place data)."""
    out = tmp_path_factory.mktemp("lerobot_train") / "run"
    run([BIN / "lerobot-train", "--policy.type=contextvla", "--policy.preset=tiny", "--policy.max_text_len=96",
         "--policy.frame_stride=2", "--policy.n_action_steps=4", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--policy.optimizer_lr=1e-3", f"--dataset.repo_id=local/{dataset_dir.name}", f"--dataset.root={dataset_dir}",
         "--dataset.video_backend=pyav", "--batch_size=2", "--steps=4", "--save_freq=4", "--log_freq=2",
         "--num_workers=0", f"--output_dir={out}", "--wandb.enable=false"])
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "config.json").is_file() and (ckpt / "policy_preprocessor.json").is_file()
    return ckpt


def episodes(d: Path) -> list[dict]:
    return json.loads((d / "results.json").read_text())["per_episode"]


SAME = ("seed", "success", "partial_success", "length", "reward", "policy_calls", "chunk_switches", "step_jump_mean",
        "jerk_mean", "switch_jump_mean", "switch_jump_max")


@pytest.mark.slow
def test_lerobot_train_checkpoint_evaluates_the_same_in_both_stacks(trained, tmp_path):
    cv = tmp_path / "contextvla_ckpt"
    run([BIN / "lerobot-contextvla", "to-contextvla", trained, cv])
    common = ["--task", "pick-place", "--episodes", "2", "--seed", "0", "--image-size", "32", "--max-steps", "24",
              "--videos", "0"]
    run([sys.executable, "-m", "contextvla", "eval", "--policy", cv, "--streaming", "--out", tmp_path / "ours",
         "--no-progress", *common])
    run([sys.executable, "-m", "lerobot_policy_contextvla.evaluate", "--policy", trained, "--out", tmp_path / "theirs",
         *common])
    ours, theirs = episodes(tmp_path / "ours"), episodes(tmp_path / "theirs")
    assert len(ours) == len(theirs) == 2
    for a, b in zip(ours, theirs):
        assert {k: a[k] for k in SAME} == {k: b[k] for k in SAME}  # the same actions: same rewards, same jerk
        assert a["policy_calls"] == 24 and a["chunk_switches"] == 5  # every step a call, a chunk every 4 steps


@pytest.mark.slow
def test_contextvla_train_checkpoint_runs_in_lerobot_rollout(dataset_dir, tmp_path):
    run([sys.executable, "-m", "contextvla", "train", "--preset", "tiny", f"dataset.path={dataset_dir}", "steps=2",
         "batch_size=2", "policy.max_text_len=96", "policy.frame_stride=2", f"output_dir={tmp_path / 'run'}"])
    final = tmp_path / "run" / "final"
    assert (final / "config.json").is_file()
    run([BIN / "lerobot-contextvla", "to-lerobot", final, tmp_path / "lr"])
    log = tmp_path / "episodes.jsonl"
    run([BIN / "lerobot-rollout", "--strategy.type=base", f"--policy.path={tmp_path / 'lr'}",
         "--robot.type=contextvla_sim", "--robot.image_size=32", "--robot.max_episode_steps=8",
         f"--robot.log_path={log}", f"--task={TASK}", "--fps=20", "--duration=6"])
    done = [json.loads(line) for line in log.read_text().splitlines()]
    assert done and all(e["steps"] == 8 and e["task"] == "pick-place" for e in done)


@pytest.mark.slow
def test_lerobot_rollout_records_the_lerobot_train_checkpoint_as_a_dataset(trained, tmp_path):
    """The README's deployment: lerobot-rollout (episodic: LeRobot's recording loop) drives the
    lerobot-train checkpoint on the stand-in robot and writes a LeRobot v3 dataset of its episodes."""
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "rollouts"
    run([BIN / "lerobot-rollout", "--strategy.type=episodic", "--strategy.reset_to_initial_position=false",
         f"--policy.path={trained}", "--robot.type=contextvla_sim", "--robot.image_size=32",
         "--dataset.repo_id=local/rollout_test", f"--dataset.root={root}", "--dataset.num_episodes=2",
         "--dataset.episode_time_s=1", "--dataset.reset_time_s=0", "--dataset.fps=20", "--fps=20",
         f"--dataset.single_task={TASK}", "--dataset.push_to_hub=false", "--dataset.video=false"], cwd=tmp_path)
    ds = LeRobotDataset("local/rollout_test", root=root)  # LeRobot stamps the repo id; the root is as given
    # episodes are wall-clock long (episode_time_s), so a busy machine records fewer steps: no count asserted
    assert ds.meta.total_episodes == 2 and ds.num_frames >= 2
    assert sorted({int(i) for i in ds.hf_dataset["episode_index"]}) == [0, 1]
    assert tuple(ds.meta.features["action"]["shape"]) == (4,)
    assert {"observation.images.front", "observation.images.wrist", "observation.state"} <= set(ds.meta.features)
    assert ds[0]["task"] == TASK


@pytest.mark.slow
def test_lerobot_rollout_with_a_missing_camera_gets_contextvlas_error(trained, tmp_path):
    """A robot without the policy's wrist camera: lerobot-rollout stops with contextvla's own message
    (the one contextvla's policy gives for the same observation) and LeRobot's fix (--rename_map)."""
    import torch

    from contextvla import ContextVLAPolicy as CorePolicy
    from lerobot_policy_contextvla.convert import to_contextvla

    to_contextvla(trained, tmp_path / "cv")
    core = CorePolicy.from_pretrained(tmp_path / "cv").eval()
    obs = {"observation.images.front": torch.zeros(1, 3, 32, 32), "observation.state": torch.zeros(1, 4),
           "task": [TASK]}
    with pytest.raises(ValueError) as ours:
        core.select_action(obs)
    done = run([BIN / "lerobot-rollout", "--strategy.type=base", f"--policy.path={trained}",
                "--robot.type=contextvla_sim", "--robot.image_size=32", "--robot.camera_names=[front]",
                f"--task={TASK}", "--fps=20", "--duration=3"], ok=False)
    assert done.returncode != 0
    assert f"ValueError: {ours.value}" in done.stderr, done.stderr[-3000:]
    assert "--rename_map=" in done.stderr.splitlines()[-1]


def stop(proc: subprocess.Popen | None) -> str:
    """The output of a process this test started (its own process group), after it has ended."""
    if proc is None:
        return ""
    try:
        return proc.communicate(timeout=60)[0]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        return proc.communicate()[0]


@pytest.mark.slow
def test_async_inference_policy_server_and_robot_client(trained, tmp_path):
    port = 18000 + os.getpid() % 1000
    log = tmp_path / "episodes.jsonl"
    server = subprocess.Popen([sys.executable, "-m", "lerobot_policy_contextvla.async_server", "--host=127.0.0.1",
                               f"--port={port}", "--fps=20"], env=ENV, stdout=subprocess.PIPE, cwd=tmp_path,
                              stderr=subprocess.STDOUT, text=True, start_new_session=True)  # logs/ goes to cwd
    client = None
    try:
        time.sleep(5)
        client = subprocess.Popen([sys.executable, "-m", "lerobot.async_inference.robot_client",
                                   f"--server_address=127.0.0.1:{port}", "--policy_type=contextvla",
                                   f"--pretrained_name_or_path={trained}", "--policy_device=cpu",
                                   "--robot.type=contextvla_sim", "--robot.image_size=32", "--robot.max_episode_steps=6",
                                   f"--robot.log_path={log}", "--actions_per_chunk=4", "--chunk_size_threshold=0.5",
                                   "--fps=20", f"--task={TASK}"], env=ENV, stdout=subprocess.PIPE, cwd=tmp_path,
                                  stderr=subprocess.STDOUT, text=True, start_new_session=True)
        deadline = time.time() + 240
        while time.time() < deadline and not (log.is_file() and len(log.read_text().splitlines()) >= 2):
            assert client.poll() is None and server.poll() is None, "a process ended early"
            time.sleep(2)
        finished = [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []
    finally:
        for proc in (client, server):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        outputs = [stop(p) for p in (client, server)]
    assert len(finished) >= 2, outputs[0][-3000:] + outputs[1][-3000:]
    assert all(e["steps"] == 6 for e in finished)
    assert "Policy type: contextvla" in outputs[1]
