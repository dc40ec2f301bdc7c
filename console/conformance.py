"""`bronchoconsole conformance ENDPOINT`: the wire contract (docs/protocol.md) checked against any
slave, one PASS/FAIL line per rule with what was measured. It speaks the wire directly, as two masters
of its own (the one that takes control, and a second one that must not get it), and drives the robot:
run it on a robot that may move through its strokes. docs/conformance.md says what each rule checks."""

from __future__ import annotations

import json
import math
import random
import statistics
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable

import msgspec
import zenoh

from console.wire import protocol as p
from console.wire.priority import raise_priority
from console.wire.zenoh_config import session_config

# The least telemetry rates the contract asks for (Hz), per capability ("" : always).
RATES = {"joints": ("", 100.0), "status": ("", 10.0), "tip": ("tip", 45.0), "camera": ("camera", 25.0),
         "em": ("em", 20.0)}
RATE_TOLERANCE = 0.95  # a rate counts as met within 5 %
RATE_WINDOW_S = 4.0  # averaged over this long (one late status at 10 Hz costs 2.5 %)
JOG_VALIDITY_MS = 100.0  # the single jog each axis gets in the jog-validity rule
MARGIN_MS = 60.0  # what the contract allows on top of a timed rule: link, telemetry period, a busy machine
GROUPS = ("rates", "jog-validity", "watchdog", "estop", "ordering", "malformed", "limits")  # the rules, by group
LIMIT_REACH_S = 10.0  # soft limits are checked where full speed reaches them within this (--all-limits: all)


@dataclass
class Result:
    rule: str
    verdict: str  # PASS, FAIL or SKIP
    figure: str  # what was measured, in words
    data: dict = field(default_factory=dict)

    def line(self) -> str:
        return f"{self.verdict:4}  {self.rule}: {self.figure}"


class NotReady(Exception):
    """The slave cannot be brought to where the rules are checked (no telemetry, held by another)."""


class Master:
    """One master speaking the wire: its own epoch and sequence numbers, its liveliness token, a
    heartbeat thread that can be paused, and the slave's telemetry as it arrives."""

    def __init__(self, session: zenoh.Session, keys: p.Keys, master: str):
        self.session, self.keys, self.master = session, keys, master
        self.epoch = int(time.time() * 1000)
        self.seq = 0
        self._lock = threading.Lock()
        self.token = session.liveliness().declare_token(keys.master_alive(master))
        self._beating = threading.Event()
        self._stop = threading.Event()
        self.last_beat = 0.0
        self._thread = threading.Thread(target=self._beat, daemon=True, name=f"heartbeat-{master}")
        self._thread.start()

    def header(self, validity_ms: float = 150.0, seq: int | None = None, epoch: int | None = None) -> p.Header:
        with self._lock:
            if seq is None:
                self.seq += 1
            return p.Header(master=self.master, epoch=self.epoch if epoch is None else epoch,
                            seq=self.seq if seq is None else seq, sent=time.time(), validity_ms=validity_ms)

    def key(self, name: str) -> str:
        return self.keys.command(name, self.master)

    def put(self, name: str, payload: bytes) -> None:
        self.session.put(self.key(name), payload)

    def jog(self, validity_ms: float = 150.0, **velocity: float) -> bytes:
        payload = p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=self.header(validity_ms), velocity=velocity))
        self.put("jog", payload)
        return payload

    def estop(self, seq: int | None = None) -> None:
        self.put("estop", p.encode(p.EStop(v=p.PROTOCOL_VERSION, header=self.header(1000.0, seq=seq))))

    def action(self, name: p.ActionName, timeout: float = 5.0) -> p.ActionReply | None:
        msg = p.Action(v=p.PROTOCOL_VERSION, header=self.header(1000.0), action=name.value)
        return self.ask(p.encode(msg), timeout)[0]

    def ask(self, payload: bytes, timeout: float = 5.0) -> tuple[p.ActionReply | None, bool]:
        """(the reply, whether it was a zenoh error reply)."""
        for reply in self.session.get(self.key("action"), payload=payload, timeout=timeout):
            sample, err = (reply.ok, False) if reply.ok is not None else (reply.err, True)
            try:
                return p.decode(p.ActionReply, sample.payload.to_bytes()), err
            except p.ProtocolError:  # zenoh's own error reply (a timeout)
                return None, True
        return None, True

    def beat(self, on: bool) -> None:
        (self._beating.set if on else self._beating.clear)()

    def _beat(self) -> None:
        while not self._stop.is_set():
            if self._beating.wait(0.1) and not self._stop.is_set():
                self.put("heartbeat", p.encode(p.Heartbeat(v=p.PROTOCOL_VERSION, header=self.header())))
                self.last_beat = time.monotonic()
                time.sleep(0.02)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.token.undeclare()


