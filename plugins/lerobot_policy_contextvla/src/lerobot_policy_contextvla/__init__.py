"""ContextVLA as a LeRobot policy (``--policy.type=contextvla``).

LeRobot imports this package at start-up because its distribution name starts with
``lerobot_policy_`` (``register_third_party_plugins``); importing it registers the config under
``contextvla``. LeRobot then finds ``modeling_contextvla.ContextVLAPolicy`` and
``processor_contextvla.make_contextvla_pre_post_processors`` by their names.
"""

from .configuration_contextvla import ContextVLAConfig

__all__ = ["ContextVLAConfig"]
