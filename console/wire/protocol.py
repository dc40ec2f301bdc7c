"""Wire protocol v2 between the master console and the slave robot.

This module is the single definition of the wire: key expressions, message schemas, and the
validating decoder. The simulator imports it; a real embedded slave implements docs/protocol.md,
which describes exactly what is here. Messages are msgpack maps with the field names below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
import msgspec
from msgspec import UNSET, UnsetType

PROTOCOL_VERSION = 2  # 2: commands on cmd/<master>/<name>, the estop command, MoveTo.speed required

# Wire names of the five axes, in the order the slave reports them.
AXES: tuple[str, ...] = ("axial", "rotation", "bend", "forceps", "jaw")

# A jog may act for at most this long after it arrives (docs/architecture.md §3).
MAX_JOG_VALIDITY_MS = 150.0

# The largest contact force the simulator accepts as input, N (a sanity bound, 25× the safe limit).
MAX_CONTACT_FORCE = 5.0


class State(str, Enum):
    """Controller states, as shown to the operator."""

    DISABLED = "DISABLED"
    HOMING = "HOMING"
    READY = "READY"
    MOVING = "MOVING"
    PROTECTIVE_STOP = "PROTECTIVE_STOP"
    FAULT = "FAULT"
    ESTOP = "ESTOP"


class ActionName(str, Enum):
    ENABLE = "enable"
    DISABLE = "disable"
    HOME = "home"
    ESTOP = "estop"
    RESET = "reset"
    TAKE_CONTROL = "take_control"
    RELEASE_CONTROL = "release_control"


# ---------------------------------------------------------------------------------------------
# Key expressions

_KEY_UNSAFE = "/*$?#"


def check_master_id(master: str) -> str:
    """A master id as it goes into key expressions: 1-64 characters, none of / * $ ? #."""
    if not master or len(master) > 64 or any(c in master for c in _KEY_UNSAFE):
        raise ValueError(f"master id {master!r} must be 1-64 characters without / * $ ? #")
    return master


@dataclass(frozen=True)
class Keys:
    """Every key expression of one robot, under the prefix `tbr/<robot_id>/`."""

    robot_id: str
    prefix: str = field(init=False)

    def __post_init__(self) -> None:
        if not self.robot_id or any(c in self.robot_id for c in _KEY_UNSAFE):
            raise ValueError(f"robot id {self.robot_id!r} must be non-empty without / * $ ? #")
        object.__setattr__(self, "prefix", f"tbr/{self.robot_id}")

    def command(self, name: str, master: str) -> str:
        """The key `master` sends command `name` (a COMMANDS key) on: cmd/<master>/<name>. The master
        id in the key is what access control binds to a console's identity; the slave rejects a
        command whose header names another master."""
        if name not in COMMANDS:
            raise ValueError(f"no command {name!r} (commands: {', '.join(COMMANDS)})")
        return f"{self.prefix}/cmd/{check_master_id(master)}/{name}"

    def commands(self, name: str) -> str:
        """Every master's command `name`: what the slave subscribes to."""
        return f"{self.prefix}/cmd/*/{name}"

    def master_of(self, key: str) -> str:
        """The master id in a command key (`tbr/<robot>/cmd/<master>/<name>`)."""
        return key.split("/")[-2]

    @property
    def joints(self) -> str:
        return f"{self.prefix}/state/joints"

    @property
    def status(self) -> str:
        return f"{self.prefix}/state/status"

    @property
    def tip(self) -> str:
        return f"{self.prefix}/state/tip"

    @property
    def camera(self) -> str:
        return f"{self.prefix}/state/camera"

    @property
    def em(self) -> str:
        return f"{self.prefix}/state/em"

    @property
    def sim_em_truth(self) -> str:  # simulator only, for accuracy tests: the EM tracker's hidden truth
        return f"{self.prefix}/sim/em_truth"

    @property
    def sim_contact(self) -> str:  # simulator only: the contact force to load the rod model with
        return f"{self.prefix}/sim/contact"

    @property
    def info(self) -> str:  # queryable: request/reply
        return f"{self.prefix}/info"

    @property
    def slave_alive(self) -> str:
        return f"{self.prefix}/alive/slave"

    def master_alive(self, master_id: str) -> str:
        return f"{self.prefix}/alive/master/{check_master_id(master_id)}"

    @property
    def masters_alive(self) -> str:
        return f"{self.prefix}/alive/master/*"


