"""`contextvla train` end to end on a dataset written by our own writer; freezing; the loader-vs-step benchmark."""

import json

import pytest
import torch
import yaml

from contextvla.cli import main
from contextvla.data.bench import write_synthetic_dataset
from contextvla.policy import ContextVLAPolicy
from contextvla.train import Trainer, load_config, loader_vs_step
from contextvla.train.checkpoint import list_checkpoints


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=16,
                                   image_size=(32, 32), state_dim=4, action_dim=3)


def test_cli_train_resume_and_run_dir(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    config = tmp_path / "exp.yaml"
    config.write_text(yaml.safe_dump({"preset": "tiny", "dataset": {"path": str(dataset)}, "output_dir": str(run),
                                      "batch_size": 2, "steps": 6, "checkpoint": {"every": 2, "keep_last": 1}}))
    assert main(["train", "--config", str(config), "--until-step", "2", "optimizer.lr=5e-4",
                 "logging.progress_bar=false"]) == 0
    # an override right after --resume is not taken for its optional PATH
    assert main(["train", "--config", str(config), "--until-step", "4", "--resume", "optimizer.lr=5e-4",
                 "logging.progress_bar=false"]) == 0
    assert [p.name for p in list_checkpoints(run)] == ["step_00000004"]
    capsys.readouterr()
    # resume from the run directory alone: the resolved config saved there is used
    assert main(["train", "--resume", str(run)]) == 0
    out = capsys.readouterr().out
    result = json.loads(out[out.rindex("{\n"):])
    assert result["step"] == 6 and result["final_dir"] == str(run / "final")

    saved = yaml.safe_load((run / "train_config.yaml").read_text())
    assert saved["optimizer"]["lr"] == 5e-4 and saved["preset"] == "tiny" and saved["output_dir"] == str(run)
    assert json.loads((run / "policy_config.json").read_text())["preset"] == "tiny"
    assert (run / "loss_curve.png").stat().st_size > 1000
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5, 6]
    assert {"loss", "lr", "grad_norm", "steps_per_s", "samples_per_s"} <= set(records[0])
    policy = ContextVLAPolicy.from_pretrained(run / "final")
    assert policy.normalizer.stats["action"]["mean"]

    # --print-config and a bad override exit cleanly
    assert main(["train", "--config", str(config), "--print-config", "steps=3"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["steps"] == 3
    assert main(["train", "--config", str(config), "optimizer.lrr=1"]) == 2
    assert "optimizer.lrr" in capsys.readouterr().err
    assert main(["train", "--config", str(config), f"output_dir={tmp_path / 'other'}", "dataset.path=/nope"]) == 2
    assert "dataset path does not exist" in capsys.readouterr().err


def test_freeze_vision_tower_and_grad_checkpointing(dataset, tmp_path):
    cfg = load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={tmp_path}", "batch_size=2", "steps=2", "freeze.vision_tower=true",
        "gradient_checkpointing=true", "logging.progress_bar=false", "logging.tensorboard=false",
        "logging.loss_curve=false"])
    trainer = Trainer(cfg).setup()
    before = {n: p.detach().clone() for n, p in trainer.policy.named_parameters()}
    assert trainer.policy.gradient_checkpointing
    assert trainer.policy.backbone.vlm.model.vision_tower.encoder.gradient_checkpointing  # HF layers too
    trainer.train()
    after = dict(trainer.policy.named_parameters())
    vision = [n for n in before if ".vision_tower." in n]
    assert vision and all(torch.equal(before[n], after[n]) for n in vision)
    assert not any(after[n].requires_grad for n in vision)
    expert = [n for n in before if n.startswith("head.")]
    assert any(not torch.equal(before[n], after[n]) for n in expert)
    assert trainer.param_counts["frozen"] == sum(before[n].numel() for n in vision)


def test_loader_vs_step_report(tmp_path):
    report = loader_vs_step({"preset": "tiny", "batch_size": 2}, loader_batches=3, train_steps=2,
                            synthetic_episodes=1, synthetic_length=12)
    json.dumps(report)
    assert report["loader"]["samples_per_s"] > 0 and report["train"]["steps_per_s"] > 0
    assert report["bottleneck"] in ("data loader", "train step")
    assert report["setup"]["num_frames"] == 4 and report["setup"]["cameras"] == ["front", "wrist"]


class InMemory(torch.utils.data.Dataset):
    """Any Dataset with the keys of docs/CONTRACTS.md trains (here: random 4-frame windows, tiny preset shapes)."""

    def __len__(self):
        return 8

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        item = {f"observation.images.{c}": torch.rand(4, 3, 32, 32, generator=g) for c in ("front", "wrist")}
        item.update({f"observation.images.{c}_is_pad": torch.tensor([j < 3 - i % 4 for j in range(4)])
                     for c in ("front", "wrist")})
        item.update({"observation.state": torch.randn(4, generator=g), "action": torch.randn(8, 3, generator=g),
                     "action_is_pad": torch.arange(8) > 5, "task": "stack", "index": torch.tensor(i)})
        return item


def test_in_memory_dataset_and_bf16_autocast(tmp_path):
    stats = {k: {"mean": [0.0] * d, "std": [1.0] * d} for k, d in (("observation.state", 4), ("action", 3))}
    cfg = load_config(preset="tiny", overrides=[f"output_dir={tmp_path}", "batch_size=2", "steps=2", "precision=bf16",
                                                "logging.progress_bar=false", "logging.loss_curve=false"])
    trainer = Trainer(cfg, dataset=InMemory(), stats=stats)
    result = trainer.train()
    assert trainer.precision == "bf16" and trainer.accelerator.mixed_precision == "bf16"
    assert result.step == 2 and result.loss is not None and result.loss == result.loss
    assert ContextVLAPolicy.from_pretrained(result.final_dir).normalizer.stats["action"]["std"] == [1.0] * 3


