"""The simulated slave's process: zenoh wiring around the controller, and its 1 kHz loop.

zenoh callbacks only decode and hand messages to the loop thread through a deque; the loop thread
alone touches the controller, publishes telemetry and replies to action queries.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
import threading
import time
from collections import deque

import numpy as np
import zenoh

from backend_sim.config import SimConfig
from backend_sim.controller import Controller
from backend_sim.instruments import CameraInstrument, EmInstrument, Every, TipInstrument, publisher
from console.wire import protocol as p
from console.wire.priority import hold_to_one_cpu, raise_priority
from console.wire.zenoh_config import TlsSettings, session_config

log = logging.getLogger("backend_sim.server")

SOFTWARE = "bronchoconsole-sim 0.1.0"
_LOG_EVERY_S = 1.0  # rate limit for "rejected message" warnings
_DEAF_AFTER_S = 0.01  # the loop wakes at least every 1 ms: a longer gap means this process was held up


class SimServer:
    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        self.keys = p.Keys(cfg.robot_id)
        self.limits = {name: a.info() for name, a in cfg.axes.items()}
        self.info = p.RobotInfo(
            v=p.PROTOCOL_VERSION, robot_id=cfg.robot_id, software=SOFTWARE,
            axes=[self.limits[n] for n in p.AXES], telemetry_hz=cfg.telemetry_hz,
            watchdog_ms=cfg.watchdog_ms, max_validity_ms=p.MAX_JOG_VALIDITY_MS,
            coil_turns_at_max=cfg.coil_turns_at_max,
            capabilities=["jog", "move", "home", "estop", "tip", "camera"] + (["em"] if cfg.em.enabled else []),
            force_warning=cfg.rod.force_warning, force_limit=cfg.rod.force_limit,
            channel_length=cfg.lumen.channel_length, scope_diameter=cfg.rod.diameter,
            forceps_diameter=cfg.lumen.forceps_diameter, bending_length=cfg.rod.length,
            lens=p.LensInfo(fov_deg=cfg.camera.fov_deg, distortion=cfg.camera.distortion),
        )
        self._info_bytes = p.encode(self.info)
        self._events: deque = deque()  # (kind, arrival, payload...) from zenoh threads
        self._stop = threading.Event()
        self._wake = threading.Event()  # set by callbacks: a command need not wait for the next tick
        self._last_warn = 0.0
        self._suppressed = 0
        self.controller = Controller(cfg, time.monotonic())
        self._contact: tuple[tuple[float, float, float], float] = ((0.0, 0.0, 0.0), -1.0)  # set by the loop
        self._beats = _HeartbeatWitness()

    # -- zenoh callbacks: decode and hand on, nothing else -------------------------------------
    # Whatever the decoder raises is a rejection: a ProtocolError as designed, anything else a decoder
    # bug that must not lose the message (uncounted, an action unanswered) in the zenoh thread.
    def _on_command(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        key = str(sample.key_expr)
        try:
            _, msg = p.decode_command(self.keys, key, sample.payload.to_bytes(), self.limits)
        except Exception as exc:
            self._events.append(("reject", now, key, _why(exc)))
            return
        self._events.append(("cmd", now, msg, None))
        self._wake.set()

    def _on_contact(self, sample: zenoh.Sample) -> None:
        try:
            msg = p.decode(p.Contact, sample.payload.to_bytes())
        except Exception as exc:
            self._events.append(("reject", time.monotonic(), self.keys.sim_contact, _why(exc)))
            return
        self._events.append(("contact", time.monotonic(), (tuple(msg.force), msg.at), None))

    def _on_action_query(self, query: zenoh.Query) -> None:
        now = time.monotonic()
        key = str(query.key_expr)
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            _, msg = p.decode_command(self.keys, key, payload, self.limits)
        except Exception as exc:
            reason = _why(exc)
            self._events.append(("reject", now, key, reason))
            self._events.append(("bad_query", now, query, reason))
            return
        self._events.append(("cmd", now, msg, query))
        self._wake.set()

    def _on_info_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.info, self._info_bytes)  # immutable and precomputed

    def _on_master_liveliness(self, sample: zenoh.Sample) -> None:
        master = str(sample.key_expr).rsplit("/", 1)[-1]
        self._events.append(("alive", time.monotonic(), master, sample.kind == zenoh.SampleKind.PUT))

    # -- loop ----------------------------------------------------------------------------------
    def _warn_rejected(self, key: str, reason: str) -> None:
        now = time.monotonic()
        if now - self._last_warn >= _LOG_EVERY_S:
            more = f" (+{self._suppressed} more)" if self._suppressed else ""
            log.warning("rejected message on %s: %s%s", key, reason, more)
            self._last_warn, self._suppressed = now, 0
        else:
            self._suppressed += 1

    def _drain(self) -> None:
        c = self.controller
        while self._events:
            kind, arrival, a, b = self._events.popleft()
            if kind == "cmd":
                reply = None
                if b is not None:
                    query = b

                    def reply(r: p.ActionReply, q=query) -> None:
                        q.reply(q.key_expr, p.encode(r))
                        q.drop()
                if isinstance(a, p.Heartbeat):
                    self._beats.arrived(arrival, a.header, c)
                c.submit(arrival, a, reply)
            elif kind == "reject":
                c.reject(a)
                self._warn_rejected(a, b)
            elif kind == "bad_query":
                a.reply_err(p.encode(p.ActionReply(v=p.PROTOCOL_VERSION, action="", ok=False,
                                                   reason=f"rejected: {b}", state=c.state.value)))
                a.drop()
            elif kind == "alive":
                c.master_alive(a, b)
            elif kind == "contact":
                self._contact = a

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def run(self, session: zenoh.Session) -> None:
        k = self.keys
        # The status (the state, an e-stop's confirmation) has a queue of its own above the streams, so that a
        # link backed up with camera frames drops frames, never a status; the joints come next.
        status_pub = session.declare_publisher(k.status, express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
        joints_pub = publisher(session, k.joints, zenoh.Priority.DATA_HIGH)
        declared = [
            session.declare_subscriber(k.sim_contact, self._on_contact),
            *(session.declare_subscriber(k.commands(name), self._on_command)
              for name in p.COMMANDS if name != "action"),
            session.declare_queryable(k.commands("action"), self._on_action_query),
            session.declare_queryable(k.info, self._on_info_query),
            session.liveliness().declare_subscriber(k.masters_alive, self._on_master_liveliness, history=True),
        ]
        # The models start before the robot announces itself: their start-up (imports, phantom, texture)
        # is a CPU burst that must not overlap an enabled robot's watchdog.
        tip = TipInstrument(session, k, self.cfg)
        camera = CameraInstrument(session, k, self.cfg.camera)
        em = EmInstrument(session, k, self.cfg.em) if self.cfg.em.enabled else None
        token = None
        try:
            for worker in (tip.worker, camera.worker, em and em.worker):
                if worker is not None:
                    worker.wait_ready(60.0)
            gc.collect()
            gc.freeze()  # the start-up heap out of the collector's reach: full collections stay short in the loop
            # The loop and zenoh's threads on one CPU, the models' processes (started above) on all:
            # a CPU taken away then holds up the loop with the heartbeats' receipt, never only the receipt.
            cpu = hold_to_one_cpu()
            if cpu is not None:
                log.info("the loop and its zenoh threads held to CPU %d", cpu)
            token = session.liveliness().declare_token(k.slave_alive)
            log.info("simulated robot %r ready", self.cfg.robot_id)
            self._loop(joints_pub, status_pub, tip, camera, em)
        finally:
            for instrument in (tip, camera, em):
                if instrument is not None:
                    instrument.close()
            if token is not None:
                token.undeclare()
            for d in (*declared, joints_pub, status_pub):
                d.undeclare()
            log.info("simulated robot %r stopped", self.cfg.robot_id)

    def _loop(self, joints_pub, status_pub, tip: TipInstrument, camera: CameraInstrument,
              em: EmInstrument | None) -> None:
        """Until stopped: take in what arrived, run the controller's due ticks, publish joints and
        status, and let each instrument ask and publish."""
        c = self.controller
        now = last_wake = time.monotonic()
        # Only beyond twice the watchdog (a suspended process; the robot has stopped) the clock restarts.
        resync_s = 2 * self.cfg.watchdog_ms * 1e-3
        ticks = _Ticks(c, self.cfg.loop_hz, resync_s, now)
        joints_every = Every(self.cfg.telemetry_hz, now)
        status_every = Every(self.cfg.status_hz, now, catch_up_s=resync_s)  # a status held up goes late, not never
        for instrument in (tip, camera, em):
            if instrument is not None:
                instrument.start(now)
        tel_seq = status_seq = 0
        last_stamp = 0.0
        while not self._stop.is_set():
            self._wake.clear()
            now = time.monotonic()
            if now - last_wake > _DEAF_AFTER_S:  # this process was held up: it could not listen meanwhile
                time.sleep(0.001)  # the zenoh threads hand on what waited for the GIL
                c.credit_deaf_time(now - last_wake)
                self._beats.deaf(now, now - last_wake)
                now = time.monotonic()
            last_wake = now
            self._drain()
            c.apply_due(now)
            ticks.run_due(now)
            self._beats.check(now, c)
            # Fixed-rate samples, plus extra ones right after a command or a change; the extra ones do not
            # shift the fixed schedule.
            if joints_every.due(now) or c.telemetry_due:
                tel_seq += 1
                # stamped with its tick's time, not the publish time (which jitters with the loop); never
                # earlier than the last one
                stamp = last_stamp = max(last_stamp, ticks.state_t + (time.time() - time.monotonic()))
                joints_pub.put(p.encode(c.joint_state(tel_seq, stamp)))
            tip.step(now, c, self._contact, em)
            if em is not None:
                em.step(now)
            camera.step(now, tip, c.axes["jaw"].measured)
            if status_every.due(now) or c.status_changed:
                status_seq += 1
                status_pub.put(p.encode(c.status(status_seq, time.time(), ticks.period_p99_us())))
            delay = ticks.next - time.monotonic()
            if delay > 0:
                self._wake.wait(delay)


class _HeartbeatWitness:
    """What the loop saw of the holder's heartbeats, told in the log when the watchdog stops the robot
    and again at the next heartbeat: whether the master fell silent (its next heartbeat was sent late)
    or its heartbeats were held up on the way (sent on time, arrived late). The sent stamps are the
    master's clock, so the delays are exact on one machine and approximate across two."""

    def __init__(self):
        self._last: tuple[float, float, int] | None = None  # the holder's last heartbeat: arrival, sent, seq
        self._deaf: deque = deque(maxlen=32)  # (when, seconds) this process was held up
        self._stopped_at: float | None = None  # when the watchdog's latched stop was told (None: no such stop)
        self._next_told = False  # the heartbeat after it too

    def deaf(self, now: float, seconds: float) -> None:
        self._deaf.append((now, seconds))

    def arrived(self, arrival: float, header: p.Header, c: Controller) -> None:
        if header.master != c.holder:
            return
        if self._stopped_at is not None and not self._next_told and self._last is not None:
            _, sent, seq = self._last
            log.warning("watchdog: the next heartbeat (seq %d, after seq %d) was sent %.0f ms "
                        "after it and arrived %.0f ms after the stop, %.1f ms after it was sent",
                        header.seq, seq, (header.sent - sent) * 1e3,
                        (arrival - self._stopped_at) * 1e3, (_wall(arrival) - header.sent) * 1e3)
            self._next_told = True
        self._last = (arrival, header.sent, header.seq)

    def check(self, now: float, c: Controller) -> None:
        """After the ticks: did the watchdog just stop the robot? (Told once per latched stop.)"""
        if c.state != p.State.PROTECTIVE_STOP:
            self._stopped_at, self._next_told = None, False
        elif self._stopped_at is None and c.reason.startswith("no heartbeat") and self._last is not None:
            self._stopped_at = now
            arrival, sent, seq = self._last
            deaf = [s for t, s in self._deaf if t > arrival]
            log.warning("watchdog: %s; the last heartbeat heard (seq %d) arrived %.0f ms before this loop pass, "
                        "%.1f ms after it was sent; this process was held up %d times since (%.0f ms credited)",
                        c.reason, seq, (now - arrival) * 1e3, (_wall(arrival) - sent) * 1e3, len(deaf),
                        sum(deaf) * 1e3)