# ---------------------------------------------------------------------------------------------
# Messages


class Header(msgspec.Struct):
    """Carried by every command."""

    master: str  # id of the sending console
    epoch: int  # the console's session epoch (changes every start)
    seq: int  # strictly increasing per master and command stream (jog, move, heartbeat, action)
    sent: float  # send time, UNIX seconds
    validity_ms: float  # jogs: how long after it is applied it may act (<= 150 ms); carried by the others


class Jog(msgspec.Struct):
    """Velocity request. Axes not named are asked to stop. Refresh before validity expires."""

    v: int
    header: Header
    velocity: dict[str, float]  # axis -> velocity in axis units per second


class MoveTo(msgspec.Struct):
    """Position request: each named axis moves to its absolute target."""

    v: int
    header: Header
    target: dict[str, float]  # axis -> absolute position in axis units
    speed: float  # fraction of each axis's max speed, (0, 1]


class Action(msgspec.Struct):
    v: int
    header: Header
    action: str  # an ActionName value


class Heartbeat(msgspec.Struct):
    v: int
    header: Header


class EStop(msgspec.Struct):
    """Emergency stop. The slave obeys it from any authenticated master, in any state, whatever its
    sequence number, epoch or arrival order; the master repeats it until the status shows ESTOP."""

    v: int
    header: Header


class ActionReply(msgspec.Struct):
    v: int
    action: str
    ok: bool
    reason: str  # why refused, or "" when ok
    state: str  # controller state after the action


class AxisState(msgspec.Struct):
    name: str
    commanded: float  # position the trajectory asks for
    measured: float  # encoder position (quantized)
    velocity: float  # measured velocity
    at_min: bool
    at_max: bool


class JointState(msgspec.Struct):
    v: int
    seq: int  # slave's telemetry counter
    stamp: float  # slave time, UNIX seconds
    axes: list[AxisState]
    echo_master: str  # master whose command was applied last
    echo_seq: int  # sequence number of that command (-1 before any)
    coil_turns: float  # passive coiling of the forceps (6.5 turns at full delivery)


class Fault(msgspec.Struct):
    code: str
    message: str
    axis: str = ""


class Refusal(msgspec.Struct):
    master: str
    seq: int
    reason: str


class Status(msgspec.Struct):
    v: int
    seq: int
    stamp: float
    state: str  # a State value
    homed: bool
    holder: str  # master id holding control, "" when free
    reason: str  # why the controller is in this state (e.g. what tripped a stop)
    faults: list[Fault]
    last_refusal: Refusal | None
    rejected: dict[str, int]  # key -> count of malformed messages rejected
    loop_period_p99_us: float


class AxisInfo(msgspec.Struct):
    name: str
    unit: str  # "mm" or "deg"
    min: float
    max: float
    max_speed: float  # units/s
    max_accel: float  # units/s^2
    resolution: float  # encoder quantum, units
    home: float


class WallContact(msgspec.Struct):
    """Where the airway wall holds the scope (the simulator: neighbouring rod nodes on one wall, summed)."""

    at: float  # mm from the bending section's base (negative: on the distal shaft behind it)
    position: list[float]  # the scope's centerline there, mm, in the TipState's frame
    force: list[float]  # N, the wall's force on the scope


