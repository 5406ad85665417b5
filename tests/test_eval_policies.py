import numpy as np
import pytest
import torch
from gymnasium import spaces

from contextvla.eval import ExpertPolicy, LastFrameNearestNeighbour, RandomPolicy, evaluate, load_policy
from test_eval_fakes import CONVENTIONS, GreedyPolicy, LineEnv


def test_random_policy_bounds_and_seed():
    space = spaces.Box(np.array([-1, 0, 5], np.float32), np.array([1, 0.5, np.inf], np.float32))
    p = RandomPolicy(space, seed=0)
    a = torch.cat([p.select_action({}) for _ in range(200)])
    assert a.shape == (200, 3)
    assert (a[:, 0] >= -1).all() and (a[:, 0] <= 1).all() and (a[:, 1] >= 0).all() and (a[:, 1] <= 0.5).all()
    assert torch.equal(RandomPolicy(space, seed=3).select_action({}), RandomPolicy(space, seed=3).select_action({}))


def _write_dataset(root, episodes=3, steps=12):
    from contextvla.data.writer import LeRobotWriter

    env = LineEnv(max_episode_steps=steps)
    features = {
        "observation.images.front": {"dtype": "video", "shape": [16, 16, 3]},
        "observation.state": {"dtype": "float32", "shape": [4]},
        "action": {"dtype": "float32", "shape": [3]},
    }
    expert = GreedyPolicy()
    w = LeRobotWriter(root, fps=20, features=features, robot_type="line", conventions=CONVENTIONS)
    for ep in range(episodes):
        obs, _ = env.reset(seed=100 + ep)
        frames, states, actions = [], [], []
        for _ in range(steps):
            a = expert.select_action({"observation.state": torch.from_numpy(obs["observation.state"])[None]})[0]
            a[1] = len(actions)  # tag each action with its frame index
            frames.append(obs["observation.images.front"])
            states.append(obs["observation.state"])
            actions.append(a.numpy())
            obs, *_ = env.step(a.numpy())
        w.add_episode({"observation.images.front": np.stack(frames), "observation.state": np.stack(states),
                       "action": np.stack(actions)}, task=env.task_description)
    w.finalize()
    return root


def test_nearest_neighbour_replays_the_matched_chunk(tmp_path):
    pytest.importorskip("av")
    root = _write_dataset(tmp_path / "ds")
    nn = LastFrameNearestNeighbour.from_dataset(root, chunk=5, n_action_steps=3)
    assert nn.keys.shape[0] == 36 and nn.chunks.shape == (36, 5, 3) and nn.camera == "front"
    assert nn.conventions["gripper"] == "+1=close"
    # the chunk of frame t is a[t : t + 5], padded with the episode's last action
    assert nn.chunks[0, :, 1].tolist() == [0, 1, 2, 3, 4]
    assert nn.chunks[11, :, 1].tolist() == [11, 11, 11, 11, 11]

    from contextvla.data.reader import LeRobotDataset

    ds = LeRobotDataset(root, keys=["observation.images.front", "observation.state"])
    item = ds[12 + 4]  # episode 1, frame 4
    obs = {"observation.images.front": item["observation.images.front"][None],
           "observation.state": item["observation.state"][None], "task": ["x"]}
    nn.reset()
    got = [nn.select_action(obs)[0, 1].item() for _ in range(3)]
    assert nn.last_match == 16 and got == [4, 5, 6]
    nn.select_action(obs)  # the queue ran out: it looks again
    assert nn.last_match == 16

    # and it runs through the harness, with the dataset's conventions checked
    res = evaluate(f"nn:{root}", LineEnv(max_episode_steps=12), episodes=2, progress=False)
    assert res.policy.startswith("nn-last-frame") and len(res.episodes) == 2
    assert len(res.replan_latencies_ms) == 2 * 12 // 5 + 2
    # options reach from_dataset (the CLI's --policy-arg)
    res = evaluate(f"nn:{root}", LineEnv(max_episode_steps=12), episodes=1, progress=False,
                   policy_kwargs={"use_state": False, "chunk": 4, "n_action_steps": 2})
    assert len(res.replan_latencies_ms) == 6 and res.policy_info["use_state"] is False


def test_expert_on_a_builtin_task():
    sim = pytest.importorskip("contextvla.sim")
    env = sim.make_env("pick-place")
    policy, name = load_policy("expert", env=env)
    assert name == "expert" and isinstance(policy, ExpertPolicy)
    assert policy.conventions["action_space"] == env.conventions["action_space"]
    res = evaluate(policy, env, episodes=1, seed=0, progress=False)
    assert res.episodes[0].success
    env.close()


def test_expert_refuses_libero():
    class FakeLibero:
        name = "libero_spatial:0"

    with pytest.raises(ValueError, match="LIBERO"):
        ExpertPolicy(FakeLibero())


def test_load_policy_specs(tmp_path):
    env = LineEnv()
    p, name = load_policy("random", env=env)
    assert isinstance(p, RandomPolicy) and name == "random"
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        load_policy(str(tmp_path / "nope"), env=env)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_policy(str(tmp_path / "empty"), env=env)
