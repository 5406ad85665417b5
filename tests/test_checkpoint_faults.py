"""Checkpoint faults: a full disk (a patched writer, and a real tmpfs when this runs as root) leaves the
previous checkpoint intact and stops with an error naming the step and the path; `--resume` with a
truncated or corrupted latest checkpoint falls back to the previous good one, says so, and continues
exactly (the same weights as a run that was never interrupted)."""

import errno
import json
import os
import shutil
import subprocess
import sys

import pytest

from contextvla.data.bench import write_synthetic_dataset
from contextvla.train import CheckpointWriteError, Trainer, TrainError, load_config
from contextvla.train import checkpoint as ckpt_io
from contextvla.train.loop import weights_digest

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=16,
                                   image_size=(32, 32), state_dim=4, action_dim=3)


def config(dataset, run_dir, *extra):
    return load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={run_dir}", "steps=8", "batch_size=2", "checkpoint.every=2",
        "checkpoint.keep_last=3", "dataset.num_workers=0", "logging.progress_bar=false",
        "logging.tensorboard=false", "logging.loss_curve=false", *extra])


@pytest.fixture(scope="module")
def straight(dataset, tmp_path_factory):
    """The uninterrupted 8-step run every resumed run must reproduce."""
    t = Trainer(config(dataset, tmp_path_factory.mktemp("straight") / "run"))
    r = t.train()
    return {"loss": r.loss, "digest": weights_digest(t.policy)}


def test_checkpoints_carry_a_manifest_that_is_checked(dataset, tmp_path):
    run = tmp_path / "run"
    Trainer(config(dataset, run, "steps=2")).train()
    ckpt = ckpt_io.list_checkpoints(run)[-1]
    manifest = json.loads((ckpt / "manifest.json").read_text())["files"]
    assert {"model.safetensors", "training_state.pt", "rng.rank0.pt", "trainer_state.json"} <= set(manifest)
    assert ckpt_io.checkpoint_problems(ckpt) == []
    assert json.loads((run / "final" / "manifest.json").read_text())["files"]


