"""Run in the MIKASA side environment by tests/test_mikasa_side.py: the conventions we declare, measured.

    .side/mikasa/bin/python tests/mikasa_side_checks.py ENV_ID   -> one JSON object on stdout

- gripper sign: 15 steps of gripper -1 then 15 of +1 from the reset pose; the opening (state[6]) after each.
- image orientation: the same seed rendered with depth (``obs_mode="rgb+depth"``), the hand moved sideways
  (8 steps of d_y = 0.6); the panda hand's origin
  projected into ``base_camera`` with SAPIEN's own OpenCV intrinsics / extrinsics must land where the depth
  image sees something at its distance; also where the image flipped up-down or left-right would put it
  (those must not match, or the check could not tell). And the benchmark chain's front image must equal
  this render's colour image, so the check is about what the policy sees.
"""

import json
import sys

import numpy as np


def main() -> None:
    env_id = sys.argv[1]
    import gymnasium as gym
    import torch

    from contextvla.mikasa import catalog
    from contextvla.mikasa.side_env import BenchmarkEnv, quiet_libraries

    quiet_libraries()
    out: dict = {"env_id": env_id}
    env = BenchmarkEnv(env_id)
    obs, _ = env.reset(catalog.START_SEED)
    front = obs["observation.images.front"]
    opening = [float(obs["observation.state"][6])]
    for g in (-1.0, 1.0):
        for _ in range(15):
            obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, g], np.float32))
        opening.append(float(obs["observation.state"][6]))
    out["gripper_opening"] = opening  # reset, after -1, after +1
    env.close()

    raw = gym.make(env_id, num_envs=1, obs_mode="rgb+depth", control_mode=catalog.CONTROL_MODE,
                   reward_mode=catalog.REWARD_MODE, sim_backend="cpu", render_backend="cpu")
    o, _ = raw.reset(seed=catalog.START_SEED)
    out["front_equals_rgbd_render"] = bool(np.array_equal(front, o["sensor_data"]["base_camera"]["rgb"][0].numpy()))
    for _ in range(8):  # the hand off the image's vertical midline, so that a left-right mirror shows too
        o, *_ = raw.step(torch.tensor([[0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 1.0]]))
    cam = o["sensor_data"]["base_camera"]
    depth = cam["depth"][0, ..., 0].numpy().astype(np.float64) / 1000.0  # mm -> m
    params = o["sensor_param"]["base_camera"]
    K, E = params["intrinsic_cv"][0].numpy(), params["extrinsic_cv"][0].numpy()
    hand = [link for link in raw.unwrapped.agent.robot.get_links() if link.name == "panda_hand"][0]
    p = hand.pose.p[0].numpy()
    pc = E @ np.append(p, 1.0)
    u, v = (K @ pc)[:2] / pc[2]
    col, row = int(round(u)), int(round(v))
    h, w = depth.shape
    win = lambda r, c: depth[max(0, r - 2): r + 3, max(0, c - 2): c + 3]  # noqa: E731
    out["hand_cam_z"] = float(pc[2])
    out["hand_pixel"] = [row, col]
    out["depth_at_hand"] = float(np.min(win(row, col)))
    out["depth_flipped_ud"] = float(np.min(win(h - 1 - row, col)))
    out["depth_flipped_lr"] = float(np.min(win(row, w - 1 - col)))
    out["depth_top_rows"] = float(np.median(depth[: h // 8]))
    out["depth_bottom_rows"] = float(np.median(depth[-h // 8:]))
    raw.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
