"""zenoh session configuration: loopback-safe, explicit endpoints, no scouting; mutual TLS beyond loopback.

zenoh's defaults listen on every interface and scout by UDP multicast; nothing here relies on
them (docs/architecture.md §6). One side listens on an explicit endpoint, the other connects to it. Beyond
loopback the link is zenoh's own TLS with both sides presenting a certificate of the pairing's CA
(console/wire/pairing.py makes them); the listening slave adds zenoh's access control (docs/security.md).
"""

from __future__ import annotations

import ipaddress
import json
import re
from dataclasses import dataclass
from pathlib import Path

import zenoh

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9a-fA-F:]+\]|[^:/\s]+):(\d{1,5})$")


def check_endpoint(endpoint: str) -> str:
    """Return the endpoint if it reads like `tcp/127.0.0.1:7447`; raise ValueError naming it otherwise."""
    m = _ENDPOINT.match(endpoint)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ValueError(f"endpoint {endpoint!r} is not of the form tcp/HOST:PORT (e.g. tcp/127.0.0.1:7447)")
    return endpoint


def endpoint_host(endpoint: str) -> str:
    """The host of an endpoint (`tls/10.0.0.2:7447` → `10.0.0.2`; IPv6 without its brackets)."""
    m = _ENDPOINT.match(check_endpoint(endpoint))
    return m.group(2).strip("[]")


def is_loopback(endpoint: str) -> bool:
    """Whether the endpoint stays on this machine (127.0.0.0/8, ::1, localhost)."""
    host = endpoint_host(endpoint)
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name other than localhost: it may resolve anywhere
        return False


def link_security(endpoint: str) -> str:
    """"tls" (mutually authenticated; session_config enforces mTLS on every tls/ endpoint),
    "loopback" (plain, this machine only) or "insecure" (plain beyond loopback)."""
    if endpoint.startswith("tls/"):
        return "tls"
    return "loopback" if is_loopback(endpoint) else "insecure"


@dataclass(frozen=True)
class TlsSettings:
    """Mutual TLS for one session: file paths only, so it pickles to a child process that opens its
    own session with the same identity. `certificate` / `private_key` are this side's (the robot's on
    the listening slave, a console's on a connecting console); `access_control`, on the slave, is the
    path of the zenoh access-control JSON the pairing wrote ("" for none)."""

    root_ca: str
    certificate: str
    private_key: str
    access_control: str = ""

    def tls_config(self, listen: bool, connect: bool) -> dict:
        cfg = {"root_ca_certificate": self.root_ca, "enable_mtls": True, "verify_name_on_connect": True}
        if listen:
            cfg.update(listen_certificate=self.certificate, listen_private_key=self.private_key)
        if connect:
            cfg.update(connect_certificate=self.certificate, connect_private_key=self.private_key)
        return cfg


def session_config(listen: list[str] | None = None, connect: list[str] | None = None,
                   tls: TlsSettings | None = None) -> zenoh.Config:
    """A peer session on exactly these endpoints. With `tls` every endpoint must be tls/ (mutual TLS,
    the peer's name verified); without it none may be."""
    listen, connect = [check_endpoint(e) for e in listen or []], [check_endpoint(e) for e in connect or []]
    endpoints = listen + connect
    if tls is None and any(e.startswith("tls/") for e in endpoints):
        raise ValueError(f"TLS endpoint in {endpoints}: it needs the pairing's certificates (bronchoconsole pair)")
    if tls is not None and any(not e.startswith("tls/") for e in endpoints):
        raise ValueError(f"with TLS every endpoint must be tls/HOST:PORT, got {endpoints}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if connect:
        # Keep retrying a peer that is not there (yet, or any more), quickly: ~0.25 s reconnects.
        cfg.insert_json5("connect/exit_on_failure", "false")
        cfg.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}))
    if tls is not None:
        cfg.insert_json5("transport/link/tls", json.dumps(tls.tls_config(bool(listen), bool(connect))))
        if tls.access_control:  # read once, at session start: a changed ACL needs a restart
            cfg.insert_json5("access_control", Path(tls.access_control).read_text(encoding="utf-8"))
    return cfg
