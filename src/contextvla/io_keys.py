"""The batch / observation keys (LeRobot's conventions, docs/CONTRACTS.md), defined once.

Torch-free and importing nothing: the dataset code, the evaluator, the server and the policy all
name their keys from here (``contextvla.inputs`` has the checks the policy runs on them).
"""

from __future__ import annotations

IMAGE_PREFIX = "observation.images."
IMAGE_KEY = IMAGE_PREFIX + "{}"  # IMAGE_KEY.format(camera)
PAD_SUFFIX = "_is_pad"  # <image key>_is_pad (frames before the episode start), action_is_pad (steps past its end)
STATE_KEY = "observation.state"
ACTION_KEY = "action"
ACTION_PAD_KEY = ACTION_KEY + PAD_SUFFIX
TASK_KEY = "task"


def image_key(camera: str) -> str:
    """``observation.images.<camera>``."""
    return IMAGE_PREFIX + camera


def pad_key(key: str) -> str:
    """``<key>_is_pad``."""
    return key + PAD_SUFFIX


def is_image_key(key: str) -> bool:
    """An image key (``observation.images.<camera>``), not its ``_is_pad`` flags."""
    return key.startswith(IMAGE_PREFIX) and not key.endswith(PAD_SUFFIX)
