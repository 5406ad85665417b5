"""Parity with the official ContextVLA code (``scripts/check_official_contextvla.py``), where its side environment
exists (``CONTEXTVLA_OFFICIAL_ENV``, default ``.side/contextvla-official`` in the repository, see
``contextvla.side_envs``); skipped with the reason otherwise."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from contextvla.side_envs import official_env

ROOT = Path(__file__).resolve().parents[1]
SIDE = official_env()
NEEDED = [SIDE / "venv" / "bin" / "python", SIDE / "ContextVLA" / "qwen_fast" / "src" / "models" / "layer_wrapper.py"]


@pytest.mark.slow
def test_official_contextvla_forward_matches_ours_on_the_same_layout(tmp_path):
    missing = [str(p) for p in NEEDED if not p.exists()]
    if missing:
        pytest.skip(f"official ContextVLA side environment absent ({', '.join(missing)} not found; set "
                    "CONTEXTVLA_OFFICIAL_ENV, recipe in scripts/check_official_contextvla.py)")
    out = tmp_path / "parity.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "check_official_contextvla.py"), "--side", str(SIDE),
                           "--json", str(out)], capture_output=True, text=True, env=env, timeout=600)
    lines = done.stdout.strip().splitlines()
    assert done.returncode == 0, done.stdout + done.stderr
    assert len(lines) == 1 and "aligned max|diff|" in lines[0] and "PASS" in lines[0]
    result = json.loads(out.read_text())
    assert result["aligned"] <= 1e-5
    assert result["side"]["checks"]["official_reload_exact"]
    assert all(result["side"]["checks"]["removal_span_matches_get_removing_indices"])
    assert all(result["side"]["checks"]["positions_match_get_rope_index"])
    assert result["loader"] == {"layout": "contextvla", "loaded": 81, "reversed_rows": [151665, 2048]}
    diffs = result["diffs"]
    assert diffs["end"] <= 1e-5  # tokens after the last FAST token cannot change the compared logits
    # every other official rule changes the logits: the comparison sees each of them
    assert all(diffs[k] > 1e-2 for k in ("slice", "delimiters", "template", "prompt", "history_pad", "official"))
    assert result["context_at_start_vs_template"] > 1e-2
