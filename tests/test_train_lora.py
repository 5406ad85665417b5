"""LoRA through peft: adapters start at the base and train only what they should; exact resume;
adapter checkpoints (trained tensors + a checked base reference); merged export without peft;
the streaming cache and the server on a LoRA policy; presets and config errors."""

import json
import os
import subprocess
import sys

import pytest
import torch

from contextvla import ContextVLAConfig, ContextVLAPolicy, adapters
from contextvla.cli import main
from contextvla.data.bench import write_synthetic_dataset
from contextvla.train import ConfigError, Trainer, TrainError, load_config
from contextvla.train.checkpoint import list_checkpoints
from contextvla.train.loop import weights_digest
from helpers import fixed_noise, random_batch

pytest.importorskip("peft")
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager:DeprecationWarning")

LORA = {"backbone": {"enabled": True, "rank": 4, "alpha": 8.0, "dropout": 0.0, "target_modules": ["q_proj", "v_proj"]},
        "expert": {"enabled": True, "rank": 2, "alpha": 2.0, "dropout": 0.0,
                   "target_modules": list(adapters.BLOCK_LINEARS)}}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=24,
                                   image_size=(32, 32), state_dim=4, action_dim=3)


def config(dataset, run_dir, *extra):
    return load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={run_dir}", "steps=20", "batch_size=4", "grad_accum_steps=2",
        "lora.enabled=true", "lora.backbone.dropout=0.1", "ema.enabled=true", "checkpoint.every=5",
        "checkpoint.keep_last=2", "logging.progress_bar=false", "logging.tensorboard=false",
        "logging.loss_curve=false", *extra])


def make_lora_policy(tiny_config, perturb=True):
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config)
    adapters.add_lora(policy, LORA)
    if perturb:  # B starts at zero; give the adapters an effect
        g = torch.Generator().manual_seed(5)
        with torch.no_grad():
            for n, p in policy.named_parameters():
                if ".lora_B." in n:
                    p.copy_(0.2 * torch.randn(p.shape, generator=g))
    return policy.eval()


def test_lora_starts_at_the_base_and_trains_only_adapters_and_the_rest(tiny_config):
    torch.manual_seed(0)
    policy = ContextVLAPolicy(tiny_config).eval()
    batch = random_batch(tiny_config, 2, seed=0)
    noise = fixed_noise(tiny_config, 2)
    before = policy.predict_action_chunk(batch, noise=noise)
    shapes = {n: m.weight.shape for n, m in policy.named_modules() if isinstance(m, torch.nn.Linear)}
    counts = adapters.add_lora(policy, LORA)
    torch.testing.assert_close(policy.predict_action_chunk(batch, noise=noise), before, rtol=0, atol=0)
    # rank * (in + out) per adapted Linear: q/v of the backbone blocks at rank 4, all expert projections at rank 2
    assert counts["backbone"] == sum(4 * (s[0] + s[1]) for n, s in shapes.items()
                                     if n.startswith("backbone.vlm.model.language_model.layers.")
                                     and n.endswith(("q_proj", "v_proj")))
    assert counts["expert"] == sum(2 * (s[0] + s[1]) for n, s in shapes.items() if n.startswith("head.expert.layers."))
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert all(adapters.is_lora_name(n) for n in trainable if n.startswith(("backbone.vlm.model.language_model.",
                                                                              "head.expert.")))
    assert not any(n.startswith("backbone.vlm.lm_head") for n in trainable)  # tied to the frozen embeddings
    assert any(n.startswith("backbone.vlm.model.vision_tower.") for n in trainable)  # openpi trains SigLIP
    assert "head.state_proj.weight" in trainable and "head.action_out_proj.weight" in trainable
    assert not any("k_proj.lora" in n for n in trainable if n.startswith("backbone."))  # only q/v targeted
    # both adapters are active: each changes the actions on its own
    outs = []
    for part in ("backbone", "expert"):
        with torch.no_grad():
            for n, p in policy.named_parameters():
                if f".lora_B.{part}." in n:
                    p.normal_(0.0, 0.2)
        outs.append(policy.predict_action_chunk(batch, noise=noise))
    assert not torch.allclose(outs[0], before) and not torch.allclose(outs[1], outs[0])
    # a LoRA policy refuses to be saved as a plain policy
    with pytest.raises(ValueError, match="LoRA adapters"):
        policy.save_pretrained("/tmp/never-written")


