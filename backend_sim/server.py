"""The simulated slave's process: zenoh wiring around the controller, and its 1 kHz loop.

zenoh callbacks only decode and hand messages to the loop thread through a deque; the loop thread
alone touches the controller, publishes telemetry and replies to action queries.
"""

from __future__ import annotations

import gc
import logging
import math
import multiprocessing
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
from backend_sim.em_tracker import EmTracker
from backend_sim.tip import TipModel
from console.wire import protocol as p
from console.wire.priority import lower_priority, raise_priority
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
        c = self.controller
        joints_pub = session.declare_publisher(k.joints, congestion_control=zenoh.CongestionControl.DROP, express=True)
        status_pub = session.declare_publisher(k.status, express=True)
        tip_pub = session.declare_publisher(k.tip, congestion_control=zenoh.CongestionControl.DROP, express=True)
        camera_pub = session.declare_publisher(k.camera, congestion_control=zenoh.CongestionControl.DROP,
                                               express=True)
        em = EmTracker(self.cfg.em) if self.cfg.em.enabled else None
        em_pub = session.declare_publisher(k.em, congestion_control=zenoh.CongestionControl.DROP, express=True)
        truth_pub = session.declare_publisher(k.sim_em_truth) if em is not None and self.cfg.em.truth else None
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
        rod = _Worker("tip-model", _tip_handler, self.cfg)
        cam_cfg = self.cfg.camera
        camera = _Worker("camera", _camera_handler, cam_cfg)
        try:
            for worker in (rod, camera):
                worker.wait_ready(60.0)
        except RuntimeError:
            rod.close()
            camera.close()
            raise
        gc.collect()
        gc.freeze()  # the start-up heap out of the collector's reach: full collections stay short in the loop
        token = session.liveliness().declare_token(k.slave_alive)
        log.info("simulated robot %r ready", self.cfg.robot_id)

        dt = 1.0 / self.cfg.loop_hz
        # A late loop runs the ticks it missed, at most 50 per pass with the events drained between passes
        # (a heartbeat that arrived during the stall counts before the watchdog sees the later ticks), so
        # simulated motion keeps real time: dropping them lost a 60 ms stall's travel on every moving axis.
        # Only beyond twice the watchdog (a suspended process; the robot has stopped) it resynchronises.
        resync_s = 2 * self.cfg.watchdog_ms * 1e-3
        tel_period = 1.0 / self.cfg.telemetry_hz
        status_period = 1.0 / self.cfg.status_hz
        periods = np.zeros(1000)
        n_periods = 0
        tel_seq = status_seq = 0
        next_tick = last_tick = last_wake = state_t = time.monotonic()  # state_t: when the axes' state is from
        last_stamp = 0.0
        next_tel = next_status = next_tick
        loop_p99_us = 0.0
        tip_seq = frame_seq = 0
        next_rod = next_frame = next_em = time.monotonic()
        last_tip = None
        try:
            while not self._stop.is_set():
                self._wake.clear()
                now = time.monotonic()
                if now - last_wake > _DEAF_AFTER_S:  # this process was held up: it could not listen meanwhile
                    time.sleep(0.001)  # the zenoh threads hand on what waited for the GIL
                    c.credit_deaf_time(now - last_wake)
                    now = time.monotonic()
                last_wake = now
                self._drain()
                c.apply_due(now)
                catch_up = 0
                while next_tick <= now and catch_up < 50:
                    c.tick(next_tick)
                    next_tick += dt
                    state_t = next_tick  # a tick moves the axes over [t, t + dt]: its state is at t + dt
                    catch_up += 1
                if catch_up:
                    periods[n_periods % len(periods)] = now - last_tick
                    n_periods += 1
                    last_tick = now
                if now - next_tick > resync_s:  # hopelessly late (process suspended): resynchronise
                    next_tick = now + dt
                elif next_tick <= now:
                    time.sleep(0)  # still behind: let the zenoh threads hand on what arrived meanwhile
                # Fixed-rate samples, plus extra ones right after a command or a change; the
                # extra ones do not shift the fixed schedule.
                tel_due = now >= next_tel
                if tel_due or c.telemetry_due:
                    tel_seq += 1
                    # stamped with its tick's time, not the publish time (which jitters with the loop); never
                    # earlier than the last one
                    stamp = last_stamp = max(last_stamp, state_t + (time.time() - time.monotonic()))
                    joints_pub.put(p.encode(c.joint_state(tel_seq, stamp)))
                    if tel_due:
                        next_tel = max(next_tel + tel_period, now)
                if rod.idle and now >= next_rod:
                    axes = c.axes
                    rod.ask(axes["axial"].measured, axes["rotation"].measured, axes["bend"].measured,
                            axes["forceps"].measured, *self._contact)
                    next_rod = max(next_rod + 1.0 / self.cfg.rod.rate_hz, now)
                answer = rod.answer()
                if answer is not None:
                    tip, camera_at = answer
                    last_tip = tip
                    tip_seq += 1
                    c.set_contact(tip["force"], tip.get("advance_limit", -1.0), tip.get("reason", ""))
                    tip_pub.put(p.encode(p.TipState(v=p.PROTOCOL_VERSION, seq=tip_seq, stamp=time.time(), **tip)))
                    if em is not None:
                        em.set_tip(camera_at, tip["direction"], tip["up"])
                if em is not None and now >= next_em:
                    sample, truth = em.sample(time.time())
                    em_pub.put(p.encode(sample))
                    if truth_pub is not None and truth is not None:
                        truth_pub.put(p.encode(truth))
                    next_em = max(next_em + 1.0 / self.cfg.em.rate_hz, now)
                if camera.idle and last_tip is not None and now >= next_frame:
                    protrusion = last_tip.get("forceps_protrusion", 0.0)
                    camera.ask(camera_at, np.array(last_tip["direction"]), np.array(last_tip["up"]), protrusion,
                               c.axes["jaw"].measured)
                    next_frame = max(next_frame + 1.0 / cam_cfg.fps, now)
                frame = camera.answer()
                if frame is not None:
                    frame_seq += 1
                    stamp, jpeg, width, height = frame
                    camera_pub.put(p.encode(p.CameraFrame(v=p.PROTOCOL_VERSION, seq=frame_seq, stamp=stamp,
                                                          width=width, height=height, jpeg=jpeg)))
                status_due = now >= next_status
                if status_due or c.status_changed:
                    if n_periods > 10:
                        loop_p99_us = float(np.percentile(periods[: min(n_periods, len(periods))], 99)) * 1e6
                    status_seq += 1
                    status_pub.put(p.encode(c.status(status_seq, time.time(), loop_p99_us)))
                    if status_due:  # a fixed rate: a period missed while held up is sent late, not skipped
                        next_status += status_period
                        if now - next_status > resync_s:
                            next_status = now
                delay = next_tick - time.monotonic()
                if delay > 0:
                    self._wake.wait(delay)
        finally:
            rod.close()
            camera.close()
            token.undeclare()
            for d in declared:
                d.undeclare()
            joints_pub.undeclare()
            status_pub.undeclare()
            tip_pub.undeclare()
            camera_pub.undeclare()
            em_pub.undeclare()
            if truth_pub is not None:
                truth_pub.undeclare()
            log.info("simulated robot %r stopped", self.cfg.robot_id)