def _wall(monotonic: float) -> float:
    """A time.monotonic() stamp on the wall clock (as a master's `sent`)."""
    return monotonic + (time.time() - time.monotonic())


class _Ticks:
    """The controller's fixed-rate ticks against the real clock, and the loop's period p99. A late loop
    runs the ticks it missed, at most 50 per pass with the events drained between passes (a heartbeat
    that arrived during the stall counts before the watchdog sees the later ticks), so simulated motion
    keeps real time: dropping them lost a 60 ms stall's travel on every moving axis."""

    def __init__(self, controller: Controller, hz: float, resync_s: float, now: float):
        self._controller, self._dt, self._resync_s = controller, 1.0 / hz, resync_s
        self.next = self._last = self.state_t = now  # state_t: when the axes' state is from
        self._periods = np.zeros(1000)
        self._n = 0
        self._p99_us = 0.0

    def run_due(self, now: float) -> None:
        ran = 0
        while self.next <= now and ran < 50:
            self._controller.tick(self.next)
            self.next += self._dt
            self.state_t = self.next  # a tick moves the axes over [t, t + dt]: its state is at t + dt
            ran += 1
        if ran:
            self._periods[self._n % len(self._periods)] = now - self._last
            self._n += 1
            self._last = now
        if now - self.next > self._resync_s:  # hopelessly late (process suspended): resynchronise
            self.next = now + self._dt
        elif self.next <= now:
            time.sleep(0)  # still behind: let the zenoh threads hand on what arrived meanwhile

    def period_p99_us(self) -> float:
        """The loop's period p99 over its last 1000 passes that ticked (µs; 0 until there are 10)."""
        if self._n > 10:
            self._p99_us = float(np.percentile(self._periods[: min(self._n, len(self._periods))], 99)) * 1e6
        return self._p99_us