DAMAGE = {
    "truncated model": ("model.safetensors", lambda b: b[: len(b) // 2], "bytes, "),
    "corrupted training state": ("training_state.pt", lambda b: b[:100] + bytes([b[100] ^ 0xFF]) + b[101:],
                                 "sha256 differs"),
    "truncated, no manifest (older checkpoint)": ("model.safetensors", lambda b: b[:-64], "unreadable"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_resume_falls_back_from_a_damaged_latest_checkpoint(dataset, straight, tmp_path, damage):
    name, change, why = DAMAGE[damage]
    run = tmp_path / "run"
    Trainer(config(dataset, run)).train(until_step=6)
    latest = run / "checkpoints" / "step_00000006"
    if "no manifest" in damage:
        (latest / "manifest.json").unlink()
    (latest / name).write_bytes(change((latest / name).read_bytes()))

    resumed = Trainer(config(dataset, run), resume=True)
    with pytest.warns(UserWarning) as warned:
        result = resumed.train()
    note = next(str(w.message) for w in warned if "damaged" in str(w.message))
    assert str(latest) in note and str(run / "checkpoints" / "step_00000004") in note and why in note
    assert resumed.start_step == 4 and result.step == 8
    # the damaged checkpoint is kept aside, never resumed from again; the resumed run is exact
    assert (run / "checkpoints" / "damaged-step_00000006" / name).is_file()
    assert [p.name for p in ckpt_io.list_checkpoints(run)] == ["step_00000004", "step_00000006", "step_00000008"]
    assert result.loss == straight["loss"] and weights_digest(resumed.policy) == straight["digest"]


def test_every_checkpoint_damaged_or_an_explicit_damaged_one_is_refused(dataset, tmp_path):
    run = tmp_path / "run"
    Trainer(config(dataset, run, "steps=4")).train()
    ckpts = ckpt_io.list_checkpoints(run)
    with open(ckpts[-1] / "model.safetensors", "r+b") as f:
        f.truncate(100)
    with pytest.raises(TrainError, match=r"--resume .*step_00000004: the checkpoint is damaged: model.safetensors"):
        Trainer(config(dataset, run, "steps=6"), resume=ckpts[-1]).setup()
    with open(ckpts[0] / "training_state.pt", "r+b") as f:
        f.truncate(10)
    with pytest.raises(TrainError, match="every checkpoint of .* is damaged"):
        Trainer(config(dataset, run, "steps=6"), resume=True).setup()


def full_disk_at(step, monkeypatch):
    """The checkpoint writer fails with ENOSPC midway through the checkpoint of ``step``."""
    real = ckpt_io.save_policy_dir

    def save_policy_dir(policy, directory, *a, **k):
        if directory.name == f".tmp-step_{step:08d}":
            real(policy, directory, *a, **k)  # the model is written, then the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(directory / "ema.safetensors"))
        return real(policy, directory, *a, **k)

    monkeypatch.setattr(ckpt_io, "save_policy_dir", save_policy_dir)


def check_stopped_at_a_full_disk(err, run, step, previous):
    msg = str(err)
    assert err.step == step and err.path == str(run / "checkpoints" / f"step_{step:08d}")
    assert f"cannot write the checkpoint of step {step} to {err.path}: No space left on device" in msg
    assert f"the previous checkpoint {run / 'checkpoints' / previous} is intact" in msg
    assert ckpt_io.list_checkpoints(run)[-1].name == previous
    assert ckpt_io.checkpoint_problems(run / "checkpoints" / previous) == []
    assert not list((run / "checkpoints").glob(".tmp-*")) and not (run / "final").exists()


def test_a_full_disk_keeps_the_previous_checkpoint_and_stops(dataset, straight, tmp_path, monkeypatch):
    run = tmp_path / "run"
    full_disk_at(4, monkeypatch)
    with pytest.raises(CheckpointWriteError) as err:
        Trainer(config(dataset, run)).train()
    check_stopped_at_a_full_disk(err.value, run, 4, "step_00000002")
    monkeypatch.undo()  # space freed: the run continues from step 2 and ends where the straight one does
    resumed = Trainer(config(dataset, run), resume=True)
    result = resumed.train()
    assert resumed.start_step == 2 and result.loss == straight["loss"]
    assert weights_digest(resumed.policy) == straight["digest"]


def test_cli_exit_status_on_a_full_disk(dataset, tmp_path, monkeypatch, capsys):
    from contextvla.cli import main

    full_disk_at(2, monkeypatch)
    run = tmp_path / "run"
    code = main(["train", "--preset", "tiny", f"dataset.path={dataset}", f"output_dir={run}", "steps=4",
                 "batch_size=2", "checkpoint.every=2", "dataset.num_workers=0", "logging.progress_bar=false",
                 "logging.tensorboard=false", "logging.loss_curve=false"])
    assert code == 5
    err = capsys.readouterr().err
    assert "cannot write the checkpoint of step 2" in err and "the previous checkpoint (none) is intact" in err


TMPFS_RUN = r"""
import os, sys
from pathlib import Path
from contextvla.train import CheckpointWriteError, Trainer, load_config
dataset, run, filler = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
cfg = load_config(preset="tiny", overrides=[f"dataset.path={dataset}", f"output_dir={run}", "steps=8", "batch_size=2",
    "checkpoint.every=2", "dataset.num_workers=0", "logging.progress_bar=false", "logging.tensorboard=false",
    "logging.loss_curve=false"])
trainer = Trainer(cfg)
real = trainer.save_checkpoint
def save(step):
    if step == 4:  # fill the file system to the last byte, then write the checkpoint for real
        fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
        for block in (65536, 1):
            try:
                while True:
                    os.write(fd, b"\0" * block)
            except OSError:
                pass
        os.close(fd)
    return real(step)
trainer.save_checkpoint = save
try:
    trainer.train()
except CheckpointWriteError as e:
    print("STEP", e.step)
    print("PATH", e.path)
    print("MESSAGE", e)
    sys.exit(5)
sys.exit(0)
"""


def _can_mount_tmpfs(where):
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    where.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(where)], capture_output=True)
    ok = mount.returncode == 0
    if ok:
        subprocess.run(["umount", str(where)], check=True)
    return ok


def test_a_real_full_tmpfs(dataset, tmp_path):
    mnt = tmp_path / "tmpfs"
    if not _can_mount_tmpfs(mnt):
        pytest.skip("mounting a tmpfs needs root (the patched-writer test above covers the same path)")
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mnt)], check=True)
    try:
        run, filler = mnt / "run", mnt / "filler"
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
        p = subprocess.run([sys.executable, "-c", TMPFS_RUN, str(dataset), str(run), str(filler)],
                           capture_output=True, text=True, env=env, timeout=240)
        assert p.returncode == 5, p.stdout + p.stderr
        out = dict(line.split(" ", 1) for line in p.stdout.splitlines() if line[:4] in ("STEP", "PATH", "MESS"))
        assert out["STEP"] == "4" and out["PATH"] == str(run / "checkpoints" / "step_00000004")
        assert "No space left on device" in out["MESSAGE"]  # torch.save's own error says "unexpected pos"
        assert [c.name for c in ckpt_io.list_checkpoints(run)] == ["step_00000002"]
        assert ckpt_io.checkpoint_problems(run / "checkpoints" / "step_00000002") == []
        assert not list((run / "checkpoints").glob(".tmp-*"))
        filler.unlink()
        result = Trainer(config(dataset, run), resume=True).train()
        assert result.step == 8
    finally:
        subprocess.run(["umount", "-l", str(mnt)])


def test_a_failed_final_write_keeps_the_old_final(dataset, tmp_path, monkeypatch):
    run = tmp_path / "run"
    Trainer(config(dataset, run, "steps=2")).train()
    before = (run / "final" / "model.safetensors").read_bytes()
    real = ckpt_io.save_policy_dir

    def failing(policy, directory, *a, **k):
        real(policy, directory, *a, **k)
        if directory.name == ".tmp-final":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt_io, "save_policy_dir", failing)
    with pytest.raises(CheckpointWriteError, match=r"cannot write .*final: No space left on device .*step_00000002 is "
                                                   r"intact \(--resume writes final/ again\)"):
        Trainer(config(dataset, run, "steps=2"), resume=True).train()
    assert (run / "final" / "model.safetensors").read_bytes() == before
    assert ckpt_io.checkpoint_problems(run / "final") == [] and not list(run.glob(".tmp-*"))
