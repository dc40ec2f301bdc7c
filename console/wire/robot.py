"""The robot as its robot-info reply describes it: every figure the console draws, plans, guides and
limits with comes from here. A slave may omit the optional figures; each then takes the documented
default below (docs/protocol.md, "Robot info"), and `omitted` names them so that the console says so."""

from __future__ import annotations

from dataclasses import dataclass, field

import msgspec

from console.wire import protocol as p

# The defaults for a slave that omits a figure: the seed's robot and its tip-force rule.
DEFAULTS = {"scope_diameter": 5.2, "forceps_diameter": 1.8, "bending_length": 50.0, "force_warning": 0.15,
            "force_limit": 0.2, "channel_length": 0.0, "lens": p.LensInfo(fov_deg=120.0, distortion=1.0)}
INSTRUMENTS = ("camera", "em", "tip")  # capabilities naming an instrument the slave has


@dataclass(frozen=True)
class Robot:
    robot_id: str
    axes: dict[str, p.AxisInfo]
    scope_diameter: float  # mm
    forceps_diameter: float  # mm
    bending_length: float  # mm, the active bending section (the kinematics' l0)
    force_warning: float  # N: the console warns at this tip contact force
    force_limit: float  # N: the slave blocks advance at this force
    channel_length: float  # mm of forceps delivery inside the working channel (0: unknown)
    lens: p.LensInfo
    instruments: frozenset[str]
    omitted: tuple[str, ...] = field(default=())  # figures the slave left out: their defaults are in use

    @classmethod
    def from_info(cls, info: p.RobotInfo) -> "Robot":
        given = {name: getattr(info, name) for name in DEFAULTS}
        omitted = tuple(name for name, v in given.items() if v is msgspec.UNSET)
        figures = {name: DEFAULTS[name] if name in omitted else v for name, v in given.items()}
        return cls(robot_id=info.robot_id, axes={a.name: a for a in info.axes},
                   instruments=frozenset(c for c in info.capabilities if c in INSTRUMENTS),
                   omitted=omitted, **figures)

    @property
    def note(self) -> str:
        """What the operator should know of the description ("" when the slave gave every figure)."""
        if not self.omitted:
            return ""
        return (f"robot {self.robot_id} omits {len(self.omitted)} of its figures; assumed: "
                + ", ".join(_shown(n, DEFAULTS[n]) for n in self.omitted))


_SHOWN = {"scope_diameter": "scope {:g} mm", "forceps_diameter": "forceps {:g} mm",
          "bending_length": "bending section {:g} mm", "force_warning": "force warning {:g} N",
          "force_limit": "force limit {:g} N", "channel_length": "channel {:g} mm (unknown)"}


def _shown(name: str, value) -> str:
    if isinstance(value, p.LensInfo):
        return f"lens {value.fov_deg:g}°, distortion {value.distortion:g}"
    return _SHOWN[name].format(value)
