"""Typed console configuration from resources/console.toml plus an optional override file."""

from __future__ import annotations

import os
import socket
import itertools
from dataclasses import dataclass
from pathlib import Path

import resources
from console.wire.protocol import AXES, MAX_JOG_VALIDITY_MS, Keys
from console.wire.zenoh_config import TlsSettings, check_endpoint
from resources import ConfigError


_consoles = itertools.count()


@dataclass(frozen=True)
class ConsoleConfig:
    robot_id: str
    connect: str
    master_id: str
    heartbeat_hz: float
    jog_validity_ms: float
    request_timeout_s: float
    telemetry_stale_ms: float
    gui_stall_ms: float
    take_control_on_connect: bool
    speed_presets: dict[str, float]
    step: dict[str, float]
    window: dict
    navigation: dict
    tls: TlsSettings | None = None  # mutual TLS (a tls/ endpoint): this console's pairing certificate

    @classmethod
    def load(cls, override_file: str | Path | None = None, tls: TlsSettings | None = None,
             **overrides) -> "ConsoleConfig":
        """`tls`: this console's certificate for a tls/ endpoint; its common name becomes master_id
        (the robot's access control lets that name, and no other, command)."""
        raw = resources.load_config("console.toml", override_file)
        raw = resources.merge_strict(raw, {k: v for k, v in overrides.items() if v is not None})
        if tls is not None:
            from console.wire.pairing import certificate_identity

            try:
                raw["master_id"], role = certificate_identity(tls.certificate)
            except (OSError, ValueError) as exc:
                raise ConfigError(f"console certificate {tls.certificate}: {exc}") from None
            if role == "observer":  # the robot would not answer its take_control anyway
                raw["take_control_on_connect"] = False
            if not raw["connect"].startswith("tls/"):
                raise ConfigError(f"a console certificate is for tls/ endpoints, not {raw['connect']}")
        elif raw["connect"].startswith("tls/"):
            raise ConfigError(f"{raw['connect']} needs this console's pairing certificate (bronchoconsole pair)")
        if not raw["master_id"]:  # unique per console, also with several in one process (tests, the bench)
            n = next(_consoles)
            raw["master_id"] = f"console-{socket.gethostname().split('.')[0]}-{os.getpid()}" + (f"-{n}" if n else "")
        try:
            Keys(raw["robot_id"])
            check_endpoint(raw["connect"])
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if any(c in raw["master_id"] for c in "/*$?# ") or len(raw["master_id"]) > 64:
            raise ConfigError(f"master_id {raw['master_id']!r} must be 1-64 characters without / * $ ? # or spaces")
        if not 0 < raw["jog_validity_ms"] <= MAX_JOG_VALIDITY_MS:
            raise ConfigError(f"jog_validity_ms must be in (0, {MAX_JOG_VALIDITY_MS}]")
        if not 1000.0 / raw["heartbeat_hz"] < raw["jog_validity_ms"]:
            raise ConfigError("heartbeat_hz too low: jogs would expire between refreshes")
        for name, frac in raw["speed_presets"].items():
            if not 0 < frac <= 1:
                raise ConfigError(f"speed_presets.{name} must be in (0, 1]")
        for axis in AXES:
            if raw["step"][axis] <= 0:
                raise ConfigError(f"step.{axis} must be > 0")
        nav = raw["navigation"]
        if nav["airway"] and not Path(nav["airway"]).is_file():
            raise ConfigError(f"navigation.airway: no such file {nav['airway']!r}")
        return cls(**raw, tls=tls)
