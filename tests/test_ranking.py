"""`contextvla reproduce --protocol ranking`: the plan (regimes x tasks x methods x seeds, seed-major),
what counts as done (records, not checkpoints), the report from records on disk, the errors."""

import argparse
import json
import shutil

import pytest

from contextvla.apps import ranking, ranking_report
from contextvla.apps.experiments import train_command
from contextvla.cli import main


def _args(**kw):
    base = dict(out=None, tasks=None, only=None, regimes=None, seeds=None, eval_episodes=None, jobs=None, workers=None,
                inspect_episodes=None, overrides=[], fresh=False, dry_run=False)
    return argparse.Namespace(**{**base, **kw})


def test_plan_is_seed_major_with_the_finetuned_regime_first():
    s = ranking.settings_from_args(_args(seeds=["0,1"]))
    cells = ranking.plan(s)
    assert s.regimes == ["finetune-deep", "finetune-via-m", "scratch-deep", "scratch-demo"]
    assert s.tasks == list(ranking.TASKS)
    per_seed = 3 * (4 + 2 + 2 + 2)
    assert len(cells) == 2 * per_seed and all(c.seed == 0 for c in cells[:per_seed])
    assert [c.key for c in cells[:5]] == ["finetune-deep/pnp-twice/single/s0", "finetune-deep/pnp-twice/full/s0",
                                          "finetune-deep/pnp-twice/contextvla/s0", "finetune-deep/pnp-twice/drop/s0",
                                          "finetune-deep/clench/single/s0"]
    assert {c.method for c in cells if c.regime != "finetune-deep"} == {"contextvla", "drop"}
    only = ranking.plan(ranking.settings_from_args(_args(only=["contextvla"], regimes=["scratch-demo"], seeds=["2"])))
    assert [c.key for c in only] == [f"scratch-demo/{t}/contextvla/s2" for t in ranking.TASKS]


def test_train_runs_carry_the_regime_the_method_and_the_base(tmp_path):
    s = ranking.settings_from_args(_args(out=tmp_path))
    ft = ranking.train_run(s, ranking.Cell("finetune-deep", "clench", "contextvla", 1))
    cmd = train_command(ft, ft.preset, ft.steps)
    assert ft.preset == "cpu-deep" and ft.steps == ranking.STEPS == 1500
    assert f"init_from={tmp_path / 'base' / 'run' / 'final'}" in cmd and "seed=1" in cmd
    assert "policy.mode=contextvla" in cmd and "policy.num_frames=8" in cmd and "policy.compress_layer=2" in cmd
    assert not any(c.startswith(("optimizer.", "scheduler.")) for c in cmd)  # one recipe: only the init differs
    sc = ranking.train_run(s, ranking.Cell("scratch-demo", "clench", "drop", 0))
    cmd = train_command(sc, sc.preset, sc.steps)
    assert sc.preset == "cpu-demo" and sc.steps == 1500 and not any(c.startswith("init_from") for c in cmd)
    assert sc.run_dir == tmp_path / "runs" / "scratch-demo" / "clench" / "drop" / "s0"
    vm = ranking.train_run(s, ranking.Cell("finetune-via-m", "clench", "contextvla", 0))
    cmd = train_command(vm, vm.preset, vm.steps)
    assert "policy.decoder_sees_past=false" in cmd and any(c.startswith("init_from=") for c in cmd)
    assert [c for c in cmd if c not in train_command(ft, ft.preset, ft.steps) and not c.startswith("output_dir=")] == [
        "policy.decoder_sees_past=false", "seed=0"]  # finetune-deep's run but for the closed path (and the seed)


def test_path_ablations_skip_what_the_regime_already_closed():
    names = lambda regime, method: [n for n, _ in ranking.ablations(ranking.Cell(regime, "clench", method, 0))]  # noqa: E731
    assert names("finetune-deep", "contextvla") == ["m-masked", "past-hidden", "m-masked-past-hidden"]
    assert names("finetune-deep", "drop") == ["past-hidden"]
    assert names("finetune-via-m", "contextvla") == ["m-masked"]  # its decoder never sees the past keys
    assert names("finetune-via-m", "drop") == [] and names("scratch-demo", "single") == []


def _fake_eval(path, successes, seeds):
    path.mkdir(parents=True, exist_ok=True)
    (path / "results.json").write_text(json.dumps({"seeds": seeds, "per_episode": [{"success": bool(x)}
                                                                                 for x in successes]}))


def _fake_trained(s, cell):
    run = ranking.train_run(s, cell)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    cmd = train_command(run, run.preset, run.steps, (), s.extra)
    (run.run_dir / "train_time.json").write_text(json.dumps({"seconds": 60.0, "overrides": cmd[4:]}))


