"""``--robot.type=contextvla_sim``: contextvla's built-in MuJoCo tasks as a LeRobot robot (a stand-in for
hardware: lerobot-record, lerobot-rollout and the async robot client drive it like an arm)."""

from .config_contextvla_sim import ContextVLASimConfig
from .contextvla_sim import ContextVLASim

__all__ = ["ContextVLASim", "ContextVLASimConfig"]
