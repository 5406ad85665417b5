"""Applications built on the library: the experiment drivers behind ``contextvla demo``,
``contextvla reproduce`` and ``contextvla validate``. They train and evaluate policies through the
library's public entry points (``contextvla train`` subprocesses, ``contextvla.eval``) and write
results; nothing in the library imports them.

- ``demo``: the quickstart, ContextVLA against a single-frame policy on one built-in task;
- ``validate``: the quickstart's recipe on every built-in task and camera setup;
- ``reproduce`` + ``reproduce_report``: the paper-style tables, and their rendering from ``results.json``;
- ``ranking`` + ``ranking_report``: ``reproduce --protocol ranking`` (several training seeds, paired
  statistics), and its tables and plot;
- ``experiments``: what they share (training runs as subprocesses with resume, evaluation records).
"""
