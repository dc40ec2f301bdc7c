"""The console model: what the operator sees of the robot, and what the operator may ask of it.

Thread model: link callbacks decode and append to `_inbox`; `poll()` runs on the GUI thread,
drains it, updates state and emits `changed`. The heartbeat comes from a keeper process of its own
(console.wire.heartbeat) that beats only while `poll()` keeps running; a ticker thread refreshes held jogs,
each valid for no longer than the jog validity after the GUI thread's last poll. So a frozen console
goes silent, its jogs expire, and the slave's watchdog stops the robot. The e-stop has a path of its
own (console.wire.estop). Registration and targeting live in console.nav.navigation, the session's recording
in console.recording.session: this class routes the operator's commands to them and hands every
message in and out to the recording where it passes (a queue append that never blocks).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import platform
import sys
import threading
import time
import traceback
from collections import OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path

import msgspec

from console import __version__
from console import commands as c
from console.config import ConsoleConfig
from console.events import Signal
from console.history import JointHistory
from console.nav.airway import Airway
from console.nav.em import EmTrack
from console.nav.navigation import Navigation
from console.nav.registration import Registration
from console.recording.recorder import Recorder, topic_of
from console.scene import SceneFeed
from console.recording.session import SessionRecording
from console.video import VideoFeed
from console.wire import protocol as p
from console.wire.estop import EStopPath
from console.wire.heartbeat import Heartbeats
from console.wire.link import Link
from console.wire.priority import raise_priority
from console.wire.robot import Robot
from console.wire.zenoh_config import link_security

log = logging.getLogger(__name__)

_MOTION_STATES = (p.State.READY.value, p.State.MOVING.value)
_STOP_STATES = (p.State.PROTECTIVE_STOP.value, p.State.FAULT.value, p.State.ESTOP.value)
_LATENCY_WINDOW = 100
CONSOLE_NICE = -5  # above the machine's other work, below the heartbeat keeper and the robot (-10)
CLOSE_SAVE_S = 5.0  # at exit, close() waits at most this long for a recording to finish saving


@dataclass(frozen=True)
class Permission:
    allowed: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.allowed


class ConsoleModel:
    def __init__(self, cfg: ConsoleConfig, link: Link, clock=time.monotonic, wall_clock=time.time):
        self.cfg = cfg
        self.link = link
        self.keys = p.Keys(cfg.robot_id)
        self.master_id = cfg.master_id
        self.epoch = int(time.time() * 1000)
        self._clock = clock

        # What we know of the robot (GUI thread only).
        self.slave_alive = False
        self.info: p.RobotInfo | None = None
        self.robot: Robot | None = None  # the info with the documented defaults for what it omits
        self.limits: dict[str, p.AxisInfo] = {}
        self.joints: p.JointState | None = None
        self.history = JointHistory()  # the last 30 s of joint telemetry, for the plots
        self.axes: dict[str, p.AxisState] = {}
        self.status: p.Status | None = None
        self.tip: p.TipState | None = None  # the slave's rod model: tip pose, contact force, deflection
        self.video = VideoFeed(wall_clock)  # the bronchoscope camera, decoded off the GUI thread
        self.airway = Airway.load(cfg.navigation.airway or None)  # the map's tree and the planner's graph
        self.em = EmTrack(clock)  # the EM tracker: newest sample, sensor health, stale watchdog, tip trail
        self._em_health: tuple = ()
        self.registration = Registration(self.airway)  # EM tracker → airway, "none" until the operator makes one
        self.navigation = Navigation(self.em, self.registration)  # the registered tip, the plan, the guidance
        self._navigation_due = False
        self.last_telemetry = -1e9
        self.latency_ms: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self.heartbeats: Heartbeats | None = None  # the heartbeat keeper process (a live link only)
        self.heartbeat_heard = False  # the slave echoed one of our heartbeats since it appeared
        self._estop: EStopPath | None = None
        self.rejected_incoming = 0
        self.telemetry_count = 0  # joint-state samples received
        self.speed_preset = "normal" if "normal" in cfg.speed_presets else next(iter(cfg.speed_presets))
        self.step_mode = False

        self.changed = Signal()  # emitted by poll() when anything shown may have changed
        self.em_sample = Signal()  # (sample) each EM sample, in order, as poll() takes it
        self.notice = Signal()  # (text, level) for the operator: refusals, errors
        self.rec = SessionRecording(self.session_metadata)
        self.scene = SceneFeed(self)  # Foxglove's 3D channels, while recorded or watched live
        self.notice.connect(lambda text, level: self._record_event("notice", level, text=text))

        self._inbox: deque = deque()
        self._lock = threading.Lock()  # _sent and _held are shared with the ticker thread
        self._send_lock = threading.Lock()  # sequence numbers leave in the order they are given
        self._seq = 0  # even: this process's commands (the heartbeat keeper's are odd)
        self._sent: OrderedDict[int, float] = OrderedDict()
        self._held: dict[tuple[str, int], None] = {}
        self._program: dict[str, float] = {}  # a program's jog (c.JogVelocity), valid until _program_until
        self._program_until = 0.0
        self.last_jog: p.Jog | None = None  # the newest jog sent (what a program's command became on the wire)
        self._last_poll = time.monotonic()  # the GUI thread's last poll (the real clock: threads compare it)
        self._gui_thread = threading.get_ident()  # the thread that polls (set again at each poll)
        self._stalled = False
        self.stalls = 0  # times the GUI thread stalled past gui_stall_ms and the heartbeats stopped
        self._asked_control = False
        self._last_echo = -1
        self._last_refusal_seen: p.Refusal | None = None
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        k = self.keys
        on_joints = self._hand_on("joints", p.JointState, k.joints, k.joints)
        on_status = self._hand_on("status", p.Status, k.status, k.status, then=self._saw_status)
        on_tip = self._hand_on("tip", p.TipState, k.tip, k.tip)
        on_em = self._hand_on("em", p.EmSample, k.em, k.em)
        self.link.subscribe(k.joints, lambda key, payload: on_joints(payload))
        self.link.subscribe(k.tip, lambda key, payload: on_tip(payload))
        self.link.subscribe(k.em, lambda key, payload: on_em(payload))
        self.link.subscribe(k.camera, lambda key, payload: self._on_camera(payload))
        self.link.subscribe(k.status, lambda key, payload: on_status(payload))
        self.link.watch_liveliness(k.slave_alive, self._on_slave_alive)
        if self.link.read_only:  # a replay: no robot to announce ourselves to, no heartbeats
            return
        self.link.declare_token(k.master_alive(self.master_id))
        # The GUI thread's polls keep the heartbeat going: on a busy machine they come first.
        raised, how = raise_priority(CONSOLE_NICE)
        (log.info if raised else log.warning)("console priority: %s", how)
        self._estop = EStopPath(self.link.urgent_publisher(k.command("estop", self.master_id)), self._estop_payload)
        self.heartbeats = self.link.start_heartbeats(
            k.command("heartbeat", self.master_id), self.master_id, self.epoch, self.cfg.heartbeat_hz,
            self.cfg.jog_validity_ms, self.cfg.gui_stall_ms)
        self._ticker = threading.Thread(target=self._tick_loop, name="console-ticker", daemon=True)
        self._ticker.start()

    def close(self) -> None:
        self._stop.set()
        if self._ticker:
            self._ticker.join(timeout=1.0)
        if self.heartbeats is not None:
            self.heartbeats.close()
        if self._estop is not None:
            self._estop.close()
        self.link.close()
        self.video.close()
        self.stop_recording()
        rec = self.recorder  # the window is closing: here the file may be waited for, bounded
        if rec is not None and not rec.wait(CLOSE_SAVE_S):
            log.warning("recording %s still saving after %g s; left unfinished (bronchoconsole recover "
                        "makes it whole)", rec.path, CLOSE_SAVE_S)

    # -- link callbacks (link threads): decode, timestamp and hand on -----------------------------
    def _hand_on(self, tag: str, kind: type, what: str, key: str = "", then=None):
        """A callback (payload, error) that decodes `kind` into the inbox as `tag`, or files why not;
        with `key`, a good message is also recorded on that key's topic; `then(msg)` sees it first."""
        topic = topic_of(key, self.cfg.robot_id) if key else ""

        def callback(payload: bytes | None, error: str = "") -> None:
            if payload is None:
                self._inbox.append(("error", self._clock(), f"{what}: {error}"))
                return
            try:
                msg = p.decode(kind, payload)
            except p.ProtocolError as exc:
                self._inbox.append(("bad", self._clock(), f"{what}: {exc}"))
                return
            if then is not None:
                then(msg)
            self._inbox.append((tag, self._clock(), msg))
            if topic:
                self._record(topic, msg, len(payload))
        return callback

    def _on_camera(self, payload: bytes) -> None:
        try:
            frame = p.decode(p.CameraFrame, payload)
        except p.ProtocolError as exc:
            self._inbox.append(("bad", self._clock(), f"camera frame: {exc}"))
            return
        self.video.offer(frame)
        self._record("/state/camera", frame, len(payload))

    def _saw_status(self, st: p.Status) -> None:
        if st.state == p.State.ESTOP.value and self._estop is not None:
            self._estop.confirm()  # here, not at the next poll: the repeats stop at once

    def _on_slave_alive(self, key: str, alive: bool) -> None:
        self._inbox.append(("slave_alive", self._clock(), alive))

    # -- GUI thread ----------------------------------------------------------------------------
    def poll(self) -> None:
        """Drain what the link delivered; emit `changed`. Call it often (e.g. 60 Hz) on one thread."""
        self._last_poll = time.monotonic()
        self._gui_thread = threading.get_ident()
        if self.heartbeats is not None:
            self.heartbeats.gui_alive()
        was_connected = self.connected
        dirty = False
        while self._inbox:
            kind, t, item = self._inbox.popleft()
            dirty = True
            if kind == "joints":
                self._take_joints(t, item)
            elif kind == "status":
                self._take_status(item)
            elif kind == "tip":
                self.tip = item
            elif kind == "em":
                self.em.take(item, t)
                self._navigation_due = True
                self.em_sample.emit(item)
            elif kind == "slave_alive":
                self.slave_alive = item
                self.heartbeat_heard = False
                if item:
                    self._asked_control = False
                    self.link.request(self.keys.info, None, self.cfg.request_timeout_s,
                                      self._hand_on("info", p.RobotInfo, "robot info", self.keys.info))
                else:  # what the robot said no longer holds: a restarted one starts afresh
                    log.warning("robot %s disappeared", self.cfg.robot_id)
                    self.status = self.info = self.robot = None
            elif kind == "info":
                self.info, self.robot = item, Robot.from_info(item)
                self.limits = self.robot.axes
                self.navigation.use_robot(self.robot)
                log.info("robot %s: %s", item.robot_id, item.software)
                if self.robot.note:
                    self.notice.emit(self.robot.note, "warning")
                self.rec.robot_info(item)
            elif kind == "reply":
                if not item.ok:
                    self.notice.emit(f"{item.action} refused: {item.reason}", "warning")
            elif kind == "error":
                self.notice.emit(item, "error")
            elif kind == "bad":
                self.rejected_incoming += 1
                log.warning("rejected incoming message %s", item)
        if self._navigation_due:
            self._update_navigation()
        em_health = (self.em.stale, tuple(self.em.health.items()))
        if em_health != self._em_health:  # the watchdog fires with no message arriving
            self._em_health = em_health
            dirty = True
        if self.connected != was_connected:
            dirty = True
            log.info("link to robot %s", "up" if self.connected else "down")
            self._record_event("link", "up" if self.connected else "down", {"robot_id": self.cfg.robot_id})
        changed, said = self.rec.state_change()
        dirty |= changed
        if said is not None:
            self.notice.emit(*said)
        if self.heartbeats is not None:  # the keeper's heartbeats, recorded as they went on the wire
            for beat in self.heartbeats.sent_since_last_call():
                self._record("/cmd/heartbeat", beat)
        if self._estop is not None and self._estop.unconfirmed:
            self._estop.unconfirmed = False
            self.notice.emit(f"E-STOP NOT CONFIRMED: the robot's status did not show ESTOP within "
                             f"{self._estop.give_up_s:.0f} s", "error")
        self._maybe_take_control()
        if (self._held or self._program) and not self.permission("jog"):
            with self._lock:
                self._held.clear()
                self._program.clear()
            dirty = True
        if dirty:
            self.changed.emit()

    def _take_joints(self, arrival: float, js: p.JointState) -> None:
        self.joints = js
        self.history.append(js)
        self.telemetry_count += 1
        self.axes = {a.name: a for a in js.axes}
        self.last_telemetry = arrival
        if js.echo_master == self.master_id:
            if js.echo_seq % 2:  # one of the keeper's heartbeats: the slave hears this console
                self.heartbeat_heard = True
                sent = self.heartbeats.sent_at(js.echo_seq) if self.heartbeats is not None else None
                if sent is not None and js.echo_seq != self._last_echo:
                    self.latency_ms.append((arrival - sent) * 1e3)
            else:
                with self._lock:
                    sent = self._sent.pop(js.echo_seq, None)
                if sent is not None:
                    self.latency_ms.append((arrival - sent) * 1e3)
            self._last_echo = js.echo_seq

    def _take_status(self, st: p.Status) -> None:
        if self.status is None or st.state != self.status.state:
            (log.warning if st.state in _STOP_STATES else log.info)("robot %s: %s", st.state, st.reason)
        self.status = st
        r = st.last_refusal
        if r is not None and r.master == self.master_id and r != self._last_refusal_seen:
            self._last_refusal_seen = r
            self.notice.emit(f"refused: {r.reason}", "warning")

    def _maybe_take_control(self) -> None:
        """Once per connection: ask for control if nobody holds it (config take_control_on_connect)."""
        if (self._asked_control or not self.connected or self.status is None or self.link.read_only
                or not self.heartbeat_heard):  # control first when the slave hears us: an enable then holds
            return
        self._asked_control = True
        if self.cfg.take_control_on_connect and self.status.holder == "":
            self._send_action(p.ActionName.TAKE_CONTROL)

    # -- what the operator may do ----------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return (self.slave_alive and self.info is not None
                and self._clock() - self.last_telemetry < self.cfg.telemetry_stale_ms * 1e-3)

    @property
    def link_security(self) -> str:
        """How the link to the robot is protected: "tls" (mutual TLS, this console's certificate),
        "loopback" (plain, this machine only), "insecure" (plain beyond loopback: anyone on that
        network can command the robot), "" for a replay (no link)."""
        return "" if self.link.read_only else link_security(self.cfg.connect)

    @property
    def state(self) -> str:
        return self.status.state if (self.status and self.connected) else "OFFLINE"

    @property
    def force_level(self) -> str:
        """"ok", "warning" or "limit" for the tip contact force, by the slave's thresholds."""
        if self.tip is None or self.robot is None:
            return "ok"
        if self.tip.force >= self.robot.force_limit:
            return "limit"
        return "warning" if self.tip.force >= self.robot.force_warning else "ok"

    @property
    def holder(self) -> str:
        return self.status.holder if self.status else ""

    @property
    def has_control(self) -> bool:
        return self.connected and self.holder == self.master_id

    @property
    def round_trip_ms(self) -> float | None:
        if not self.latency_ms:
            return None
        ordered = sorted(self.latency_ms)
        return ordered[len(ordered) // 2]

    def permission(self, what: str) -> Permission:
        """May the operator do `what` now? `what` is "jog", "move", "record" or an ActionName value."""
        if self.link.read_only:
            return Permission(False, self.link.read_only)
        if what == "record":  # one file at a time: the last one is finished before another starts
            return Permission(not self.saving, self.rec.busy_reason)
        if what == p.ActionName.ESTOP.value:
            return Permission(True)  # always offered; delivery is reported if the link is down
        if not self.connected:
            return Permission(False, "no connection to the robot")
        st = self.status
        if st is None:
            return Permission(False, "waiting for robot status")
        if what == p.ActionName.TAKE_CONTROL.value:
            return Permission(self.holder != self.master_id, "you hold control")
        if self.holder != self.master_id:
            return Permission(False, f"observer: control is held by {self.holder}" if self.holder else "take control first")
        s = st.state
        if what == p.ActionName.RELEASE_CONTROL.value:
            return Permission(True)
        if what in ("jog", "move"):
            if s not in _MOTION_STATES:  # the slave's own words say why
                return Permission(False, f"{s.replace('_', ' ').lower()}: {st.reason}")
            return Permission(st.homed, "home the robot first")
        if what == p.ActionName.ENABLE.value:
            if not self.heartbeat_heard:
                return Permission(False, "the robot does not hear this console's heartbeat")
            return Permission(s in ("DISABLED", "PROTECTIVE_STOP"), f"already {s}")
        if what == p.ActionName.DISABLE.value:
            return Permission(s in ("READY", "MOVING", "HOMING", "PROTECTIVE_STOP"), f"not enabled ({s})")
        if what == p.ActionName.HOME.value:
            return Permission(s == "READY", "enable first" if s == "DISABLED" else f"cannot home in {s}")
        if what == p.ActionName.RESET.value:
            return Permission(s in ("ESTOP", "FAULT"), "nothing to reset")
        return Permission(False, f"unknown command {what}")

    def held(self) -> set[tuple[str, int]]:
        with self._lock:
            return set(self._held)

    # -- commands from the view ------------------------------------------------------------------
    def submit(self, cmd: c.Command) -> None:
        self._record_event("command", type(cmd).__name__, dataclasses.asdict(cmd))
        if isinstance(cmd, c.JogPress):
            self._jog_press(cmd.axis, cmd.direction)
        elif isinstance(cmd, c.JogRelease):
            self._jog_release(cmd.axis, cmd.direction)
        elif isinstance(cmd, c.ReleaseAllJogs):
            with self._lock:
                had = bool(self._held)
                self._held.clear()
            if had:
                self._send_jog()
        elif isinstance(cmd, c.SetSpeed):
            if cmd.preset not in self.cfg.speed_presets:
                raise ValueError(f"unknown speed preset {cmd.preset!r}")
            self.speed_preset = cmd.preset
            self._send_jog()  # held axes take the new speed at once
        elif isinstance(cmd, c.SetStepMode):
            self.step_mode = cmd.enabled
        elif isinstance(cmd, c.JogVelocity):
            self._jog_velocity(cmd.velocity)
        elif isinstance(cmd, c.MoveAxes):
            self._move_axes(cmd.target, cmd.speed)
        elif isinstance(cmd, c.SetRecording):
            perm = self.permission("record")
            if cmd.enabled and not perm:
                self.notice.emit(f"record: {perm.reason}", "warning")
                return
            self.start_recording() if cmd.enabled else self.stop_recording()
        elif isinstance(cmd, (c.RecordLandmark, c.RefineRegistration, c.ResetRegistration)):
            self._register(cmd)
            self._update_navigation()
        elif isinstance(cmd, c.PickTarget):
            self._pick_target(cmd)
        elif isinstance(cmd, c.RequestAction):
            if cmd.action is p.ActionName.ESTOP:
                self._send_estop()
                return
            perm = self.permission(cmd.action.value)
            if not perm:
                self.notice.emit(f"{cmd.action.value}: {perm.reason}", "warning")
                return
            self._send_action(cmd.action)
        else:
            raise TypeError(f"not a console command: {cmd!r}")
        self.changed.emit()

    # -- navigation ------------------------------------------------------------------------------
    def _update_navigation(self) -> None:
        """The registered tip and the guidance from the newest EM sample, with the drive's bend and how
        far the forceps stand out of the working channel (delivered − channel length)."""
        self._navigation_due = False
        bend = self.axes["bend"].measured if "bend" in self.axes else None
        protrusion = 0.0
        if "forceps" in self.axes and self.robot is not None and self.robot.channel_length > 0:
            protrusion = max(0.0, self.axes["forceps"].measured - self.robot.channel_length)
        self.navigation.update(protrusion, bend)

    def _pick_target(self, cmd: c.PickTarget) -> None:
        try:
            plan = (self.navigation.retarget() if cmd.projection == "nodule"
                    else self.navigation.pick(cmd.projection, cmd.a, cmd.b))
        except ValueError as exc:
            self.notice.emit(f"target: {exc}", "warning")
            return
        self.notice.emit(f"target set beyond {plan.names[-1]}: {plan.summary()['route_mm']} mm along the airways", "info")
        self._record_event("target", "set", plan.summary())
        self._update_navigation()

    def _register(self, cmd) -> None:
        """Landmark, refine or reset. What was done is an operator event; what could not be, a notice."""
        if isinstance(cmd, c.ResetRegistration):
            problem, detail = self.navigation.reset_registration()
        elif isinstance(cmd, c.RecordLandmark):
            problem, detail = self.navigation.record_landmark(cmd.name)
        else:
            problem, detail = self.navigation.refine_registration()
        if problem:
            self.notice.emit(problem, "warning")
        if detail is not None:
            reg = self.registration
            log.info("registration %s (FRE %s mm, residual %s mm)", reg.state, reg.fre_mm, reg.residual_mm)
            self._record_event("registration", reg.state, {**detail, **reg.summary()})

    def _jog_press(self, axis: str, direction: int) -> None:
        if axis not in p.AXES or direction not in (-1, 1):
            raise ValueError(f"bad jog {axis} {direction}")
        perm = self.permission("jog")
        if not perm:
            self.notice.emit(f"jog: {perm.reason}", "warning")
            return
        if self.step_mode:
            self._step(axis, direction)
            return
        with self._lock:
            self._held[(axis, direction)] = None
        self._send_jog()

    def _jog_release(self, axis: str, direction: int) -> None:
        with self._lock:
            if (axis, direction) not in self._held:
                return
            del self._held[(axis, direction)]
        self._send_jog()

    def _step(self, axis: str, direction: int) -> None:
        limit = self.limits[axis]
        start = self.axes[axis].commanded if axis in self.axes else limit.home
        target = min(limit.max, max(limit.min, start + direction * self.cfg.step[axis]))
        self._send_move({axis: target}, self.cfg.speed_presets[self.speed_preset])

    def _send_move(self, target: dict[str, float], speed: float) -> None:
        self._publish("move", lambda: p.MoveTo(
            v=p.PROTOCOL_VERSION, header=self._header(10_000.0), target=target, speed=speed))

    def _checked(self, values: dict[str, float], what: str, bound) -> dict[str, float]:
        """`values` per axis, each finite and within `bound(info) -> (lo, hi)`, else ValueError."""
        for axis, x in values.items():
            info = self.limits.get(axis)
            if info is None:
                raise ValueError(f"{what}: unknown axis {axis!r}" if axis not in p.AXES
                                 else f"{what}: no robot info yet for {axis}")
            lo, hi = bound(info)
            if not (math.isfinite(x) and lo <= x <= hi):
                raise ValueError(f"{what} {x} {info.unit} of {axis} outside [{lo}, {hi}]")
        return dict(values)

    def _jog_velocity(self, velocity: dict[str, float]) -> None:
        velocity = self._checked(velocity, "jog velocity", lambda a: (-a.max_speed, a.max_speed))
        perm = self.permission("jog")
        if not perm:
            with self._lock:
                self._program.clear()
            if velocity:
                self.notice.emit(f"jog: {perm.reason}", "warning")
            return
        with self._lock:
            self._program = velocity
            self._program_until = self._clock() + self.cfg.jog_validity_ms * 1e-3
        self._send_jog()

    def _move_axes(self, target: dict[str, float], speed: float) -> None:
        target = self._checked(target, "move target", lambda a: (a.min, a.max))
        if not 0 < speed <= 1:
            raise ValueError(f"move speed {speed} must be in (0, 1]")
        perm = self.permission("move")
        if not perm:
            self.notice.emit(f"move: {perm.reason}", "warning")
            return
        self._send_move(target, speed)

    # -- sending ---------------------------------------------------------------------------------
    def _header(self, validity_ms: float, remember: bool = False) -> p.Header:
        """The next header. Call with _send_lock held when the message is published right after."""
        with self._lock:
            self._seq += 2
            if remember:
                self._sent[self._seq] = self._clock()
                while len(self._sent) > 512:
                    self._sent.popitem(last=False)
            return p.Header(master=self.master_id, epoch=self.epoch, seq=self._seq,
                            sent=time.time(), validity_ms=validity_ms)

    def _publish(self, name: str, make):
        """Build command `name` around a fresh header and publish it, atomically with respect to order."""
        if self.link.read_only:
            return
        with self._send_lock:
            msg = make()
            payload = p.encode(msg)
            self.link.publish(self.keys.command(name, self.master_id), payload)
            self._record(f"/cmd/{name}", msg, len(payload))
            return msg

    def jog_velocities(self) -> dict[str, float]:
        """What held buttons and a running program's jog ask for together, each within max speed."""
        frac = self.cfg.speed_presets[self.speed_preset]
        with self._lock:
            held = list(self._held)
            vel = dict(self._program) if self._clock() < self._program_until else {}
        for axis, direction in held:
            if axis in self.limits:
                vmax = self.limits[axis].max_speed
                vel[axis] = max(-vmax, min(vmax, vel.get(axis, 0.0) + direction * vmax * frac))
        return vel

    def _send_jog(self, refresh: bool = False) -> None:
        """The jog the held buttons and a program ask for now. A `refresh` (the ticker's, for held buttons)
        acts no longer than the jog validity after the GUI thread's last poll: a frozen GUI cannot keep an
        axis moving. Any other jog comes from the GUI thread itself, alive: the full validity."""
        if not self.slave_alive:
            return
        validity = self.cfg.jog_validity_ms
        if refresh:
            validity -= 1e3 * (time.monotonic() - self._last_poll)
            if validity < 1.0:
                return
        # The velocities are read under the send lock, so the newest held set leaves last.
        self.last_jog = self._publish("jog", lambda: p.Jog(
            v=p.PROTOCOL_VERSION, header=self._header(validity, remember=True),
            velocity=self.jog_velocities()))

    def _send_estop(self) -> None:
        """Out now on its own path and repeated until the status shows it; said when it cannot go."""
        if self._estop is None:
            perm = self.permission(p.ActionName.ESTOP.value)
            self.notice.emit(f"estop: {perm.reason or 'no link'}", "error")
            return
        log.warning("E-STOP")
        self._estop.trigger()
        if not self.slave_alive:
            self.notice.emit("E-STOP NOT DELIVERED: no connection to the robot", "error")
        self.changed.emit()

    def _estop_payload(self) -> bytes:
        msg = p.EStop(v=p.PROTOCOL_VERSION, header=self._header(1000.0))
        payload = p.encode(msg)
        self._record("/cmd/estop", msg, len(payload))
        return payload

    def _send_action(self, action: p.ActionName) -> None:
        msg = p.Action(v=p.PROTOCOL_VERSION, header=self._header(1000.0), action=action.value)
        log.info("action %s", action.value)
        payload = p.encode(msg)
        self.link.request(self.keys.command("action", self.master_id), payload, self.cfg.request_timeout_s,
                          self._hand_on("reply", p.ActionReply, action.value, "/cmd/action/reply"))
        self._record("/cmd/action", msg, len(payload))

    # -- recording (console.recording.session) ---------------------------------------------------
    @property
    def recorder(self) -> Recorder | None:
        return self.rec.recorder

    @property
    def recording(self) -> bool:
        return self.rec.recording

    @property
    def saving(self) -> bool:
        return self.rec.saving

    def start_recording(self, path: str | Path | None = None, **options) -> Recorder:
        return self.rec.start(path, self.info, **options)

    def stop_recording(self, wait_s: float = 0.0) -> None:
        self.rec.stop(wait_s)

    def session_metadata(self) -> dict:
        """The recording's "session" metadata record: software, where it ran, configuration, phantom."""
        phantom = self.airway.generator  # parsed once at start: a JSON parse here held the GIL past a heartbeat
        return {
            "software": f"bronchoconsole {__version__}",
            "protocol_version": str(p.PROTOCOL_VERSION),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "robot_id": self.cfg.robot_id,
            "master_id": self.master_id,
            "epoch": str(self.epoch),
            "endpoint": self.cfg.connect,
            "host": platform.node(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "config": msgspec.to_builtins(self.cfg),
            "phantom": {"file": self.cfg.navigation.airway or "phantom/default.json", **phantom},
            "phantom_seed": str(phantom.get("params", {}).get("seed", "")),
        }

    def _record(self, topic: str, msg, size: int = 256) -> None:
        self.rec.record(topic, msg, size)

    def _record_event(self, kind: str, name: str, args: dict | None = None, text: str = "") -> None:
        self.rec.event(kind, name, args, text)

    def heartbeat_intervals_ms(self, last: int = 3000) -> list[float]:
        """The intervals between the heartbeats sent (ms), the last minute by default; the slave stops
        the robot past its watchdog (100 ms)."""
        return self.heartbeats.intervals_ms(last) if self.heartbeats is not None else []

    def _gui_stack(self) -> str:
        """Where the GUI thread is now: the last frames of its Python stack (what held it up)."""
        frame = sys._current_frames().get(self._gui_thread)
        return "".join(traceback.format_stack(frame, limit=8)) if frame is not None else "(no Python frame)"

    def _tick_loop(self) -> None:
        """Refresh held jogs at heartbeat_hz; say when the GUI thread stalls and the heartbeats stop."""
        period = 1.0 / self.cfg.heartbeat_hz
        next_t = time.monotonic()
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += period
            if time.monotonic() - next_t > 1.0:
                next_t = time.monotonic()
            stalled = self.heartbeats is not None and self.heartbeats.stalled
            if stalled != self._stalled:
                self._stalled = stalled
                self.stalls += stalled
                if self.slave_alive:  # else there were no heartbeats to stop (e.g. the window is being built)
                    if stalled:
                        log.warning("GUI thread stalled: heartbeats stopped; it is in:\n%s", self._gui_stack())
                    else:
                        log.info("GUI thread responsive: heartbeats resumed")
            with self._lock:
                holding = bool(self._held)
            if holding:
                self._send_jog(refresh=True)
