"""``--robot.type=contextvla_sim``: a built-in contextvla MuJoCo task as a LeRobot robot (no hardware)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.robots import RobotConfig


@RobotConfig.register_subclass("contextvla_sim")
@dataclass(kw_only=True)
class ContextVLASimConfig(RobotConfig):
    task: str = "pick-place"  # a built-in task: pick-place | pnp-twice | cover-stack | clench
    image_size: int = 64  # square camera images, as `contextvla generate --image-size`
    camera_names: list[str] = field(default_factory=lambda: ["front", "wrist"])
    seed: int = 0  # episode i (from connect) is reset with seed + i, as `contextvla eval --seed`
    # steps after which an episode ends and the next one starts (default: the task's own length)
    max_episode_steps: int | None = None
    log_path: str | None = None  # append one JSON line per finished episode (seed, steps, success, partial)
