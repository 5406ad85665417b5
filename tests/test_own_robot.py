"""Your own robot: a dataset the project did not write (other camera names and dims, no conventions)
trains through `contextvla train` without overrides and its checkpoint evaluates; conventions are
declared by override or `contextvla dataset annotate`; your own env runs through `contextvla eval --env`;
`contextvla generate --cameras front` records one camera and the evaluation env renders only it."""

import csv
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from contextvla.cli import main
from contextvla.config import ContextVLAConfig
from contextvla.data import DatasetMeta, LeRobotWriter
from contextvla.data.features import policy_features
from contextvla.policy import ContextVLAPolicy
from contextvla.train import ConfigError, Trainer, TrainError, load_config

QUIET = ["logging.progress_bar=false", "logging.tensorboard=false", "logging.loss_curve=false"]
OWN_ROBOT_DOC = Path(__file__).resolve().parents[1] / "docs" / "own-robot.md"


def write_foreign(root, *, cameras=("agentview",), state_dim=6, action_dim=7, episodes=2, length=12):
    """A dataset as another tool writes it: no contextvla conventions, cameras and dims of its own."""
    rng = np.random.default_rng(0)
    features = {f"observation.images.{c}": {"dtype": "video", "shape": [32, 32, 3]} for c in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": [state_dim]}
    features["action"] = {"dtype": "float32", "shape": [action_dim]}
    with LeRobotWriter(root, fps=20, features=features, robot_type="someone_elses_arm") as w:
        for e in range(episodes):
            ep = {f"observation.images.{c}": rng.integers(0, 255, (length, 32, 32, 3), dtype=np.uint8) for c in cameras}
            ep["observation.state"] = rng.normal(size=(length, state_dim)).astype(np.float32)
            ep["action"] = rng.normal(size=(length, action_dim)).astype(np.float32)
            w.add_episode(ep, task=f"put the block in bin {e}")
    info_path = Path(root) / "meta" / "info.json"  # drop our block altogether, as LeRobot's writer would
    info = json.loads(info_path.read_text())
    del info["contextvla"]
    info_path.write_text(json.dumps(info, indent=4))
    return Path(root)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    return write_foreign(tmp_path_factory.mktemp("foreign") / "ds")


def train_args(data, run, *extra):
    return ["train", "--preset", "tiny", f"dataset.path={data}", f"output_dir={run}", "steps=2", "batch_size=2",
            *QUIET, *extra]


def test_foreign_dataset_trains_without_overrides_and_the_checkpoint_evaluates(foreign, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(train_args(foreign, run)) == 0
    err = capsys.readouterr().err
    assert "policy features from the dataset: cameras ['agentview'], state_dim 6, action_dim 7" in err
    warning = [line for line in err.splitlines() if "declares no" in line]
    assert len(warning) == 1, err  # once, on one line
    assert "declares no image orientation, gripper sign, action space" in warning[0]
    assert "dataset.conventions.gripper=<+1=close|+1=open>" in warning[0]
    assert f"contextvla dataset annotate {foreign} --image-orientation" in warning[0]

    cfg = ContextVLAPolicy.from_pretrained(run / "final").config
    assert cfg.cameras == ("agentview",) and (cfg.state_dim, cfg.action_dim) == (6, 7)
    assert (cfg.max_state_dim, cfg.max_action_dim) == (8, 8)  # the tiny preset's widths hold them
    assert cfg.conventions.fps == 20 and cfg.conventions.gripper is None

    # the checkpoint evaluates in an env of the same shape, given as module:callable (kwargs via --env-arg)
    out = tmp_path / "eval"
    assert main(["eval", "--env", "own_env:make_line_env", "--env-arg", "max_episode_steps=6",
                 "--policy", str(run / "final"), "--episodes", "2", "--seed", "3", "--videos", "1",
                 "--out", str(out), "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["task"] == "own_env:make_line_env" and results["seeds"] == [3, 4]
    assert results["env"]["cameras"] == ["agentview"] and results["mean_length"] == 6.0
    assert results["policy_info"]["cameras"] == ["agentview"]
    assert len(list(csv.DictReader(open(out / "episodes.csv")))) == 2
    assert (out / "videos" / "episode_000_seed3.mp4").is_file()


def test_explicit_camera_mismatch_shows_the_override(foreign, tmp_path, capsys):
    assert main(train_args(foreign, tmp_path / "run", "policy.cameras=[front,wrist]")) == 2
    err = capsys.readouterr().err
    assert "policy cameras 'front', 'wrist' are not in the dataset; dataset cameras: ['agentview']" in err
    assert "train with policy.cameras=[agentview]" in err


def test_dims_raise_the_max_widths_unless_weights_fix_them(tmp_path):
    wide = write_foreign(tmp_path / "wide", cameras=("left", "right"), state_dim=12, action_dim=10, episodes=1)
    meta = DatasetMeta(wide)
    cfg = load_config(preset="tiny", overrides=[f"dataset.path={wide}"])
    pc = cfg.policy_config(meta)
    assert pc.cameras == ("left", "right") and (pc.state_dim, pc.action_dim) == (12, 10)
    assert (pc.max_state_dim, pc.max_action_dim) == (12, 10)
    # explicit values win; an explicit dim above the preset's width raises it too (no dataset needed)
    pc = load_config(preset="tiny", overrides=["policy.state_dim=9", "policy.cameras=[right]"]).policy_config(meta)
    assert pc.cameras == ("right",) and (pc.state_dim, pc.max_state_dim, pc.max_action_dim) == (9, 9, 10)
    assert load_config(preset="tiny", overrides=["policy.action_dim=11"]).policy_config().max_action_dim == 11
    # where weights fix the width, a larger dim is an error naming what fixes it
    with pytest.raises(ValueError, match=r"observation.state has 12 dims \(the dataset\), more than max_state_dim=8 "
                                         r"fixed by init_from=ckpt"):
        policy_features(meta, ContextVLAConfig.from_preset("tiny"), {}, fixed_by="init_from=ckpt")
    # ... as a contextvla checkpoint directory does: cameras and dims follow the dataset, the widths stay
    ckpt = tmp_path / "ckpt"
    ContextVLAPolicy(ContextVLAConfig.from_preset("tiny"), load_backbone_weights=False).save_pretrained(ckpt)
    with pytest.raises(ConfigError, match=r"action has 10 dims \(the dataset\), more than max_action_dim=8 fixed by "
                                          f"init_from={ckpt}"):
        load_config(preset="tiny", overrides=[f"init_from={ckpt}", "policy.state_dim=4"]).policy_config(meta)
    narrow = DatasetMeta(write_foreign(tmp_path / "narrow", episodes=1))
    pc = load_config(preset="tiny", overrides=[f"init_from={ckpt}"]).policy_config(narrow)
    assert pc.cameras == ("agentview",) and (pc.state_dim, pc.action_dim, pc.max_state_dim) == (6, 7, 8)


def test_train_presets_leave_the_dataset_features_to_the_dataset():
    """A train preset's `policy` entries count as the user's (they are merged into `policy`), so no preset
    may set a feature field: those come from the policy preset (a default) or from the dataset."""
    from contextvla.data.features import FEATURE_FIELDS
    from contextvla.presets import TRAIN_PRESETS, preset_overrides

    for name in TRAIN_PRESETS:
        assert not set(preset_overrides(name).get("policy", {})) & set(FEATURE_FIELDS), name


def test_pi0_checkpoint_fixes_the_max_widths(tmp_path):
    from test_pretrained import write_pi0

    write_pi0(tmp_path / "pi0")
    wide = write_foreign(tmp_path / "wide", cameras=("front", "wrist"), state_dim=4, action_dim=10, episodes=1)
    cfg = load_config(preset="tiny", overrides=[f"dataset.path={wide}", f"output_dir={tmp_path / 'run'}",
                                                f"init_from=pi0:{tmp_path / 'pi0'}", *QUIET])
    with pytest.raises(TrainError, match=r"action has 10 dims \(the dataset\), more than max_action_dim=8 fixed by "
                                         r"init_from=pi0:.*reduce the action vector to at most 8 dims"):
        Trainer(cfg).setup()


def test_conventions_by_override_and_by_annotate(foreign, tmp_path, capsys):
    data = tmp_path / "ds"
    shutil.copytree(foreign, data)
    run = tmp_path / "run"

    def setup(*extra):
        cfg = load_config(preset="tiny", overrides=[f"dataset.path={data}", f"output_dir={run}", "overwrite=true",
                                                    *QUIET, *extra])
        return Trainer(cfg).setup()

    # a train-config override declares one: the warning names only the others, the checkpoint carries it
    trainer = setup("dataset.conventions.gripper=+1=close")
    (warning,) = [n for n in trainer.notices if "declares no" in n]
    assert "declares no image orientation, action space (" in warning and "gripper" not in warning
    assert trainer.policy_config.conventions.gripper == "+1=close"

    before = json.loads((data / "meta" / "info.json").read_text())
    assert main(["dataset", "annotate", str(data), "--image-orientation", "upright", "--gripper", "+1=close",
                 "--action-space", "ee_pos_abs"]) == 0
    after = json.loads((data / "meta" / "info.json").read_text())
    conv = {"image_orientation": "upright", "gripper": "+1=close", "action_space": "ee_pos_abs"}
    assert after.pop("contextvla") == {"conventions": conv} and after == before  # every other field kept
    assert list(json.loads((data / "meta" / "info.json").read_text()))[:-1] == list(before)  # and their order
    assert DatasetMeta(data).conventions == conv
    assert not list((data / "meta").glob("*.tmp"))

    trainer = setup()
    assert not [n for n in trainer.notices if "declares no" in n]
    c = trainer.policy_config.conventions
    assert (c.image_orientation, c.gripper, c.action_space, c.fps) == ("upright", "+1=close", "ee_pos_abs", 20)

    # contradicting what the dataset declares is an error, in a run and in annotate (unless --force)
    with pytest.raises(TrainError, match=r"gripper: .*declares '\+1=close', given '\+1=open'"):
        setup("dataset.conventions.gripper=+1=open")
    capsys.readouterr()
    assert main(["dataset", "annotate", str(data), "--gripper", "+1=open"]) == 2
    assert "declares '+1=close', given '+1=open'" in capsys.readouterr().err
    assert main(["dataset", "annotate", str(data), "--gripper", "+1=open", "--force"]) == 0
    assert DatasetMeta(data).conventions == dict(conv, gripper="+1=open")
    capsys.readouterr()
    assert main(["dataset", "info", str(data)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["cameras"] == {"agentview": [32, 32]} and info["shapes"] == {"observation.state": [6], "action": [7]}
    assert info["undeclared_conventions"] == []


def test_own_env_through_the_cli_with_comparison(tmp_path, capsys):
    """A wrapped built-in task with another camera name: same seeds, statistics, videos and comparison."""
    out = tmp_path / "cmp"
    assert main(["eval", "--env", "own_env:make_pick_place", "--policy", "expert", "--policy", "random",
                 "--episodes", "2", "--videos", "1", "--video-cameras", "agentview", "--out", str(out),
                 "--no-progress"]) == 0
    summaries = {s["policy"]: s for s in json.loads((out / "comparison.json").read_text())}
    assert summaries["expert"]["success"]["k"] == 2 and summaries["random"]["success"]["k"] == 0
    assert summaries["expert"]["seeds"] == summaries["random"]["seeds"] == [0, 1]
    assert "p vs first" in (out / "comparison.md").read_text() and (out / "comparison.png").is_file()
    results = json.loads((out / "expert" / "results.json").read_text())
    assert results["env"]["cameras"] == ["agentview"] and results["env"]["max_episode_steps"] == 160
    assert results["env"]["conventions"]["gripper"] == "+1=close"  # found through the wrapper
    assert (out / "expert" / "videos" / "episode_000_seed0.mp4").is_file()

    capsys.readouterr()
    assert main(["eval", "--env", "nowhere_module:make_env", "--policy", "random", "--out", str(tmp_path / "x")]) == 2
    assert "no module named 'nowhere_module'" in capsys.readouterr().err
    assert main(["eval", "--env", "own_env:make_nothing", "--policy", "random", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "has no attribute 'make_nothing'" in err and "make_pick_place" in err
    assert main(["eval", "--env", "own_env", "--policy", "random"]) == 2
    assert "expected package.module:callable" in capsys.readouterr().err


def test_generate_front_only_trains_and_evaluates_on_a_front_only_env(tmp_path, capsys):
    from contextvla.eval import evaluate
    from contextvla.eval.envs import cameras_for_policies
    from contextvla.sim.generate import read_summary

    data = tmp_path / "front"
    assert main(["generate", "--task", "pick-place", "--episodes", "1", "--out", str(data), "--cameras", "front",
                 "--workers", "1", "--image-size", "32", "--no-progress"]) == 0
    info = json.loads((data / "meta" / "info.json").read_text())
    assert [k for k, f in info["features"].items() if f["dtype"] == "video"] == ["observation.images.front"]
    assert sorted(p.name for p in (data / "videos").iterdir()) == ["observation.images.front"]
    assert read_summary(data)["cameras"] == ["front"]

    run = tmp_path / "run"  # no policy.* overrides: front only, state 4, action 4 from the dataset
    assert main(train_args(data, run, "steps=1", "policy.tokenizer=words")) == 0
    ckpt = str(run / "final")
    assert ContextVLAPolicy.from_pretrained(ckpt).config.cameras == ("front",)
    res = evaluate(ckpt, "pick-place", episodes=1, max_steps=3, env_kwargs={"image_size": 32}, progress=False)
    assert res.env_info["cameras"] == ["front"]  # the env rendered only what the policy reads
    assert cameras_for_policies("pick-place", None, [ckpt, "expert"]) == {"cameras": ("front",)}
    assert cameras_for_policies("pick-place", None, ["expert"]) == {}  # nothing to go by: both cameras
    assert cameras_for_policies("pick-place", None, [ckpt, "nn:data"]) == {}
    both = {"cameras": ["front", "wrist"]}
    assert cameras_for_policies("pick-place", both, [ckpt]) == both
    assert cameras_for_policies("own_env:make_pick_place", None, [ckpt]) == {}

    assert main(["generate", "--task", "pick-place", "--episodes", "1", "--out", str(tmp_path / "bad"),
                 "--cameras", "top", "--workers", "1", "--no-progress"]) == 2
    assert "unknown camera 'top'; available: front, wrist" in capsys.readouterr().err


def test_readme_own_env_example_runs(tmp_path, monkeypatch):
    """The "Evaluating in your own environment" Python example of docs/own-robot.md, as written there."""
    text = OWN_ROBOT_DOC.read_text()
    block = re.search(r"<!-- example: own-env -->\s*```python\n(.*?)```", text, re.S)
    assert block, f"{OWN_ROBOT_DOC} has no own-env example block"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__main__"}  # as `python my_env.py` runs it
    exec(compile(block.group(1), "docs/own-robot.md (own-env example)", "exec"), namespace)
    results = json.loads((tmp_path / "outputs" / "eval" / "reach" / "results.json").read_text())
    assert results["episodes"] == 5 and results["env"]["cameras"] == ["agentview"]
    assert (tmp_path / "outputs" / "eval" / "reach" / "episodes.csv").is_file()
