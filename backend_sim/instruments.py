"""The simulated robot's instruments, polled by the slave's 1 kHz loop and never blocking it: the tip
model and the camera, each in a process of its own (a solve or a frame holds its interpreter for
milliseconds), and the EM tracker in the loop (a real one in a process of its own). Each asks at its
own rate and publishes what it has."""

from __future__ import annotations

import logging
import math
import multiprocessing
import time

import numpy as np
import zenoh

from backend_sim.config import CameraConfig, EmConfig, SimConfig
from backend_sim.em_tracker import EmTracker
from backend_sim.ndi_tracker import ndi_handler
from backend_sim.tip import TipModel
from console.logs import stderr_only
from console.wire import protocol as p
from console.wire.priority import lower_priority

FAILURES_EVERY_S = 10.0  # a failing model's log: the first failure, then a count at most this often


def publisher(session: zenoh.Session, key: str, priority: zenoh.Priority = zenoh.Priority.DATA):
    """A stream's publisher: the newest sample matters, a late one is dropped rather than queued."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, express=True,
                                     priority=priority)


class Every:
    """A fixed-rate schedule: `due(now)` is true once a period. A period missed while the loop was held
    up is made up late within `catch_up_s`; beyond that (by default at once) the schedule restarts now."""

    def __init__(self, hz: float, now: float, catch_up_s: float = 0.0):
        self.period, self.next, self.catch_up_s = 1.0 / hz, now, catch_up_s

    def due(self, now: float) -> bool:
        if now < self.next:
            return False
        self.next += self.period
        if now - self.next > self.catch_up_s:
            self.next = now
        return True


class TipInstrument:
    """The bending section's model: asked at rod.rate_hz with the axes' positions and the contact input;
    its answer goes out on the tip key, to the controller (contact force, how far the airway lets the
    scope go) and to the EM tracker (where the tip sensor is)."""

    def __init__(self, session: zenoh.Session, keys: p.Keys, cfg: SimConfig):
        self.worker = Worker("tip-model", tip_handler, cfg)
        self._hz = cfg.rod.rate_hz
        self._pub = publisher(session, keys.tip)
        self._seq = 0
        self.last: dict | None = None  # the newest TipState fields
        self.camera_at: np.ndarray | None = None  # the camera's position in the airway frame

    def start(self, now: float) -> None:
        self._every = Every(self._hz, now)

    def step(self, now: float, controller, contact, em: "EmInstrument | None") -> None:
        if self.worker.idle and self._every.due(now):
            axes = controller.axes
            self.worker.ask(axes["axial"].measured, axes["rotation"].measured, axes["bend"].measured,
                            axes["forceps"].measured, *contact)
        answer = self.worker.answer()
        if answer is None:
            return
        tip, self.camera_at = answer
        self.last = tip
        self._seq += 1
        controller.set_contact(tip["force"], tip.get("advance_limit", -1.0), tip.get("reason", ""))
        self._pub.put(p.encode(p.TipState(v=p.PROTOCOL_VERSION, seq=self._seq, stamp=time.time(), **tip)))
        if em is not None:
            em.set_tip(self.camera_at, tip["direction"], tip["up"])

    def close(self) -> None:
        self.worker.close()
        self._pub.undeclare()


class CameraInstrument:
    """The bronchoscope camera: a frame asked at its fps from the tip's newest pose (rendered, or from a
    real source), published as it comes."""

    def __init__(self, session: zenoh.Session, keys: p.Keys, cfg: CameraConfig):
        self.worker = Worker("camera", camera_handler, cfg)
        self._fps = cfg.fps
        self._pub = publisher(session, keys.camera, zenoh.Priority.DATA_LOW)  # the bulk: last
        self._seq = 0

    def start(self, now: float) -> None:
        self._every = Every(self._fps, now)

    def step(self, now: float, tip: TipInstrument, jaw_mm: float) -> None:
        pose = tip.last
        if self.worker.idle and pose is not None and self._every.due(now):
            self.worker.ask(tip.camera_at, np.array(pose["direction"]), np.array(pose["up"]),
                            pose.get("forceps_protrusion", 0.0), jaw_mm)
        frame = self.worker.answer()
        if frame is not None:
            self._seq += 1
            stamp, jpeg, width, height = frame
            self._pub.put(p.encode(p.CameraFrame(v=p.PROTOCOL_VERSION, seq=self._seq, stamp=stamp, width=width,
                                                 height=height, jpeg=jpeg)))

    def close(self) -> None:
        self.worker.close()
        self._pub.undeclare()


class EmInstrument:
    """The EM tracker: a sample of every sensor at em.rate_hz. Simulated in the loop (and, for tests, the
    truth beside it), or with `[em] source` a real tracker in a process of its own (backend_sim.ndi_tracker)."""

    def __init__(self, session: zenoh.Session, keys: p.Keys, cfg: EmConfig):
        self.worker = Worker("em-tracker", ndi_handler, cfg) if cfg.source else None
        self._simulated = None if cfg.source else EmTracker(cfg)
        self._hz = cfg.rate_hz
        self._pub = publisher(session, keys.em)
        self._truth_pub = session.declare_publisher(keys.sim_em_truth) if cfg.truth and not cfg.source else None

    def start(self, now: float) -> None:
        self._every = Every(self._hz, now)

    def set_tip(self, position, direction, up) -> None:
        """The tip model's newest pose: where the simulated tip sensor is (a real tracker measures it)."""
        if self._simulated is not None:
            self._simulated.set_tip(position, direction, up)

    def step(self, now: float) -> None:
        if self.worker is not None:
            if self.worker.idle and self._every.due(now):
                self.worker.ask()
            sample = self.worker.answer()
            if sample is not None:
                self._pub.put(p.encode(sample))
            return
        if not self._every.due(now):
            return
        sample, truth = self._simulated.sample(time.time())
        self._pub.put(p.encode(sample))
        if self._truth_pub is not None and truth is not None:
            self._truth_pub.put(p.encode(truth))

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        self._pub.undeclare()
        if self._truth_pub is not None:
            self._truth_pub.undeclare()


