"""Scripted experts: success / partial-success detection, and the single-frame ambiguities are real."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from contextvla.sim import TASKS, make_env, make_expert

ALL_TASKS = sorted(TASKS)


def _run(env, policy, seed, options=None, stop=None):
    """Roll out ``policy(obs)``; returns (obs, action taken on it, expert phase, info after it) records.

    With ``stop(phase, records)``, the rollout ends before executing the first action for which
    it is true (that last record then carries the info from before it).
    """
    obs, info = env.reset(seed=seed, options=options)
    records = []
    for _ in range(env.max_episode_steps):
        action = policy(obs)
        phase = getattr(policy, "phase", "")
        if stop is not None and stop(phase, records):
            records.append((obs, action, phase, info))
            break
        next_obs, _, terminated, truncated, info = env.step(action)
        records.append((obs, action, phase, info))
        obs = next_obs
        if terminated or truncated:
            break
    return records


def _mad(a: dict, b: dict, cam: str) -> float:
    key = f"observation.images.{cam}"
    return float(np.abs(a[key].astype(np.int16) - b[key].astype(np.int16)).mean())


@pytest.mark.parametrize("name", ALL_TASKS)
def test_expert_succeeds_and_do_nothing_fails(name):
    env = make_env(name, cameras=())  # no rendering: physics and checks only
    expert = make_expert(env)
    for seed in range(5):
        records = _run(env, expert, seed)
        assert records[-1][3]["success"], f"{name}: expert failed on seed {seed}"
        assert records[-1][3]["partial_success"]
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        hold = np.array([*obs["observation.state"][:3], -1.0], dtype=np.float32)
        records = _run(env, lambda o: hold, seed)
        assert not records[-1][3]["success"] and not records[-1][3]["partial_success"]
    env.close()


# (task, phase in which partial_success must first become true, phase for success)
MOMENTS = [
    ("pick-place", "lift_a", "release_b"),
    ("pnp-twice", "release_b", "release_a"),
    ("cover-stack", "release_near", "release_far"),
    ("clench", "opening", "opening"),
    ("cue-place", "lift_cube", "release_pad_2"),  # seed 3's cue is pad 2
]


@pytest.mark.parametrize("name,partial_phase,success_phase", MOMENTS)
def test_partial_success_set_at_the_right_moment(name, partial_phase, success_phase):
    env = make_env(name, cameras=())
    expert = make_expert(env)
    records = _run(env, expert, seed=3)
    first_partial = next(i for i, r in enumerate(records) if r[3]["partial_success"])
    first_success = next(i for i, r in enumerate(records) if r[3]["success"])
    assert records[first_partial][2] == partial_phase
    assert records[first_success][2] == success_phase
    assert first_partial < first_success
    # cumulative: once set, never unset
    assert all(r[3]["partial_success"] for r in records[first_partial:])
    assert all(r[3]["success"] for r in records[first_success:])
    if name == "clench":
        assert records[first_partial][3]["cycles"] == 1 and records[first_success][3]["cycles"] == 5
    env.close()


def test_pnp_twice_start_and_end_frames_are_ambiguous():
    """'Cube on A, gripper hovering above it': expert descends at the start, holds at the end."""
    env = make_env("pnp-twice")
    expert = make_expert(env)
    start = _run(env, expert, seed=0, stop=lambda phase, _: phase == "descend_a")[-1]
    obs_s, act_s = start[0], start[1]
    cube_xy = env.task_params["cube_xy"]
    # another episode whose (randomised) final drop point equals this episode's start offset
    end = _run(env, expert, seed=1, options={"drop_a": cube_xy})
    obs_e, act_e, phase_e = end[-1][0], end[-1][1], end[-1][2]
    assert phase_e == "hold" and end[-1][3]["success"]
    for cam in ("front", "wrist"):
        assert _mad(obs_s, obs_e, cam) < 0.5, cam  # near-identical frames (mean |diff| < 0.5 / 255)
    np.testing.assert_allclose(obs_s["observation.state"], obs_e["observation.state"], atol=1e-3)
    # ... but the expert's actions differ: descend vs stay
    ee_z = obs_s["observation.state"][2]
    assert act_s[2] < ee_z - 0.005
    assert abs(act_e[2] - obs_e["observation.state"][2]) < 1e-3
    env.close()


def test_pnp_twice_transport_direction_is_ambiguous():
    """Mid-way between the plates with the cube: +x on the way to B, -x on the way back."""
    env = make_env("pnp-twice")
    expert = make_expert(env)
    # all y offsets zero, so both transports follow the same line
    records = _run(env, expert, seed=2,
                   options={"cube_xy": [-0.13, 0.0], "drop_b": [0.13, 0.0], "drop_a": [-0.13, 0.0]})
    to_b = [r for r in records if r[2] == "carry_to_b"]
    to_a = [r for r in records if r[2] == "carry_to_a"]
    x = lambda r: float(r[0]["observation.state"][0])  # noqa: E731
    r_b, r_a = min(((p, q) for p in to_b for q in to_a), key=lambda pq: abs(x(pq[0]) - x(pq[1])) + abs(x(pq[0])))
    assert abs(x(r_b)) < 0.01 and abs(x(r_a)) < 0.01
    for cam in ("front", "wrist"):
        assert _mad(r_b[0], r_a[0], cam) < 1.5, cam
    np.testing.assert_allclose(r_b[0]["observation.state"], r_a[0]["observation.state"], atol=0.005)
    assert r_b[1][0] > x(r_b) + 0.005 and r_a[1][0] < x(r_a) - 0.005
    env.close()


def test_cover_stack_covering_cup_is_ambiguous():
    """After covering, 'gripper above a cup' means: leave (it hides the cube) or descend (it's free)."""
    env = make_env("cover-stack")
    expert = make_expert(env)
    left = _run(env, expert, seed=0, stop=lambda phase, _: phase == "approach_far")[-1]
    cover_xy = env.body_pos("cup_0")[:2]
    free_xy = env.body_pos("cup_1")[:2]
    # a second episode with the roles of the two sites swapped: the cube (and so the covering
    # cup) where the free cup was, and the free cup where the covering cup stood
    theta = np.arctan2(*(cover_xy - free_xy)[::-1])
    near = free_xy + 0.11 * np.array([np.cos(theta + np.pi / 2), np.sin(theta + np.pi / 2)])
    options = {"cube_xy": free_xy, "far_cup_xy": cover_xy, "near_cup_xy": near}
    arrive = _run(env, expert, seed=1, options=options, stop=lambda phase, _: phase == "descend_far")[-1]
    for cam in ("front", "wrist"):
        assert _mad(left[0], arrive[0], cam) < 1.0, cam
    np.testing.assert_allclose(left[0]["observation.state"], arrive[0]["observation.state"], atol=0.003)
    s = left[0]["observation.state"]
    assert np.linalg.norm(left[1][:2] - s[:2]) > 0.005 and abs(left[1][2] - s[2]) < 1e-3  # moves away
    assert np.linalg.norm(arrive[1][:2] - s[:2]) < 1e-3 and arrive[1][2] < s[2] - 0.005  # descends
    env.close()


def test_clench_half_open_is_ambiguous():
    env = make_env("clench")
    expert = make_expert(env)
    # same arm pose, different (random) start openings -> different phases of the cycle
    pose = {"gripper_start": [0.02, 0.01, 0.1]}
    records = [r for seed in range(4) for r in _run(env, expert, seed=seed, options=pose)[:40]]
    half = 0.055  # half of the 0.11 m maximum opening
    closing = [r for r in records if r[2] == "closing"]
    opening = [r for r in records if r[2] == "opening"]
    op = lambda r: float(r[0]["observation.state"][3])  # noqa: E731
    rc, ro = min(((p, q) for p in closing for q in opening),
                 key=lambda pq: abs(op(pq[0]) - op(pq[1])) + abs(op(pq[0]) - half))
    assert abs(op(rc) - op(ro)) < 0.002 and abs(op(rc) - half) < 0.01
    for cam in ("front", "wrist"):
        assert _mad(rc[0], ro[0], cam) < 1.0, cam
    assert rc[1][3] - ro[1][3] > 0.3  # +1 = close: the closing command is clearly larger
    env.close()


def test_clench_counts_cycles_only_while_the_arm_stays_put():
    import numpy as np

    from contextvla.sim import make_env

    env = make_env("clench")
    results = {}
    for name in ("cycle_in_place", "random"):
        env.reset(seed=3)
        for t in range(env.max_episode_steps):
            if name == "random":
                a = env.action_space.sample()
            else:
                a = np.array([*env.ee_pos, 1.0 if (t // 8) % 2 == 0 else -1.0], np.float32)
            _, _, _, _, info = env.step(a)
        results[name] = info
    assert results["cycle_in_place"]["success"] and not results["cycle_in_place"]["arm_moved"]
    assert results["random"]["arm_moved"] and not results["random"]["success"]
    env.close()


def test_cue_place_is_ambiguous_once_the_light_is_out():
    """After the lift, the three cue values give the same frames and state, and three directions."""
    env = make_env("cue-place")
    expert = make_expert(env)
    layout = {"cube_xy": [0.01, -0.08], "gripper_start": [0.1, -0.05, 0.12], "drop_xy": None}
    firsts, lits = [], []
    for cue in range(3):
        opts = {**layout, "cue": cue, "drop_xy": [(-0.15, 0.0, 0.15)[cue], 0.08]}
        rec = _run(env, expert, seed=0, options=opts, stop=lambda phase, _: phase.startswith("carry"))
        firsts.append(rec[-1])
        lits.append(next(r for r in rec if r[2] == "grasp_cube"))
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        for cam in ("front", "wrist"):
            assert _mad(firsts[a][0], firsts[b][0], cam) < 0.5, (a, b, cam)  # light out: the same frame
        np.testing.assert_allclose(firsts[a][0]["observation.state"], firsts[b][0]["observation.state"], atol=1e-3)
        assert _mad(lits[a][0], lits[b][0], "front") > 0.3  # while grasping, the lit pad differs
    xs = [r[1][0] for r in firsts]
    assert xs[0] < xs[1] - 0.002 and xs[2] > xs[1] + 0.002  # towards the left, the middle, the right pad
    assert not firsts[0][3]["cue_lit"] and lits[0][3]["cue_lit"]
    env.close()
