"""Bitwise numerics: what every mode x head x backbone computes (loss, gradients, chunks, cached and uncached
control steps, a short training run) equals the committed reference, byte for byte.

The reference (``tests/fixtures/numerics_reference.json``) was written by ``scripts/numerics_reference.py
--write`` before the interface refactor of issue 25; a change that is meant to change numbers rewrites it
in its own commit, saying why."""

import importlib.util
import json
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
def test_numerics_are_bitwise_unchanged():
    script = load_script()
    ref = json.loads(REFERENCE.read_text())
    new = script.compute()
    diff = script.differences(ref, new)
    assert not diff, "numerics changed:\n" + "\n".join(diff[:40])
    # the reference covers every combination the configuration accepts (only mem on Qwen2.5-VL is refused)
    assert len(new["combinations"]) == 33 and sorted(new["skipped"]) == [
        "qwen_tiny/dit/mem", "qwen_tiny/fast/mem", "qwen_tiny/flow/mem"]