class TipState(msgspec.Struct):
    """The bending section's tip from the slave's rod model (the simulator: its Cosserat rod)."""

    v: int
    seq: int
    stamp: float  # slave time, UNIX seconds
    position: list[float]  # tip position, mm, robot base frame (the seed's kinematics frame)
    direction: list[float]  # unit tip tangent, robot base frame
    bend: float  # the bend the shape was solved for, deg: the drive's, or less where the wall leaves it no room
    contact_force: list[float]  # N, the most loaded wall contact's force on the scope (frame: `frame`)
    force: float  # |contact_force|, N: what the slave's force limit looks at
    deflection: float  # tip displacement the contact force causes, mm
    solve_ms: float  # time the model took for this sample
    shape: list[list[float]] = []  # the section's centerline base → tip, mm
    frame: str = "robot"  # "airway": positions in the phantom's frame; "robot": the robot base frame
    branch: str = ""  # the airway the tip is in ("" without an airway model)
    up: list[float] = []  # unit, the bend's side of the tip (the camera's image top)
    advance_limit: float = -1.0  # axial mm the advance may not pass (-1: none), with `reason`
    reason: str = ""
    forceps_protrusion: float = 0.0  # mm beyond the tip
    forceps_tip: list[float] = []
    touches_nodule: bool = False
    contacts: list[WallContact] = []  # every wall contact on the distal shaft and the section, base → tip


class CameraFrame(msgspec.Struct):
    """One bronchoscope video frame."""

    v: int
    seq: int  # frame number
    stamp: float  # capture time, slave clock, UNIX seconds
    width: int
    height: int
    jpeg: bytes


EM_STATES: tuple[str, ...] = ("ok", "missing", "out_of_volume")  # per EM sensor, as trackers report it


class EmSensor(msgspec.Struct):
    """One EM sensor's pose in the tracker's frame (the field generator's), as the tracker measured it.
    Its frame: z along the scope's tip tangent, y toward the bend side (TipState.up)."""

    name: str  # "tip" (the scope's tip), "reference" (fixed on the patient)
    state: str  # an EM_STATES value; the pose is NaN unless "ok"
    position: list[float]  # mm, tracker frame
    orientation: list[float]  # unit quaternion w, x, y, z: sensor frame → tracker frame


class EmSample(msgspec.Struct):
    """One frame of the EM tracker: every sensor's pose at one instant."""

    v: int
    seq: int  # the tracker's frame number
    stamp: float  # measurement time, slave clock, UNIX seconds
    sensors: list[EmSensor]


class EmTruth(msgspec.Struct):
    """Simulator only (key sim/em_truth, with `[em] truth = true`), for accuracy tests: the hidden
    tracker → airway transform and the noise-free tip pose of EM frame `seq`. The console never reads it."""

    v: int
    seq: int  # the EmSample frame this is the truth of
    stamp: float
    rotation: list[float]  # unit quaternion w, x, y, z: airway = R · tracker + translation
    translation: list[float]  # mm
    tip_position: list[float]  # mm, airway frame
    tip_direction: list[float]  # unit, airway frame
    tip_up: list[float]  # unit, airway frame


class Contact(msgspec.Struct):
    """Simulator input (key sim/contact): a force on the bending section, robot base frame."""

    v: int
    force: list[float]  # N, 3 components
    at: float = -1.0  # mm from the section's base; < 0: at the tip


class LensInfo(msgspec.Struct):
    """The camera's projection: field of view across the image circle, and distortion (1 = equidistant
    fisheye ... 0 = pinhole-like; the model in docs/camera.md)."""

    fov_deg: float
    distortion: float


class RobotInfo(msgspec.Struct):
    """What the robot is. The figures after `capabilities` are optional: a slave that leaves one out
    gets the documented default (console.wire.robot.DEFAULTS, docs/protocol.md) and the console says so."""

    v: int
    robot_id: str
    software: str
    axes: list[AxisInfo]  # strokes, speeds and accelerations, per axis
    telemetry_hz: float
    watchdog_ms: float
    max_validity_ms: float
    coil_turns_at_max: float
    capabilities: list[str]  # commands it obeys, and the instruments it has ("camera", "em", "tip")
    force_warning: float | UnsetType = UNSET  # N: the console warns at this tip contact force
    force_limit: float | UnsetType = UNSET  # N: the slave blocks advance at this force (docs/architecture.md §3)
    channel_length: float | UnsetType = UNSET  # mm of forceps delivery inside the working channel (0: unknown)
    scope_diameter: float | UnsetType = UNSET  # mm, the scope's outer diameter: airways narrower stop it
    forceps_diameter: float | UnsetType = UNSET  # mm: airways narrower stop the forceps
    bending_length: float | UnsetType = UNSET  # mm, the active bending section (the kinematics' l0)
    lens: LensInfo | UnsetType = UNSET  # the camera's