class Conformance:
    def __init__(self, endpoint: str, robot_id: str, trials: int = 5, all_limits: bool = False,
                 out: Callable[[str], None] = print):
        self.keys = p.Keys(robot_id)
        self.trials, self.all_limits, self.out = trials, all_limits, out
        self.results: list[Result] = []
        self.session = zenoh.open(session_config(connect=[endpoint]))
        self.status: p.Status | None = None
        self.joints: p.JointState | None = None
        self.arrivals = {name: deque(maxlen=8000) for name in RATES}  # (arrived, the slave's stamp)
        self.received = dict.fromkeys(RATES, 0)
        self._subs = [self.session.declare_subscriber(getattr(self.keys, name), self._on(name)) for name in RATES]
        self.a = self.b = None
        self.info: p.RobotInfo | None = None

    def _on(self, name: str):
        kind = p.STATE[name]

        def got(sample) -> None:
            try:
                msg = p.decode(kind, sample.payload.to_bytes())
            except p.ProtocolError:
                return
            self.arrivals[name].append((time.monotonic(), msg.stamp))
            self.received[name] += 1
            if name in ("status", "joints"):
                setattr(self, name, msg)
        return got

    # -- helpers -----------------------------------------------------------------------------------
    def record(self, rule: str, ok: bool | None, figure: str, **data) -> Result:
        r = Result(rule, "SKIP" if ok is None else "PASS" if ok else "FAIL", figure, data)
        self.results.append(r)
        self.out(r.line())
        return r

    def wait(self, cond: Callable[[], bool], timeout: float) -> float | None:
        """Seconds until cond() held, None if it did not within timeout."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if cond():
                return time.monotonic() - t0
            time.sleep(0.002)
        return None

    def state(self) -> str:
        return self.status.state if self.status else "?"

    def positions(self) -> dict[str, float]:
        return {a.name: a.measured for a in self.joints.axes}

    def axis(self, name: str) -> p.AxisState:
        return next(a for a in self.joints.axes if a.name == name)

    def at_rest(self) -> bool:
        return self.joints is not None and all(abs(a.velocity) < 1e-9 for a in self.joints.axes)

    def unmoved(self, before: dict[str, float]) -> float:
        """The largest move since `before`, in units of each axis's resolution: whole steps, give or take
        rounding, so "at most one step" (a drive still settling into its last count) is < 1.5."""
        now, limits = self.positions(), {a.name: a for a in self.info.axes}
        return max(abs(now[n] - before[n]) / limits[n].resolution for n in before)

    def ready(self) -> None:
        """Enabled, homed and at rest, held by master A (reset and re-enabled as needed)."""
        state = self.state()
        if state == "ESTOP":
            reply = self.a.action(p.ActionName.RESET)
            state = reply.state if reply else state
        if state in ("DISABLED", "PROTECTIVE_STOP"):
            self.a.action(p.ActionName.ENABLE)
        if self.wait(lambda: self.state() == "READY" and self.at_rest(), 10.0) is None:
            raise NotReady(f"the robot did not come back to READY at rest (state {self.state()})")

    # -- the run -----------------------------------------------------------------------------------
    def run(self, only: tuple[str, ...] = ()) -> list[Result]:
        """Every group of rules, or those named in `only` (robot info, liveliness and control always
        run: the others need them)."""
        groups = {"rates": self._rates, "jog-validity": self._jog_validities, "watchdog": self._watchdog, "estop": self._estop,
                  "ordering": self._ordering, "malformed": self._hostile, "limits": self._limits}
        try:
            self._connect()
            self._control()
            for name in GROUPS:
                if not only or name in only:
                    groups[name]()
        except NotReady as exc:
            self.record("setup", False, str(exc))
        finally:
            self._release()
        return self.results

    def _connect(self) -> None:
        if self.wait(lambda: self.status is not None and self.joints is not None, 10.0) is None:
            raise NotReady(f"no status and joint state from {self.keys.prefix} within 10 s")
        t0 = time.monotonic()
        replies = list(self.session.get(self.keys.info, timeout=5.0))
        ms = (time.monotonic() - t0) * 1e3
        try:
            self.info = p.decode(p.RobotInfo, replies[0].ok.payload.to_bytes())
        except (IndexError, AttributeError, p.ProtocolError) as exc:
            self.record("robot info", False, f"no valid RobotInfo on {self.keys.info}: {exc}")
            raise NotReady("no robot info") from None
        names = [a.name for a in self.info.axes]
        needed = {"jog", "move", "home", "estop"} - set(self.info.capabilities)
        self.record("robot info", names == list(p.AXES) and not needed,
                    f"answered in {ms:.1f} ms: axes {', '.join(names)}; capabilities {', '.join(self.info.capabilities)}"
                    + (f"; missing {', '.join(sorted(needed))}" if needed else ""), reply_ms=round(ms, 2))
        alive = list(self.session.liveliness().get(self.keys.slave_alive, timeout=2.0))
        self.record("liveliness", any(r.ok is not None for r in alive), f"token {self.keys.slave_alive} "
                    + ("declared" if alive else "not found"))
    def _rates(self) -> None:
        """Telemetry rates in the steady state (after homing), by the slave's own stamps: what it
        publishes, whatever this machine adds on the way."""
        time.sleep(RATE_WINDOW_S)
        now = time.monotonic()
        for name, (capability, least) in RATES.items():
            if capability and capability not in self.info.capabilities:
                self.record(f"telemetry rate {name}", None, f"no {capability!r} capability")
                continue
            stamps = [stamp for arrived, stamp in self.arrivals[name] if now - arrived <= RATE_WINDOW_S]
            hz = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 2 and stamps[-1] > stamps[0] else 0.0
            self.record(f"telemetry rate {name}", hz >= RATE_TOLERANCE * least,
                        f"{hz:.1f} Hz (at least {least:g}, less {100 * (1 - RATE_TOLERANCE):g} %)", hz=round(hz, 2))

    def _control(self) -> None:
        if self.status.holder:
            raise NotReady(f"control is held by {self.status.holder}: release it first")
        self.a = Master(self.session, self.keys, f"conformance-a-{int(time.time())}")
        self.b = Master(self.session, self.keys, f"conformance-b-{int(time.time())}")
        tokenless = f"conformance-c-{int(time.time())}"
        self.a.beat(True)
        self.b.beat(True)
        time.sleep(0.3)  # the tokens reach the slave
        c = p.Action(v=p.PROTOCOL_VERSION, header=p.Header(master=tokenless, epoch=1, seq=1, sent=time.time(),
                                                           validity_ms=1000.0), action="take_control")
        reply = next(iter(self.session.get(self.keys.command("action", tokenless), payload=p.encode(c),
                                           timeout=5.0)), None)
        c_reply = p.decode(p.ActionReply, reply.ok.payload.to_bytes()) if reply is not None and reply.ok else None
        got = self.a.action(p.ActionName.TAKE_CONTROL)
        if got is None or not got.ok:
            raise NotReady(f"take_control refused: {got.reason if got else 'no reply'}")
        other = self.b.action(p.ActionName.TAKE_CONTROL)
        ok = other is not None and not other.ok and c_reply is not None and not c_reply.ok
        self.record("exclusive control", ok, f"a second master's take_control: {other.reason if other else 'no reply'!r}; "
                    f"a master without a liveliness token: {c_reply.reason if c_reply else 'no reply'!r}")
        for action in (p.ActionName.ENABLE, p.ActionName.HOME):
            reply = self.a.action(action)
            if reply is None or not reply.ok:
                raise NotReady(f"{action.value} refused: {reply.reason if reply else 'no reply'}")
        if self.wait(lambda: self.status.homed and self.state() == "READY" and self.at_rest(), 120.0) is None:
            raise NotReady(f"homing did not end READY within 120 s (state {self.state()})")
        # the second master's jogs move nothing
        before = self.positions()
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            self.b.jog(**{a.name: 0.25 * a.max_speed for a in self.info.axes})
            time.sleep(0.02)
        time.sleep(0.2)
        moved = self.unmoved(before)
        self.record("exclusive control: jogs of another master", moved < 1.5,
                    f"moved {moved:.0f} resolution steps" + (f"; refusal {self.status.last_refusal.reason!r}"
                                                            if self.status.last_refusal else ""))

    def _toward_room(self, axis: str) -> float:
        """+1 or -1: the direction with more of the stroke left."""
        info = next(a for a in self.info.axes if a.name == axis)
        x = self.axis(axis).measured
        return 1.0 if info.max - x >= x - info.min else -1.0

    def _command_ends(self, axis: str, timeout: float = 1.5) -> float | None:
        """Seconds from now to the last change of the axis's commanded position (the trajectory, which
        the contract stops; the measured position lags it by the drive), once it has held still for
        100 ms; 0 if it never changed, None if it still changes after `timeout`."""
        t0 = time.monotonic()
        last, changed = self.axis(axis).commanded, t0
        while time.monotonic() - t0 < timeout:
            now, commanded = time.monotonic(), self.axis(axis).commanded
            if commanded != last:
                last, changed = commanded, now
            elif now - changed >= 0.1:
                return changed - t0
            time.sleep(0.002)
        return None

    def _jog_validities(self) -> None:
        for axis in p.AXES:
            self._jog_validity(axis)

    def _jog_validity(self, axis: str) -> None:
        self.ready()
        info = next(a for a in self.info.axes if a.name == axis)
        speed = 0.25 * info.max_speed * self._toward_room(axis)
        self.a.jog(JOG_VALIDITY_MS, **{axis: speed})
        ends = self._command_ends(axis)
        self.a.jog()  # the release a console sends: stops the axis if the jog did not expire
        if ends == 0.0:
            self.record(f"jog validity {axis}", False, "one jog did not move the axis")
            return
        moving_ms = math.inf if ends is None else ends * 1e3
        braking_ms = abs(speed) / info.max_accel * 1e3
        bound = JOG_VALIDITY_MS + braking_ms + MARGIN_MS
        self.record(f"jog validity {axis}", moving_ms <= bound,
                    f"one {JOG_VALIDITY_MS:g} ms jog moved its command {moving_ms:.0f} ms (validity + braking "
                    f"{braking_ms:.0f} ms + {MARGIN_MS:g} ms at most)", moving_ms=round(moving_ms, 1), bound_ms=bound)

    def _watchdog(self) -> None:
        delays = []
        for _ in range(self.trials):
            self.ready()
            self.a.beat(False)
            time.sleep(0.03)  # a beat in flight is out
            last = self.a.last_beat
            if self.wait(lambda: self.state() == "PROTECTIVE_STOP", 5.0) is None:
                delays.append(math.inf)
            else:
                delays.append((time.monotonic() - last) * 1e3)
            self.a.beat(True)
            time.sleep(0.1)
        w = self.info.watchdog_ms
        ok = all(w - 10.0 <= d <= w + MARGIN_MS for d in delays)
        self.record("watchdog", ok, f"{len(delays)} trials: last heartbeat → PROTECTIVE_STOP min {min(delays):.0f}, "
                    f"median {statistics.median(delays):.0f}, max {max(delays):.0f} ms (watchdog_ms {w:g}; "
                    f"allowed {w - 10:g}…{w + MARGIN_MS:g})", delays_ms=[round(d, 1) for d in delays])

    def _latched(self, who: str, send: Callable[[], None]) -> None:
        self.ready()
        t0 = time.monotonic()
        send()
        took = self.wait(lambda: self.state() == "ESTOP", 2.0)
        if took is None:
            self.record(f"e-stop latch ({who})", False, f"no ESTOP within 2 s (state {self.state()})")
            return
        self.wait(self.at_rest, 5.0)
        enable = self.a.action(p.ActionName.ENABLE)
        still = self.wait(lambda: self.state() != "ESTOP", 0.3) is None
        reset = self.a.action(p.ActionName.RESET)
        ok = enable is not None and not enable.ok and still and reset is not None and reset.ok
        self.record(f"e-stop latch ({who})", ok, f"ESTOP {took * 1e3:.0f} ms after it was sent; enable while latched: "
                    f"{'refused' if enable and not enable.ok else 'ACCEPTED'}; reset: {'ok' if reset and reset.ok else 'refused'}",
                    to_estop_ms=round((time.monotonic() - t0) * 1e3, 1))

    def _estop(self) -> None:
        self._latched("from the holder", lambda: self.a.estop())
        self._latched("from another master", lambda: self.b.estop())
        self._latched("with a stale seq", lambda: self.a.estop(seq=0))
        self._homed_after_estop()

    def _homed_after_estop(self) -> None:
        """A slave may keep `homed` through an e-stop or clear it; motion must follow what it says."""
        self.ready()
        homed, axis = self.status.homed, "rotation"
        speed = 0.25 * next(a for a in self.info.axes if a.name == axis).max_speed * self._toward_room(axis)
        before = self.status.last_refusal
        moved = self._moves(lambda: self.a.jog(100.0, **{axis: speed}), axis)
        after = self.status.last_refusal
        refused = after is not None and after != before and "home" in after.reason
        ok = moved if homed else (not moved and refused)
        self.record("homed after an e-stop", ok, f"homed {'kept' if homed else 'cleared'}; a jog "
                    + ("moved" if moved else "was refused" if refused else "did nothing, unrefused"), homed=homed)

    def _moves(self, send: Callable[[], None], axis: str) -> bool:
        """Whether what `send` puts moves the axis's command (the measured position still lags a
        previous one by the drive); then released, and the command still again."""
        resolution = next(a for a in self.info.axes if a.name == axis).resolution
        before = self.axis(axis).commanded
        send()
        time.sleep(0.4)
        moved = abs(self.axis(axis).commanded - before) > resolution
        self.a.jog()
        self._command_ends(axis)
        return moved

    def _ordering(self) -> None:
        self.ready()
        axis = "rotation"
        speed = 0.25 * next(a for a in self.info.axes if a.name == axis).max_speed * self._toward_room(axis)
        first = p.Jog(v=p.PROTOCOL_VERSION, header=self.a.header(100.0), velocity={axis: speed})
        payload = p.encode(first)
        moved = self._moves(lambda: self.a.put("jog", payload), axis)
        replayed = self._moves(lambda: self.a.put("jog", payload), axis)
        self.record("replayed command", moved and not replayed,
                    f"a jog moved the axis: {moved}; the same bytes again: {'MOVED' if replayed else 'ignored'}")
        older = p.Jog(v=p.PROTOCOL_VERSION, header=self.a.header(100.0, seq=first.header.seq - 1),
                      velocity={axis: speed})
        stale = self._moves(lambda: self.a.put("jog", p.encode(older)), axis)
        self.record("ordering: a lower seq", not stale, "a jog numbered below the last: "
                    + ("MOVED" if stale else "ignored"))
        old_epoch = p.Jog(v=p.PROTOCOL_VERSION, header=self.a.header(100.0, seq=10**9, epoch=self.a.epoch - 1),
                          velocity={axis: speed})
        old = self._moves(lambda: self.a.put("jog", p.encode(old_epoch)), axis)
        self.a.epoch += 1  # a restarted master: a greater epoch starts its numbers afresh
        self.a.seq = 0
        new = self._moves(lambda: self.a.jog(100.0, **{axis: speed}), axis)
        self.record("ordering: epochs", not old and new, "an older epoch's jog: " + ("MOVED" if old else "ignored")
                    + "; a newer epoch's first jog: " + ("moved" if new else "IGNORED"))
        self.a.action(p.ActionName.TAKE_CONTROL)  # an action accepted in this epoch, then one numbered below it
        stale = p.Action(v=p.PROTOCOL_VERSION, header=self.a.header(1000.0, seq=self.a.seq - 1), action="take_control")
        reply, err = self.a.ask(p.encode(stale))
        ok = reply is not None and not err and not reply.ok and reply.action == "take_control" \
            and reply.reason == "stale sequence number"
        self.record("ordering: a stale action", ok, "an action numbered below the last: "
                    + ("no reply" if reply is None else f"{'an ERROR' if err else 'a normal'} reply, ok {reply.ok}, "
                       f"action {reply.action!r}, reason {reply.reason!r}"))
        def sent_at(t: float) -> None:
            header = msgspec.structs.replace(self.a.header(100.0), sent=t)
            self.a.put("jog", p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=header, velocity={axis: speed})))
        obeyed = [self._moves(lambda t=t: sent_at(t), axis) for t in (0.0, time.time() + 86400.0)]
        self.record("sent is not checked", all(obeyed), "jogs sent in 1970 and a day ahead: "
                    + ", ".join("moved" if o else "IGNORED" for o in obeyed))

    def _hostile(self) -> None:
        for name in p.COMMANDS:
            self._malformed(name)
        self._still_running()

    def _malformed(self, name: str) -> None:
        """Hostile payloads on cmd/<A>/<name>: each rejected and counted, nothing moves."""
        self.ready()
        key = self.a.key(name)
        rng = random.Random(name)
        good = {"jog": lambda h: p.Jog(v=p.PROTOCOL_VERSION, header=h, velocity={"rotation": 1.0}),
                "move": lambda h: p.MoveTo(v=p.PROTOCOL_VERSION, header=h, target={"rotation": 10.0}, speed=0.5),
                "heartbeat": lambda h: p.Heartbeat(v=p.PROTOCOL_VERSION, header=h),
                "estop": lambda h: p.EStop(v=p.PROTOCOL_VERSION, header=h),
                "action": lambda h: p.Action(v=p.PROTOCOL_VERSION, header=h, action="enable")}[name]
        valid = msgspec.to_builtins(good(self.a.header(100.0)))
        nested: object = 0
        for _ in range(100):
            nested = [nested]
        payloads = [
            *(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64))) for _ in range(5)),  # noise
            p.encode(good(self.a.header(100.0)))[:-3],  # cut short
            msgspec.msgpack.encode({**valid, "v": p.PROTOCOL_VERSION + 7}),  # another version
            msgspec.msgpack.encode({k: v for k, v in valid.items() if k != "header"}),  # a field missing
            msgspec.msgpack.encode({**valid, "header": {**valid["header"], "master": "someone-else"}}),  # spoofed
            msgspec.msgpack.encode({**valid, "header": {**valid["header"], "seq": -5}}),  # negative seq
            msgspec.msgpack.encode({**valid, "extra": nested}),  # nested 100 deep
            msgspec.msgpack.encode({**valid, "pad": "x" * (p.MAX_COMMAND_BYTES + 1)}),  # over the size cap
            msgspec.msgpack.encode({**valid, "header": {**valid["header"], "validity_ms": math.nan}}),  # not finite
        ]
        if name == "jog":
            payloads.append(msgspec.msgpack.encode({**valid, "velocity": {"rotation": 1e9}}))  # above max_speed
        if name == "move":
            payloads.append(msgspec.msgpack.encode({**valid, "target": {"rotation": 1e9}}))  # outside the stroke
            payloads.append(msgspec.msgpack.encode({k: v for k, v in valid.items() if k != "speed"}))  # no speed
        if name == "action":
            payloads.append(msgspec.msgpack.encode({**valid, "action": "self_destruct"}))  # unknown action
        before, counted = self.positions(), self.status.rejected.get(key, 0)
        errors = 0
        for payload in payloads:
            if name == "action":
                reply, err = self.a.ask(payload)
                errors += bool(err and reply is not None and not reply.ok)
            else:
                self.session.put(key, payload)
        took = self.wait(lambda: self.status.rejected.get(key, 0) - counted >= len(payloads), 3.0)
        time.sleep(0.3)
        got = self.status.rejected.get(key, 0) - counted
        moved = self.unmoved(before)
        ok = got == len(payloads) and moved < 1.5 and self.state() == "READY"
        if name == "action":
            ok = ok and errors == len(payloads)
        self.record(f"malformed payloads on {name}", ok,
                    f"{len(payloads)} sent, {got} counted in Status.rejected[{key!r}]"
                    + (f", {errors} error replies" if name == "action" else "")
                    + f"; moved {moved:.0f} resolution steps; state {self.state()}",
                    sent=len(payloads), counted=got, seconds_to_count=took)

    def _still_running(self) -> None:
        replies = list(self.session.get(self.keys.info, timeout=5.0))
        n = self.received["status"]
        time.sleep(0.5)
        flowing = self.received["status"] > n
        self.record("still running after the hostile payloads", bool(replies) and flowing,
                    f"robot info {'answers' if replies else 'SILENT'}; status {'flowing' if flowing else 'STOPPED'}")

    def _limits(self) -> None:
        for info in self.info.axes:
            self.ready()
            x = self.axis(info.name).measured
            sign = self._toward_room(info.name)
            end = info.max if sign > 0 else info.min
            reach_s = abs(end - x) / info.max_speed
            if reach_s > LIMIT_REACH_S and not self.all_limits:
                self.record(f"soft limit {info.name}", None, f"{reach_s:.0f} s away at full speed (--all-limits checks it)")
                continue
            flag = "at_max" if sign > 0 else "at_min"
            t_end = time.monotonic() + reach_s + 5.0
            states = set()  # what the robot was in while jogged: a stop on the way says why it fell short
            while time.monotonic() < t_end and not getattr(self.axis(info.name), flag):
                self.a.jog(**{info.name: sign * info.max_speed})
                states.add(self.state())
                time.sleep(0.02)
            self.a.jog()  # release
            self.wait(self.at_rest, 3.0)
            a = self.axis(info.name)
            over = (a.measured - info.max) if sign > 0 else (info.min - a.measured)
            ok = getattr(a, flag) and over <= info.resolution
            self.record(f"soft limit {info.name}", ok, f"jogged at full speed ({info.max_speed:g} {info.unit}/s) to "
                        f"{a.measured:g} (limit {end:g}; beyond it by {max(over, 0.0):g}; {flag} {getattr(a, flag)}; "
                        f"states while jogged: {', '.join(sorted(states))})")

    def _release(self) -> None:
        for m in (self.a, self.b):
            if m is not None:
                if m is self.a:
                    m.action(p.ActionName.DISABLE, timeout=2.0)
                    m.action(p.ActionName.RELEASE_CONTROL, timeout=2.0)
                m.close()
        for s in self._subs:
            s.undeclare()
        self.session.close()


def run(endpoint: str, robot_id: str, trials: int, all_limits: bool, json_out=None, only=()) -> int:
    """Check the slave at `endpoint`; exit code 0 only if no rule failed."""
    raise_priority()  # it keeps time (heartbeats, the delays it measures) as the console's keeper does
    results = Conformance(endpoint, robot_id, trials, all_limits).run(tuple(only))
    failed = [r for r in results if r.verdict == "FAIL"]
    counts = {v: sum(r.verdict == v for r in results) for v in ("PASS", "FAIL", "SKIP")}
    print(f"{counts['PASS']} passed, {counts['FAIL']} failed, {counts['SKIP']} skipped")
    if json_out is not None:
        json_out.write_text(json.dumps({"endpoint": endpoint, "robot_id": robot_id, "counts": counts,
                                        "results": [asdict(r) for r in results]}, indent=2))
    return 1 if failed else 0
