#!/usr/bin/env bash
# The GPU check: pi0 latency, fine-tuning step time / memory per regime, 200 demo training steps, FSDP,
# the fleet benchmark (1-16 robots against one server, batching off / on).
#
#   scripts/gpu_check.sh OUT_DIR           on one CUDA GPU (budget: under 9 minutes on one H100)
#   scripts/gpu_check.sh --dry OUT_DIR     the same calls at tiny dimensions on the CPU (seconds; tests/test_gpu_check.py)
#
# Needs the package importable (it puts ./src first on sys.path) and torch, transformers, accelerate,
# peft, safetensors, tokenizers; nothing is downloaded. What each JSON holds: scripts/gpu_check.py.
set -euo pipefail
cd "$(dirname "$0")/.."
DRY=""
if [ "${1:-}" = "--dry" ]; then DRY="--dry"; shift; fi
OUT=${1:-outputs/gpu_check}
export PYTHONUNBUFFERED=1 TOKENIZERS_PARALLELISM=false
# a hard stop inside the 9-minute budget: every part writes its JSON when it ends, so what ran is kept
exec timeout "${GPU_CHECK_TIMEOUT:-525}" "${PYTHON:-python}" scripts/gpu_check.py $DRY --out "$OUT"
