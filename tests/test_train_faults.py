"""Training faults: non-finite steps are skipped and counted, N in a row stop the run with the offending
batches written out; a batch that cannot be loaded (in this process or a DataLoader worker, which may
even die) stops the run naming the sample, its episode, frame and file; a dataset that fails the
start-up check is refused before the model is built, or its bad episodes skipped on request."""

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from contextvla.data import LeRobotWriter, MultiFrameDataset
from contextvla.data.bench import write_synthetic_dataset
from contextvla.data.video import clear_cache
from contextvla.train import DataLoadError, NonFiniteLossError, Trainer, TrainError, load_config
from contextvla.train.checkpoint import list_checkpoints
from contextvla.train.logging import read_metrics

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "good", episodes=2, length=16,
                                   image_size=(32, 32), state_dim=4, action_dim=3)


def per_episode_files(root, episodes=4, length=12):
    """The writer with one data file and one mp4 per camera per episode (file size limit 0)."""
    rng = np.random.default_rng(0)
    features = {f"observation.images.{c}": {"dtype": "video", "shape": [32, 32, 3]} for c in ("front", "wrist")}
    features["observation.state"] = {"dtype": "float32", "shape": [4]}
    features["action"] = {"dtype": "float32", "shape": [3]}
    with LeRobotWriter(root, fps=20, features=features, data_files_size_in_mb=0, video_files_size_in_mb=0) as w:
        for _ in range(episodes):
            w.add_episode({"observation.images.front": rng.integers(0, 255, (length, 32, 32, 3), dtype=np.uint8),
                           "observation.images.wrist": rng.integers(0, 255, (length, 32, 32, 3), dtype=np.uint8),
                           "observation.state": rng.normal(size=(length, 4)).astype(np.float32),
                           "action": rng.normal(size=(length, 3)).astype(np.float32)}, task="t")
    return root


def cfg(path, run_dir, *extra):
    return load_config(preset="tiny", overrides=[
        f"dataset.path={path}", f"output_dir={run_dir}", "batch_size=2", "steps=8", "checkpoint.every=2",
        "dataset.num_workers=0", "logging.progress_bar=false", "logging.tensorboard=false",
        "logging.loss_curve=false", *extra])


def poison_forwards(trainer, calls_to_poison):
    calls = {"n": 0}

    def hook(module, inputs, output):
        calls["n"] += 1
        return (output[0] * float("nan"), output[1]) if calls["n"] in calls_to_poison else output

    trainer.policy.register_forward_hook(hook)


