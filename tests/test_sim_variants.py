"""Task variants (colours, camera, light, instruction) and multi-task datasets of the built-in tasks."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from contextvla.data import LeRobotDataset
from contextvla.sim import TASKS, make_env, make_expert
from contextvla.sim.generate import generate_dataset, parse_tasks, read_summary, task_episode_seed
from contextvla.sim.variants import COLOR_GROUPS, PARAPHRASES, jitter_rgb

ALL_TASKS = list(TASKS)


def _rollout(env, seed):
    """The expert's actions and the final info of one episode."""
    expert = make_expert(env)
    obs, _ = env.reset(seed=seed)
    actions = []
    for _ in range(env.max_episode_steps):
        actions.append(expert.act(obs))
        obs, _, _, truncated, info = env.step(actions[-1])
        if truncated:
            break
    return np.stack(actions), info


@pytest.mark.parametrize("name", ALL_TASKS)
def test_same_layout_and_expert_with_and_without_variants(name):
    plain, varied = make_env(name, cameras=()), make_env(name, cameras=(), variants=True)
    for seed in (0, 7):
        obs_p, info_p = plain.reset(seed=seed)
        obs_v, info_v = varied.reset(seed=seed)
        assert set(plain.task_params) == set(varied.task_params)
        for key, value in plain.task_params.items():
            np.testing.assert_array_equal(np.asarray(varied.task_params[key]), np.asarray(value), err_msg=key)
        np.testing.assert_array_equal(varied.data.qpos, plain.data.qpos)
        np.testing.assert_array_equal(obs_v["observation.state"], obs_p["observation.state"])
        assert "variant" in info_v and "variant" not in info_p
        assert obs_p["task"] == plain.task_description and plain.variant == {}
    # the expert reads ground truth only: the same actions over a whole episode, and it succeeds
    actions_p, info_p = _rollout(plain, 3)
    actions_v, info_v = _rollout(varied, 3)
    np.testing.assert_array_equal(actions_v, actions_p)
    assert info_v["success"] and info_p["success"]
    plain.close(), varied.close()


@pytest.mark.parametrize("name", ALL_TASKS)
def test_experts_succeed_with_variants(name):
    env = make_env(name, cameras=(), variants=True)
    for seed in (11, 12):
        _, info = _rollout(env, seed)
        assert info["success"], f"{name}: expert failed with variants on seed {seed}"
    env.close()


def test_variants_are_deterministic_per_seed_and_differ_between_seeds():
    env = make_env("pick-place", image_size=32, variants=True)
    other = make_env("pick-place", image_size=32, variants=True)
    obs0, _ = env.reset(seed=0)
    v0 = json.loads(json.dumps(env.variant))  # JSON-able
    obs1, _ = env.reset(seed=1)
    v1 = env.variant
    assert v0 != v1 and v0["camera"] != v1["camera"] and v0["colors"] != v1["colors"]
    assert not np.array_equal(obs0["observation.images.front"], obs1["observation.images.front"])
    again, _ = other.reset(seed=0)  # another env, same seed: the same variant and the same images
    assert other.variant == v0
    for key in ("observation.images.front", "observation.images.wrist"):
        np.testing.assert_array_equal(again[key], obs0[key])
    env.reset()  # unseeded: the stream goes on
    assert env.variant["seed"] is None and env.variant != v1
    # every reset starts from the canonical model: re-applying seed 0 after others gives the same model
    env.reset(seed=0)
    np.testing.assert_array_equal(env.model.geom_rgba, other.model.geom_rgba)
    np.testing.assert_array_equal(env.model.cam_quat, other.model.cam_quat)
    env.close(), other.close()


def test_variants_change_only_what_they_should():
    plain, varied = make_env("cover-stack", image_size=32), make_env("cover-stack", image_size=32, variants=True)
    plain.reset(seed=4), varied.reset(seed=4)
    m, ref = varied.model, plain.model
    front, wrist = m.cam("front").id, m.cam("wrist").id
    shift = m.cam_pos[front] - ref.cam_pos[front]
    assert 0 < np.abs(shift).max() <= 0.02
    cos = abs(float(np.dot(m.cam_quat[front], ref.cam_quat[front])))
    angle = np.degrees(2 * np.arccos(min(1.0, cos)))
    assert 0 < angle <= 3.0 * np.sqrt(3) + 1e-6
    np.testing.assert_array_equal(m.cam_pos[wrist], ref.cam_pos[wrist])  # the wrist camera stays on the hand
    np.testing.assert_array_equal(m.cam_quat[wrist], ref.cam_quat[wrist])
    assert not np.array_equal(m.geom_rgba, ref.geom_rgba)
    np.testing.assert_array_equal(m.geom_rgba[:, 3], ref.geom_rgba[:, 3])  # opacity untouched
    assert 0.85 <= m.light_diffuse[0, 0] / ref.light_diffuse[0, 0] <= 1.15
    assert varied.describe() == {"variants": True} and plain.describe() == {}
    plain.close(), varied.close()


