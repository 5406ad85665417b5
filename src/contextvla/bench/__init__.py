"""Benchmarks: inference latency per policy call (``latency``), training step time and memory
(``train_step``), and the ``contextvla bench`` command (``cli``). Results are JSON dicts (plus a
PNG bar chart next to the JSON file)."""
