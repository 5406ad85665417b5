"""LeRobot's async-inference policy server, serving ``--policy_type=contextvla``.

    python -m lerobot_policy_contextvla.async_server --host=127.0.0.1 --port=8080 --fps=20
    python -m lerobot.async_inference.robot_client --server_address=127.0.0.1:8080 --policy_type=contextvla \\
        --pretrained_name_or_path=<LeRobot checkpoint> --robot.type=... --actions_per_chunk=5 --task="..."

LeRobot 0.6.1's ``lerobot.async_inference.policy_server`` accepts only the policy types listed in
``lerobot.async_inference.constants.SUPPORTED_POLICIES`` and does not import plugins (its robot
client does), so ``python -m lerobot.async_inference.policy_server`` refuses ``contextvla``. This
entry point imports the plugins, adds ``contextvla`` to that list and runs LeRobot's own ``serve``
unchanged (same flags, same gRPC service).

History: the server calls ``predict_action_chunk`` with one frame per camera for each observation it
runs the policy on; the plugin pushes it into its own frame history as one control step. The
server runs the policy only on the observations it keeps (the client sends one whenever its queue
is below ``chunk_size_threshold``, the server drops those too similar to the last one and keeps
the newest), so the history holds those frames, not every control step's: the window spans
``frame_stride`` *calls*. Exact history needs one call per control step (``actions_per_chunk=1``)
or contextvla's own server (``contextvla serve``, which takes every frame).
"""

from __future__ import annotations

import sys

POLICY_TYPE = "contextvla"


def allow_contextvla() -> None:
    """Register the plugin and let LeRobot's policy server accept its type."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    from lerobot.async_inference import constants

    if POLICY_TYPE not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append(POLICY_TYPE)  # the list policy_server imported by name


def main() -> None:
    allow_contextvla()
    from lerobot.async_inference.policy_server import serve

    serve()


if __name__ == "__main__":
    sys.exit(main())
