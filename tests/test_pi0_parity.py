"""``single`` mode against LeRobot 0.6.1's own pi0 (scripts/check_pi0_parity.py).

Needs the side environment with LeRobot (recipe in the script's docstring), found at
``$CONTEXTVLA_LEROBOT_ENV`` (default ``.side/lerobot061`` in the repository, see ``contextvla.side_envs``).
Without it the test skips and says why: CI does not have it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from contextvla.side_envs import lerobot_env

ROOT = Path(__file__).resolve().parent.parent
ENV = lerobot_env()


@pytest.mark.slow
def test_single_mode_matches_lerobot_pi0(tmp_path):
    if not (ENV / "bin" / "python").is_file():
        pytest.skip(f"no LeRobot 0.6.1 side environment at {ENV} (set CONTEXTVLA_LEROBOT_ENV; recipe in "
                    "scripts/check_pi0_parity.py)")
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "OMP_NUM_THREADS": "2"}
    out = tmp_path / "parity.json"
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / "check_pi0_parity.py"), "--lerobot-env", str(ENV),
                           "--json", str(out)], capture_output=True, text=True, env=env, timeout=900)
    lines = done.stdout.strip().splitlines()
    assert done.returncode == 0, f"{done.stdout[-4000:]}\n{done.stderr[-4000:]}"
    assert len(lines) == 1 and lines[0].startswith("pi0 parity vs lerobot 0.6.1") and lines[0].endswith("| OK")
    r = json.loads(out.read_text())
    d = r["diffs"]
    assert max(d["actions"], d["loss"], d["end-to-end"], d["resize"]) <= 1e-5
    assert r["prompt_ids_equal"][0] == r["prompt_ids_equal"][1] == 5
    assert r["bf16_dtypes_equal"][0] == r["bf16_dtypes_equal"][1] > 100
    assert r["real_keys"] == 778 and r["one_to_one"] and r["fixture_equal"]
    assert r["rules"]["full(1 frame) vs single"] == 0.0 and r["rules"]["contextvla padded vs 1 frame"] <= 1e-5
    assert r["rules"]["contextvla vs single"] > 1e-3  # PaliGemma: blocks < n keep the current frame from the text
    # LeRobot 0.6.1's untied lm_head was ignored (strict load), its processor statistics were read
    assert any(k.endswith("paligemma.lm_head.weight") for k in r["load_report"]["ignored"])
    assert "normalizer_processor" in r["load_report"]["stats_source"]