# ---------------------------------------------------------------------------------------------
# What travels on which key, defined once (the slave's subscriptions, the console's, the recording's
# channels all read these tables).

# Commands, master → slave, on cmd/<master>/<name>; "action" is a queryable (request/reply).
COMMANDS: dict[str, type] = {"jog": Jog, "move": MoveTo, "heartbeat": Heartbeat, "action": Action, "estop": EStop}
# Telemetry, slave → masters, on state/<name>.
STATE: dict[str, type] = {"joints": JointState, "status": Status, "tip": TipState, "camera": CameraFrame,
                          "em": EmSample}


# ---------------------------------------------------------------------------------------------
# Encoding and validating decoding


class ProtocolError(ValueError):
    """A message that must be rejected. The text says what was wrong."""


_encoder = msgspec.msgpack.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg)


class _Envelope(msgspec.Struct):
    v: int


# Size and shape limits, checked before anything is decoded (the depth only where the slave decodes).
# The largest legal command is 248 bytes (a MoveTo naming all five axes, a 64-character master id, 64-bit
# epoch and seq); 16 times that leaves room for fields a newer console adds, and a megabyte "command"
# costs the decoder a length check.
MAX_COMMAND_BYTES = 4096
# Telemetry and every other slave → console message: a camera frame (the simulator's 400 × 400 JPEG is
# ~14 kB; a full-HD one stays well under 1 MB) is the largest by far.
MAX_STATE_BYTES = 8 * 1024 * 1024
# Arrays/maps inside each other. Legal messages nest 3 deep (TipState.shape, Status.faults); msgspec
# recurses into every level, also of an unknown field it skips.
MAX_NESTING = 32

_envelope = msgspec.msgpack.Decoder(_Envelope)
_decoders: dict[type, msgspec.msgpack.Decoder] = {}


def decode(kind: type, payload: bytes, limits: dict[str, AxisInfo] | None = None):
    """Decode and validate one message of type `kind`; raise ProtocolError when it is bad.

    With `limits` (the slave's axis table) command values are range-checked as well.
    """
    inbound = kind in _TO_SLAVE
    cap = MAX_COMMAND_BYTES if inbound else MAX_STATE_BYTES
    if len(payload) > cap:
        raise ProtocolError(f"{kind.__name__} of {len(payload)} bytes exceeds the {cap}-byte limit")
    # What the slave decodes is depth-checked without recursion, so hostile nesting never reaches
    # msgspec whatever the recursion limit. What the console decodes comes from its robot, and scanning
    # its telemetry would cost ~1% of a core (measured); there msgspec's own recursion guard (a
    # RecursionError, caught below) is the backstop.
    if inbound and _nests_deeper(payload, MAX_NESTING):
        raise ProtocolError(f"{kind.__name__} nests arrays/maps more than {MAX_NESTING} deep")
    version = _decode(_envelope, payload, kind).v
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"{kind.__name__} has unsupported version {version} (speaks {PROTOCOL_VERSION})")
    decoder = _decoders.get(kind)
    if decoder is None:
        decoder = _decoders[kind] = msgspec.msgpack.Decoder(kind)
    msg = _decode(decoder, payload, kind)
    header = getattr(msg, "header", None)
    if header is not None:
        _check_header(header, kind)
    if isinstance(msg, Action) and msg.action not in _ACTION_NAMES:
        raise ProtocolError(f"unknown action {msg.action!r}")
    if limits is not None:
        _check_ranges(msg, limits)
    if isinstance(msg, Contact):
        _check_contact(msg)
    elif isinstance(msg, EmSample):
        _check_em(msg)
    elif isinstance(msg, EmTruth):
        _check_em_truth(msg)
    return msg