def _why(exc: Exception) -> str:
    """A rejection's reason: the ProtocolError's text, or what else the decoder raised."""
    return str(exc) if isinstance(exc, p.ProtocolError) else f"decoder failed: {type(exc).__name__}: {exc}"


def _tip_handler(cfg: SimConfig):
    """(axial, rotation, bend, forceps, contact force, contact at) → (TipState fields, the camera's
    position in the airway frame): the scope in the airway phantom, or with the lumen off the section in
    free space loaded by the sim/contact input."""
    if not cfg.lumen.enabled:
        model = TipModel(cfg.rod)
        # the camera's view: the robot frame on the trachea's axis, the straight tip (robot z = axial + l0)
        # axial − entry_offset deep
        robot_to_airway = np.array([0.0, 0.0, -cfg.rod.length - cfg.lumen.entry_offset])

        def free(axial, rotation, bend, forceps, force, at):
            t = model.sample(axial, rotation, bend, force, at)
            return dict(position=t.position.tolist(), direction=t.direction.tolist(), up=t.up.tolist(),
                        bend=t.bend_deg, contact_force=t.contact_force.tolist(), force=t.force,
                        deflection=t.deflection, solve_ms=t.solve_ms, shape=np.round(t.shape, 4).tolist(),
                        frame="robot"), t.position + robot_to_airway
        return free

    from backend_sim.lumen import ScopeInLumen
    from console.nav.airway import Airway

    lumen = ScopeInLumen.from_config(Airway.load(), cfg.rod, channel_length=cfg.lumen.channel_length,
                                     entry_offset=cfg.lumen.entry_offset,
                                     forceps_diameter=cfg.lumen.forceps_diameter)

    def in_airway(axial, rotation, bend, forceps, force, at):
        st = lumen.update(axial, rotation, bend, forceps)
        limit = st.axial_limit_mm if st.blocked and math.isfinite(st.axial_limit_mm) else -1.0
        return dict(position=st.tip_position.tolist(), direction=st.tip_direction.tolist(), up=st.tip_up.tolist(),
                    bend=bend, contact_force=st.contact_force.tolist(), force=st.force, deflection=st.deflection,
                    solve_ms=st.solve_ms, shape=np.round(st.section, 4).tolist(), frame="airway", branch=st.branch,
                    advance_limit=limit, reason=st.reason, forceps_protrusion=st.forceps_protrusion_mm,
                    forceps_tip=st.forceps_tip.tolist(), touches_nodule=st.touches_nodule), st.tip_position
    return in_airway


