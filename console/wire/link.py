"""The console's link to the slave: one interface, implemented over zenoh.

Callbacks given to a link run on the link's own threads. They must only hand data on (append to
a deque the GUI thread drains, emit a queued signal) and never block, touch widgets or call the
link back. A test or a replay can stand in for zenoh by implementing `Link`.
"""

from __future__ import annotations

import abc
import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import zenoh

from console.wire.heartbeat import Heartbeats, HeartbeatSpec
from console.wire.zenoh_config import TlsSettings, session_config

log = logging.getLogger(__name__)

DataCallback = Callable[[str, bytes], None]  # (key, payload)
AliveCallback = Callable[[str, bool], None]  # (key, alive)
ReplyCallback = Callable[[bytes | None, str], None]  # (payload or None, error text)


class Link(abc.ABC):
    read_only: str = ""  # why nothing can be sent over this link (a replay), "" for a live one

    @abc.abstractmethod
    def publish(self, key: str, payload: bytes) -> None: ...

    @abc.abstractmethod
    def subscribe(self, key: str, callback: DataCallback) -> None: ...

    @abc.abstractmethod
    def request(self, key: str, payload: bytes | None, timeout_s: float, callback: ReplyCallback) -> None:
        """Ask a queryable; `callback` gets the first reply, or None and an error text."""

    @abc.abstractmethod
    def declare_token(self, key: str) -> None:
        """Announce this console's liveliness under `key` until close."""

    @abc.abstractmethod
    def watch_liveliness(self, key: str, callback: AliveCallback) -> None:
        """Report tokens matching `key` appearing and disappearing (current ones included)."""

    @abc.abstractmethod
    def urgent_publisher(self, key: str) -> Callable[[bytes], None]:
        """A publisher of its own for `key`, declared now, at the highest priority, never dropping:
        the e-stop's path, which waits behind nothing."""

    @abc.abstractmethod
    def start_heartbeats(self, key: str, master: str, epoch: int, hz: float, validity_ms: float,
                         stall_ms: float) -> Heartbeats | None:
        """Heartbeats on `key` from a keeper process of their own (console.wire.heartbeat), or None when
        this link sends nothing."""

    @abc.abstractmethod
    def close(self) -> None: ...


class ZenohLink(Link):
    """A zenoh peer session that connects to the slave's endpoint (and any further endpoints,
    e.g. a recorder or a benchmark's tap) and keeps reconnecting; with `tls` (this console's
    certificate from the pairing) over mutually authenticated TLS to tls/ endpoints only."""

    def __init__(self, connect: str, *more: str, tls: TlsSettings | None = None):
        self.endpoint = connect
        self._endpoints = (connect, *more)
        self._tls = tls
        self._session = zenoh.open(session_config(connect=list(self._endpoints), tls=tls))
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list = []
        self._lock = threading.Lock()
        self._requests = ThreadPoolExecutor(max_workers=2, thread_name_prefix="link-request")
        self._closed = False

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self._closed:
                return
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._publishers[key] = self._session.declare_publisher(key, express=True)
            pub.put(payload)

    def urgent_publisher(self, key: str) -> Callable[[bytes], None]:
        pub = self._session.declare_publisher(key, express=True, priority=zenoh.Priority.REAL_TIME,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._publishers[key] = pub  # undeclared at close

        def put(payload: bytes) -> None:
            if not self._closed:
                pub.put(payload)
        return put

    def start_heartbeats(self, key: str, master: str, epoch: int, hz: float, validity_ms: float,
                         stall_ms: float) -> Heartbeats:
        return Heartbeats(HeartbeatSpec(self._endpoints, key, master, epoch, hz, validity_ms, stall_ms, self._tls))

    def subscribe(self, key: str, callback: DataCallback) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())
        self._declared.append(self._session.declare_subscriber(key, on_sample))

    def request(self, key: str, payload: bytes | None, timeout_s: float, callback: ReplyCallback) -> None:
        def ask() -> None:
            try:
                for reply in self._session.get(key, payload=payload, timeout=timeout_s):
                    if reply.ok is not None:
                        callback(reply.ok.payload.to_bytes(), "")
                    else:
                        callback(reply.err.payload.to_bytes(), "error reply")
                    return
                callback(None, f"no reply from {key} within {timeout_s:.1f} s")
            except zenoh.ZError as exc:
                callback(None, f"request to {key} failed: {exc}")
        if not self._closed:
            self._requests.submit(ask)

    def declare_token(self, key: str) -> None:
        self._declared.append(self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key: str, callback: AliveCallback) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        self._declared.append(self._session.liveliness().declare_subscriber(key, on_sample, history=True))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._requests.shutdown(wait=True, cancel_futures=True)
        for d in self._declared:
            d.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self._session.close()
