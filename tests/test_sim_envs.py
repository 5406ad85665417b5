"""Built-in MuJoCo tasks: API / contract, image orientation and size, determinism per seed."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from contextvla.sim import TASKS, make_env, make_expert

ALL_TASKS = sorted(TASKS)


@pytest.fixture(scope="module")
def envs():
    made = {name: make_env(name) for name in ALL_TASKS}
    yield made
    for env in made.values():
        env.close()


def _same_obs(a: dict, b: dict) -> bool:
    return all(
        np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k] for k in a
    ) and set(a) == set(b)


@pytest.mark.parametrize("name", ALL_TASKS)
def test_contract(envs, name):
    env = envs[name]
    obs, info = env.reset(seed=0)
    assert env.cameras == ("front", "wrist")
    assert env.fps == 20.0 and env.max_episode_steps > 0 and env.task_description
    assert env.conventions["gripper"] == "+1=close" and env.conventions["image_orientation"] == "upright"
    assert env.conventions["action_space"] == "ee_pos_abs" and env.conventions["fps"] == 20
    for cam in env.cameras:
        img = obs[f"observation.images.{cam}"]
        assert img.dtype == np.uint8 and img.shape == (64, 64, 3)
        assert img.std() > 5  # something was rendered
    assert obs["observation.state"].dtype == np.float32 and obs["observation.state"].shape == (4,)
    assert obs["task"] == env.task_description
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (4,)
    assert info["success"] is False and info["partial_success"] is False
    obs2, reward, terminated, truncated, info2 = env.step(env.action_space.sample())
    assert set(obs2) == set(obs) and {"success", "partial_success"} <= set(info2)
    assert isinstance(reward, float) and terminated is False and truncated is False
    with pytest.raises(ValueError):
        env.step(np.zeros(3))


def test_image_size_configurable_and_truncation():
    env = make_env("clench", image_size=(48, 80), max_episode_steps=3, cameras=("wrist",))
    obs, _ = env.reset(seed=0)
    assert obs["observation.images.wrist"].shape == (48, 80, 3)
    assert "observation.images.front" not in obs
    truncs = [env.step(np.array([0, 0, 0.1, -1.0]))[3] for _ in range(3)]
    assert truncs == [False, False, True]
    env.close()


def test_images_are_upright(envs):
    """Lifting the cube moves it up in the front image (row 0 = top of the scene)."""
    env = envs["pick-place"]
    env.reset(seed=0)

    def green_row(z):
        env.set_free_pose("cube", (0.0, 0.0, z))
        env.set_gripper((0.2, 0.15, 0.25))
        import mujoco

        mujoco.mj_forward(env.model, env.data)
        img = env.render_camera("front").astype(int)
        mask = (img[..., 1] > 150) & (img[..., 0] < 120) & (img[..., 2] < 150)
        assert mask.sum() > 3
        return np.nonzero(mask)[0].mean()

    assert green_row(0.20) < green_row(0.03) - 5


@pytest.mark.parametrize("name", ALL_TASKS)
def test_determinism_per_seed(envs, name):
    env = envs[name]
    other = make_env(name)  # a second instance must agree too
    expert, other_expert = make_expert(env), make_expert(other)
    obs_a, _ = env.reset(seed=7)
    obs_b, _ = other.reset(seed=7)
    assert _same_obs(obs_a, obs_b)
    for _ in range(30):
        act_a, act_b = expert.act(obs_a), other_expert.act(obs_b)
        np.testing.assert_array_equal(act_a, act_b)
        obs_a, *_ = env.step(act_a)
        obs_b, *_ = other.step(act_b)
        assert _same_obs(obs_a, obs_b)
    # resetting the same env again with the same seed reproduces the start exactly
    again, _ = env.reset(seed=7)
    first, _ = other.reset(seed=7)
    assert _same_obs(again, first)
    # a different seed gives a different episode
    diff, _ = other.reset(seed=8)
    assert not np.array_equal(diff["observation.state"], first["observation.state"])
    assert not np.array_equal(diff["observation.images.front"], first["observation.images.front"])
    other.close()


def test_reset_options_override(envs):
    env = envs["pnp-twice"]
    _, _ = env.reset(seed=0, options={"cube_xy": [-0.14, 0.01], "drop_a": [-0.12, -0.01]})
    np.testing.assert_allclose(env.body_pos("cube")[:2], [-0.14, 0.01], atol=1e-3)
    np.testing.assert_allclose(env.task_params["drop_a"], [-0.12, -0.01])


def test_unknown_task():
    with pytest.raises(KeyError):
        make_env("no-such-task")
