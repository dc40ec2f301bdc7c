"""The recording's channels, live: Foxglove's WebSocket protocol (foxglove-sdk) on 127.0.0.1:PORT, so
Foxglove in another window (or, through a tunnel, another room) watches the session as it happens
(`--foxglove [PORT]` on demo, connect and replay; docs/recording.md).

Every channel of `recorder.CHANNELS` is advertised at start with the recording's schema (JSON Schema;
the camera as `foxglove.CompressedImage`), so a layout made on a recording works live and back. A
message is encoded only while some client is subscribed to its channel; then it costs one JSON
encode on the thread that passes it (a link thread, the GUI thread). foxglove-sdk queues per client
(a slow client loses the oldest messages, not the console's time).

Loopback only: the protocol carries the patient's video and the robot's state, and this server has
no authentication; to watch from elsewhere, carry the port over something that has it (ssh -L).
"""

from __future__ import annotations

import json
import logging
import time

import msgspec

from console import FOXGLOVE_PORT
from console.recording.recorder import CHANNELS, compressed_image, json_schema
from console.wire import protocol as p

log = logging.getLogger(__name__)


class FoxgloveLive:
    def __init__(self, port: int = FOXGLOVE_PORT, name: str = "BronchoConsole"):
        import foxglove
        from foxglove.websocket import ServerListener

        self._context = foxglove.Context()
        self._channels = {}
        for topic, kind in CHANNELS.items():
            doc = json_schema(kind)
            schema = foxglove.Schema(name=doc["title"], encoding="jsonschema", data=json.dumps(doc).encode())
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                     context=self._context)
        self._subscribed: set[str] = set()  # topics a client subscribed to since `newly_subscribed` last said
        live = self

        class Listener(ServerListener):  # its defaults do nothing; called on foxglove-sdk's threads
            def on_subscribe(self, client, channel) -> None:
                live._subscribed.add(channel.topic)

        self._server = foxglove.start_server(name=name, host="127.0.0.1", port=port, context=self._context,
                                             server_listener=Listener())
        self.port = self._server.port
        self.sent = 0
        log.info("Foxglove live on ws://127.0.0.1:%d", self.port)

    def record(self, topic: str, msg: msgspec.Struct) -> None:
        """Any thread: `msg` on `topic`, if anyone watches that channel."""
        channel = self._channels.get(topic)
        if channel is None or not channel.has_sinks():
            return
        if isinstance(msg, p.CameraFrame):
            msg = compressed_image(msg)
        channel.log(msgspec.json.encode(msg), log_time=time.time_ns())
        self.sent += 1

    def newly_subscribed(self, topic: str) -> bool:
        """Whether a client subscribed to `topic` since the last call (a state sent rarely, such as the
        scene, is sent again for it)."""
        if topic in self._subscribed:
            self._subscribed.discard(topic)
            return True
        return False

    def close(self) -> None:
        self._server.stop()
        for channel in self._channels.values():
            channel.close()