def test_a_cell_is_done_from_its_records_alone_and_only_with_its_settings(tmp_path):
    s = ranking.settings_from_args(_args(out=tmp_path, eval_episodes=4))
    drop = ranking.Cell("scratch-demo", "clench", "drop", 0)
    assert not ranking.cell_done(s, drop)
    _fake_trained(s, drop)
    assert not ranking.cell_done(s, drop)  # trained, not evaluated
    _fake_eval(ranking.eval_dir(s, drop), [1, 0, 1, 1], s.eval_seeds)
    assert ranking.cell_done(s, drop)  # no checkpoint needed
    from contextvla.apps.experiments import keep_training_record  # results/ keeps no run directories

    kept = keep_training_record(ranking.run_dir(s, drop), ranking.eval_dir(s, drop))
    shutil.rmtree(ranking.run_dir(s, drop))  # a fresh clone
    assert ranking.cell_done(s, drop) and (ranking.eval_dir(s, drop) / "train_time.json").is_file()
    assert keep_training_record(ranking.run_dir(s, drop), ranking.eval_dir(s, drop)) == kept  # nothing lost
    moved = tmp_path / "elsewhere"  # the records in another folder (a clone elsewhere): still done there
    shutil.copytree(tmp_path / "eval", moved / "eval")
    assert ranking.cell_done(ranking.settings_from_args(_args(out=moved, eval_episodes=4)), drop)
    assert not ranking.cell_done(ranking.settings_from_args(_args(out=tmp_path, eval_episodes=5)), drop)
    other = ranking.settings_from_args(_args(out=tmp_path, eval_episodes=4, overrides=["optimizer.lr=1e-4"]))
    assert not ranking.cell_done(other, drop)  # trained with other settings
    ctx = ranking.Cell("scratch-demo", "clench", "contextvla", 0)
    _fake_trained(s, ctx)
    _fake_eval(ranking.eval_dir(s, ctx), [1, 1, 1, 1], s.eval_seeds)
    assert not ranking.cell_done(s, ctx)  # a contextvla run is also inspected
    _fake_eval(ranking.eval_dir(s, ctx, "m-masked"), [1, 0, 1, 1], s.eval_seeds)
    d = ranking.inspect_dir(s, ctx)
    d.mkdir(parents=True)
    (d / "inspect.json").write_text(json.dumps({"attention": {}, "probe": {}}))
    assert ranking.cell_done(s, ctx)
    # the other path ablations need the checkpoint, which is gone: they are reported as left out, not faked
    assert [n for n, _ in ranking.missing_ablations(s, ctx)] == ["past-hidden", "m-masked-past-hidden"]
    assert ranking.evaluate_ablations(s, ctx) == ["past-hidden", "m-masked-past-hidden"]
    assert not ranking.eval_dir(s, ctx, "past-hidden").exists()


def test_path_ablations_in_the_report(tmp_path):
    s = ranking.settings_from_args(_args(out=tmp_path, eval_episodes=4, regimes=["scratch-demo"], tasks=["clench"]))
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / "protocol.json").write_text(json.dumps(ranking.protocol_record(s)))
    ctx, drop = (ranking.Cell("scratch-demo", "clench", m, 0) for m in ("contextvla", "drop"))
    _fake_eval(ranking.eval_dir(s, ctx), [1, 1, 1, 1], s.eval_seeds)
    _fake_eval(ranking.eval_dir(s, ctx, "m-masked"), [1, 1, 1, 0], s.eval_seeds)
    _fake_eval(ranking.eval_dir(s, ctx, "past-hidden"), [0, 0, 0, 0], s.eval_seeds)
    _fake_eval(ranking.eval_dir(s, drop), [1, 0, 1, 0], s.eval_seeds)
    _fake_eval(ranking.eval_dir(s, drop, "past-hidden"), [0, 0, 1, 0], s.eval_seeds)
    md = ranking_report.write(tmp_path)
    rec = json.loads((tmp_path / "results.json").read_text())
    paths = {(d["method"], d["seed"]): d["ablations"] for d in rec["paths"]}
    assert paths[("contextvla", 0)]["past-hidden"] == {"k": 0, "p": pytest.approx(0.125)}
    assert "m-masked-past-hidden" not in paths[("contextvla", 0)] and paths[("drop", 0)]["past-hidden"]["k"] == 1
    assert "## Which path the past takes" in md and (tmp_path / "paths.png").read_bytes()[:4] == b"\x89PNG"
    assert "| scratch-demo | clench | contextvla | 0 | 4/4 | 3/4 (1.00) | 0/4 (0.12) | - |" in md


