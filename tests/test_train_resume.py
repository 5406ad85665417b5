"""Checkpoints and exact resume: 20 steps straight == 10 steps + resume + 10 steps, bit for bit (CPU, fixed seed)."""

import json

import pytest
import torch

from contextvla.data.bench import write_synthetic_dataset
from contextvla.policy import ContextVLAPolicy
from contextvla.train import Trainer, TrainError, load_config
from contextvla.train.checkpoint import list_checkpoints, load_training_state
from contextvla.train.loop import weights_digest


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # matches the `tiny` policy preset: cameras front/wrist, 32 px, state 4, action 3
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=24,
                                   image_size=(32, 32), state_dim=4, action_dim=3)


def config(dataset, run_dir, *extra):
    return load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={run_dir}", "steps=20", "batch_size=4", "grad_accum_steps=2",
        "ema.enabled=true", "checkpoint.every=5", "checkpoint.keep_last=2", "logging.progress_bar=false",
        "logging.tensorboard=false", "logging.loss_curve=false", *extra])


def test_exact_resume_and_checkpoint_layout(dataset, tmp_path):
    straight = Trainer(config(dataset, tmp_path / "a"))
    ra = straight.train()

    first = Trainer(config(dataset, tmp_path / "b", "dataset.num_workers=1"))  # workers must not change the data
    rb = first.train(until_step=10)
    assert rb.step == 10 and rb.final_dir is None
    # a fresh (non-resume) start in a run directory with checkpoints is refused
    with pytest.raises(TrainError, match="--resume"):
        Trainer(config(dataset, tmp_path / "b")).setup()
    resumed = Trainer(config(dataset, tmp_path / "b"), resume=True)
    rc = resumed.train()
    assert resumed.start_step == 10 and rc.step == 20

    # bitwise: final loss, weights, EMA, optimizer state
    assert rc.loss == ra.loss
    assert weights_digest(resumed.policy) == weights_digest(straight.policy)
    for k, v in straight.ema.shadow.items():
        assert torch.equal(v, resumed.ema.shadow[k]), k
    sa = straight.optimizer.state_dict()["state"]
    sc = resumed.optimizer.state_dict()["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sc[i]["exp_avg_sq"]) for i in sa)
    la = [json.loads(line)["loss"] for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    lc = [json.loads(line)["loss"] for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert la == lc and len(la) == 20  # the whole per-step loss curve, not just the end

    # layout: keep-last-2 complete checkpoints, no temp dirs, loadable as a policy
    ckpts = list_checkpoints(tmp_path / "b")
    assert [p.name for p in ckpts] == ["step_00000015", "step_00000020"]
    assert not list((tmp_path / "b" / "checkpoints").glob(".tmp-*"))
    last = ckpts[-1]
    names = {p.name for p in last.iterdir()}
    assert {"config.json", "model.safetensors", "stats.json", "ema.safetensors", "training_state.pt",
            "rng.rank0.pt", "trainer_state.json", "train_config.yaml"} <= names
    state = load_training_state(last)
    assert state["step"] == 20 and state["data_position"] == 40 and state["optimizer"] is not None
    assert json.loads((last / "trainer_state.json").read_text())["epoch"] == 1
    stats = json.loads((last / "stats.json").read_text())
    assert set(stats) == {"observation.state", "action"} and "mean" in stats["action"]
    loaded = ContextVLAPolicy.from_pretrained(last)
    assert weights_digest(loaded) == weights_digest(resumed.policy)
    # final = EMA weights (differ from the raw weights)
    final = ContextVLAPolicy.from_pretrained(tmp_path / "b" / "final")
    assert weights_digest(final) != weights_digest(resumed.policy)
    p_final = dict(final.named_parameters())
    for k, v in resumed.ema.shadow.items():
        assert torch.equal(p_final[k], v), k

    # resuming a finished run is a no-op; resuming from an explicit older checkpoint re-runs the tail
    again = Trainer(config(dataset, tmp_path / "b"), resume=ckpts[0]).train()
    assert again.step == 20 and again.loss == ra.loss


def test_stale_temp_dir_is_cleaned_and_overwrite(dataset, tmp_path):
    run = tmp_path / "r"
    Trainer(config(dataset, run, "steps=3", "checkpoint.every=0", "ema.enabled=false")).train()
    (run / "checkpoints" / ".tmp-step_00000009").mkdir()  # an interrupted save
    t = Trainer(config(dataset, run, "steps=3", "checkpoint.every=0", "ema.enabled=false", "overwrite=true"))
    t.train()
    assert [p.name for p in list_checkpoints(run)] == ["step_00000003"]
    assert not list((run / "checkpoints").glob(".tmp-*"))
