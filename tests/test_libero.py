"""The LIBERO adapter, for real: one libero_spatial env, a few steps, orientation vs the raw render.

~30 s on 2 CPU cores (env creation 6-18 s, each reset ~6 s incl. the settle steps).
"""

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.libero]


@pytest.fixture(scope="module")
def env():
    pytest.importorskip("libero")
    from contextvla.sim.libero import make_libero_env

    e = make_libero_env("libero_spatial:0", image_size=96)
    yield e
    e.close()


def test_names_and_suites():
    from contextvla.sim.libero import SUITE_MAX_STEPS, parse_name

    assert parse_name("libero_10:7") == ("libero_10", 7)
    assert parse_name("libero_goal") == ("libero_goal", 0)
    with pytest.raises(ValueError):
        parse_name("libero_goal:x")
    assert SUITE_MAX_STEPS == {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}


def test_libero_spatial_adapter(env):
    import mujoco

    from contextvla.eval import RandomPolicy, evaluate

    assert env.cameras == ("front", "wrist") and env.fps == 20.0 and env.max_episode_steps == 220
    assert env.action_space.shape == (7,)
    assert env.conventions["gripper"] == "+1=close" and env.conventions["image_orientation"] == "upright"
    # a policy trained on LeRobot's LIBERO data (info.json: 10 fps, configs/pi0_libero.yaml) passes the check
    from contextvla.eval.checks import check_conventions

    check_conventions(env.conventions, {"fps": 10, "gripper": "+1=close", "action_space": "ee_delta_osc"})
    assert env.init_states.shape[0] == 50
    assert "black bowl" in env.task_description

    obs, info = env.reset(seed=52)  # 52 % 50 -> initial state 2
    assert info == {"success": False, "partial_success": False, "step": 0, "init_state": 2}
    # the 10 settle steps ran inside reset: robosuite counted them, our episode clock did not
    assert env.inner.timestep == 10 and env.t == 0
    for cam in ("front", "wrist"):
        img = obs[f"observation.images.{cam}"]
        assert img.dtype == np.uint8 and img.shape == (96, 96, 3)
    state = obs["observation.state"]
    assert state.dtype == np.float32 and state.shape == (8,)
    np.testing.assert_allclose(state[:3], env.raw_obs["robot0_eef_pos"], rtol=1e-6)
    np.testing.assert_allclose(state[6:], env.raw_obs["robot0_gripper_qpos"], rtol=1e-6)
    assert obs["task"] == env.task_description

    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert env.inner.timestep == 13 and env.t == 3 and not truncated and info["step"] == 3
    with pytest.raises(ValueError, match="7 values"):
        env.step(np.zeros(4))

    # images = robosuite's raw (OpenGL, bottom-up) images rotated by 180 degrees
    for cam, raw_name in (("front", "agentview"), ("wrist", "robot0_eye_in_hand")):
        np.testing.assert_array_equal(obs[f"observation.images.{cam}"], np.rot90(env.raw_obs[f"{raw_name}_image"], 2))
    # ... and against an independent raw render of the current state
    raw = env.sim.render(camera_name="agentview", height=96, width=96)
    forced = env._observation(env.inner._get_observations(force_update=True))
    np.testing.assert_array_equal(forced["observation.images.front"], np.rot90(raw, 2))
    assert not np.array_equal(forced["observation.images.front"], raw)

    # upright: the gripper (above the table, seen from the front) is in the top part of the adapter's
    # image, where the camera model projects it (a raw render has it in the bottom part)
    m, d = env.sim.model._model, env.sim.data._data
    seg = env.sim.render(camera_name="agentview", height=96, width=96, segmentation=True)
    grip = [i for i in range(m.ngeom) if "gripper0" in (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "")]
    mask = (seg[..., 0] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 1], grip)
    rows = np.nonzero(np.rot90(mask, 2))[0]
    cam = m.camera("agentview").id
    v = d.cam_xmat[cam].reshape(3, 3).T @ (d.site_xpos[m.site("gripper0_grip_site").id] - d.cam_xpos[cam])
    f = 0.5 * 96 / np.tan(np.deg2rad(m.cam_fovy[cam]) / 2)
    projected_row = 48 - f * v[1] / -v[2]
    assert rows.size > 50 and rows.mean() < 48 and projected_row < 48
    assert abs(rows.mean() - projected_row) < 15

    # the harness drives it unchanged (fresh reset with init state 0, a few random steps)
    res = evaluate(RandomPolicy(env.action_space), env, episodes=1, seed=0, max_steps=4, progress=False)
    ep = res.episodes[0]
    assert ep.length == 4 and ep.policy_calls == 4 and not ep.success
    assert res.env_info["conventions"]["action_space"] == "ee_delta_osc" and res.env_info["suite"] == "libero_spatial"


def test_harness_dispatches_libero_names():
    from contextvla.eval import make_env

    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        make_env("libero_nonexistent")