def test_report_from_records(tmp_path):
    s = ranking.settings_from_args(_args(out=tmp_path, eval_episodes=10, regimes=["finetune-deep,scratch-deep"],
                                         tasks=["clench,pnp-twice"]))
    tmp_path.mkdir(exist_ok=True)
    (tmp_path / "protocol.json").write_text(json.dumps(ranking.protocol_record(s)))
    rates = {"single": [1, 2, 1], "full": [6, 7, 5], "contextvla": [9, 8, 9], "drop": [5, 6, 4]}
    for regime in ("finetune-deep", "scratch-deep"):
        for task in ("clench", "pnp-twice"):
            for m in ranking.REGIMES[regime].methods:
                for seed in s.seeds:
                    if (regime, task, m, seed) == ("scratch-deep", "pnp-twice", "drop", 2):
                        continue  # a missing seed
                    k = rates[m][seed] - (3 if regime == "scratch-deep" else 0)
                    _fake_eval(ranking.eval_dir(s, ranking.Cell(regime, task, m, seed)), [1] * k + [0] * (10 - k),
                               s.eval_seeds)
    _fake_eval(tmp_path / "base" / "eval" / "clench", [1] * 2 + [0] * 8, s.eval_seeds)
    md = ranking_report.write(tmp_path)
    data = json.loads((tmp_path / "results.json").read_text())
    summary = data["numbers"]["summary"]
    assert summary["finetune-deep/clench/contextvla"]["k"] == [9, 8, 9]
    assert summary["finetune-deep/average/contextvla"]["mean"] == pytest.approx(26 / 30)
    assert summary["scratch-deep/pnp-twice/drop"]["seeds"] == 2 and "scratch-deep/average/drop" not in summary
    paired = {(p["regime"], p["task"], p["a"], p["b"]): p for p in data["numbers"]["paired"]}
    assert paired[("finetune-deep", "clench", "contextvla", "drop")]["diff"] == pytest.approx(11 / 30)
    assert ("scratch-deep", "pnp-twice", "contextvla", "drop") not in paired  # drop lacks seed 2 there
    across = {(x["isolates"], x["method"], x["task"]): x for x in data["numbers"]["across"]}
    assert across[("pretraining", "contextvla", "clench")]["diff"] == pytest.approx(0.3)
    assert "| contextvla | 87% [" in md and "(9/8/9)" in md and "(2 of 3 seeds)" in md
    assert "| - | 2/10 |" in md  # the base alone (tasks in grid order): pnp-twice not evaluated, clench 2/10
    assert (tmp_path / "ranking.png").read_bytes()[:4] == b"\x89PNG"


