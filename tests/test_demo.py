"""`contextvla demo` end to end on tiny settings: generation, both trainings, the pipelined
evaluation (one policy in a background process while the other trains), the summary, and resume."""

import json

import pytest

from contextvla.apps import demo, experiments
from contextvla.cli import main
from helpers import InProcessTrain


@pytest.fixture
def tiny_demo(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    monkeypatch.setattr(experiments, "POLL_S", 0.01)
    monkeypatch.setattr(experiments, "launch", InProcessTrain)
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--episodes", "2", "--steps", "2", "--batch-size", "4",
            "--eval-episodes", "1", "--set", "logging.progress_bar=false", "--set", "logging.tensorboard=false"]
    return out, argv


def test_demo_end_to_end_then_resumes(tiny_demo, capsys):
    out, argv = tiny_demo
    assert main([*argv, "--jobs", "2", "--threads", "1"]) == 0
    text = capsys.readouterr().out
    assert "side by side (1 CPU thread(s) each)" in text
    assert "evaluating contextvla in the background" in text  # trained first: evaluated while single trained
    assert "total wall time" in text
    summary = json.loads((out / "summary.json").read_text())
    assert [r["policy"] for r in summary["rows"]] == list(demo.RUNS)
    for row in summary["rows"]:
        for key in ("success", "partial_success", "handover_success"):
            assert row[key]["n"] == 1
        assert row["latency_ms"]["median_ms"] > 0 and row["train_min"] > 0
    md = (out / "summary.md").read_text()
    assert "| contextvla |" in md and "| single |" in md and "handover success" in md
    for check in demo.CHECKS:
        comparison = json.loads((out / "eval" / check / "comparison.json").read_text())
        assert [c["policy"] for c in comparison] == list(demo.RUNS)
        assert all(c["seeds"] == [10_000] for c in comparison)  # the same seeds for both policies
    for name in ("training_curves.png", "success_rollout.png", "success_handover.png",
                 "rollout_contextvla.mp4", "rollout_single.mp4"):
        assert (out / name).stat().st_size > 0, name
    stamps = {p: p.stat().st_mtime for p in (out / "eval").rglob("results.json")}
    assert len(stamps) == 2 * len(demo.RUNS)

    # a second invocation trains and evaluates nothing
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "contextvla: reusing" in text and "single: reusing" in text
    assert {p: p.stat().st_mtime for p in (out / "eval").rglob("results.json")} == stamps

    # a stale evaluation (checkpoint newer than its results) is redone, the other is kept
    stale = out / "eval" / "handover" / "single" / "results.json"
    weights = out / "runs" / "single" / "final" / "model.safetensors"
    weights.touch()
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "in the background" not in text  # one after the other: nothing to overlap with
    assert stale.stat().st_mtime > stamps[stale]
    kept = out / "eval" / "rollout" / "contextvla" / "results.json"
    assert kept.stat().st_mtime == stamps[kept]


@pytest.mark.slow
def test_validate_runs_every_setup_on_a_shared_dataset(tmp_path, monkeypatch, capsys):
    """One task x two camera setups, tiny budgets: one dataset per task, a front-only setup trains policies
    that read only the front camera, the table has one row per cell with both checks."""
    pytest.importorskip("mujoco")
    monkeypatch.setattr(experiments, "POLL_S", 0.01)
    monkeypatch.setattr(experiments, "launch", InProcessTrain)
    out = tmp_path / "validate"
    argv = ["validate", "--out", str(out), "--tasks", "clench", "--episodes", "2", "--steps", "2",
            "--batch-size", "4", "--eval-episodes", "1", "--set", "logging.progress_bar=false",
            "--set", "logging.tensorboard=false"]
    assert main(argv) == 0
    data = json.loads((out / "results.json").read_text())
    assert [(r["task"], r["cameras"]) for r in data["rows"]] == [("clench", "front+wrist"), ("clench", "front")]
    assert sorted(p.name for p in (out / "data").iterdir()) == ["clench"]
    assert not (out / "clench" / "front" / "data").exists()  # the cells share the task's dataset
    cfg = json.loads((out / "clench" / "front" / "runs" / "contextvla" / "final" / "config.json").read_text())
    assert cfg["cameras"] == ["front"]
    for row in data["rows"]:
        for key in ("contextvla_rollout", "single_rollout", "contextvla_handover", "single_handover"):
            assert row[key]["n"] == 1
    md = (out / "results.md").read_text()
    assert "| clench | front |" in md and "handover from phase `opening`" in md
    assert (out / "results.png").stat().st_size > 0
    with pytest.raises(ValueError, match="unknown"):
        main(["validate", "--tasks", "pnp-thrice", "--out", str(out)])
