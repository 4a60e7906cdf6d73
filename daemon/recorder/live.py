"""The live Foxglove connection: the recorder's channels served over the Foxglove WebSocket protocol.

The Foxglove SDK (Rust under its Python bindings) runs the server on threads of its own; this side only logs
encoded messages to channels of a context the recording does not share, so the live rate (``foxglove.rate_hz``
for the per-tick topics) is independent of the file's every tick. The server advertises no capability that lets a
client publish, call services or set parameters: it is read-only.
"""

from __future__ import annotations

import logging
from typing import Any

from tether.daemon.recorder.messages import schema_name
from tether.daemon.settings import FoxgloveSection

log = logging.getLogger(__name__)

#: Every channel's schema: any JSON object (Foxglove reads the standard ones by schema name).
ANY_OBJECT = b'{"type":"object"}'


class Channels:
    """One SDK channel per topic in one context, made on first use."""

    def __init__(self, context: Any) -> None:
        import foxglove  # the SDK loads its Rust core: imported where it is used, in the recorder's thread

        self._foxglove = foxglove
        self.context = context
        self._channels: dict[str, Any] = {}

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._foxglove.Schema(name=schema_name(topic), encoding="jsonschema", data=ANY_OBJECT)
            channel = self._channels[topic] = self._foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                                      context=self.context)
        channel.log(data, log_time=log_time_ns)


class Live:
    def __init__(self, settings: FoxgloveSection, machine: str) -> None:
        import foxglove

        self.settings = settings
        self.channels = Channels(foxglove.Context())
        self.server = foxglove.start_server(name=f"tether {machine}", host=settings.host, port=settings.port,
                                            context=self.channels.context, capabilities=[])
        self.port: int = self.server.port
        self.period_ns = int(1e9 / settings.rate_hz)
        self._due_ns = 0
        log.info("Foxglove live server on ws://%s:%d (read-only, joint states at %g Hz)", settings.host, self.port,
                 settings.rate_hz)

    def due(self, ns: int) -> bool:
        """Whether this tick's per-tick topics go out live (on a grid of ``rate_hz``)."""
        if ns < self._due_ns:
            return False
        self._due_ns += self.period_ns  # a grid: the average rate is rate_hz whatever the tick rate
        if self._due_ns <= ns:  # fallen behind (a pause in snapshots): start the grid again from now
            self._due_ns = ns + self.period_ns
        return True

    def stop(self) -> None:
        self.server.stop()