def _decode(decoder: msgspec.msgpack.Decoder, payload: bytes, kind: type):
    try:
        return decoder.decode(payload)
    except RecursionError:
        raise ProtocolError(f"malformed {kind.__name__}: nested too deeply") from None
    except Exception as exc:  # DecodeError, ValidationError, or whatever else hostile bytes provoke
        raise ProtocolError(f"malformed {kind.__name__}: {exc}") from None


def _msgpack_table() -> list[tuple[int, int, int] | None]:
    """Per msgpack type byte: (0, bytes to skip, 0) for a scalar, (1, length bytes, extra bytes) for
    str/bin/ext, (2, 0, items) for a fixarray/fixmap, (3, count bytes, items per count) for the
    others; None for the unused 0xc1."""
    t: list[tuple[int, int, int] | None] = [None] * 256
    for b in range(256):
        if b <= 0x7F or b >= 0xE0 or b in (0xC0, 0xC2, 0xC3):
            t[b] = (0, 0, 0)
        elif b <= 0x8F:
            t[b] = (2, 0, 2 * (b & 0x0F))
        elif b <= 0x9F:
            t[b] = (2, 0, b & 0x0F)
        elif b <= 0xBF:
            t[b] = (0, b & 0x1F, 0)
    for b, skip in {0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2, 0xD2: 4, 0xD3: 8,
                    0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}.items():
        t[b] = (0, skip, 0)
    for b, (n, extra) in {0xC4: (1, 0), 0xC5: (2, 0), 0xC6: (4, 0), 0xC7: (1, 1), 0xC8: (2, 1), 0xC9: (4, 1),
                          0xD9: (1, 0), 0xDA: (2, 0), 0xDB: (4, 0)}.items():
        t[b] = (1, n, extra)
    for b, (n, per) in {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}.items():
        t[b] = (3, n, per)
    return t


_MSGPACK = _msgpack_table()


def _nests_deeper(data: bytes, limit: int) -> bool:
    """Whether msgpack `data` has arrays/maps more than `limit` deep: one pass, no recursion. Bytes
    that are not msgpack stop the scan (False): the decoder rejects them."""
    open_items: list[int] = []  # items still to come in each open array/map, innermost last
    i, n = 0, len(data)
    while i < n:
        entry = _MSGPACK[data[i]]
        if entry is None:
            return False
        form, a, b = entry
        i += 1
        if form == 1:  # length-prefixed: str, bin, ext
            if i + a > n:
                return False
            i += a + b + int.from_bytes(data[i:i + a], "big")
        elif form == 0:
            i += a
        if open_items:
            open_items[-1] -= 1
        if form >= 2:  # an array or a map opens
            if len(open_items) >= limit:
                return True
            items = b
            if form == 3:
                if i + a > n:
                    return False
                items = b * int.from_bytes(data[i:i + a], "big")
                i += a
            if items:
                open_items.append(items)
                continue
        while open_items and open_items[-1] == 0:
            open_items.pop()
    return False


def decode_command(keys: Keys, key: str, payload: bytes, limits: dict[str, AxisInfo] | None = None):
    """A command that arrived on `key` (cmd/<master>/<name>): its name and its validated message,
    whose header must name the key's master (the identity access control let publish there)."""
    name = key.rsplit("/", 1)[-1]
    kind = COMMANDS.get(name)
    if kind is None:
        raise ProtocolError(f"no command {name!r} on {key}")
    msg = decode(kind, payload, limits)
    master = keys.master_of(key)
    if msg.header.master != master:
        raise ProtocolError(f"header.master {msg.header.master!r} is not the key's master {master!r}")
    return name, msg


def _finite(value: float, what: str) -> None:
    if not math.isfinite(value):
        raise ProtocolError(f"{what} is not a finite number ({value})")


