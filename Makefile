# The two commands a new user runs: `make demo` and `make test`. Both build .venv from scratch when needed.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export TOKENIZERS_PARALLELISM ?= false

.PHONY: demo test test-fast install clean mikasa

$(STAMP): pyproject.toml Makefile
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or: make PYTHON=python3 ...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first and pinned: the local CPU wheel; the project's own range (torch>=2.4) then installs nothing more.
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[all,test,libero]"
	# The real openpi client for the server tests; it declares numpy<2 but runs on numpy 2 (see pyproject.toml).
	$(PIP) install -q --no-deps "openpi-client==0.1.2"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" tests

# MIKASA-Robo-VLA's own environment (.side/mikasa, ~2.5-5 min, 2.3 GB) and, with apt, the lavapipe
# Vulkan driver from bookworm-backports that SAPIEN needs on a CPU: docs/mikasa.md
mikasa:
	bash scripts/mikasa_setup.sh

demo: $(STAMP)
	$(PY) -m contextvla demo --out outputs/demo

clean:
	rm -rf $(VENV) outputs .pytest_cache
