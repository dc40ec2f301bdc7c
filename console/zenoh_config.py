"""zenoh session configuration: loopback-safe, explicit endpoints, no scouting.

zenoh's defaults listen on every interface and scout by UDP multicast; nothing here relies on
them (DESIGN.md §5). One side listens on an explicit endpoint, the other connects to it.
"""

from __future__ import annotations

import json
import re

import zenoh

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/(\[[0-9a-fA-F:]+\]|[^:/\s]+):(\d{1,5})$")


def check_endpoint(endpoint: str) -> str:
    """Return the endpoint if it reads like `tcp/127.0.0.1:7447`; raise ValueError naming it otherwise."""
    m = _ENDPOINT.match(endpoint)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise ValueError(f"endpoint {endpoint!r} is not of the form tcp/HOST:PORT (e.g. tcp/127.0.0.1:7447)")
    return endpoint


def session_config(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen or []]))
    cfg.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect or []]))
    if connect:
        # Keep retrying a peer that is not there (yet, or any more), quickly: ~0.25 s reconnects.
        cfg.insert_json5("connect/exit_on_failure", "false")
        cfg.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}))
    return cfg