def tip_handler(cfg: SimConfig):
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
                                     forceps_diameter=cfg.lumen.forceps_diameter,
                                     shaft_length=cfg.lumen.shaft_length, shaft_stiffness=cfg.lumen.shaft_stiffness)

    def in_airway(axial, rotation, bend, forceps, force, at):
        st = lumen.update(axial, rotation, bend, forceps)
        limit = st.axial_limit_mm if st.blocked and math.isfinite(st.axial_limit_mm) else -1.0
        return dict(position=st.tip_position.tolist(), direction=st.tip_direction.tolist(), up=st.tip_up.tolist(),
                    bend=st.bend_deg, contact_force=st.contact_force.tolist(), force=st.force, deflection=st.deflection,
                    solve_ms=st.solve_ms, shape=np.round(st.section, 4).tolist(), frame="airway", branch=st.branch,
                    advance_limit=limit, reason=st.reason, forceps_protrusion=st.forceps_protrusion_mm,
                    forceps_tip=st.forceps_tip.tolist(), touches_nodule=st.touches_nodule,
                    contacts=[p.WallContact(at=round(c.at, 3), position=np.round(c.position, 4).tolist(),
                                            force=np.round(c.force, 6).tolist()) for c in st.contacts]), st.tip_position
    return in_airway


def camera_handler(cfg: CameraConfig):
    """Frames for a tip pose: rendered in the airway phantom, or with `[camera] source` from a real
    source through OpenCV (a UVC device index, or a video file, played in a loop), the pose unused."""
    if cfg.source:
        return captured_frames(cfg)
    from backend_sim.camera import Camera, default_render_size, encode_jpeg
    from console.nav.airway import Airway

    camera = Camera(Airway.load(), cfg.width, cfg.height, cfg.fov_deg, cfg.distortion,
                    internal=cfg.render_size or default_render_size(cfg.width, cfg.height))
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


def captured_frames(cfg: CameraConfig):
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
    stderr_only(logging.INFO)  # a spawned process logs nowhere until told; its lines go to the simulator's stderr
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
    failures = _Failures(make_handler.__name__)
    while True:
        try:
            request = conn.recv()
            while conn.poll():
                request = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):  # the simulator is gone
            return
        try:
            answer = handle(*request)
            failures.answered()
        except KeyboardInterrupt:
            return
        except Exception:  # a model failure (a serial port's OSError too) must not stop the robot: no answer
            failures.failed()
            answer = None
        try:
            conn.send(answer)
        except (EOFError, OSError):
            return


class _Failures:
    """A model's failures in the log without a line per request (a camera unplugged fails 30 times a
    second): the first with its traceback, then how many more at most every FAILURES_EVERY_S, and the
    recovery."""

    def __init__(self, name: str, now=time.monotonic) -> None:
        self.name, self.now, self.log = name, now, logging.getLogger("backend_sim.worker")
        self.count = self.unsaid = 0
        self.said_at = 0.0

    def failed(self) -> None:
        self.count += 1
        if self.count == 1:
            self.log.exception("%s failed", self.name)
            self.said_at = self.now()
            return
        self.unsaid += 1
        if self.now() - self.said_at >= FAILURES_EVERY_S:
            self.log.error("%s failed %d more times in %.0f s", self.name, self.unsaid, self.now() - self.said_at)
            self.unsaid, self.said_at = 0, self.now()

    def answered(self) -> None:
        if self.count:
            self.log.warning("%s answers again after %d failures", self.name, self.count)
            self.count = self.unsaid = 0


class Worker:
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
