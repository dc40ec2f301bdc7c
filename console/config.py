"""Typed console configuration from resources/console.toml plus an optional override file, each
key's type and range stated in a msgspec Struct (backend_sim/config.py reads the simulator's alike)."""

from __future__ import annotations

import itertools
import os
import socket
from pathlib import Path
from typing import Annotated

import msgspec

import resources
from console.wire.protocol import AXES, MAX_JOG_VALIDITY_MS, Keys
from console.wire.zenoh_config import TlsSettings, check_endpoint
from resources import ConfigError, ConfigSection, Positive


_consoles = itertools.count()


class Window(ConfigSection):
    width: Annotated[int, msgspec.Meta(gt=0)]
    height: Annotated[int, msgspec.Meta(gt=0)]
    fullscreen: bool


class NavigationConfig(ConfigSection):
    airway: str  # the patient's airway model (bronchoconsole-airway JSON); "" = the bundled phantom

    def __post_init__(self):
        if self.airway and not Path(self.airway).is_file():
            raise ValueError(f"airway: no such file {self.airway!r}")


class ConsoleConfig(ConfigSection):
    robot_id: str
    connect: str
    master_id: Annotated[str, msgspec.Meta(max_length=64)]
    heartbeat_hz: Positive
    jog_validity_ms: Annotated[float, msgspec.Meta(gt=0, le=MAX_JOG_VALIDITY_MS)]
    request_timeout_s: Positive
    telemetry_stale_ms: Positive
    gui_stall_ms: Positive
    take_control_on_connect: bool
    speed_presets: dict[str, float]  # name → fraction of each axis's max speed
    step: dict[str, float]  # axis → how far one tap of step mode moves it
    window: Window
    navigation: NavigationConfig
    tls: TlsSettings | None = None  # mutual TLS (a tls/ endpoint): this console's pairing certificate
    set_by_load = ("tls",)  # not keys of a config file

    def __post_init__(self):
        for key, check in (("robot_id", Keys), ("connect", check_endpoint)):
            try:
                check(getattr(self, key))
            except ValueError as exc:
                raise ValueError(f"{key}: {exc}") from None
        if any(c in self.master_id for c in "/*$?# "):
            raise ValueError(f"master_id: {self.master_id!r} must be 1-64 characters without / * $ ? # or spaces")
        if not 1000.0 / self.heartbeat_hz < self.jog_validity_ms:
            raise ValueError("heartbeat_hz: too low, jogs would expire between refreshes")
        if set(self.step) != set(AXES):
            raise ValueError(f"step: must give each of {', '.join(AXES)}")
        for axis, step in self.step.items():
            if not step > 0:
                raise ValueError(f"step.{axis}: must be > 0, got {step}")
        if not self.speed_presets:
            raise ValueError("speed_presets: needs at least one")
        for name, fraction in self.speed_presets.items():
            if not 0 < fraction <= 1:
                raise ValueError(f"speed_presets.{name}: must be in (0, 1], got {fraction}")

    @classmethod
    def load(cls, override_file: str | Path | None = None, tls: TlsSettings | None = None,
             **overrides) -> "ConsoleConfig":
        """`tls`: this console's certificate for a tls/ endpoint; its common name becomes master_id
        (the robot's access control lets that name, and no other, command)."""
        raw = resources.load_config("console.toml", override_file)
        raw = resources.merge(raw, {k: v for k, v in overrides.items() if v is not None})
        connect = raw.get("connect")
        if tls is not None:
            from console.wire.pairing import certificate_identity

            try:
                raw["master_id"], role = certificate_identity(tls.certificate)
            except (OSError, ValueError) as exc:
                raise ConfigError(f"console certificate {tls.certificate}: {exc}") from None
            if role == "observer":  # the robot would not answer its take_control anyway
                raw["take_control_on_connect"] = False
            if not str(connect).startswith("tls/"):
                raise ConfigError(f"a console certificate is for tls/ endpoints, not {connect}")
        elif str(connect).startswith("tls/"):
            raise ConfigError(f"{connect} needs this console's pairing certificate (bronchoconsole pair)")
        if not raw.get("master_id"):  # unique per console, also with several in one process (tests, the bench)
            n = next(_consoles)
            raw["master_id"] = f"console-{socket.gethostname().split('.')[0]}-{os.getpid()}" + (f"-{n}" if n else "")
        return msgspec.structs.replace(resources.convert(raw, cls), tls=tls)