def test_cover_stack_cups_stay_identical():
    env = make_env("cover-stack", cameras=(), variants=True)
    cup_geoms = [sorted(env.geoms_of(c)) for c in env.cups]
    canonical = env.model.geom_rgba[cup_geoms[0][0]].copy()
    colours = set()
    for seed in range(6):
        env.reset(seed=seed)
        rgba = env.model.geom_rgba[cup_geoms[0] + cup_geoms[1]]
        assert np.all(rgba == rgba[0]), f"seed {seed}: the cups differ"
        colours.add(tuple(rgba[0]))
    assert len(colours) == 6 and tuple(canonical) not in colours
    env.close()


def test_colour_identity_is_kept_at_the_extremes():
    """Every corner of the jitter ranges keeps red red, blue blue, the cube green and the cups yellow."""
    from contextvla.sim.scene import RGBA

    def corners(group):
        _, dh, s, v = COLOR_GROUPS[group]
        return [(h, a, b) for h in (-dh, dh) for a in s for b in v]

    for group, base, check in (
        ("plate_a", RGBA["plate_a"], lambda r, g, b: r > 0.5 and r > 1.8 * g and r > 2 * b),
        ("plate_b", RGBA["plate_b"], lambda r, g, b: b > 0.5 and b > 1.4 * g and b > 2 * r),
        ("cube", RGBA["cube"], lambda r, g, b: g > 0.45 and g > 1.5 * r and g > 1.5 * b),
        ("cups", RGBA["cup"], lambda r, g, b: r > 0.6 and g > 0.5 and b < 0.5 * g),
    ):
        for corner in corners(group):
            rgb = jitter_rgb(base, *corner)
            assert check(*rgb), f"{group} at {corner}: {rgb}"


def test_paraphrases():
    for name, cls in TASKS.items():
        table = PARAPHRASES[name]
        assert len(table) >= 4 and len(set(table)) == len(table) and table[0] == cls.task_description
    env = make_env("clench", cameras=(), variants=True)
    seen = set()
    for seed in range(40):
        obs, info = env.reset(seed=seed)
        assert obs["task"] == env.variant["instruction"] == PARAPHRASES["clench"][info["variant"]["instruction"]]
        seen.add(obs["task"])
    assert env.step(np.array([0, 0, 0.1, -1.0]))[0]["task"] == obs["task"]  # the episode's instruction
    assert seen == set(PARAPHRASES["clench"])
    env.close()


def test_parse_tasks():
    assert parse_tasks("all") == ALL_TASKS
    assert parse_tasks("clench, pick_place") == ["clench", "pick-place"]
    assert parse_tasks(["cover-stack"]) == ["cover-stack"]
    with pytest.raises(ValueError, match="unknown task 'stack'; valid: pnp-twice, cover-stack, clench, pick-place"):
        parse_tasks("clench,stack")
    with pytest.raises(ValueError, match="named twice"):
        parse_tasks("clench,clench")


STEPS = 190  # every expert succeeds by step ~181 (cover-stack); keeps the test short


def _columns(root, key):
    table = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0], columns=[key, "index"])
    values = np.stack(table.column(key).to_numpy(zero_copy_only=False))
    return values[np.argsort(table.column("index").to_numpy())]


@pytest.fixture(scope="module")
def mixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("mix") / "one_worker"
    return generate_dataset("all", episodes=2, out=root, workers=1, seed=3, image_size=32, cameras=("front",),
                            max_episode_steps=STEPS, progress=False, variants=True)


