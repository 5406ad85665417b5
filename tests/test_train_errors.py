"""Bad input fails before training with a clear message; a NaN loss stops training at its step and saves nothing
corrupt."""

import numpy as np
import pytest
import torch

from contextvla.data import LeRobotWriter
from contextvla.data.bench import write_synthetic_dataset
from contextvla.policy import ContextVLAPolicy
from contextvla.train import NonFiniteLossError, Trainer, TrainError, load_config
from contextvla.train.checkpoint import list_checkpoints


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    good = write_synthetic_dataset(root / "good", episodes=2, length=16, image_size=(32, 32), state_dim=4, action_dim=3)
    one_cam = write_synthetic_dataset(root / "one_cam", episodes=1, length=16, cameras=("front",),
                                      image_size=(32, 32), state_dim=4, action_dim=3)
    wide = write_synthetic_dataset(root / "wide", episodes=1, length=16, image_size=(32, 32), state_dim=4, action_dim=5)
    no_state = root / "no_state"
    features = {f"observation.images.{c}": {"dtype": "video", "shape": [32, 32, 3]} for c in ("front", "wrist")}
    features["action"] = {"dtype": "float32", "shape": [3]}
    with LeRobotWriter(no_state, fps=20, features=features) as w:
        w.add_episode({"observation.images.front": np.zeros((16, 32, 32, 3), np.uint8),
                       "observation.images.wrist": np.zeros((16, 32, 32, 3), np.uint8),
                       "action": np.zeros((16, 3), np.float32)}, task="t")
    return {"good": good, "one_cam": one_cam, "wide": wide, "no_state": no_state, "missing": root / "nope"}


def cfg(path, run_dir, *extra):
    return load_config(preset="tiny", overrides=[
        f"dataset.path={path}", f"output_dir={run_dir}", "batch_size=2", "steps=8", "checkpoint.every=2",
        "logging.progress_bar=false", "logging.tensorboard=false", "logging.loss_curve=false", *extra])


@pytest.mark.parametrize("which, extra, message", [
    ("missing", [], "dataset path does not exist"),
    # cameras and dims come from the dataset; an explicit `policy.*` that disagrees is an error
    ("one_cam", ["policy.cameras=[front,wrist]"], r"camera 'wrist' is not in the dataset.*policy.cameras=\[front\]"),
    ("wide", ["policy.action_dim=3"], "action dim: dataset 5, policy action_dim=3"),
    ("no_state", [], "observation.state: not in the dataset"),
])
def test_bad_dataset_fails_before_training(data, tmp_path, which, extra, message):
    run = tmp_path / "run"
    with pytest.raises(TrainError, match=message):
        Trainer(cfg(data[which], run, *extra)).train()
    assert not list_checkpoints(run)


def test_unset_dataset_path(tmp_path):
    with pytest.raises(TrainError, match="dataset.path is not set"):
        Trainer(load_config(preset="tiny", overrides=[f"output_dir={tmp_path}"])).setup()


def test_injected_nan_stops_at_its_step_and_keeps_good_checkpoints(data, tmp_path):
    run = tmp_path / "run"  # max_nonfinite_steps=1: stop at the first NaN step (one is skipped by default)
    trainer = Trainer(cfg(data["good"], run, "max_nonfinite_steps=1")).setup()
    calls = {"n": 0}

    def poison(module, inputs, output):  # the 5th forward (= step 5, no accumulation) returns NaN
        calls["n"] += 1
        if calls["n"] == 5:
            return output[0] * float("nan"), output[1]
        return output

    trainer.policy.register_forward_hook(poison)
    with pytest.raises(NonFiniteLossError, match="NaN/inf at step 5 of 8") as err:
        trainer.train()
    assert err.value.step == 5
    assert [p.name for p in list_checkpoints(run)] == ["step_00000002", "step_00000004"]
    assert not (run / "final").exists()
    assert not list((run / "checkpoints").glob(".tmp-*"))
    good = ContextVLAPolicy.from_pretrained(list_checkpoints(run)[-1])
    assert all(torch.isfinite(p).all() for p in good.parameters())


def test_infinite_lr_never_saves_corrupt_weights(data, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(NonFiniteLossError) as err:
        Trainer(cfg(data["good"], run, "optimizer.lr=.inf", "checkpoint.every=1", "scheduler.warmup_steps=0")).train()
    assert err.value.step == 1 and "weights are NaN/inf after step 1" in str(err.value)
    assert not list_checkpoints(run) and not (run / "final").exists()