def test_errors_and_dry_run(tmp_path, capsys):
    assert main(["reproduce", "--protocol", "ranking", "--regimes", "scratch-imagined", "--out", str(tmp_path)]) == 2
    assert "unknown regime(s) ['scratch-imagined']" in capsys.readouterr().err
    assert main(["reproduce", "--protocol", "ranking", "--tasks", "pick-place", "--out", str(tmp_path)]) == 2
    assert "the ranking grid's tasks" in capsys.readouterr().err
    assert main(["reproduce", "--protocol", "ranking", "--seeds", "0,0", "--out", str(tmp_path)]) == 2
    assert "repeats a seed" in capsys.readouterr().err
    assert main(["reproduce", "--protocol", "ranking", "--seeds", "1", "--dry-run", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "30 run(s), 0 already done" in out and out.count("contextvla train --preset") == 30
    assert not (tmp_path / "protocol.json").exists()


@pytest.mark.slow
def test_a_small_grid_end_to_end_then_resumed_from_records(tmp_path, monkeypatch, capsys):
    """Datasets, the base (variant mixture, single-frame training, its own evaluation), fine-tuned and
    scratch runs, their evaluations and the contextvla diagnostics; then, with every checkpoint
    deleted, a second invocation finds everything done and only rewrites the report."""
    from dataclasses import replace

    from contextvla.apps import experiments
    from helpers import InProcessTrain

    monkeypatch.setattr(experiments, "POLL_S", 0.01)
    monkeypatch.setattr(experiments, "launch", InProcessTrain)
    monkeypatch.setattr(ranking, "DEMOS", 2)
    monkeypatch.setattr(ranking, "EVAL_MAX_STEPS", 6)
    monkeypatch.setattr(ranking, "BASE", replace(ranking.BASE, episodes_per_task=1, steps=2))
    monkeypatch.setattr(ranking, "REGIMES", {k: replace(r, steps=2) for k, r in ranking.REGIMES.items()})
    inspected = []

    def fake_inspect_cli(cmd):  # `contextvla inspect` has its own tests: here only that it is called
        out = ranking.Path(cmd[cmd.index("--out") + 1])
        out.mkdir(parents=True)
        (out / "inspect.json").write_text(json.dumps({"attention": {}, "probe": {}}))
        inspected.append(cmd[cmd.index("--policy") + 1])
        return argparse.Namespace(returncode=0, stderr="")

    monkeypatch.setattr(ranking, "run_inspect", fake_inspect_cli)
    argv = ["reproduce", "--protocol", "ranking", "--tasks", "clench", "--seeds", "0", "--eval-episodes", "1",
            "--jobs", "1", "--set", "logging.progress_bar=false", "--set", "logging.tensorboard=false",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "10 run(s), 0 already done" in text
    base = tmp_path / "base" / "run" / "final"
    cfg = json.loads((base / "config.json").read_text())
    assert cfg["mode"] == "single" and cfg["num_frames"] == 1 and cfg["preset"] == "deep"
    from contextvla.sim.generate import read_summary

    mix = read_summary(tmp_path / "base" / "data")
    assert mix["variants"] is True and mix["tasks"] == list(ranking.BASE_TASKS)
    ft = json.loads((tmp_path / "runs" / "finetune-deep" / "clench" / "contextvla" / "s0" / "final" /
                     "config.json").read_text())
    assert ft["mode"] == "contextvla" and ft["num_frames"] == 8 and ft["preset"] == "deep"
    demo = json.loads((tmp_path / "runs" / "scratch-demo" / "clench" / "drop" / "s0" / "final" /
                       "config.json").read_text())
    assert demo["preset"] == "demo" and demo["mode"] == "drop"
    assert sorted(inspected) == sorted(str(tmp_path / "runs" / r / "clench" / "contextvla" / "s0" / "final")
                                       for r in ranking.REGIMES)
    masked = json.loads((tmp_path / "eval" / "scratch-deep" / "clench" / "contextvla-m-masked" / "s0" /
                         "results.json").read_text())
    assert masked["policy_info"]["mode"] == "drop"
    for regime in ranking.REGIMES:  # the path ablations, on the same weights
        for method in ranking.PATH_ABLATIONS:
            for name, kw in ranking.ablations(ranking.Cell(regime, "clench", method, 0)):
                info = json.loads((tmp_path / "eval" / regime / "clench" / f"{method}-{name}" / "s0" /
                                   "results.json").read_text())["policy_info"]
                assert info["mode"] == kw.get("mode", method), (regime, method, name)
                hidden = regime == "finetune-via-m" or kw.get("decoder_sees_past") is False
                assert info["decoder_sees_past"] is not hidden, (regime, method, name)
    md = (tmp_path / "results.md").read_text()
    assert "## finetune-deep" in md and "## The pretrained base by itself" in md and "What the context token" in md

    for regime in ranking.REGIMES:  # each run's training record is kept beside its evaluation
        rec = json.loads((tmp_path / "eval" / regime / "clench" / "drop" / "s0" / "train_time.json").read_text())
        assert rec["seconds"] > 0 and f"output_dir={tmp_path / 'runs' / regime / 'clench' / 'drop' / 's0'}" in \
            rec["overrides"]
    shutil.rmtree(tmp_path / "runs")  # as in a fresh clone: results/ keeps no run directories
    monkeypatch.setattr(experiments, "launch", lambda *a: pytest.fail("trained again"))
    assert main(argv) == 0
    assert "10 run(s), 10 already done" in capsys.readouterr().out


def test_runs_on_parts_of_the_grid_add_up_in_its_protocol_record(tmp_path):
    """Two drivers on different regimes (e.g. one per core) leave one record covering both; other shared
    settings in the same --out are refused."""
    part = lambda regimes, seeds="0", episodes=10: ranking.protocol_record(ranking.settings_from_args(  # noqa: E731
        _args(out=tmp_path, eval_episodes=episodes, regimes=[regimes], seeds=[seeds])))
    first = ranking.merged_record({}, part("scratch-deep,scratch-demo"))
    both = ranking.merged_record(first, part("finetune-deep", seeds="1"))
    assert list(both["regimes"]) == ["finetune-deep", "scratch-deep", "scratch-demo"]  # the grid's order
    assert both["seeds"] == [0, 1] and both["tasks"] == list(ranking.TASKS)
    with pytest.raises(ranking.RankingError, match=r"other settings \(eval_seeds: .*eval_episodes: 10 there, 20 now"):
        ranking.merged_record(both, part("finetune-deep", episodes=20))
