"""Two CPU processes (torchrun, gloo through accelerate): identical final weights, and each rank sees
a different half of every global batch (the effective batch is split, not duplicated)."""

import json
import os
import subprocess
import sys

import pytest
import yaml

from contextvla.data.bench import write_synthetic_dataset
from contextvla.policy import ContextVLAPolicy
from contextvla.train.data import ShardedBatchSampler
from contextvla.train.loop import weights_digest


@pytest.mark.slow
def test_two_processes_split_the_batch_and_agree(tmp_path):
    data = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=24, image_size=(32, 32), state_dim=4,
                                   action_dim=3)
    run = tmp_path / "run"
    cfg = {"preset": "tiny", "dataset": {"path": str(data)}, "output_dir": str(run), "batch_size": 4, "steps": 6,
           "checkpoint": {"every": 3}, "logging": {"rank_logs": True, "progress_bar": False, "tensorboard": False,
                                                   "loss_curve": False}}
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "contextvla", "train", "--config", str(tmp_path / "cfg.yaml")]
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    logs = {}
    for r in (0, 1):
        lines = [json.loads(x) for x in (run / "rank_logs" / f"rank{r}.jsonl").read_text().splitlines()]
        logs[r] = lines
    batches = {r: [x for x in logs[r] if "index" in x] for r in (0, 1)}
    assert len(batches[0]) == len(batches[1]) == 6
    sampler = ShardedBatchSampler(48, 2, world_size=2, rank=0, seed=0)
    for a, b in zip(batches[0], batches[1]):
        assert a["step"] == b["step"] and a["position"] == b["position"]
        assert len(a["index"]) == len(b["index"]) == 2
        assert not set(a["index"]) & set(b["index"])  # each rank a different half ...
        assert a["index"] + b["index"] == sampler.global_indices(a["position"])  # ... of the same global batch
    digests = [[x for x in logs[r] if "final_digest" in x][-1]["final_digest"] for r in (0, 1)]
    assert digests[0] == digests[1]  # identical weights on both ranks
    result = json.loads((run / "result.json").read_text())
    assert result["world_size"] == 2 and result["ranks_agree"] is True and result["step"] == 6
    saved = ContextVLAPolicy.from_pretrained(run / "checkpoints" / "step_00000006")
    assert weights_digest(saved) == digests[0]
