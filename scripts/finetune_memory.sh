#!/usr/bin/env bash
# Fine-tuning memory on a CPU: what docs/finetuning.md's "Fine-tuning memory" section reports.
#
#   scripts/finetune_memory.sh [OUT_DIR]        (default outputs/finetune-memory)
#
# 1. Two reduced-width pi0 shapes (S1, S2: pi0's depths, head counts and token counts, the widths
#    and head_dim / 4 and / 2): the fine-tuning regimes x full / contextvla (and checkpointing),
#    batch 1, bf16: measured peak RSS and the bytes autograd saved, next to the memory model.
# 2. pi0 itself where it fits this machine's RAM (the model's prediction <= MAX_GB): LoRA with a
#    frozen SigLIP, expert-only, LoRA (SigLIP trained, openpi's choice) with checkpointing; and
#    peak memory against history length (2 and 4 frames; 1 = single, 8 above).
# 3. `contextvla bench memory`: the GPU table and the history plot from the model, checked
#    against these measurements.
#
# Every run holds $LOCK (default /tmp/heavy.lock: a shared machine); MAX_GB (default 12) caps what is started.
set -euo pipefail
OUT=${1:-outputs/finetune-memory}
MAX_GB=${MAX_GB:-12}
LOCK=${LOCK:-/tmp/heavy.lock}
PY=${PY:-python}
mkdir -p "$OUT"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
# S1 / S2: pi0's depths, head counts and token counts; widths and head_dim / 4 and / 2
S1="--set backbone.text.hidden_size=512 --set backbone.text.intermediate_size=4096 --set backbone.text.head_dim=64
    --set backbone.vision.hidden_size=288 --set backbone.vision.intermediate_size=1076 --set expert.hidden_size=256
    --set expert.intermediate_size=1024 --set expert.head_dim=64"
S2="--set backbone.text.hidden_size=1024 --set backbone.text.intermediate_size=8192 --set backbone.text.head_dim=128
    --set backbone.vision.hidden_size=576 --set backbone.vision.intermediate_size=2152 --set expert.hidden_size=512
    --set expert.intermediate_size=2048 --set expert.head_dim=128"
COMMON="--preset pi0 --dtype bfloat16 --views 2 --batch 1 --steps 1 --warmup 1 --compress-layers 2 --threads 2
        --count-saved --max-predicted-gb $MAX_GB"
run() {  # name, extra args... (one small invocation each: a run cut short keeps the others)
  local name=$1; shift
  [ -f "$OUT/$name.json" ] && { echo "skip $name (exists)"; return; }
  echo "== $name"
  # shellcheck disable=SC2086
  flock "$LOCK" $PY -m contextvla bench train $COMMON "$@" --out "$OUT/$name.json"
}
ROWS=full,contextvla-n2
run S1 --frames 8 --regimes full-ft,lora,lora-frozen-vision,expert-only --rows "$ROWS" $S1
run S1-ckpt --frames 8 --regimes lora --checkpointing on --rows "$ROWS" $S1
run S2 --frames 8 --regimes lora,lora-frozen-vision,expert-only --rows "$ROWS" $S2
run S2-ckpt --frames 8 --regimes lora-frozen-vision --checkpointing on --rows "$ROWS" $S2
run pi0 --frames 8 --regimes lora-frozen-vision --checkpointing on --rows single,$ROWS
run pi0-nockpt --frames 8 --regimes lora-frozen-vision,expert-only --rows contextvla-n2
for f in 2 4; do
  run "pi0-frames$f" --frames "$f" --regimes lora-frozen-vision --checkpointing on --rows "$ROWS"
done
run pi0-lora --frames 8 --regimes lora --checkpointing on --rows contextvla-n2
$PY -m contextvla bench memory --preset pi0 --measured "$OUT"/*.json --out "${MEMORY_OUT:-$OUT/memory.json}"