def test_one_nan_step_is_skipped_counted_and_the_run_goes_on(good, tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(cfg(good, run)).setup()
    poison_forwards(trainer, {5})
    result = trainer.train()
    assert result.step == 8 and result.nonfinite_steps == 1 and result.final_dir
    records = {r["step"]: r for r in read_metrics(run)}
    assert records[5]["skipped"] == 1.0 and np.isnan(records[5]["loss"]) and records[8]["nonfinite_steps"] == 1.0
    adam = trainer.optimizer.state_dict()["state"]
    assert all(int(s["step"]) == 7 for s in adam.values())  # 8 steps, 7 updates
    assert not (run / "nonfinite_batches.json").exists()


def test_nan_steps_in_a_row_stop_the_run_with_the_batches_written_out(good, tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(cfg(good, run, "max_nonfinite_steps=3")).setup()
    poison_forwards(trainer, {4, 5, 6})  # steps 4, 5, 6 (no accumulation: one forward per step)
    batches = []
    original = trainer.model.forward

    def record(batch):
        batches.append({k: batch[k].tolist() for k in ("episode_index", "frame_index")})
        return original(batch)

    trainer.model.forward = record
    with pytest.raises(NonFiniteLossError) as err:
        trainer.train()
    msg = str(err.value)
    assert err.value.step == 6 and "the loss is NaN/inf at step 6 of 8" in msg and "steps 4-6" in msg
    last = batches[5]
    assert f"episode {last['episode_index'][0]} frame {last['frame_index'][0]}" in msg
    assert str(run / "nonfinite_batches.json") in msg
    saved = json.loads((run / "nonfinite_batches.json").read_text())
    assert [s["step"] for s in saved["steps"]] == [4, 5, 6]
    for s, b in zip(saved["steps"], batches[3:6]):
        assert s["micro_batches"][0]["episode_index"] == b["episode_index"]
        assert s["micro_batches"][0]["frame_index"] == b["frame_index"]
    # checkpoints of the steps before (step 4 was skipped: its checkpoint holds step 3's weights), no final
    assert [p.name for p in list_checkpoints(run)] == ["step_00000002", "step_00000004"]
    assert not (run / "final").exists()


def test_an_infinite_gradient_is_skipped_too(good, tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(cfg(good, run, "max_nonfinite_steps=1")).setup()
    param = next(p for p in trainer.policy.parameters() if p.requires_grad)
    calls = {"n": 0}

    def hook(grad):
        calls["n"] += 1
        return grad * float("inf") if calls["n"] == 3 else grad

    param.register_hook(hook)
    with pytest.raises(NonFiniteLossError, match="the gradient norm is (inf|nan) at step 3 of 8"):
        trainer.train()
    assert [p.name for p in list_checkpoints(run)] == ["step_00000002"]


@pytest.mark.parametrize("workers", [0, 1])
def test_a_video_removed_after_start_up_names_the_sample(good, tmp_path, workers):
    import shutil

    clear_cache()
    data = shutil.copytree(good, tmp_path / "ds")
    run = tmp_path / "run"
    trainer = Trainer(cfg(data, run, f"dataset.num_workers={workers}")).setup()
    video = data / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    video.unlink()
    with pytest.raises(DataLoadError) as err:
        trainer.train()
    msg = str(err.value)
    assert err.value.step == 1 and msg.startswith("step 1: loading a training batch failed: loading sample")
    assert "video file missing" in msg and str(video) in msg
    assert "(episode " in msg and ", frame " in msg
    assert not list_checkpoints(run)


class DiesInWorker(torch.utils.data.Dataset):
    """A worker process that dies (os._exit) on its first item: no Python exception to carry."""

    def __init__(self, base):
        self.base, self.meta, self.stats, self.parent = base, base.meta, base.stats, os.getpid()

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        if os.getpid() != self.parent:
            os._exit(3)
        return self.base[i]

    def sample_info(self, i):
        return self.base.sample_info(i)


def test_a_dead_worker_names_the_batch(good, tmp_path):
    ds = DiesInWorker(MultiFrameDataset(good, num_frames=4, action_horizon=8))
    trainer = Trainer(cfg(good, tmp_path / "run", "dataset.num_workers=1", "policy.num_frames=4"), dataset=ds)
    with pytest.raises(DataLoadError) as err:
        trainer.train()
    msg = str(err.value)
    assert "step 1: the data loader failed while loading batch 0" in msg and "exited unexpectedly" in msg
    first = trainer.sampler.global_indices(0)[0]
    info = ds.sample_info(first)
    assert f"{first} (episode {info['episode_index']} frame {info['frame_index']})" in msg


def nan_in_episode(root, episode, frame):
    path = root / f"data/chunk-000/file-{episode:03d}.parquet"
    t = pq.read_table(path)
    a = np.stack(t.column("action").to_numpy(zero_copy_only=False))
    a[frame, 1] = np.nan
    col = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1).astype(np.float32)), 3)
    i = t.column_names.index("action")
    pq.write_table(t.set_column(i, t.schema.field(i), col), path)


def test_a_bad_dataset_is_refused_before_the_model_is_built_or_its_bad_episodes_skipped(tmp_path, monkeypatch):
    data = per_episode_files(tmp_path / "ds")
    nan_in_episode(data, 1, 7)
    (data / "videos/observation.images.front/chunk-000/file-002.mp4").unlink()
    built = []
    import contextvla.policy as policy_mod

    real = policy_mod.ContextVLAPolicy.__init__
    monkeypatch.setattr(policy_mod.ContextVLAPolicy, "__init__",
                        lambda self, *a, **k: (built.append(1), real(self, *a, **k))[1])
    with pytest.raises(TrainError) as err:
        Trainer(cfg(data, tmp_path / "run")).setup()
    msg = str(err.value)
    assert "failed the start-up check (nothing was trained)" in msg
    assert "data/chunk-000/file-001.parquet, episode 1, frame 7, key 'action': NaN/inf" in msg
    assert "videos/observation.images.front/chunk-000/file-002.mp4, episode 2, key 'observation.images.front': " \
           "video file is missing" in msg
    assert ("dataset.skip_bad_episodes=true to train without the 2 episode(s) with errors "
            "(1-2; 2 of 4 would remain)") in msg
    assert not built and not (tmp_path / "run" / "checkpoints").exists()

    trainer = Trainer(cfg(data, tmp_path / "run", "dataset.skip_bad_episodes=true", "steps=2"))
    result = trainer.train()
    assert result.step == 2 and trainer.dataset.episodes == [0, 3] and len(trainer.dataset) == 24
    notice = next(n for n in trainer.notices if n.startswith("dataset.skip_bad_episodes"))
    assert "training on 2 of 4 episodes; skipped 2 with errors: 1-2" in notice and "NaN/inf" in notice

    # the same refusal from the command line (exit status 2), with the report
    from contextvla.cli import main

    assert main(["train", "--preset", "tiny", f"dataset.path={data}", f"output_dir={tmp_path / 'cli'}", "steps=1",
                 "batch_size=2", "logging.progress_bar=false", "logging.tensorboard=false"]) == 2
