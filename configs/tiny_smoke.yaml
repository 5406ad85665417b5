# Seconds on a CPU: a smoke test of the whole train path on any small dataset with cameras front/wrist,
# 32 px images, state dim 4, action dim 3 (e.g. contextvla.data.bench.write_synthetic_dataset).
preset: tiny
name: tiny_smoke
dataset: {path: data/tiny}
output_dir: runs/tiny_smoke