def _camera_handler(cfg):
    """Frames for a tip pose: rendered in the airway phantom, or with `[camera] source` from a real
    source through OpenCV (a UVC device index, or a video file, played in a loop), the pose unused."""
    if cfg.source:
        return _captured_frames(cfg)
    from backend_sim.camera import Camera, encode_jpeg
    from console.nav.airway import Airway

    camera = Camera(Airway.load(), cfg.width, cfg.height, cfg.fov_deg, cfg.distortion)
    last: dict = {}  # pose → JPEG of the previous frame: a still scope costs no render

    def frame(position, direction, up, protrusion_mm, jaw_mm):
        stamp = time.time()  # capture: the render starts from this pose
        key = (tuple(np.round(position, 3)), tuple(np.round(direction, 5)), tuple(np.round(up, 5)),
               round(protrusion_mm, 3), round(jaw_mm, 3))
        if key not in last:
            last.clear()
            last[key] = encode_jpeg(camera.render(position, direction, up, protrusion_mm, jaw_mm), cfg.jpeg_quality)
        return stamp, last[key], cfg.width, cfg.height
    return frame


def _captured_frames(cfg):
    import cv2

    from backend_sim.camera import encode_jpeg

    device = cfg.source.isdigit()
    capture = cv2.VideoCapture(int(cfg.source) if device else cfg.source)
    if not capture.isOpened():
        raise ValueError(f"camera source {cfg.source!r} does not open "
                         f"({'no such video device' if device else 'not a video file OpenCV can read'})")

    def frame(*_pose):
        ok, image = capture.read()  # a device: blocks until its next frame
        if not ok and not device:  # the file's end: from its start again
            capture.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = capture.read()
        if not ok:
            raise RuntimeError(f"camera source {cfg.source!r} gave no frame")
        stamp = time.time()
        return stamp, encode_jpeg(image, cfg.jpeg_quality), image.shape[1], image.shape[0]
    return frame


def _worker_process(conn, make_handler, cfg) -> None:
    """A model in a process of its own, answering the newest request: a rod solve or a frame holds the
    GIL for milliseconds, which on a thread stretched the 1 kHz loop's period p99 from 1.05 to 4.8 ms
    (measured)."""
    try:
        handle = make_handler(cfg)
    except Exception as exc:  # e.g. a camera source that does not open: say so, at once
        conn.send(f"failed: {exc}")
        return
    # Started at the loop's priority (imports, phantom, texture: at nice 10 beside a busy machine's
    # normal processes that took 10 s instead of 1.5 s); now 10 below it, so that the 1 kHz loop wins
    # the CPU over the models (POSIX; nice 0 when the loop runs at nice -10).
    lower_priority(10)
    conn.send("ready")
    while True:
        try:
            request = conn.recv()
            while conn.poll():
                request = conn.recv()
            conn.send(handle(*request))
        except (EOFError, OSError, KeyboardInterrupt):  # the simulator is gone
            return
        except Exception:  # a model failure must not stop the robot: no answer this time
            logging.getLogger("backend_sim.worker").exception("%s failed", make_handler.__name__)
            conn.send(None)


class _Worker:
    """The loop's side of a model process: one request in flight, polled without blocking."""

    def __init__(self, name: str, make_handler, cfg) -> None:
        ctx = multiprocessing.get_context("spawn")  # the same on Linux, Windows and frozen
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker_process, args=(child, make_handler, cfg), daemon=True, name=name)
        self._proc.start()
        child.close()
        self.idle = True

    def wait_ready(self, timeout_s: float) -> None:
        if not self._conn.poll(timeout_s):
            raise RuntimeError(f"{self._proc.name} did not start within {timeout_s} s")
        said = self._conn.recv()
        if said != "ready":
            raise RuntimeError(f"{self._proc.name} {said}")

    def ask(self, *request) -> None:
        self._conn.send(request)
        self.idle = False

    def answer(self):
        if self.idle or not self._conn.poll():
            return None
        self.idle = True
        return self._conn.recv()

    def close(self) -> None:
        self._conn.close()  # the process sees EOF and returns
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()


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
