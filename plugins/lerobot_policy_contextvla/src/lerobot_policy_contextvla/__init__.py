"""ContextVLA as a LeRobot policy (``--policy.type=contextvla``).

LeRobot imports this package at start-up because its distribution name starts with
``lerobot_policy_`` (``register_third_party_plugins``); importing it registers the config under
``contextvla`` (and the stand-in robot ``contextvla_sim``). LeRobot then finds
``modeling_contextvla.ContextVLAPolicy`` and ``processor_contextvla.make_contextvla_pre_post_processors``
by their names.
"""

from .configuration_contextvla import ContextVLAConfig
from .sim_robot import ContextVLASimConfig

__all__ = ["ContextVLAConfig", "ContextVLASimConfig"]