def _check_header(h: Header, kind: type) -> None:
    if not h.master or len(h.master) > 64:
        raise ProtocolError("header.master must be 1-64 characters")
    if h.seq < 0 or h.epoch < 0:
        raise ProtocolError("header.seq and header.epoch must be >= 0")
    _finite(h.sent, "header.sent")
    _finite(h.validity_ms, "header.validity_ms")
    if h.validity_ms <= 0:
        raise ProtocolError(f"header.validity_ms must be > 0 (got {h.validity_ms})")
    if kind is Jog and h.validity_ms > MAX_JOG_VALIDITY_MS:
        raise ProtocolError(f"jog validity {h.validity_ms} ms exceeds {MAX_JOG_VALIDITY_MS} ms")


def _check_ranges(msg, limits: dict[str, AxisInfo]) -> None:
    if isinstance(msg, Jog):
        for axis, vel in msg.velocity.items():
            info = _axis(limits, axis)
            _finite(vel, f"jog velocity of {axis}")
            if abs(vel) > info.max_speed * (1 + 1e-9):
                raise ProtocolError(f"jog velocity {vel} {info.unit}/s of {axis} exceeds max {info.max_speed}")
    elif isinstance(msg, MoveTo):
        _finite(msg.speed, "move speed")
        if not 0 < msg.speed <= 1:
            raise ProtocolError(f"move speed {msg.speed} must be in (0, 1]")
        for axis, target in msg.target.items():
            info = _axis(limits, axis)
            _finite(target, f"move target of {axis}")
            if not info.min <= target <= info.max:
                raise ProtocolError(f"move target {target} of {axis} outside [{info.min}, {info.max}] {info.unit}")


def _check_contact(msg: Contact) -> None:
    if len(msg.force) != 3:
        raise ProtocolError(f"contact force needs 3 components (got {len(msg.force)})")
    for f in msg.force:
        _finite(f, "contact force")
    _finite(msg.at, "contact position")
    if math.sqrt(sum(f * f for f in msg.force)) > MAX_CONTACT_FORCE:
        raise ProtocolError(f"contact force above {MAX_CONTACT_FORCE} N")


def _check_quaternion(q: list[float], what: str) -> None:
    if len(q) != 4:
        raise ProtocolError(f"{what} needs 4 components w, x, y, z (got {len(q)})")
    for x in q:
        _finite(x, what)
    if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-3:
        raise ProtocolError(f"{what} is not a unit quaternion")


def _check_em(msg: EmSample) -> None:
    if msg.seq < 0:
        raise ProtocolError("EM frame number must be >= 0")
    _finite(msg.stamp, "EM stamp")
    names = set()
    for s in msg.sensors:
        if not s.name or s.name in names:
            raise ProtocolError(f"EM sensor name {s.name!r} is empty or repeated")
        names.add(s.name)
        if s.state not in EM_STATES:
            raise ProtocolError(f"EM sensor {s.name}: unknown state {s.state!r}")
        if len(s.position) != 3 or len(s.orientation) != 4:
            raise ProtocolError(f"EM sensor {s.name}: position needs 3 and orientation 4 components")
        if s.state == "ok":  # NaN only where the tracker says the sensor has no pose
            for x in s.position:
                _finite(x, f"EM sensor {s.name} position")
            _check_quaternion(s.orientation, f"EM sensor {s.name} orientation")


def _check_em_truth(msg: EmTruth) -> None:
    _check_quaternion(msg.rotation, "EM truth rotation")
    for name in ("translation", "tip_position", "tip_direction", "tip_up"):
        values = getattr(msg, name)
        if len(values) != 3:
            raise ProtocolError(f"EM truth {name} needs 3 components")
        for x in values:
            _finite(x, f"EM truth {name}")


_ACTION_NAMES = frozenset(a.value for a in ActionName)
_TO_SLAVE = frozenset(COMMANDS.values()) | {Contact}  # what the slave decodes: size- and depth-capped


def _axis(limits: dict[str, AxisInfo], axis: str) -> AxisInfo:
    try:
        return limits[axis]
    except KeyError:
        raise ProtocolError(f"unknown axis {axis!r}") from None
