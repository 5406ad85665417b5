"""The LeRobot plugin's own tests (plugins/lerobot_policy_contextvla/tests), run in the LeRobot 0.6.1
side environment (``make lerobot``), found at ``$CONTEXTVLA_LEROBOT_ENV`` (default ``.side/lerobot061``
in the repository, see ``contextvla.side_envs``). Without it the test skips and says why."""

import os
import subprocess
from pathlib import Path

import pytest

from contextvla.side_envs import LEROBOT_VAR, lerobot_env

ROOT = Path(__file__).resolve().parent.parent
PLUGIN_TESTS = ROOT / "plugins" / "lerobot_policy_contextvla" / "tests"
ENV = lerobot_env()


@pytest.mark.slow
def test_lerobot_plugin_suite_in_side_env():
    python = ENV / "bin" / "python"
    if not python.is_file():
        pytest.skip(f"no LeRobot 0.6.1 side environment at {ENV} (build it with `make lerobot`; {LEROBOT_VAR} "
                    f"moves it); the plugin's tests in {PLUGIN_TESTS.relative_to(ROOT)} run there "
                    "(`make test-lerobot`). "
                    "CI does not build it: 45 min from scratch, measured (plugins/lerobot_policy_contextvla/README.md)")
    probe = subprocess.run([str(python), "-c", "import lerobot_policy_contextvla, lerobot; print(lerobot.__version__)"],
                           capture_output=True, text=True, env={**os.environ, "PYTHONPATH": ""})
    assert probe.returncode == 0, f"{ENV} has no usable plugin (rerun `make lerobot`):\n{probe.stderr[-2000:]}"
    assert probe.stdout.strip() == "0.6.1"
    env = {**os.environ, "PYTHONPATH": "", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([str(python), "-m", "pytest", "-q", "-p", "no:cacheprovider", str(PLUGIN_TESTS)],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=3000)
    tail = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    assert done.returncode == 0, f"{done.stdout[-6000:]}\n{done.stderr[-3000:]}"
    assert " passed" in tail and "failed" not in tail and "skipped" not in tail, tail
