#!/usr/bin/env bash
# Fine-tuning memory on a CPU: what README's "Fine-tuning memory" section reports.
#
#   scripts/finetune_memory.sh [OUT_DIR]        (default outputs/finetune-memory)
#
# 1. Two reduced-width pi0 shapes (S1, S2: every depth, head count and token count of pi0, the
#    widths / 4 and / 2), every fine-tuning regime x full / contextvla x checkpointing off / on,
#    batch 1, bf16: measured peak RSS and the bytes autograd saved, next to the memory model.
# 2. pi0 itself where it fits this machine's RAM (the model's prediction <= MAX_GB): LoRA with a
#    frozen SigLIP, expert-only, LoRA (SigLIP trained, openpi's choice) with checkpointing; and
#    peak memory against history length (2 and 4 frames; 1 = single, 8 above).
# 3. `contextvla bench memory`: the GPU table and the history plot from the model, checked
#    against these measurements.
#
# Every run holds /tmp/heavy.lock (shared machine); MAX_GB (default 12) caps what is started.
set -euo pipefail
OUT=${1:-outputs/finetune-memory}
MAX_GB=${MAX_GB:-12}
PY=${PY:-python}
mkdir -p "$OUT"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
S1="--set backbone.text.hidden_size=512 --set backbone.text.intermediate_size=4096 --set backbone.vision.hidden_size=288
    --set backbone.vision.intermediate_size=1076 --set expert.hidden_size=256 --set expert.intermediate_size=1024"
S2="--set backbone.text.hidden_size=1024 --set backbone.text.intermediate_size=8192 --set backbone.vision.hidden_size=576
    --set backbone.vision.intermediate_size=2152 --set expert.hidden_size=512 --set expert.intermediate_size=2048"
COMMON="--preset pi0 --dtype bfloat16 --views 2 --batch 1 --steps 1 --warmup 1 --compress-layers 2 --threads 2
        --count-saved --max-predicted-gb $MAX_GB"
run() {  # name, extra args...
  local name=$1; shift
  [ -f "$OUT/$name.json" ] && { echo "skip $name (exists)"; return; }
  echo "== $name"
  # shellcheck disable=SC2086
  flock /tmp/heavy.lock $PY -m contextvla bench train $COMMON "$@" --out "$OUT/$name.json"
}
ROWS=full,contextvla-n2
for size in S1 S2; do
  run "$size" --frames 8 --regimes full-ft,lora,lora-frozen-vision,expert-only --checkpointing off,on \
      --rows "$ROWS" ${!size}
done
run pi0 --frames 8 --regimes lora-frozen-vision,expert-only,lora --checkpointing off,on --rows single,$ROWS
for f in 2 4; do
  run "pi0-frames$f" --frames "$f" --regimes lora-frozen-vision --checkpointing on --rows "$ROWS"
done
$PY -m contextvla bench memory --preset pi0 --measured "$OUT"/*.json --out "$OUT/memory.json"