def test_lora_exact_resume_and_adapter_checkpoint(dataset, tmp_path):
    straight = Trainer(config(dataset, tmp_path / "a"))
    ra = straight.train()
    first = Trainer(config(dataset, tmp_path / "b"))
    assert first.train(until_step=10).step == 10
    resumed = Trainer(config(dataset, tmp_path / "b"), resume=True)
    rc = resumed.train()
    assert resumed.start_step == 10 and rc.step == 20
    assert rc.loss == ra.loss
    assert weights_digest(resumed.policy) == weights_digest(straight.policy)
    for k, v in straight.ema.shadow.items():
        assert torch.equal(v, resumed.ema.shadow[k]), k
    la = [json.loads(x)["loss"] for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    lc = [json.loads(x)["loss"] for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert la == lc and len(la) == 20

    # the checkpoint holds what was trained (LoRA + the non-adapted trainables) and a reference to the base
    last = list_checkpoints(tmp_path / "b")[-1]
    names = {p.name for p in last.iterdir()}
    assert {"adapter.safetensors", "adapter_config.json", "config.json", "stats.json", "training_state.pt"} <= names
    assert "model.safetensors" not in names
    from safetensors.torch import load_file

    saved = load_file(str(last / "adapter.safetensors"))
    trained = {n for n, p in resumed.policy.named_parameters() if p.requires_grad}
    assert set(saved) == trained and not any(".base_layer." in n for n in saved)
    meta = json.loads((last / "adapter_config.json").read_text())
    assert meta["base"]["kind"] == "dir" and meta["base"]["relative"] == "../../base"  # a random init: <run>/base
    assert meta["lora"]["backbone"]["dropout"] == 0.1 and meta["lora"]["expert"]["rank"] == 32
    assert (tmp_path / "b" / "base" / "model.safetensors").is_file()
    assert weights_digest(ContextVLAPolicy.from_pretrained(last)) == weights_digest(resumed.policy)
    final = ContextVLAPolicy.from_pretrained(tmp_path / "b" / "final")  # EMA weights of the trained tensors
    p_final = dict(final.named_parameters())
    for k, v in resumed.ema.shadow.items():
        assert torch.equal(p_final[k], v), k

    # the run directory can move: the base is found relative to the checkpoint
    moved = tmp_path / "moved"
    os.rename(tmp_path / "b", moved)
    assert weights_digest(ContextVLAPolicy.from_pretrained(moved / "checkpoints" / last.name)) == \
        weights_digest(resumed.policy)
    # a changed base is refused, naming the digest
    base_file = moved / "base" / "model.safetensors"
    tensors = load_file(str(base_file))
    key = next(k for k in tensors if "language_model.layers.0.mlp.up_proj" in k)
    tensors[key] = tensors[key] + 1e-3
    from safetensors.torch import save_file

    save_file(tensors, str(base_file))
    with pytest.raises(adapters.AdapterError, match="base weights differ"):
        ContextVLAPolicy.from_pretrained(moved / "final")
    # lora settings that differ from the checkpoint's are refused on resume
    with pytest.raises(TrainError, match="differ"):
        Trainer(config(dataset, tmp_path / "a", "lora.expert.rank=4"), resume=True).setup()


@pytest.mark.slow
def test_export_merge_writes_a_plain_checkpoint_that_loads_without_peft(dataset, tmp_path):
    run = tmp_path / "run"
    Trainer(config(dataset, run, "steps=4", "ema.enabled=false", "checkpoint.every=0",
                   "lora.backbone.dropout=0.0")).train()
    assert main(["export", str(run / "final"), "--out", str(tmp_path / "x")]) == 2  # --merge is required
    assert main(["export", str(run / "final"), "--merge", "--out", str(tmp_path / "merged")]) == 0
    names = {p.name for p in (tmp_path / "merged").iterdir()}
    assert names == {"config.json", "model.safetensors", "stats.json"}
    from safetensors import safe_open

    with safe_open(str(tmp_path / "merged" / "model.safetensors"), "pt") as f:
        keys = set(f.keys())
    assert not any("lora" in k or "base_layer" in k for k in keys)
    plain = ContextVLAPolicy(ContextVLAConfig.from_json(run / "final" / "config.json")).save_pretrained(tmp_path / "p")
    with safe_open(str(plain / "model.safetensors"), "pt") as f:
        assert keys == set(f.keys())  # what a plain policy writes

    lora_policy = ContextVLAPolicy.from_pretrained(run / "final").eval()
    cfg = lora_policy.config
    batch = {k: v for k, v in random_batch(cfg, 2, seed=3).items() if k != "action"}
    ref = lora_policy.predict_action_chunk(batch, noise=fixed_noise(cfg, 2)).numpy()
    torch.save({"batch": batch, "noise": fixed_noise(cfg, 2), "ref": ref}, tmp_path / "case.pt")
    code = ("import sys, torch; sys.modules['peft'] = None\n"  # importing peft now fails
            "from contextvla import ContextVLAPolicy\n"
            f"case = torch.load({str(tmp_path / 'case.pt')!r}, weights_only=False)\n"
            f"p = ContextVLAPolicy.from_pretrained({str(tmp_path / 'merged')!r}).eval()\n"
            "out = p.predict_action_chunk(case['batch'], noise=case['noise']).numpy()\n"
            "print(abs(out - case['ref']).max())\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert float(proc.stdout.strip().splitlines()[-1]) < 1e-5
    # a plain checkpoint exports too (policy files only), here cast to bf16
    assert main(["export", str(tmp_path / "merged"), "--out", str(tmp_path / "bf16"), "--dtype", "bfloat16"]) == 0
    assert {p.dtype for p in ContextVLAPolicy.from_pretrained(tmp_path / "bf16").parameters()} == {torch.bfloat16}


def test_bf16_training_stores_frozen_weights_in_bf16_and_checkpoints_run_without_autocast(dataset, tmp_path):
    cfg = config(dataset, tmp_path / "r", "steps=2", "precision=bf16", "ema.enabled=false", "checkpoint.every=0")
    trainer = Trainer(cfg)
    trainer.train()
    params = dict(trainer.policy.named_parameters())
    lm = "backbone.vlm.model.language_model.layers.0."
    assert params[lm + "mlp.up_proj.base_layer.weight"].dtype == torch.bfloat16
    assert params[lm + "input_layernorm.weight"].dtype == torch.float32  # 1-D tensors stay fp32
    assert params[lm + "self_attn.q_proj.lora_A.backbone.weight"].dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in params.values() if p.requires_grad)
    # loaded for inference, a stack mixing bf16 and fp32 matrices is upcast (losslessly) so it runs without autocast
    loaded = ContextVLAPolicy.from_pretrained(tmp_path / "r" / "final").eval()
    for n, p in loaded.named_parameters():
        torch.testing.assert_close(p, params[n].float(), rtol=0, atol=0, check_dtype=False)
    batch = {k: v for k, v in random_batch(loaded.config, 2).items() if k != "action"}
    assert torch.isfinite(loaded.predict_action_chunk(batch)).all()
    # the trainer resumes from the same checkpoint with the training dtypes
    again = Trainer(config(dataset, tmp_path / "r", "steps=3", "precision=bf16", "ema.enabled=false",
                           "checkpoint.every=0"), resume=True).setup()
    assert weights_digest(again.policy) == weights_digest(trainer.policy)

    # expert-only with bf16: the frozen VLM is stored in bf16, the checkpoint loads back as it is and runs
    eo = load_config(preset="tiny", overrides=[f"dataset.path={dataset}", f"output_dir={tmp_path / 'eo'}",
                                               "steps=1", "batch_size=2", "precision=bf16", "train_expert_only=true",
                                               "logging.progress_bar=false"])
    t = Trainer(eo)
    t.train()
    assert all(p.dtype == torch.float32 for n, p in t.policy.named_parameters() if n.startswith("head."))
    assert t.policy.backbone.layers[0].mlp.up_proj.weight.dtype == torch.bfloat16
    assert not any(p.requires_grad for n, p in t.policy.named_parameters() if n.startswith("backbone."))
    eo_loaded = ContextVLAPolicy.from_pretrained(tmp_path / "eo" / "final").eval()
    assert weights_digest(eo_loaded) == weights_digest(t.policy)
    assert torch.isfinite(eo_loaded.predict_action_chunk(batch)).all()


def test_streaming_and_server_work_on_a_lora_policy(tiny_config):
    from contextvla.inference import StreamingPolicy
    from test_streaming import episode, run_select

    policy = make_lora_policy(tiny_config.replace(n_action_steps=3))
    obs, noise = episode(policy.config, steps=8)
    ref = run_select(policy, obs, noise)
    with StreamingPolicy(policy) as stream:
        out = run_select(stream, obs, noise)
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)

    pytest.importorskip("websockets")
    pytest.importorskip("openpi_client")
    import numpy as np

    from test_serve import STATS, client, local_run, openpi_obs, serving
    from test_serve import episode as serve_episode

    policy.set_stats(STATS)
    frames = serve_episode(policy.config, 5, seed=2)
    expected = local_run(policy, frames)
    with serving(policy) as srv:
        c = client(srv)
        for i, f in enumerate(frames):
            np.testing.assert_allclose(c.infer(openpi_obs(f))["actions"], expected[i], atol=1e-5, rtol=0)


def test_presets_and_config_errors():
    lora = load_config(preset="pi0-lora")
    parts = lora.lora.parts()
    assert lora.lora.enabled and lora.gradient_checkpointing and lora.policy_preset == "pi0"
    assert (parts["backbone"]["rank"], parts["backbone"]["alpha"]) == (16, 16.0)  # openpi gemma_2b_lora
    assert (parts["expert"]["rank"], parts["expert"]["alpha"]) == (32, 32.0)  # openpi gemma_300m_lora
    assert parts["backbone"]["target_modules"] == list(adapters.BLOCK_LINEARS) == parts["expert"]["target_modules"]
    assert lora.optimizer.lr == load_config(preset="pi0").optimizer.lr
    eo = load_config(preset="pi0-expert-only")
    assert eo.train_expert_only and not eo.lora.enabled
    with pytest.raises(ConfigError, match="lora.backbone adapts the VLM"):
        load_config(preset="tiny", overrides=["lora.enabled=true", "train_expert_only=true"])
    with pytest.raises(ConfigError, match="target_modules"):
        load_config(preset="tiny", overrides=["lora.enabled=true", "lora.expert.target_modules=[fc1]"])
    with pytest.raises(ConfigError, match="frozen_dtype=bfloat16"):
        load_config(preset="tiny", overrides=["frozen_dtype=bfloat16"])


def test_lora_on_a_head_without_expert_is_a_clear_error(dataset, tmp_path):
    cfg = load_config(preset="tiny", overrides=[f"dataset.path={dataset}", f"output_dir={tmp_path}", "batch_size=2",
                                                "steps=1", "lora.enabled=true", "policy.action_head=dit",
                                                "policy.dit_freeze_backbone=false"])
    with pytest.raises(TrainError, match="no action expert"):
        Trainer(cfg).setup()


def test_lora_from_a_pi0_checkpoint_refers_to_it(dataset, tmp_path):
    """init_from="pi0:<dir>": the adapter checkpoint names the pi0 checkpoint as its base (nothing copied)."""
    from test_pretrained import write_pi0

    write_pi0(tmp_path / "pi0", seed=3)
    cfg = load_config(preset="tiny", overrides=[
        f"dataset.path={dataset}", f"output_dir={tmp_path / 'run'}", "batch_size=2", "steps=2",
        f"init_from=pi0:{tmp_path / 'pi0'}", "policy.mode=contextvla", "lora.enabled=true",
        "logging.progress_bar=false", "logging.tensorboard=false"])
    trainer = Trainer(cfg)
    result = trainer.train()
    meta = json.loads((tmp_path / "run" / "final" / "adapter_config.json").read_text())
    assert meta["base"]["kind"] == "pi0" and meta["base"]["source"] == str(tmp_path / "pi0")
    assert not (tmp_path / "run" / "base").exists()
    loaded = ContextVLAPolicy.from_pretrained(result.final_dir)
    assert loaded.config.to_dict() == trainer.policy.config.to_dict()
    assert weights_digest(loaded) == weights_digest(trainer.policy)
