"""Bitwise numerics: what every mode x head x backbone computes (loss, gradients, chunks, cached and uncached
control steps, a short training run) equals the committed reference, byte for byte.

The reference (``tests/fixtures/numerics_reference.json``) was written by ``scripts/numerics_reference.py
--write`` before the interface refactor of issue 25; a change that is meant to change numbers rewrites it
in its own commit, saying why. It is computed in a subprocess with the kernels held to AVX2
(``PINNED_ISA``), so AVX2 and AVX-512 machines reproduce the same bytes."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "fixtures" / "numerics_reference.json"


def load_script():
    spec = importlib.util.spec_from_file_location("numerics_reference", ROOT / "scripts" / "numerics_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_numerics_are_bitwise_unchanged(tmp_path):
    script = load_script()
    if script.isa_problem():
        pytest.skip(script.isa_problem())
    ref = json.loads(REFERENCE.read_text())
    env = {**os.environ, **script.PINNED_ISA, "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "numerics_reference.py"), "--write",
                           str(tmp_path / "new.json")], env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    new = json.loads((tmp_path / "new.json").read_text())
    diff = script.differences(ref, new)
    assert not diff, "numerics changed:\n" + "\n".join(diff[:40])
    # the reference covers every combination the configuration accepts (only mem on Qwen2.5-VL is refused)
    assert len(new["combinations"]) == 33 and sorted(new["skipped"]) == [
        "qwen_tiny/dit/mem", "qwen_tiny/fast/mem", "qwen_tiny/flow/mem"]
