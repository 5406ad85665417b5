import argparse
import json

import pytest

from contextvla.eval import RandomPolicy, compare, markdown_table
from contextvla.eval import cli as eval_cli
from test_eval_fakes import GreedyPolicy, LineEnv


def test_comparison_table_and_chart(tmp_path):
    env = LineEnv(max_episode_steps=10)
    results = compare([GreedyPolicy(), RandomPolicy(env.action_space), GreedyPolicy()], env, episodes=6, seed=2,
                      out_dir=tmp_path, videos=1, progress=False)
    assert [r.policy for r in results] == ["greedy", "random", "greedy-1"]
    # every policy saw the same seeds
    assert all([e.seed for e in r.episodes] == [2, 3, 4, 5, 6, 7] for r in results)

    table = (tmp_path / "comparison.md").read_text()
    assert "| policy | success | 95% CI |" in table
    for name in ("greedy", "random", "greedy-1"):
        assert f"| {name} |" in table
    assert "| greedy | 6/6 (100%) | 61%-100% |" in table
    assert table.count("\n| ") == 4  # header + 3 rows (the separator starts with "|---")

    png = (tmp_path / "comparison.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    summaries = json.loads((tmp_path / "comparison.json").read_text())
    assert [s["policy"] for s in summaries] == ["greedy", "random", "greedy-1"]
    for name in ("greedy", "random", "greedy-1"):
        assert (tmp_path / name / "results.json").is_file()
        assert (tmp_path / name / "episodes.csv").is_file()
        assert (tmp_path / name / "videos" / "episode_000_seed2.mp4").is_file()
    assert not list(tmp_path.glob(".policy*"))
    assert json.loads((tmp_path / "random" / "results.json").read_text())["policy"] == "random"


def test_markdown_table_pvalue_column():
    env = LineEnv(max_episode_steps=10)
    res = compare([GreedyPolicy(), RandomPolicy(env.action_space)], env, episodes=8, progress=False)
    table = markdown_table(res)
    rows = [line for line in table.splitlines() if line.startswith("| greedy") or line.startswith("| random")]
    assert rows[0].endswith("| - |")
    assert rows[1].split("|")[-2].strip() not in ("-", "n/a")


def _args(argv):
    p = argparse.ArgumentParser()
    eval_cli.add_arguments(p)
    return p.parse_args(argv)


def test_cli_single_and_compare_on_a_builtin_task(tmp_path, capsys):
    pytest.importorskip("mujoco")
    out = tmp_path / "one"
    rc = eval_cli.run(_args(["--task", "pick-place", "--policy", "random", "--episodes", "2", "--max-steps", "5",
                             "--out", str(out), "--videos", "1", "--no-progress"]))
    assert rc == 0
    assert "random on pick-place: success 0/2" in capsys.readouterr().out
    data = json.loads((out / "results.json").read_text())
    assert data["per_episode"][0]["length"] == 5 and (out / "videos" / "episode_000_seed0.mp4").is_file()

    out = tmp_path / "cmp"
    rc = eval_cli.run(_args(["--task", "pick-place", "--policy", "expert", "--policy", "random", "--name", "exp",
                             "--name", "rnd", "--episodes", "1", "--max-steps", "4", "--videos", "0",
                             "--out", str(out), "--no-progress"]))
    assert rc == 0
    assert "| exp |" in capsys.readouterr().out
    assert (out / "comparison.png").is_file() and (out / "rnd" / "results.json").is_file()


def test_cli_reports_errors(tmp_path, capsys):
    rc = eval_cli.run(_args(["--task", "pick-place", "--policy", str(tmp_path / "missing"), "--episodes", "1",
                             "--out", str(tmp_path / "x"), "--no-progress"]))
    assert rc == 2 and "checkpoint directory" in capsys.readouterr().err
    rc = eval_cli.run(_args(["--task", "no-such-task", "--policy", "random", "--out", str(tmp_path / "y"),
                             "--no-progress"]))
    assert rc == 2 and "no-such-task" in capsys.readouterr().err


def test_cli_convention_mismatch_exit_code(tmp_path, capsys, tiny_config):
    pytest.importorskip("mujoco")
    from contextvla.policy import ContextVLAPolicy

    cfg = tiny_config.replace(conventions={"gripper": "+1=open"}, action_dim=4)
    ContextVLAPolicy(cfg, load_backbone_weights=False).save_pretrained(tmp_path / "ckpt")
    rc = eval_cli.run(_args(["--task", "pick-place", "--policy", str(tmp_path / "ckpt"), "--episodes", "1",
                             "--out", str(tmp_path / "out"), "--no-progress"]))
    err = capsys.readouterr().err
    assert rc == 3 and "gripper" in err and "+1=open" in err
