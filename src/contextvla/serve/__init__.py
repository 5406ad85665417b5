"""Serve a policy over websockets with the openpi protocol (``contextvla serve``).

``PolicyServer(policy, ...)`` speaks what the PyPI ``openpi-client`` expects (msgpack-numpy frames,
metadata on connect, ``{"actions", "server_timing"}`` replies, ``GET /healthz``), keeps the
multi-frame history and streaming cache per connection, and maps incoming keys to the policy's
cameras / state / instruction (``ObservationMapping``). Protocol details: ``serve/server.py``;
key mapping: ``serve/mapping.py``.
"""

from .mapping import ObservationError, ObservationMapping, convert_observation
from .server import DEFAULT_MAX_MESSAGE_BYTES, PolicyServer, Session
from .wire import packb, unpackb

__all__ = ["DEFAULT_MAX_MESSAGE_BYTES", "ObservationError", "ObservationMapping", "PolicyServer", "Session",
           "convert_observation", "packb", "unpackb"]
