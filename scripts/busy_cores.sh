#!/usr/bin/env bash
# Run a command while every core is kept busy by a CPU burner (one spinning process per core),
# as on a shared CI machine: `scripts/busy_cores.sh make test`. BURNERS=N sets how many spin.
set -euo pipefail
n=${BURNERS:-$(nproc)}
pids=()
for _ in $(seq "$n"); do
  python3 -c 'while True: pass' &
  pids+=($!)
done
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
echo "busy_cores: $n burner(s) running; $*" >&2
"$@"