def _why(exc: Exception) -> str:
    """A rejection's reason: the ProtocolError's text, or what else the decoder raised."""
    return str(exc) if isinstance(exc, p.ProtocolError) else f"decoder failed: {type(exc).__name__}: {exc}"


def _watch_parent(server: SimServer) -> None:
    """Stop when stdin reaches EOF: the parent console holds the pipe's other end, so its exit
    (clean, crash or kill -9) closes it. Works the same on Windows."""
    try:
        while os.read(sys.stdin.fileno(), 1024):  # unbuffered: no lock left held at interpreter shutdown
            pass
    except (OSError, ValueError):
        pass
    log.info("parent console is gone: stopping")
    server.stop()


def _log_link(event) -> None:
    """Who connected (a link passed mutual TLS, if on): the address, the peer's zenoh id."""
    up = event.kind == zenoh.SampleKind.PUT
    log.info("link %s: %s (zenoh id %s)", "up" if up else "down", event.link.dst, event.link.zid)


def serve(cfg: SimConfig, exit_with_parent: bool = False, tls: TlsSettings | None = None) -> int:
    """Run the simulated robot on `cfg.listen`; with `tls` (the robot's certificate and the pairing's
    access control) as a mutually authenticated TLS listener."""
    # Before any thread exists (they inherit it): the robot's loop and watchdog keep their time on a busy
    # machine, as an embedded controller would; its model workers drop 10 below it once started.
    raised, how = raise_priority()
    (log.info if raised else log.warning)("simulator priority: %s", how)
    if cfg.break_rule:
        log.warning("BROKEN ON PURPOSE (break_rule = %r): this simulator violates the contract, for tests", cfg.break_rule)
    server = SimServer(cfg)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.stop())
    if exit_with_parent:
        threading.Thread(target=_watch_parent, args=(server,), daemon=True, name="parent-watch").start()
    if tls is not None:
        # A refused peer sees only a connect timeout; zenoh's TLS layer says why, here, on standard
        # output ("invalid peer certificate: BadSignature", "peer sent no certificates"). RUST_LOG overrides.
        zenoh.init_log_from_env_or("error,zenoh_link_tls=warn")
    try:
        session = zenoh.open(session_config(listen=[cfg.listen], tls=tls))
    except (zenoh.ZError, ValueError, OSError) as exc:
        log.error("cannot listen on %s: %s", cfg.listen, exc)
        return 2
    listen_links = getattr(session.info, "declare_link_events_listener", None)  # zenoh >= 1.5 has it
    links = listen_links(_log_link) if listen_links else None
    if tls is not None:
        log.info("mutual TLS on %s; access control from %s", cfg.listen, tls.access_control)
    try:
        server.run(session)
    except RuntimeError as exc:  # a model that could not start
        log.error("%s", exc)
        return 1
    finally:
        if links is not None:
            links.undeclare()
        session.close()
    return 0
