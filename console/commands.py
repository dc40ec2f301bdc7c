"""Typed commands the views hand to the console model (one per operator intent)."""

from __future__ import annotations

from dataclasses import dataclass

from console.wire.protocol import ActionName


@dataclass(frozen=True)
class JogPress:
    axis: str
    direction: int  # +1 or -1


@dataclass(frozen=True)
class JogRelease:
    axis: str
    direction: int


@dataclass(frozen=True)
class ReleaseAllJogs:
    """Every finger is off (window lost focus, touch cancelled)."""


@dataclass(frozen=True)
class SetSpeed:
    preset: str  # a key of the config's speed_presets


@dataclass(frozen=True)
class SetStepMode:
    enabled: bool


@dataclass(frozen=True)
class RequestAction:
    action: ActionName


@dataclass(frozen=True)
class JogVelocity:
    """A program's velocity request (a trial's profile), axis -> units/s. Like a held button it lapses
    unless repeated within the jog validity; it adds to what buttons hold; {} ends it."""

    velocity: dict[str, float]


@dataclass(frozen=True)
class MoveAxes:
    """Move the named axes to absolute targets at `speed` (fraction of each axis's max speed)."""

    target: dict[str, float]
    speed: float = 0.5


@dataclass(frozen=True)
class SetRecording:
    """Start (to a new file in the per-user recordings folder) or stop recording the session."""

    enabled: bool


@dataclass(frozen=True)
class RecordLandmark:
    """The scope's tip is on this registration landmark (a console.nav.registration.LANDMARKS name): take
    the EM tip position, averaged over the last half second, and solve once 3 are recorded."""

    name: str


@dataclass(frozen=True)
class RefineRegistration:
    """Fit the EM trail (the last minute of the tip's path) to the airway centerlines."""


@dataclass(frozen=True)
class ResetRegistration:
    """Forget the registration and its landmarks."""


@dataclass(frozen=True)
class PickTarget:
    """A tap on the navigation map: the target becomes the airway point under it (the plan follows).
    `projection` "coronal" (a, b = airway x, z) or "sagittal" (y, z), mm; "nodule" returns to the nodule."""

    projection: str
    a: float = 0.0
    b: float = 0.0


Command = (JogPress | JogRelease | ReleaseAllJogs | SetSpeed | SetStepMode | RequestAction | SetRecording
           | RecordLandmark | RefineRegistration | ResetRegistration | PickTarget | JogVelocity | MoveAxes)
