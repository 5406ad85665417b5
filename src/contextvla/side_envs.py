"""Where the side environments are: Python environments beside the project's own, holding the
reference code that parity checks run against (LeRobot 0.6.1, the official ContextVLA code) and
benchmarks whose dependencies conflict with ours (MIKASA-Robo).

Each is found at its environment variable when it is set, else under ``.side/`` at the root of
this repository (``$CONTEXTVLA_SIDE_DIR`` moves that folder). Checks that need one skip, naming
the directory they looked in and the variable that moves it, when it is absent.

==========================  ===========================  =====================================
environment                 variable                     default
==========================  ===========================  =====================================
LeRobot 0.6.1 (Python 3.12) ``CONTEXTVLA_LEROBOT_ENV``   ``.side/lerobot061``
official ContextVLA code    ``CONTEXTVLA_OFFICIAL_ENV``  ``.side/contextvla-official``
MIKASA-Robo (Python 3.11)   ``CONTEXTVLA_MIKASA_ENV``    ``.side/mikasa`` (``make mikasa``)
==========================  ===========================  =====================================
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]  # src/contextvla/side_envs.py -> the repository
SIDE_DIR_VAR = "CONTEXTVLA_SIDE_DIR"
LEROBOT_VAR, LEROBOT_DIR = "CONTEXTVLA_LEROBOT_ENV", "lerobot061"
OFFICIAL_VAR, OFFICIAL_DIR = "CONTEXTVLA_OFFICIAL_ENV", "contextvla-official"
MIKASA_VAR, MIKASA_DIR = "CONTEXTVLA_MIKASA_ENV", "mikasa"


def side_dir() -> Path:
    """The folder holding the side environments by default (``$CONTEXTVLA_SIDE_DIR`` or ``<repo>/.side``)."""
    given = os.environ.get(SIDE_DIR_VAR)
    return Path(given) if given else REPO_ROOT / ".side"


def side_env(var: str, name: str) -> Path:
    """``$var`` when it is set, else ``side_dir() / name``."""
    given = os.environ.get(var)
    return Path(given) if given else side_dir() / name


def lerobot_env() -> Path:
    """The LeRobot 0.6.1 environment (a venv: ``bin/python`` inside)."""
    return side_env(LEROBOT_VAR, LEROBOT_DIR)


def official_env() -> Path:
    """The official ContextVLA side folder (``venv/`` and the ``ContextVLA/`` clone inside)."""
    return side_env(OFFICIAL_VAR, OFFICIAL_DIR)


def mikasa_env() -> Path:
    """The MIKASA-Robo environment (a venv: ``bin/python`` inside; built by ``make mikasa``)."""
    return side_env(MIKASA_VAR, MIKASA_DIR)
