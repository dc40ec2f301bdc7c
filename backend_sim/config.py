"""Typed simulator configuration, read from resources/sim.toml (plus an optional override file)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import resources
from console.wire.protocol import AXES, AxisInfo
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


# The rules the simulator can break for the conformance command's own tests ("": none, the default).
BREAKABLE_RULES = ("", "jog_expiry", "estop_latch")

# What a robot description file may hold: its axes, bending section, camera and working channel.
ROBOT_SECTIONS = ("axes", "rod", "camera", "lumen")


@dataclass(frozen=True)
class CameraConfig:
    """The bronchoscope camera (backend_sim.camera), rendered from the tip pose in its own process."""

    width: int
    height: int
    fps: float
    fov_deg: float
    distortion: float  # 1 = equidistant fisheye ... 0 = pinhole-like (console.nav.lens)
    jpeg_quality: int
    source: str  # "": rendered in the phantom; a device index ("0") or a video file: a real source


@dataclass(frozen=True)
class LumenConfig:
    """The scope in the airway phantom (backend_sim.lumen); off: the section in free space (rod only)."""

    enabled: bool
    entry_offset: float  # mm of axial travel before the tip passes the top of the trachea (< 0: starts inside)
    channel_length: float  # mm of forceps delivery inside the working channel
    forceps_diameter: float  # mm


@dataclass(frozen=True)
class EmConfig:
    """The EM tracker (backend_sim.em_tracker): sensors, rate, noise, the hidden airway → tracker transform."""

    enabled: bool
    rate_hz: float
    position_noise_mm: float  # RMS of the 3-D position error
    orientation_noise_deg: float  # RMS of the orientation error's angle
    seed: int  # draws the hidden transform (where not given) and the noise
    rotation_deg: list[float]  # [] (seeded) or [rx, ry, rz]: airway → tracker rotation R = Rz·Ry·Rx
    translation: list[float]  # [] (seeded) or the airway origin in the tracker frame, mm
    volume_min: list[float]  # the field generator's measurement volume, a box in the tracker frame, mm
    volume_max: list[float]
    reference: bool  # a reference sensor fixed on the patient
    reference_position: list[float]  # airway frame, mm
    missing: list[str]  # sensors reported missing (an unplugged coil)
    truth: bool  # publish sim/em_truth (tests only)

    @property
    def sensors(self) -> tuple[str, ...]:
        return ("tip", "reference") if self.reference else ("tip",)


def _em_config(raw: dict) -> EmConfig:
    em = EmConfig(**raw)

    def vector(key: str, allow_empty: bool = False) -> None:
        value = getattr(em, key)
        if allow_empty and value == []:
            return
        if len(value) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            raise ConfigError(f"em.{key} must be 3 numbers{' or []' if allow_empty else ''}, got {value!r}")

    if em.rate_hz <= 0:
        raise ConfigError("em.rate_hz must be > 0")
    for key in ("position_noise_mm", "orientation_noise_deg"):
        if getattr(em, key) < 0:
            raise ConfigError(f"em.{key} must be >= 0")
    vector("rotation_deg", allow_empty=True)
    vector("translation", allow_empty=True)
    for key in ("volume_min", "volume_max", "reference_position"):
        vector(key)
    if not all(lo < hi for lo, hi in zip(em.volume_min, em.volume_max)):
        raise ConfigError(f"em.volume_min {em.volume_min} must be below em.volume_max {em.volume_max} on every axis")
    for name in em.missing:
        if name not in em.sensors:
            raise ConfigError(f"em.missing: no sensor {name!r} (sensors: {', '.join(em.sensors)})")
    return em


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
    break_rule: str  # tests of `bronchoconsole conformance` only: one rule of the contract broken on purpose
    axes: dict[str, AxisConfig]
    rod: RodConfig
    camera: CameraConfig
    lumen: LumenConfig
    em: EmConfig

    @classmethod
    def load(cls, override_file: str | Path | None = None, robot_file: str | Path | None = None,
             **overrides) -> "SimConfig":
        """resources/sim.toml, then a robot description (`robot_file`: the sections ROBOT_SECTIONS name,
        e.g. resources/robots/thin-scope.toml), then the override file, then `overrides`."""
        raw = resources.load_config("sim.toml", None)
        if robot_file is not None:
            robot = resources.load_toml(robot_file)
            if set(robot) - set(ROBOT_SECTIONS):
                bad = sorted(set(robot) - set(ROBOT_SECTIONS))[0]
                raise ConfigError(f"{robot_file}: {bad!r} does not describe the robot "
                                  f"(a robot file holds {', '.join(ROBOT_SECTIONS)}; the rest goes in --config)")
            raw = resources.merge_strict(raw, robot, "")
        if override_file is not None:
            raw = resources.merge_strict(raw, resources.load_toml(override_file), "")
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
        if not 0 <= camera.distortion <= 1:
            raise ConfigError("camera.distortion must be in [0, 1]")
        if not 1 <= camera.jpeg_quality <= 100:
            raise ConfigError("camera.jpeg_quality must be in 1..100")
        raw["camera"] = camera
        lumen = LumenConfig(**raw["lumen"])
        for key in ("channel_length", "forceps_diameter"):
            if getattr(lumen, key) < 0:
                raise ConfigError(f"lumen.{key} must be >= 0")
        raw["lumen"] = lumen
        raw["em"] = _em_config(raw["em"])
        for key in ("loop_hz", "telemetry_hz", "status_hz", "watchdog_ms", "estop_decel_factor"):
            if raw[key] <= 0:
                raise ConfigError(f"{key} must be > 0")
        if raw["command_latency_ms"] < 0:
            raise ConfigError("command_latency_ms must be >= 0")
        if raw["break_rule"] not in BREAKABLE_RULES:
            raise ConfigError(f"break_rule must be one of {', '.join(map(repr, BREAKABLE_RULES))}, "
                              f"got {raw['break_rule']!r}")
        if not 0 < raw["homing_speed_fraction"] <= 1:
            raise ConfigError("homing_speed_fraction must be in (0, 1]")
        return cls(**raw)
