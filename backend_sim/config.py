"""Typed simulator configuration, read from resources/sim.toml (plus an optional override file)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import resources
from console.protocol import AXES, AxisInfo
from resources import ConfigError


@dataclass(frozen=True)
class AxisConfig:
    name: str
    unit: str
    min: float
    max: float
    max_speed: float
    max_accel: float
    resolution: float
    home: float
    start: float
    tracking_tau_ms: float

    def info(self) -> AxisInfo:
        return AxisInfo(
            name=self.name, unit=self.unit, min=self.min, max=self.max, max_speed=self.max_speed,
            max_accel=self.max_accel, resolution=self.resolution, home=self.home,
        )


@dataclass(frozen=True)
class RodConfig:
    """The bending section's Cosserat rod (backend_sim.rod), solved live by backend_sim.tip."""

    length: float  # mm, = l0 of the kinematics
    diameter: float  # mm
    youngs_modulus: float  # N/mm², effective (identified by `bronchoconsole experiment force-map`)
    density: float  # kg/mm³
    shear_coefficient: float
    steps: int  # RK4 steps along the rod
    gravity: list[float]  # mm/s², robot frame
    rate_hz: float  # shape solves per second
    force_warning: float  # N
    force_limit: float  # N: advance is blocked at this contact force


@dataclass(frozen=True)
class CameraConfig:
    """The bronchoscope camera (backend_sim.camera), rendered from the tip pose in its own process."""

    width: int
    height: int
    fps: float
    fov_deg: float
    jpeg_quality: int


@dataclass(frozen=True)
class LumenConfig:
    """The scope in the airway phantom (backend_sim.lumen); off: the section in free space (rod only)."""

    enabled: bool
    entry_offset: float  # mm of axial travel before the tip passes the top of the trachea (< 0: starts inside)
    channel_length: float  # mm of forceps delivery inside the working channel
    forceps_diameter: float  # mm


@dataclass(frozen=True)
class SimConfig:
    robot_id: str
    listen: str
    loop_hz: float
    telemetry_hz: float
    status_hz: float
    watchdog_ms: float
    command_latency_ms: float
    estop_decel_factor: float
    homing_speed_fraction: float
    following_error_fault: float
    coil_turns_at_max: float
    axes: dict[str, AxisConfig]
    rod: RodConfig
    camera: CameraConfig
    lumen: LumenConfig

    @classmethod
    def load(cls, override_file: str | Path | None = None, **overrides) -> "SimConfig":
        raw = resources.load_config("sim.toml", override_file)
        raw = resources.merge_strict(raw, {k: v for k, v in overrides.items() if v is not None})
        axes = {}
        for name in AXES:
            a = raw["axes"][name]
            axis = AxisConfig(name=name, **a)
            if not axis.min < axis.max:
                raise ConfigError(f"axes.{name}: min {axis.min} must be below max {axis.max}")
            if not axis.min <= axis.start <= axis.max or not axis.min <= axis.home <= axis.max:
                raise ConfigError(f"axes.{name}: start and home must lie within [min, max]")
            for key in ("max_speed", "max_accel", "resolution", "tracking_tau_ms"):
                if getattr(axis, key) <= 0:
                    raise ConfigError(f"axes.{name}.{key} must be > 0")
            axes[name] = axis
        raw["axes"] = axes
        rod = RodConfig(**raw["rod"])
        for key in ("length", "diameter", "youngs_modulus", "density", "shear_coefficient", "steps", "rate_hz"):
            if getattr(rod, key) <= 0:
                raise ConfigError(f"rod.{key} must be > 0")
        if len(rod.gravity) != 3:
            raise ConfigError("rod.gravity must have 3 components (mm/s², robot frame)")
        if not 0 < rod.force_warning <= rod.force_limit:
            raise ConfigError("rod: need 0 < force_warning <= force_limit")
        raw["rod"] = rod
        camera = CameraConfig(**raw["camera"])
        for key in ("width", "height", "fps", "fov_deg"):
            if getattr(camera, key) <= 0:
                raise ConfigError(f"camera.{key} must be > 0")
        if not 1 <= camera.jpeg_quality <= 100:
            raise ConfigError("camera.jpeg_quality must be in 1..100")
        raw["camera"] = camera
        lumen = LumenConfig(**raw["lumen"])
        for key in ("channel_length", "forceps_diameter"):
            if getattr(lumen, key) < 0:
                raise ConfigError(f"lumen.{key} must be >= 0")
        raw["lumen"] = lumen
        for key in ("loop_hz", "telemetry_hz", "status_hz", "watchdog_ms", "estop_decel_factor"):
            if raw[key] <= 0:
                raise ConfigError(f"{key} must be > 0")
        if raw["command_latency_ms"] < 0:
            raise ConfigError("command_latency_ms must be >= 0")
        if not 0 < raw["homing_speed_fraction"] <= 1:
            raise ConfigError("homing_speed_fraction must be in (0, 1]")
        return cls(**raw)
