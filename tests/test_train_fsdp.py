"""FSDP that shards the model: two CPU processes (gloo). The decoder blocks are FSDP units (one module
call per block), each rank holds half of their parameters, and training matches DDP.

Tolerance: the two runs differ only in how gradients are summed across ranks (all-reduce vs
reduce-scatter: another order of float additions), so every weight agrees to a few fp32 ulps
(atol 1e-6 on weights of magnitude <= ~1) -- except the SigLIP key-projection biases: softmax is
invariant to adding one constant to every key of a query, so their exact gradient is zero and
their AdamW update is normalized rounding noise, whose sign differs between the runs. Those must
stay at noise level (|b| < 1e-4) in both.
"""

import json
import os
import subprocess
import sys

import pytest
import torch

from contextvla.data.bench import write_synthetic_dataset
from contextvla.policy import ContextVLAPolicy

ZERO_GRADIENT = ".self_attn.k_proj.bias"  # SigLIP (attention with key biases): see the module docstring


def torchrun(run, data, *overrides):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "contextvla",
           "train", "--preset", "tiny", f"dataset.path={data}", f"output_dir={run}", "batch_size=4",
           "grad_accum_steps=2", "steps=4", "checkpoint.every=2", "logging.rank_logs=true",
           "logging.progress_bar=false", "logging.tensorboard=false", "logging.loss_curve=false", *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "returned a view tensor" not in proc.stderr  # block outputs own their storage (FSDP2's hooks)
    return proc


@pytest.mark.slow
def test_fsdp_shards_whole_blocks_and_trains_like_ddp(tmp_path):
    data = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=24, image_size=(32, 32), state_dim=4,
                                   action_dim=3)
    torchrun(tmp_path / "ddp", data)
    # FSDP, stopped at step 2 and resumed (sharded optimizer state per rank)
    torchrun(tmp_path / "fsdp", data, "distributed.strategy=fsdp", "--until-step", "2")
    torchrun(tmp_path / "fsdp", data, "distributed.strategy=fsdp", "--resume")

    ddp = dict(ContextVLAPolicy.from_pretrained(tmp_path / "ddp" / "final").named_parameters())
    fsdp = dict(ContextVLAPolicy.from_pretrained(tmp_path / "fsdp" / "final").named_parameters())  # strict load
    assert ddp.keys() == fsdp.keys()
    for name in ddp:
        if ZERO_GRADIENT in name and "vision_tower" in name:
            assert ddp[name].abs().max() < 1e-4 and fsdp[name].abs().max() < 1e-4, name
        else:
            torch.testing.assert_close(fsdp[name], ddp[name], atol=1e-6, rtol=0, msg=name)
    moved = [n for n in ddp if not torch.equal(ddp[n], ContextVLAPolicy.from_pretrained(
        tmp_path / "fsdp" / "checkpoints" / "step_00000002").get_parameter(n))]
    assert len(moved) > 0.9 * len(ddp)  # the comparison is not between untrained weights

    # each rank holds half of every unit's parameters: the blocks (4 backbone + 4 expert) and the 2 SigLIP layers
    shards = []
    for r in (0, 1):
        first = json.loads((tmp_path / "fsdp" / "rank_logs" / f"rank{r}.jsonl").read_text().splitlines()[0])
        shards.append(first["fsdp_shards"])
    assert shards[0]["units"] == shards[1]["units"] == 10
    full = shards[0]["unit_params_full"]
    assert full > 0.6 * sum(p.numel() for p in ddp.values())
    assert shards[0]["unit_params_local"] + shards[1]["unit_params_local"] == full
    assert all(s["unit_params_local"] < 0.51 * full for s in shards)
    assert (tmp_path / "fsdp" / "checkpoints" / "step_00000004" / "optimizer.rank1.pt").is_file()
    result = json.loads((tmp_path / "fsdp" / "result.json").read_text())
    assert result["world_size"] == 2 and result["step"] == 4


def test_fsdp_units_are_whole_decoder_blocks(tiny_config):
    """The default units exist in the policy as modules whose forward is called once per block."""
    from contextvla.backbones.blocks import DecoderBlock
    from contextvla.train.config import DistributedConfig
    from contextvla.train.setup import fsdp_units_present

    policy = ContextVLAPolicy(tiny_config)
    units = fsdp_units_present(policy, DistributedConfig().fsdp_wrap)
    assert units == ["DecoderBlock", "SiglipEncoderLayer"]
    calls = []
    hooks = [m.register_forward_pre_hook(lambda m, a: calls.append(m)) for m in policy.modules()
             if isinstance(m, DecoderBlock)]
    from helpers import random_batch

    policy(random_batch(tiny_config))
    for h in hooks:
        h.remove()
    blocks = [m for m in policy.modules() if isinstance(m, DecoderBlock)]
    assert len(blocks) == 8 and set(map(id, calls)) == set(map(id, blocks))  # every block runs through its forward
