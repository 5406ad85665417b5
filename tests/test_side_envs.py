"""Side-environment locations: an environment variable, else a folder in this repository; no
machine's absolute directory in the code, tests or scripts."""

import re
from pathlib import Path

from contextvla import side_envs

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_in_the_repository_and_variables_move_them(monkeypatch, tmp_path):
    for var in (side_envs.SIDE_DIR_VAR, side_envs.LEROBOT_VAR, side_envs.OFFICIAL_VAR, side_envs.MIKASA_VAR):
        monkeypatch.delenv(var, raising=False)
    assert side_envs.lerobot_env() == ROOT / ".side" / "lerobot061"
    assert side_envs.official_env() == ROOT / ".side" / "contextvla-official"
    assert side_envs.mikasa_env() == ROOT / ".side" / "mikasa"
    monkeypatch.setenv(side_envs.SIDE_DIR_VAR, str(tmp_path))
    assert side_envs.lerobot_env() == tmp_path / "lerobot061"
    monkeypatch.setenv(side_envs.LEROBOT_VAR, str(tmp_path / "mine"))
    assert side_envs.lerobot_env() == tmp_path / "mine"
    assert side_envs.official_env() == tmp_path / "contextvla-official"
    assert side_envs.mikasa_env() == tmp_path / "mikasa"


def test_no_machine_directory_is_written_into_the_project():
    pattern = re.compile(r"(?<![\w.])/(work|root|home)/[\w.-]+")
    hits = []
    for folder in ("src", "tests", "scripts", "docs", "configs"):
        for path in (ROOT / folder).rglob("*"):
            if path.suffix in (".py", ".md", ".sh", ".yaml", ".toml") and path.is_file():
                for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
                    if pattern.search(line):
                        hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not hits, "absolute directories of one machine:\n" + "\n".join(hits)