def test_dataset_conventions_travel_into_the_checkpoint(tmp_path):
    """Conventions the dataset declares end up in the trained policy's config (and so get checked at eval)."""
    from contextvla.sim.generate import generate_dataset

    data = generate_dataset("clench", 1, tmp_path / "clench", workers=1, seed=0, image_size=32, progress=False)
    cfg = load_config(preset="tiny", overrides=[
        f"dataset.path={data}", f"output_dir={tmp_path / 'run'}", "batch_size=2", "steps=1",
        "policy.state_dim=4", "policy.action_dim=4", "policy.tokenizer=words", "logging.progress_bar=false"])
    result = Trainer(cfg).train()
    conv = ContextVLAPolicy.from_pretrained(result.final_dir).config.conventions
    assert (conv.image_orientation, conv.gripper, conv.action_space, conv.fps) == ("upright", "+1=close",
                                                                                    "ee_pos_abs", 20)


def test_fine_tune_from_a_pi0_checkpoint(dataset, tmp_path):
    """init_from="pi0:<dir>": released pi0 weights (LeRobot layout) in contextvla mode, on our dataset."""
    from safetensors.torch import load_file

    from test_pretrained import write_pi0

    write_pi0(tmp_path / "pi0", seed=3)
    cfg = load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={tmp_path / 'run'}", "batch_size=2", "steps=1",
        f"init_from=pi0:{tmp_path / 'pi0'}", "policy.mode=contextvla", "optimizer.lr=0", "scheduler.warmup_steps=0",
        "logging.progress_bar=false"])
    result = Trainer(cfg).train()
    tuned = ContextVLAPolicy.from_pretrained(result.final_dir)
    raw = load_file(str(tmp_path / "pi0" / "model.safetensors"))
    assert tuned.config.mode == "contextvla"
    torch.testing.assert_close(tuned.head.state_proj.weight, raw["model.state_proj.weight"].float())
    # the fine-tuning dataset's statistics normalize the policy, not the checkpoint's
    assert tuned.normalizer.stats["action"]["mean"] == pytest.approx(
        json.loads((dataset / "meta" / "stats.json").read_text())["action"]["mean"], rel=1e-5)


@pytest.mark.parametrize("head", ["flow", "fast", "dit"])
def test_every_head_trains_through_the_same_switch(dataset, tmp_path, head):
    """`policy.action_head=flow|fast|dit` on the same dataset and trainer; the result reloads and predicts."""
    from contextvla.tokenizers import FASTTokenizer
    from helpers import smooth_chunks

    extra = []
    if head == "fast":
        FASTTokenizer.fit(smooth_chunks(400), vocab_size=256, scale=10.0).save(tmp_path / "fast")
        extra = [f"policy.fast_tokenizer={tmp_path / 'fast'}", "policy.max_text_len=64"]
    cfg = load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={tmp_path / 'run'}", "batch_size=2", "steps=3",
        f"policy.action_head={head}", "logging.progress_bar=false", *extra])
    result = Trainer(cfg).train()
    assert result.step == 3 and result.loss is not None and result.loss == result.loss  # finite
    policy = ContextVLAPolicy.from_pretrained(result.final_dir).eval()
    assert policy.config.action_head == head
    from contextvla.data import MultiFrameDataset

    sample = MultiFrameDataset.for_policy(dataset, policy.config)[0]
    batch = {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in sample.items()}
    assert policy.predict_action_chunk(batch).shape == (1, policy.config.action_horizon, policy.config.action_dim)


def test_mem_fine_tunes_from_a_pi0_checkpoint_with_checkpointing(dataset, tmp_path):
    """mode="mem" through the same trainer: pi0 weights load with no new or missing key, the vision tower's
    space-time layers train under gradient checkpointing, and the result reloads and predicts."""
    from contextvla.data import MultiFrameDataset
    from test_pretrained import write_pi0

    write_pi0(tmp_path / "pi0", seed=3)
    cfg = load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={tmp_path / 'run'}", "batch_size=2", "steps=2",
        f"init_from=pi0:{tmp_path / 'pi0'}", "policy.mode=mem", "gradient_checkpointing=true",
        "logging.progress_bar=false"])
    trainer = Trainer(cfg).setup()
    assert not trainer.policy.load_report.skipped and trainer.policy.config.mem_temporal_layers == [0, 1]
    before = trainer.policy.backbone.vision_tower.encoder.layers[0].self_attn.k_proj.weight.detach().clone()
    result = trainer.train()
    assert result.step == 2 and result.loss == result.loss
    policy = ContextVLAPolicy.from_pretrained(result.final_dir).eval()
    assert policy.config.mode == "mem"
    assert not torch.equal(policy.backbone.vision_tower.encoder.layers[0].self_attn.k_proj.weight, before)
    sample = MultiFrameDataset.for_policy(dataset, policy.config)[0]
    assert sample["observation.images.front"].shape[0] == policy.config.num_frames
    batch = {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in sample.items()}
    assert policy.predict_action_chunk(batch).shape == (1, policy.config.action_horizon, policy.config.action_dim)
