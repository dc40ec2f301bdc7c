"""The slave controller: state machine, safety authority and axes, stepped by the server's loop.

Pure logic with an explicit clock (`now`, monotonic seconds), so tests can drive it in simulated
time. The server feeds it decoded commands and liveliness events and publishes its snapshots.

States (console.wire.protocol.State):
    DISABLED --enable--> READY --home--> HOMING --(axes at home)--> READY <-> MOVING
    READY/MOVING/HOMING --heartbeat silence or holder lost--> PROTECTIVE_STOP (latched; enable clears)
    any --estop--> ESTOP (controlled stop, then drives off; latched; reset -> DISABLED)
    enabled --following error--> FAULT (drives off; reset -> DISABLED)
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from backend_sim.axes import Axis
from backend_sim.config import SimConfig
from console.wire.protocol import (
    AXES, PROTOCOL_VERSION, Action, ActionName, ActionReply, AxisState, EStop, Fault, Heartbeat, Jog,
    JointState, MoveTo, Refusal, State, Status,
)

log = logging.getLogger("backend_sim.controller")

ENABLED = (State.READY, State.MOVING, State.HOMING)
ReplyFn = Callable[[ActionReply], None]


@dataclass
class _Pending:
    due: float
    msg: object
    reply: ReplyFn | None = None


@dataclass
class _StreamTrack:
    epoch: int = -1
    seq: int = -1


@dataclass
class Counters:
    rejected: dict[str, int] = field(default_factory=dict)  # malformed, per key
    stale: int = 0  # out-of-order or repeated sequence numbers dropped


class Controller:
    def __init__(self, cfg: SimConfig, now: float = 0.0):
        self.cfg = cfg
        self.axes = {name: Axis(cfg.axes[name]) for name in AXES}
        self.state = State.DISABLED
        self.reason = "powered up: enable, then home"
        self.homed = False
        self.drives_on = False
        self.holder = ""
        self.faults: list[Fault] = []
        self.last_refusal: Refusal | None = None
        self.counters = Counters()
        self.echo_master = ""
        self.echo_seq = -1
        self.last_heartbeat = now
        self.status_changed = True
        self.telemetry_due = False  # a command was applied since the last joint-state snapshot
        self._inbox: deque[_Pending] = deque()
        self._streams: dict[tuple[str, type], _StreamTrack] = {}
        self._alive: set[str] = set()
        self.contact_force = 0.0  # N, on the tip, from the rod model (set by the server)
        self.advance_limit = -1.0  # axial mm the airway lets the scope reach (-1: none), and why
        self.advance_reason = ""
        self._latency = cfg.command_latency_ms * 1e-3
        self._dt = 1.0 / cfg.loop_hz

    # -- inputs (called from the server's loop thread) ---------------------------------------
    def submit(self, now: float, msg, reply: ReplyFn | None = None) -> None:
        """A decoded, validated command that arrived at `now`; it acts after the command latency."""
        self._inbox.append(_Pending(now + self._latency, msg, reply))

    def master_alive(self, master: str, alive: bool) -> None:
        if alive:
            self._alive.add(master)
            return
        self._alive.discard(master)
        if master == self.holder:
            self.holder = ""
            self.status_changed = True
            if self.state in ENABLED:
                self._protective_stop(f"control holder {master} disappeared")

    def set_contact(self, force: float, advance_limit: float = -1.0, reason: str = "") -> None:
        """From the tip model: the wall's force on the tip, and how far the airway lets the scope go."""
        self.contact_force = force
        self.advance_limit, self.advance_reason = advance_limit, reason

    def credit_deaf_time(self, seconds: float) -> None:
        """The loop could not listen for `seconds` (the simulator's own process was held up on a busy
        machine): heartbeats sent meanwhile wait to be handed on, so that time is not the master's
        silence. A frozen master is still stopped; later by at most the time this process lost."""
        self.last_heartbeat += seconds

    def reject(self, key: str) -> None:
        self.counters.rejected[key] = self.counters.rejected.get(key, 0) + 1
        self.status_changed = True

    # -- the loop ------------------------------------------------------------------------------
    def apply_due(self, now: float) -> None:
        """Apply the commands whose latency has elapsed (also between ticks, so they act at once)."""
        while self._inbox and self._inbox[0].due <= now:
            p = self._inbox.popleft()
            self._apply(now, p.msg, p.reply)

    def tick(self, now: float) -> None:
        """Advance one loop period: apply due commands, run the watchdog, move the axes."""
        self.apply_due(now)

        if self.state in ENABLED and now - self.last_heartbeat > self.cfg.watchdog_ms * 1e-3:
            silent = (now - self.last_heartbeat) * 1e3
            self._protective_stop(f"no heartbeat from {self.holder or 'any master'} for {silent:.0f} ms")

        axial = self.axes["axial"]
        blocked = self._advance_blocked()
        if blocked and axial.cmd_vel > 0 and axial.mode != "stop":  # the wall came to the tip mid-advance
            axial.stop()
            self._refuse(self.holder, -1, blocked)
        for axis in self.axes.values():
            axis.step(self._dt, now, self.drives_on)

        if self.state == State.ESTOP and self.drives_on and not any(a.moving for a in self.axes.values()):
            self.drives_on = False  # category 1: controlled stop, then drives off
            self.status_changed = True
        if self.drives_on and self.state in ENABLED:
            for name, axis in self.axes.items():
                if abs(axis.cmd_pos - axis.actual) > self.cfg.following_error_fault:
                    self._fault("following_error", f"{name} following error exceeds limit", name)
                    break
        if self.state == State.HOMING and not any(a.moving for a in self.axes.values()):
            self.homed = True
            self._set(State.READY, "homed")
        elif self.state in (State.READY, State.MOVING):
            moving = any(a.moving for a in self.axes.values())
            idle = "ready" if self.homed else "ready: home the axes"
            self._set(State.MOVING if moving else State.READY, "moving" if moving else idle)

    # -- snapshots ---------------------------------------------------------------------------
    def joint_state(self, seq: int, stamp: float) -> JointState:
        self.telemetry_due = False
        forceps = self.axes["forceps"]
        turns = self.cfg.coil_turns_at_max * (forceps.measured - forceps.cfg.min) / (forceps.cfg.max - forceps.cfg.min)
        return JointState(
            v=PROTOCOL_VERSION, seq=seq, stamp=stamp,
            axes=[
                AxisState(name=n, commanded=a.cmd_pos, measured=a.measured, velocity=a.actual_vel,
                          at_min=a.at_min, at_max=a.at_max)
                for n, a in self.axes.items()
            ],
            echo_master=self.echo_master, echo_seq=self.echo_seq, coil_turns=turns,
        )

    def status(self, seq: int, stamp: float, loop_p99_us: float) -> Status:
        self.status_changed = False
        return Status(
            v=PROTOCOL_VERSION, seq=seq, stamp=stamp, state=self.state.value, homed=self.homed,
            holder=self.holder, reason=self.reason, faults=list(self.faults),
            last_refusal=self.last_refusal, rejected=dict(self.counters.rejected),
            loop_period_p99_us=loop_p99_us,
        )

    # -- internals -----------------------------------------------------------------------------
    def _set(self, state: State, reason: str) -> None:
        if state != self.state or reason != self.reason:
            if state != self.state:
                log.info("state %s -> %s (%s)", self.state.value, state.value, reason)
            self.state, self.reason = state, reason
            self.status_changed = True

    def _stop_all(self, decel_factor: float = 1.0) -> None:
        for axis in self.axes.values():
            axis.stop(decel_factor)

    def _disable(self, reason: str) -> None:
        self._stop_all()
        self.drives_on = False
        self._set(State.DISABLED, reason)

    def _protective_stop(self, reason: str) -> None:
        self._stop_all()
        self._set(State.PROTECTIVE_STOP, reason)

    def _fault(self, code: str, message: str, axis: str = "") -> None:
        self.faults.append(Fault(code=code, message=message, axis=axis))
        self._stop_all()
        self.drives_on = False
        self._set(State.FAULT, message)

    def _estop(self, master: str) -> None:
        if self.state != State.ESTOP:  # a repeat leaves the first stop's reason
            self._stop_all(self.cfg.estop_decel_factor)
            self._set(State.ESTOP, f"e-stop by {master}")

    def _refuse(self, master: str, seq: int, reason: str) -> None:
        self.last_refusal = Refusal(master=master, seq=seq, reason=reason)
        self.status_changed = True

    def _fresh(self, msg) -> bool:
        """Drop out-of-order and repeated commands, per master and message type (jogs, moves,
        heartbeats and actions travel separately); a new epoch (console restart) starts afresh."""
        h = msg.header
        track = self._streams.setdefault((h.master, type(msg)), _StreamTrack())
        if (h.epoch, h.seq) <= (track.epoch, track.seq):
            self.counters.stale += 1
            return False
        track.epoch, track.seq = h.epoch, h.seq
        return True

    def _motion_refusal(self, master: str) -> str:
        if self.holder != master:
            return f"control is held by {self.holder}" if self.holder else "take control first"
        if self.state not in (State.READY, State.MOVING):
            return {
                State.DISABLED: "robot is disabled: enable it",
                State.HOMING: "homing in progress",
                State.PROTECTIVE_STOP: f"protective stop ({self.reason}): re-enable",
                State.FAULT: f"fault ({self.reason}): reset",
                State.ESTOP: "e-stop latched: reset",
            }.get(self.state, f"not allowed in {self.state.value}")
        if not self.homed:
            return "not homed: home first"
        return ""

    def _advance_blocked(self) -> str:
        limit = self.cfg.rod.force_limit
        if self.contact_force >= limit:
            return f"contact force {self.contact_force:.2f} N at the {limit} N limit: advance blocked (retract or bend away)"
        if self.advance_limit >= 0 and self.axes["axial"].cmd_pos >= self.advance_limit:
            return f"advance blocked: {self.advance_reason or 'the airway stops the scope'}"
        return ""

    def _apply(self, now: float, msg, reply: ReplyFn | None) -> None:
        h = msg.header
        if isinstance(msg, EStop) or (isinstance(msg, Action) and msg.action == ActionName.ESTOP.value):
            # The one command no rule drops: not ordering, not epochs, not control, not the state.
            self._estop(h.master)
            if reply:
                reply(self._reply(ActionName.ESTOP.value, True, ""))
            self.echo_master, self.echo_seq = h.master, h.seq
            self.telemetry_due = True
            return
        if not self._fresh(msg):
            if reply:
                reply(self._reply(msg.action, False, "stale sequence number"))
            return
        self._act(now, msg, reply)
        # Every processed command is echoed (refused ones too), so any master can time its link.
        self.echo_master, self.echo_seq = h.master, h.seq
        self.telemetry_due = True

    def _act(self, now: float, msg, reply: ReplyFn | None) -> None:
        h = msg.header
        expires = now + h.validity_ms * 1e-3
        if isinstance(msg, Heartbeat):
            if h.master == self.holder:
                self.last_heartbeat = now
        elif isinstance(msg, Jog):
            refusal = self._motion_refusal(h.master)
            if refusal:
                if any(v != 0.0 for v in msg.velocity.values()):
                    self._refuse(h.master, h.seq, refusal)
                return
            blocked = self._advance_blocked()
            for name, axis in self.axes.items():
                if name == "axial" and blocked and msg.velocity.get(name, 0.0) > 0:
                    axis.stop()
                    self._refuse(h.master, h.seq, blocked)
                elif name in msg.velocity:
                    axis.jog(msg.velocity[name], math.inf if self.cfg.break_rule == "jog_expiry" else expires)
                elif axis.mode == "jog":
                    axis.stop()
        elif isinstance(msg, MoveTo):
            refusal = self._motion_refusal(h.master)
            if refusal:
                self._refuse(h.master, h.seq, refusal)
                return
            blocked = self._advance_blocked()
            for name, target in msg.target.items():
                if name == "axial" and blocked and target > self.axes[name].cmd_pos:
                    self._refuse(h.master, h.seq, blocked)
                    continue
                self.axes[name].move_to(target, msg.speed)
        elif isinstance(msg, Action):
            ok, reason = self._action(now, h.master, ActionName(msg.action))
            if not ok:
                self._refuse(h.master, h.seq, reason)
            if reply:
                reply(self._reply(msg.action, ok, reason))

    def _reply(self, action: str, ok: bool, reason: str) -> ActionReply:
        return ActionReply(v=PROTOCOL_VERSION, action=action, ok=ok, reason=reason, state=self.state.value)

    def _action(self, now: float, master: str, action: ActionName) -> tuple[bool, str]:
        s = self.state
        if action is ActionName.TAKE_CONTROL:
            # Control needs a live token: the holder's token vanishing is what stops the robot when its
            # console dies, so a master without one could hold control that nothing takes back.
            if master not in self._alive:
                return False, f"no liveliness token from {master}: declare alive/master/{master} before taking control"
            if self.holder in ("", master) or self.holder not in self._alive:
                if self.holder != master:
                    self.holder = master
                    self.last_heartbeat = now
                    self.status_changed = True
                return True, ""
            return False, f"control is held by {self.holder}"
        if self.holder != master:
            return False, f"control is held by {self.holder}" if self.holder else "take control first"
        if action is ActionName.RELEASE_CONTROL:
            if s in ENABLED or s == State.PROTECTIVE_STOP:
                self._disable("control released")
            self.holder = ""
            self.status_changed = True
            return True, ""
        if action is ActionName.ENABLE:
            broken = (State.ESTOP,) if self.cfg.break_rule == "estop_latch" else ()  # tests only: unlatched
            if s not in (State.DISABLED, State.PROTECTIVE_STOP, *broken):
                return False, f"cannot enable in {s.value}"
            self.drives_on = True
            self.last_heartbeat = now
            self._set(State.READY, "ready" if self.homed else "ready: home the axes")
            return True, ""
        if action is ActionName.DISABLE:
            if s not in ENABLED and s != State.PROTECTIVE_STOP:
                return False, f"cannot disable in {s.value}"
            self._disable("disabled by operator")
            return True, ""
        if action is ActionName.HOME:
            if s not in (State.READY, State.MOVING):
                return False, "enable before homing" if s == State.DISABLED else f"cannot home in {s.value}"
            speed = self.cfg.homing_speed_fraction
            for axis in self.axes.values():
                axis.move_to(axis.cfg.home, speed)
            self._set(State.HOMING, "homing")
            return True, ""
        if action is ActionName.RESET:
            if s not in (State.ESTOP, State.FAULT):
                return False, f"nothing to reset in {s.value}"
            self.faults.clear()
            self._disable("reset: enable to continue")
            return True, ""
        return False, f"unknown action {action}"