def test_mixture_dataset(mixture):
    s = read_summary(mixture)
    assert s["tasks"] == ALL_TASKS and s["task"] == ",".join(ALL_TASKS) and s["variants"] is True
    assert s["episodes"] == 2 * len(ALL_TASKS) and s["episodes_per_task"] == {t: 2 for t in ALL_TASKS}
    assert s["generation_seed"] == 3 and s["max_episode_steps"] == STEPS
    for t in ALL_TASKS:
        per = s["per_task"][t]
        assert per["episodes"] == 2 and len(per["episode_seeds"]) == 2
        assert set(per["episode_seeds"] + per["failed_seeds"]) <= {task_episode_seed(3, t, k) for k in range(12)}
    # interleaved: candidate k of every task in round k; a failed candidate is simply skipped
    kept = {t: s["per_task"][t]["episode_seeds"] for t in ALL_TASKS}
    expected = [(t, task_episode_seed(3, t, k)) for k in range(12) for t in ALL_TASKS
                if task_episode_seed(3, t, k) in kept[t]]
    assert list(zip(s["episode_tasks"], s["episode_seeds"])) == expected
    ds = LeRobotDataset(mixture)
    assert ds.meta.num_episodes == 2 * len(ALL_TASKS) and len(ds) == 2 * len(ALL_TASKS) * STEPS
    # every episode's task string is its instruction: a paraphrase of its own task
    for ep, (name, seed) in enumerate(zip(s["episode_tasks"], s["episode_seeds"])):
        start, _ = ds.episode_bounds(ep)
        env = make_env(name, cameras=(), variants=True, max_episode_steps=STEPS)
        obs, _ = env.reset(seed=seed)
        assert ds[start]["task"] == obs["task"] and obs["task"] in PARAPHRASES[name]
    assert len(set(ds.meta.tasks)) > 4  # paraphrases: more instructions than tasks


def test_mixture_is_identical_with_two_workers(mixture, tmp_path):
    parallel = generate_dataset("all", episodes=2, out=tmp_path / "two", workers=2, seed=3, image_size=32,
                                cameras=("front",), max_episode_steps=STEPS, progress=False, variants=True)
    for key in ("action", "observation.state", "task_index"):
        np.testing.assert_array_equal(_columns(parallel, key), _columns(mixture, key))
    a, b = read_summary(parallel), read_summary(mixture)
    for key in ("episode_seeds", "episode_tasks", "per_task"):
        assert a[key] == b[key]
    assert LeRobotDataset(parallel).meta.tasks == LeRobotDataset(mixture).meta.tasks


def test_cli_all_tasks_and_bad_task(tmp_path, capsys):
    from contextvla.cli import main

    out = tmp_path / "cli"
    rc = main(["generate", "--task", "all", "--episodes", "1", "--out", str(out), "--workers", "1",
               "--image-size", "32", "--cameras", "front", "--max-episode-steps", str(STEPS), "--variants",
               "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "wrote 5 episodes (pnp-twice 1, cover-stack 1, clench 1, pick-place 1, cue-place 1)" in printed
    assert "variants" in printed
    assert read_summary(out)["variants"] is True
    assert main(["generate", "--task", "clench,stack", "--episodes", "1", "--out", str(tmp_path / "bad"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "unknown task 'stack'; valid: pnp-twice, cover-stack, clench, pick-place, cue-place, or 'all'" in err


def test_mixture_reads_as_multi_frame_windows_and_trains(mixture, tmp_path):
    from contextvla.cli import main
    from contextvla.data import MultiFrameDataset

    s = read_summary(mixture)
    ds = MultiFrameDataset(mixture, num_frames=4, frame_stride=2, action_horizon=10)
    for ep in (0, 3, 7):  # windows of differently long tasks stay inside their episode
        start, end = ds.base.episode_bounds(ep)
        for row, pad in ((start, [True, True, True, False]), (end - 1, [False] * 4)):
            item = ds[row]
            assert int(item["episode_index"]) == ep and item["task"] in PARAPHRASES[s["episode_tasks"][ep]]
            assert item["observation.images.front"].shape == (4, 3, 32, 32)
            assert item["observation.images.front_is_pad"].tolist() == pad
        assert ds[end - 1]["action_is_pad"].tolist() == [False] + [True] * 9
    # the tiny preset's byte prompts hold 48 tokens: the longest instruction needs 91 (89 bytes + bos + newline)
    assert main(["train", "--preset", "tiny", f"dataset.path={mixture}", "steps=2", "batch_size=2",
                 f"output_dir={tmp_path / 'run'}", "policy.max_text_len=96", "logging.progress_bar=false"]) == 0
    assert (tmp_path / "run" / "final").is_dir()


def test_eval_on_variants(tmp_path, capsys):
    from contextvla.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--task", "clench", "--policy", "expert", "--env-arg", "variants=true", "--episodes", "2",
                 "--videos", "0", "--out", str(out), "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["env"]["variants"] is True and results["success"]["k"] == 2
