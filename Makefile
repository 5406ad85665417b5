# The two commands a new user runs: `make demo` and `make test`. Both build .venv from scratch when needed.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export TOKENIZERS_PARALLELISM ?= false

.PHONY: demo test test-fast lint install clean lerobot test-lerobot mikasa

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

# ruff (configured in pyproject.toml) first: CI (.ci/run) runs `make test`.
RUFF_VERSION ?= 0.17.8
lint: $(STAMP)
	$(PIP) install -q "ruff==$(RUFF_VERSION)"
	$(VENV)/bin/ruff check src tests scripts

test: lint
	$(PY) -m pytest -q tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow" tests

# MIKASA-Robo-VLA's own environment (.side/mikasa, ~2.5-5 min, 2.3 GB) and, with apt, the lavapipe
# Vulkan driver from bookworm-backports that SAPIEN needs on a CPU: docs/mikasa.md
mikasa:
	bash scripts/mikasa_setup.sh

demo: $(STAMP)
	$(PY) -m contextvla demo --out outputs/demo

# LeRobot 0.6.1 beside the project (Python 3.12): the plugin (plugins/lerobot_policy_contextvla), its tests and
# the LeRobot side of scripts/check_pi0_parity.py run there. Default place: .side/lerobot061 ($$CONTEXTVLA_LEROBOT_ENV moves it; see
# src/contextvla/side_envs.py). torch 2.13.0 from PyPI is its CUDA build (~5 GB with its nvidia-* wheels; it runs on
# the CPU); lerobot 0.6.1 asks for torch<2.12 / torchvision<0.27, so it goes in with --no-deps, followed by what its
# core, dataset, training (accelerate), async-inference (grpcio, protobuf, matplotlib) and pi (scipy) parts import.
# torchcodec is left out (LeRobot then decodes videos with PyAV), and so are wandb and the robot SDKs. Two pins
# differ from LeRobot's: transformers 5.27.1 (contextvla's SigLIP layout, as in .venv) and PyAV 17 (contextvla's
# decoder passes `threads`; LeRobot's PyAV path works with it).
LEROBOT_PYTHON ?= python3.12
LEROBOT_ENV ?= $(or $(CONTEXTVLA_LEROBOT_ENV),.side/lerobot061)
LEROBOT_PIP := PIP_CONSTRAINT= $(LEROBOT_ENV)/bin/python -m pip
LEROBOT_STAMP := $(LEROBOT_ENV)/.installed

$(LEROBOT_STAMP): pyproject.toml plugins/lerobot_policy_contextvla/pyproject.toml
	@PYENV_VERSION=$${PYENV_VERSION:-3.12.1} command -v $(LEROBOT_PYTHON) >/dev/null 2>&1 || { echo "need $(LEROBOT_PYTHON) on PATH (or: make lerobot LEROBOT_PYTHON=...)"; exit 1; }
	test -x $(LEROBOT_ENV)/bin/python || PYENV_VERSION=$${PYENV_VERSION:-3.12.1} $(LEROBOT_PYTHON) -m venv $(LEROBOT_ENV)
	$(LEROBOT_PIP) install -q torch==2.13.0 torchvision==0.28.0 "transformers==5.27.1" "numpy>=2.0,<2.3" safetensors
	$(LEROBOT_PIP) install -q --no-deps lerobot==0.6.1
	$(LEROBOT_PIP) install -q "draccus>=0.11.6,<0.12" "einops>=0.8,<0.9" "packaging>=24.2,<26" "termcolor>=2.4,<4" \
	    "Pillow>=10,<13" "gymnasium>=1.1.1,<2" "opencv-python-headless>=4.9,<4.14" "requests>=2.32,<3" "tqdm>=4.66,<5" \
	    "setuptools>=71,<82" pyyaml "datasets>=4.8,<5" "pandas>=2,<3" "pyarrow>=21,<30" "av==17.0.0" "jsonlines>=4,<5" \
	    "accelerate>=1.14,<2" "grpcio>=1.73.1,<2" "protobuf>=6.31.1,<8" "matplotlib>=3.10.3,<4" "scipy>=1.14,<2" \
	    "deepdiff>=7.0.1,<9" "pyserial>=3.5,<4" tokenizers "mujoco>=3.3,<4" "websockets>=13" "msgpack>=1.0" "pytest>=8"
	# transformers 5.27 needs huggingface-hub>=2.4; datasets 4.8 declares <2 (and the step above pulled it back to 1.x)
	# but LeRobot's dataset reads local directories and the hub the same way with 2.x
	$(LEROBOT_PIP) install -q "huggingface-hub>=2.4,<3"
	# the project and the plugin, editable; their dependencies are all above (no second torch)
	$(LEROBOT_PIP) install -q --no-deps -e . -e plugins/lerobot_policy_contextvla
	# LeRobot's own pi0 (the parity references) needs its pinned transformers (<5.6, with huggingface-hub<2), while
	# contextvla's model code needs the transformers of .venv (5.27: SigLIP without the vision_model level): the
	# pinned ones go to an overlay that only the reference scripts put first on PYTHONPATH.
	$(LEROBOT_PIP) install -q --no-deps --upgrade --target $(LEROBOT_ENV)/pi0-reference transformers==5.5.4 \
	    "huggingface-hub>=1.6,<2" "tokenizers>=0.22,<0.23" kernels==0.12.3
	touch $(LEROBOT_STAMP)

lerobot: $(LEROBOT_STAMP)

test-lerobot: $(LEROBOT_STAMP)
	$(LEROBOT_ENV)/bin/python -m pytest -q plugins/lerobot_policy_contextvla/tests

clean:
	rm -rf $(VENV) outputs .pytest_cache
