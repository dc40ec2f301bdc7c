"""Typed simulator configuration, read from resources/sim.toml (plus an optional override file).

Each section is a msgspec Struct that states its keys' types and ranges; what relates one key to
another is checked in its __post_init__ (its error says "key: problem"). A bad key is a ConfigError
that names it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import msgspec

import resources
from backend_sim.ndi_tracker import tracker_config
from console.wire.protocol import AXES, AxisInfo
from resources import ConfigError, ConfigSection, NonNegative, Positive, Vector

# The rules the simulator can break for the conformance command's own tests ("": none, the default).
BREAKABLE_RULES = ("", "jog_expiry", "estop_latch")

# What a robot description file may hold: its axes, bending section, camera and working channel.
ROBOT_SECTIONS = ("axes", "rod", "camera", "lumen")


class AxisConfig(ConfigSection):
    unit: str
    min: float
    max: float
    max_speed: Positive
    max_accel: Positive
    resolution: Positive
    home: float
    start: float
    tracking_tau_ms: Positive
    name: str = ""  # its table's name
    set_by_load = ("name",)  # not a key of a config file

    def __post_init__(self):
        if not self.min < self.max:
            raise ValueError(f"min: {self.min} must be below max {self.max}")
        for key in ("start", "home"):
            if not self.min <= getattr(self, key) <= self.max:
                raise ValueError(f"{key}: {getattr(self, key)} must lie within [min, max] = [{self.min}, {self.max}]")

    def info(self) -> AxisInfo:
        return AxisInfo(
            name=self.name, unit=self.unit, min=self.min, max=self.max, max_speed=self.max_speed,
            max_accel=self.max_accel, resolution=self.resolution, home=self.home,
        )


class RodConfig(ConfigSection):
    """The bending section's Cosserat rod (backend_sim.rod), solved live by backend_sim.tip."""

    length: Positive  # mm, = l0 of the kinematics
    diameter: Positive  # mm
    youngs_modulus: Positive  # N/mm², effective (identified by `bronchoconsole experiment force-map`)
    density: Positive  # kg/mm³
    shear_coefficient: Positive
    steps: Annotated[int, msgspec.Meta(gt=0)]  # RK4 steps along the rod
    gravity: Vector  # mm/s², robot frame
    rate_hz: Positive  # shape solves per second
    force_warning: Positive  # N
    force_limit: Positive  # N: advance is blocked at this contact force

    def __post_init__(self):
        if not self.force_warning <= self.force_limit:
            raise ValueError(f"force_warning: {self.force_warning} must not exceed force_limit {self.force_limit}")


class CameraConfig(ConfigSection):
    """The bronchoscope camera (backend_sim.camera), rendered from the tip pose in its own process."""

    width: Annotated[int, msgspec.Meta(gt=0)]
    height: Annotated[int, msgspec.Meta(gt=0)]
    fps: Positive
    fov_deg: Positive
    distortion: Annotated[float, msgspec.Meta(ge=0, le=1)]  # 1 = equidistant fisheye ... 0 = pinhole-like
    jpeg_quality: Annotated[int, msgspec.Meta(ge=1, le=100)]
    render_size: Annotated[int, msgspec.Meta(ge=0)]  # rays per side, scaled to width × height; 0: camera.default_render_size
    source: str  # "": rendered in the phantom; a device index ("0") or a video file: a real source

    def __post_init__(self):
        if 0 < self.render_size < 16:
            raise ValueError(f"render_size: {self.render_size} must be 0 (the renderer's default) or at least 16")


class LumenConfig(ConfigSection):
    """The scope in the airway phantom (backend_sim.lumen); off: the section in free space (rod only)."""

    enabled: bool
    entry_offset: float  # mm of axial travel before the tip passes the top of the trachea (< 0: starts inside)
    channel_length: NonNegative  # mm of forceps delivery inside the working channel
    forceps_diameter: NonNegative  # mm
    shaft_length: Positive  # mm of the distal shaft behind the bending section that the wall may deflect
    shaft_stiffness: Positive  # its EI over the bending section's


class EmConfig(ConfigSection):
    """The EM tracker (backend_sim.em_tracker): sensors, rate, noise, the hidden airway → tracker transform."""

    enabled: bool
    rate_hz: Positive
    position_noise_mm: NonNegative  # RMS of the 3-D position error
    orientation_noise_deg: NonNegative  # RMS of the orientation error's angle
    seed: int  # draws the hidden transform (where not given) and the noise
    rotation_deg: list[float]  # [] (seeded) or [rx, ry, rz]: airway → tracker rotation R = Rz·Ry·Rx
    translation: list[float]  # [] (seeded) or the airway origin in the tracker frame, mm
    volume_min: Vector  # the field generator's measurement volume, a box in the tracker frame, mm
    volume_max: Vector
    reference: bool  # a reference sensor fixed on the patient
    reference_position: Vector  # airway frame, mm
    missing: list[str]  # sensors reported missing (an unplugged coil)
    truth: bool  # publish sim/em_truth (tests only)
    source: str  # "": simulated; a real tracker (backend_sim.ndi_tracker): "aurora", "aurora:PORT", "ndi-dummy"
    rom_files: list[str]  # tool definition files for a real tracker, one per sensor (wired Aurora tools need none)

    def __post_init__(self):
        for key in ("rotation_deg", "translation"):
            if len(getattr(self, key)) not in (0, 3):
                raise ValueError(f"{key}: must be 3 numbers or [], got {getattr(self, key)!r}")
        if not all(lo < hi for lo, hi in zip(self.volume_min, self.volume_max)):
            raise ValueError(f"volume_min: {self.volume_min} must be below volume_max {self.volume_max} on every axis")
        for name in self.missing:
            if name not in self.sensors:
                raise ValueError(f"missing: no sensor {name!r} (sensors: {', '.join(self.sensors)})")
        if self.source:
            try:
                tracker_config(self.source, self.rom_files)
            except ValueError as exc:
                raise ValueError(f"source: {exc}") from None

    @property
    def sensors(self) -> tuple[str, ...]:
        return ("tip", "reference") if self.reference else ("tip",)


class SimConfig(ConfigSection):
    robot_id: str
    listen: str
    loop_hz: Positive
    telemetry_hz: Positive
    status_hz: Positive
    watchdog_ms: Positive
    command_latency_ms: NonNegative
    estop_decel_factor: Positive
    homing_speed_fraction: Annotated[float, msgspec.Meta(gt=0, le=1)]
    following_error_fault: float
    coil_turns_at_max: float
    break_rule: str  # tests of `bronchoconsole conformance` only: one rule of the contract broken on purpose
    axes: dict[str, AxisConfig]
    rod: RodConfig
    camera: CameraConfig
    lumen: LumenConfig
    em: EmConfig

    def __post_init__(self):
        if self.break_rule not in BREAKABLE_RULES:
            raise ValueError(f"break_rule: must be one of {', '.join(map(repr, BREAKABLE_RULES))}, "
                             f"got {self.break_rule!r}")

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
            raw = resources.merge(raw, robot)
        if override_file is not None:
            raw = resources.merge(raw, resources.load_toml(override_file))
        raw = resources.merge(raw, {k: v for k, v in overrides.items() if v is not None})
        axes = raw.get("axes")
        if not isinstance(axes, dict) or set(axes) != set(AXES):
            raise ConfigError(f"config key 'axes' must have one table for each of {', '.join(AXES)}")
        # axis by axis, so that an error names its axis
        raw["axes"] = {name: resources.convert({**axes[name], "name": name}, AxisConfig, f"axes.{name}")
                       for name in AXES}
        return resources.convert(raw, cls)
