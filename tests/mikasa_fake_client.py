"""A stand-in for the MIKASA side process in tests: the real client (``contextvla.mikasa.client.run``,
the openpi protocol to a real ``PolicyServer``) on a fake env, so the main side's plumbing is tested
without the benchmark. ``python -m mikasa_fake_client`` takes the client's arguments.

Behaviour by environment variable: ``FAKE_HANG_SEED`` (that seed's first step sleeps forever),
``FAKE_CRASH_SEED`` (that seed's first step kills the process), ``FAKE_ENV_ERROR`` (the env cannot be
created: an ``env_error`` record with that text). An episode succeeds at step 3 when its seed is even.
"""

import os
import time

import numpy as np

from contextvla.mikasa import catalog, client, records


class FakeEnv:
    def __init__(self, env_id: str, image_size: int):
        self.env_id, self.size = env_id, image_size
        self.max_episode_steps, self.control_hz = 8, 20.0
        self.seed, self.t = None, 0
        self.actions: list[np.ndarray] = []

    def describe(self) -> dict:
        return {"env_id": self.env_id, "max_episode_steps": self.max_episode_steps, "task": "touch the cube",
                "conventions": catalog.conventions()}

    def _obs(self) -> dict:
        rng = np.random.default_rng([self.seed, self.t])
        obs = {f"observation.images.{c}": rng.integers(0, 255, (self.size, self.size, 3), dtype=np.uint8)
               for c in catalog.CAMERAS}
        obs["observation.state"] = rng.standard_normal(catalog.STATE_DIM).astype(np.float32)
        obs["task"] = "touch the cube"
        return obs

    def reset(self, seed: int):
        self.seed, self.t = seed, 0
        return self._obs(), {"success": False}

    def step(self, action):
        a = np.asarray(action, np.float32)
        assert a.shape == (catalog.ACTION_DIM,), a.shape
        if self.t == 0 and str(self.seed) == os.environ.get("FAKE_HANG_SEED"):
            time.sleep(3600)
        if self.t == 0 and str(self.seed) == os.environ.get("FAKE_CRASH_SEED"):
            os._exit(3)
        self.t += 1
        success = self.seed % 2 == 0 and self.t >= 3
        return self._obs(), 1.0, success, self.t >= self.max_episode_steps, {"success": success}

    def close(self) -> None:
        pass


def main() -> None:
    args = client.parser().parse_args()
    if os.environ.get("FAKE_ENV_ERROR"):
        records.emit("env_error", env_id=args.env_id, error=os.environ["FAKE_ENV_ERROR"])
        records.emit("done")
        return
    client.run(FakeEnv(args.env_id, args.image_size), args)


if __name__ == "__main__":
    main()
