"""[MIKASA side] The evaluation client: the benchmark's env asks ``contextvla serve`` for actions, as a robot does.

    .side/mikasa/bin/python -m contextvla.mikasa.client RememberColor3-VLA-v0 --server ws://127.0.0.1:8000 \\
        --seeds 4242424242 4242424243 [--image-size 64] [--video-dir DIR --videos 2]

Per seed (one ``episode`` record each): a new connection to the server (one connection = one episode:
a fresh frame history and streaming cache there), ``env.reset(seed)``, then every control step one
message with the current frame of each camera the policy reads (``observation.images.<camera>``, uint8
(H, W, 3)), ``observation.state`` (7,), ``prompt`` and ``frame_index``; the message asks for a chunk
(``infer``) only when the previous chunk's first ``n_action_steps`` actions (from the server's
metadata) are used up, every other frame goes with ``"infer": False`` so the server's history sees
every frame (docs/serving.md). The episode ends as ``benchmarking.run_episode`` ends it: at
``terminated`` / ``truncated`` or after ``max_episode_steps``; its result is the benchmark's
``success_once``.

Before the first episode the server's metadata is checked against the env: cameras, image size,
state / action dimensions and the declared conventions (image orientation, gripper sign, action
space, fps); a mismatch stops the run (``env_error``) naming both values. A server that is gone
(refused, closed, an error reply) fails that episode with the reason; the next episode connects anew.
``--video-dir``: the first ``--videos`` episodes' frames (both cameras) as ``episode_<i>.npz``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import deque
from pathlib import Path

import numpy as np

from . import catalog, records

COMPARED = ("image_orientation", "gripper", "action_space", "fps")


class IncompatiblePolicy(RuntimeError):
    pass


def check_metadata(md: dict, env, image_size: int, camera_map: dict[str, str]) -> list[str]:
    """The policy cameras in the order it reads them, or :class:`IncompatiblePolicy` naming both sides."""
    problems = []
    cams = list(md.get("cameras") or [])
    unknown = [c for c in cams if camera_map.get(c, c) not in catalog.CAMERAS]
    if unknown:
        problems.append(f"policy cameras {unknown} are not env cameras {list(catalog.CAMERAS)} "
                        "(map them with --camera-map POLICY_CAM=ENV_CAM)")
    size = list(md.get("image_size") or [])
    if size and size != [image_size, image_size]:
        problems.append(f"policy image_size {size} != rendered {image_size} px (render with --image-size {size[0]})")
    for key, want in (("state_dim", catalog.STATE_DIM), ("action_dim", catalog.ACTION_DIM)):
        if md.get(key) is not None and int(md[key]) != want:
            problems.append(f"policy {key} {md[key]} != env {want}")
    env_conv, pol_conv = catalog.conventions(env.control_hz), md.get("conventions") or {}
    for key in COMPARED:
        a, b = env_conv.get(key), pol_conv.get(key)
        if a is None or b is None:
            continue
        same = (float(a) == float(b) if key == "fps"
                else str(a).replace(" ", "").lower() == str(b).replace(" ", "").lower())
        if not same:
            problems.append(f"conventions.{key}: env {env.env_id} declares {a!r}, the policy {b!r}")
    if problems:
        raise IncompatiblePolicy("; ".join(problems))
    return cams


def connect(url: str, api_key: str | None):
    from openpi_client import websocket_client_policy

    try:
        return websocket_client_policy.WebsocketClientPolicy(host=url, api_key=api_key)
    except Exception as e:  # noqa: BLE001 - refused, DNS, handshake (401) ...
        raise ConnectionError(f"cannot reach the policy server at {url}: {records.short_error(e)}") from e


def run_episode(env, seed: int, episode: int, args, md_cache: dict) -> dict:
    rec: dict = {"env_id": env.env_id, "seed": seed, "episode": episode, "success": False, "length": 0,
                 "reward": 0.0, "terminated": False, "truncated": False, "policy_calls": 0, "latency_ms": []}
    frames: dict[str, list] = {"front": [], "wrist": [], "success": []}
    video = args.video_dir is not None and episode < args.videos
    client = None
    t0 = time.perf_counter()
    try:
        client = connect(args.server, os.environ.get(args.api_key_env) if args.api_key_env else None)
        md = client.get_server_metadata()
        if "cams" not in md_cache:
            md_cache["cams"] = check_metadata(md, env, args.image_size, args.camera_map)
        cams, n_steps = md_cache["cams"], max(1, int(md.get("n_action_steps") or 1))
        obs, info = env.reset(seed)
        queue: deque = deque()
        for t in range(min(env.max_episode_steps, args.max_steps or env.max_episode_steps)):
            if video:
                frames["front"].append(obs["observation.images.front"])
                frames["wrist"].append(obs["observation.images.wrist"])
                frames["success"].append(info["success"])
            msg = {f"observation.images.{c}": obs[f"observation.images.{args.camera_map.get(c, c)}"] for c in cams}
            msg.update({"observation.state": obs["observation.state"], "prompt": obs["task"], "frame_index": t,
                        "reset": t == 0, "infer": not queue})
            ts = time.perf_counter()
            try:
                reply = client.infer(msg)
            except Exception as e:  # noqa: BLE001 - closed connection, error text frame
                raise ConnectionError(f"policy server at {args.server} failed at step {t}: "
                                      f"{records.short_error(e)}") from e
            if not queue:
                rec["latency_ms"].append((time.perf_counter() - ts) * 1e3)
                rec["policy_calls"] += 1
                chunk = reply.get("actions") if isinstance(reply, dict) else None
                if chunk is None:
                    raise ConnectionError(f"policy server reply without actions at step {t}: "
                                          f"{reply.get('error') if isinstance(reply, dict) else reply!r}")
                queue.extend(np.asarray(chunk, dtype=np.float32)[:n_steps])
            obs, reward, terminated, truncated, info = env.step(queue.popleft())
            rec["length"] = t + 1
            rec["reward"] += reward
            rec["success"] = bool(info["success"])
            if t % 10 == 0:
                records.emit("step", env_id=env.env_id, seed=seed, t=t)
            if terminated or truncated:
                rec.update(terminated=terminated, truncated=truncated)
                break
        if video:
            frames["front"].append(obs["observation.images.front"])
            frames["wrist"].append(obs["observation.images.wrist"])
            frames["success"].append(info["success"])
    except IncompatiblePolicy:
        raise
    except Exception as e:  # noqa: BLE001 - the episode fails with its reason; the run goes on
        rec["error"] = records.short_error(e)
        rec["success"] = False
    finally:
        if client is not None:
            try:
                client._ws.close()  # openpi-client has no close(); the connection object is its only state
            except Exception:  # noqa: BLE001
                pass
    rec["wall_s"] = time.perf_counter() - t0
    if video and frames["front"]:
        args.video_dir.mkdir(parents=True, exist_ok=True)
        path = args.video_dir / f"episode_{episode:03d}_seed{seed}.npz"
        np.savez_compressed(path, front=np.stack(frames["front"]), wrist=np.stack(frames["wrist"]),
                            success=np.asarray(frames["success"], bool))
        rec["frames"] = str(path)
    return rec


def _camera_map(text: str) -> dict[str, str]:
    out = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        a, _, b = part.partition("=")
        out[a.strip()] = b.strip()
    return out


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m contextvla.mikasa.client", description=__doc__.splitlines()[0])
    p.add_argument("env_id")
    p.add_argument("--server", required=True, help="ws://HOST:PORT of `contextvla serve`")
    p.add_argument("--seeds", type=int, nargs="+", required=True)
    p.add_argument("--first-episode", type=int, default=0, help="the episode index of the first seed")
    p.add_argument("--image-size", type=int, default=catalog.BENCHMARK_IMAGE_SIZE)
    p.add_argument("--camera-map", type=_camera_map, default={}, help="POLICY_CAM=ENV_CAM[,...] (env: front, wrist)")
    p.add_argument("--api-key-env", default="CONTEXTVLA_API_KEY")
    p.add_argument("--video-dir", type=Path, default=None)
    p.add_argument("--videos", type=int, default=0, help="save the frames of episodes with index < N")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop episodes earlier than the benchmark does (smoke tests; not for reported numbers)")
    return p


def run(env, args: argparse.Namespace) -> None:
    """Every seed of ``args`` on ``env`` (anything with ``env_id``, ``max_episode_steps``, ``control_hz``,
    ``describe()``, ``reset(seed)``, ``step(action)``, ``close()`` as ``side_env.BenchmarkEnv``)."""
    records.emit("env", **env.describe())
    md_cache: dict = {}
    try:
        for i, seed in enumerate(args.seeds):
            records.emit("episode", **run_episode(env, seed, args.first_episode + i, args, md_cache))
    except IncompatiblePolicy as e:
        records.emit("env_error", env_id=args.env_id, error=f"incompatible policy: {e}")
    finally:
        env.close()
    records.emit("done")


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from .side_env import BenchmarkEnv, quiet_libraries

    quiet_libraries()
    try:
        catalog.check_env_id(args.env_id)
        env = BenchmarkEnv(args.env_id, image_size=args.image_size)
    except Exception as e:  # noqa: BLE001 - Vulkan missing, assets missing, unknown id ...
        records.emit("env_error", env_id=args.env_id, error=records.short_error(e))
        records.emit("done")
        return 0
    run(env, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
