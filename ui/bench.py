"""`bronchoconsole bench`: latency, jitter and CPU figures, printed as JSON.

Every figure comes with a floor measured in the same run (a raw TCP round trip between two
processes, a bare publish), so it reads as a ratio on a shared, noisy machine. Nothing here is a
pass/fail test; targets are printed beside the figures.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from console.simproc import free_port, start_simulator, stop_simulator
from console.wire import protocol as p
from console.wire.zenoh_config import session_config

_ECHO_SERVER = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", 0)); s.listen(1); print(s.getsockname()[1], flush=True)
c, _ = s.accept(); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
while True:
    d = c.recv(4096)
    if not d: break
    c.sendall(d)
"""


def _stats(samples_s: list[float]) -> dict:
    if not samples_s:
        return {"n": 0}
    a = np.asarray(samples_s) * 1e3
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 4),
            "p99_ms": round(float(np.percentile(a, 99)), 4), "max_ms": round(float(a.max()), 4)}


def raw_tcp_round_trip(n: int, size: int = 64) -> dict:
    """The floor: a 64-byte TCP echo between two processes on loopback."""
    server = subprocess.Popen([sys.executable, "-c", _ECHO_SERVER], stdout=subprocess.PIPE, text=True)
    try:
        port = int(server.stdout.readline())
        with socket.create_connection(("127.0.0.1", port)) as s:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            msg = b"x" * size
            samples = []
            for i in range(n + 50):
                t0 = time.perf_counter()
                s.sendall(msg)
                got = 0
                while got < size:
                    got += len(s.recv(4096))
                if i >= 50:
                    samples.append(time.perf_counter() - t0)
        return _stats(samples)
    finally:
        server.kill()
        server.wait()


class _Peer:
    """A bare master on the wire, for timing the slave's command echo."""

    def __init__(self, endpoint: str, robot_id: str, tls=None):
        self.keys = p.Keys(robot_id)
        self.session = zenoh.open(session_config(connect=[endpoint], tls=tls))  # tls: a "bench" certificate
        self.echo = threading.Event()
        self.want = -1
        self.status: p.Status | None = None
        self.sub = self.session.declare_subscriber(self.keys.joints, self._on_joints)
        self.ssub = self.session.declare_subscriber(
            self.keys.status, lambda s: setattr(self, "status", p.decode(p.Status, s.payload.to_bytes())))
        self.pub = self.session.declare_publisher(self.keys.command("jog", "bench"), express=True)

    def _on_joints(self, sample: zenoh.Sample) -> None:
        js = p.decode(p.JointState, sample.payload.to_bytes())
        if js.echo_master == "bench" and js.echo_seq == self.want:
            self.echo.set()

    def round_trips(self, n: int) -> tuple[list[float], int]:
        epoch, samples, lost = int(time.time() * 1000), [], 0
        for seq in range(1, n + 101):
            self.want = seq
            self.echo.clear()
            jog = p.Jog(v=p.PROTOCOL_VERSION, header=p.Header("bench", epoch, seq, time.time(), 100.0), velocity={})
            t0 = time.perf_counter()
            self.pub.put(p.encode(jog))
            if not self.echo.wait(1.0):
                lost += 1
                continue
            if seq > 100:
                samples.append(time.perf_counter() - t0)
        return samples, lost

    def close(self) -> None:
        for d in (self.sub, self.ssub, self.pub):
            d.undeclare()
        self.session.close()


_TWO_SIMS = "[camera]\nfps = 1.0\n"  # two simulators at once on the machine: the renderer nearly idle in both


def tls_versus_tcp(n: int, blocks: int = 4) -> dict:
    """The jog → telemetry echo round trip (as _Peer.round_trips times it) over mutual TLS with the
    pairing's access control beside plain tcp, in the same run: two alike simulators on loopback (camera
    at 1 fps so both fit), one behind mTLS, timed in alternating blocks so the machine's noise falls on
    both alike. The certificates are freshly paired in a temporary folder."""
    import shutil

    from console.wire.pairing import Pairing
    from console.simproc import self_command

    folder = Path(tempfile.mkdtemp(prefix="bench-tls-"))
    sims, peers = [], {}
    try:
        pairing = Pairing.of("bench-tls", folder)
        pairing.init(["127.0.0.1"])
        pairing.add_console("bench")  # the master _Peer sends as: its own command keys
        config = folder / "sim.toml"
        config.write_text(_TWO_SIMS)
        tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
        sims.append(start_simulator(tcp, "bench-tcp", config, log_level="WARNING"))
        sims.append(subprocess.Popen([*self_command(), "--log-level", "WARNING", "sim", "--listen", tls,
                                      "--robot-id", "bench-tls", "--config", str(config),
                                      "--tls-dir", str(pairing.robot_dir), "--exit-with-parent"],
                                     stdin=subprocess.PIPE))
        peers = {"tcp": _Peer(tcp, "bench-tcp"), "mtls": _Peer(tls, "bench-tls", pairing.console_tls("bench"))}
        deadline = time.monotonic() + 30
        while any(peer.status is None for peer in peers.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        for name, peer in peers.items():
            if peer.status is None:
                raise RuntimeError(f"no status from the {name} simulator within 30 s")
        samples: dict[str, list[float]] = {name: [] for name in peers}
        lost = dict.fromkeys(peers, 0)
        for _ in range(blocks):
            for name, peer in peers.items():
                got, missed = peer.round_trips(max(1, n // blocks))
                samples[name] += got
                lost[name] += missed
    finally:
        for peer in peers.values():
            peer.close()
        for sim in sims:
            stop_simulator(sim)
        shutil.rmtree(folder, ignore_errors=True)
    out = {name: {**_stats(samples[name]), "lost": lost[name]} for name in peers}
    return {**out, "p50_ratio_mtls_over_tcp": round(out["mtls"]["p50_ms"] / out["tcp"]["p50_ms"], 2),
            "p99_ratio_mtls_over_tcp": round(out["mtls"]["p99_ms"] / out["tcp"]["p99_ms"], 2),
            "how": f"{blocks} alternating blocks, two simulators (camera 1 fps) on loopback, the same run"}


def _make_ready(model, wait) -> None:
    """Control, enable, home; `wait(cond, timeout_s)` keeps the model polled meanwhile."""
    from console import commands as c

    if not wait(lambda: model.has_control, 10):
        raise RuntimeError("bench console got no control of the simulator")
    for action, ok in ((p.ActionName.ENABLE, lambda: model.state == "READY"),
                       (p.ActionName.HOME, lambda: model.status.homed and model.state == "READY")):
        model.submit(c.RequestAction(action))
        wait(ok, 10)


class _TappedConsole:
    """The real window and its console, connected to the slave and to a tap that listens: zenoh peers do
    not relay for each other, so the tap is where the console's commands are seen leaving it. `floor()`
    times a bare publish to the tap on a key only it hears, beside every figure."""

    def __init__(self, endpoint: str, robot_id: str, command: str):
        from console.config import ConsoleConfig
        from console.wire.link import ZenohLink
        from console.model import ConsoleModel
        from ui.app import build_window, make_app

        make_app(headless=True)
        tap = f"tcp/127.0.0.1:{free_port()}"
        self.wire = zenoh.open(session_config(listen=[tap]))
        self.model = ConsoleModel(ConsoleConfig.load(robot_id=robot_id, connect=endpoint), ZenohLink(endpoint, tap))
        self.model.start()
        self.arrivals: list[float] = []
        self.floor_key = f"{self.model.keys.prefix}/bench/floor"
        self.subs = [self.wire.declare_subscriber(k, lambda s: self.arrivals.append(time.perf_counter()))
                     for k in (self.model.keys.command(command, self.model.master_id), self.floor_key)]
        self.win = build_window(self.model)
        self.win.show()

    def time_to_wire(self, act) -> float | None:
        """Seconds from `act()` to the first arrival at the tap (None: nothing within 1 s)."""
        from ui.tour import wait_until

        self.arrivals.clear()
        t0 = time.perf_counter()
        act()
        wait_until(lambda: bool(self.arrivals), 1.0)
        return self.arrivals[0] - t0 if self.arrivals else None

    def floor(self) -> float | None:
        return self.time_to_wire(lambda: self.model.link.publish(self.floor_key, b"floor"))

    def close(self) -> None:
        self.win.close()
        for sub in self.subs:
            sub.undeclare()
        self.wire.close()
        self.model.close()


def _button_to_wire(endpoint: str, robot_id: str, presses: int) -> dict:
    """Touch-press the Advance button of the real window; time until the jog arrives on the wire."""
    from ui.tour import Touch, pump, wait_until

    console = _TappedConsole(endpoint, robot_id, "jog")
    try:
        _make_ready(console.model, wait_until)
        touch, button = Touch(console.win), console.win.jog_buttons[("axial", 1)]
        ui_samples, floor_samples = [], []
        for _ in range(presses):
            ui_samples.append(console.time_to_wire(lambda: touch.press(button)))
            touch.release(button)
            pump(30)
            floor_samples.append(console.floor())
            pump(20)
        return {"button_to_wire": _stats([t for t in ui_samples if t is not None]),
                "publish_to_wire_floor": _stats([t for t in floor_samples if t is not None])}
    finally:
        console.close()


_BURNER = """
import os
try:
    os.setpriority(os.PRIO_PROCESS, 0, 0)  # normal priority, whatever the parent runs at
except (AttributeError, OSError):
    pass
while True:
    pass
"""


class burners:
    """`n` CPU-bound processes at normal priority for as long as the `with` block runs: other work on
    the machine (a virus scan, an update, a browser), started and stopped by whoever measures."""

    def __init__(self, n: int):
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "burners":
        self.procs = [subprocess.Popen([sys.executable, "-c", _BURNER]) for _ in range(self.n)]
        return self

    def __exit__(self, *exc) -> None:
        for proc in self.procs:
            proc.kill()
        for proc in self.procs:
            proc.wait()


def _heartbeat_stats(intervals_ms: list[float], watchdog_ms: float | None) -> dict:
    a = np.asarray(intervals_ms) if intervals_ms else np.zeros(1)
    return {"n": len(intervals_ms), **{f"p{q:g}_ms": round(float(np.percentile(a, q)), 2) for q in (50, 99, 99.9)},
            "max_ms": round(float(a.max()), 2), "over_60_ms": int((a > 60).sum()), "slave_watchdog_ms": watchdog_ms}


def _busy_session(endpoint: str, robot_id: str, seconds: float, n_burners: int) -> dict:
    """The real window on its camera page (30 fps video, the map) for `seconds`, holding a rotation jog
    by touch half of the time (5 s CW, 5 s rest, 5 s CCW, 5 s rest), beside `n_burners` CPU burners:
    protective stops, GUI stalls and the intervals between the heartbeats the keepers sent."""
    from console.config import ConsoleConfig
    from console.wire.link import ZenohLink
    from console.model import ConsoleModel
    from ui.app import build_window, make_app
    from ui.tour import Touch, pump, wait_until

    make_app(headless=True)
    model = ConsoleModel(ConsoleConfig.load(robot_id=robot_id, connect=endpoint), ZenohLink(endpoint))
    model.start()
    win = build_window(model)
    win.show()
    stops: list[str] = []
    intervals: list[float] = []
    try:
        _make_ready(model, wait_until)
        touch = Touch(win)
        enable = win.action_buttons[p.ActionName.ENABLE]
        with burners(n_burners):
            pump(1000)  # the load is on before the clock starts (the GUI keeps polling meanwhile)
            read = model.heartbeats.beats
            stalls0 = model.stalls
            t_end = time.monotonic() + seconds
            phase = 0
            while time.monotonic() < t_end:
                button = win.jog_buttons[("rotation", 1 if phase % 4 == 0 else -1)] if phase % 2 == 0 else None
                if button is not None:
                    touch.press(button)
                phase_end = min(t_end, time.monotonic() + 5.0)
                while time.monotonic() < phase_end:
                    pump(100)
                    if model.state == "PROTECTIVE_STOP":
                        stops.append(model.status.reason)
                        if button is not None:
                            touch.release(button)
                            button = None
                        wait_until(lambda: enable.isEnabled(), 2)
                        touch.tap(enable)
                        wait_until(lambda: model.state == "READY", 2)
                if button is not None:
                    touch.release(button)
                phase += 1
                beats = model.heartbeats.beats  # the keepers' ring holds ~80 s: read it every phase
                intervals += model.heartbeat_intervals_ms(beats - read)
                read = beats
        return {"seconds": seconds, "cpu_burners": n_burners, "load_average_1min": round(os.getloadavg()[0], 2)
                if hasattr(os, "getloadavg") else None, "protective_stops": len(stops), "stop_reasons": stops[:10],
                "gui_stalls": model.stalls - stalls0, "keeper_priority": model.heartbeats.priority,
                "heartbeat_interval": _heartbeat_stats(intervals, model.info.watchdog_ms if model.info else None)}
    finally:
        win.close()
        model.close()


def _estop_to_wire(endpoint: str, robot_id: str, presses: int) -> dict:
    """Touch-down on the real window's E-STOP → the e-stop on the wire, while the GUI is busy: the plots
    page drawing, the video arriving, a recording running; beside the floor (a bare publish)."""
    from console import commands as c
    from ui.tour import Touch, pump, wait_until

    console = _TappedConsole(endpoint, robot_id, "estop")
    model, win = console.model, console.win
    try:
        _make_ready(model, wait_until)
        touch = Touch(win)
        touch.tap(win.view_buttons["Plots"])
        model.start_recording(Path(tempfile.mkdtemp()) / "busy.mcap")
        samples, floor = [], []
        for _ in range(presses):
            samples.append(console.time_to_wire(lambda: touch.press(win.estop)))
            touch.release(win.estop)
            wait_until(lambda: model.state == "ESTOP", 2)
            model.submit(c.RequestAction(p.ActionName.RESET))
            wait_until(lambda: model.state == "DISABLED", 2)
            floor.append(console.floor())
            pump(50)
        return {"estop_touch_to_wire": {**_stats([t for t in samples if t is not None]), "page": "plots",
                                        "video": True, "recording": True},
                "estop_publish_to_wire_floor": _stats([t for t in floor if t is not None])}
    finally:
        model.stop_recording()
        console.close()


def _camera_to_screen(endpoint: str, robot_id: str, seconds: float) -> dict:
    """The real window showing the simulator's 30 fps video: capture → painted, decode and paint cost."""
    from console.config import ConsoleConfig
    from console.wire.link import ZenohLink
    from console.model import ConsoleModel
    from ui.app import build_window, make_app
    from ui.tour import pump, wait_until

    make_app(headless=True)
    model = ConsoleModel(ConsoleConfig.load(robot_id=robot_id, connect=endpoint), ZenohLink(endpoint))
    model.start()
    win = build_window(model)
    win.show()
    try:
        if not wait_until(lambda: win.camera_view.painted_seq > 0, 10):
            raise RuntimeError("no camera frame reached the screen")
        view, video = win.camera_view, model.video
        view.latency_ms.clear(), view.paint_ms.clear(), video.decode_ms.clear()
        beats_before = model.heartbeats.beats
        received, dropped = video.received, video.dropped
        pump(int(seconds * 1000))

        def ms(samples) -> dict:
            return _stats([v / 1e3 for v in samples])
        beats = model.heartbeat_intervals_ms(model.heartbeats.beats - beats_before)
        return {"camera_to_screen": {**ms(view.latency_ms), "frames_received": video.received - received,
                                     "dropped_before_decode": video.dropped - dropped, "seconds": seconds},
                "camera_decode": ms(video.decode_ms), "camera_view_paint": ms(view.paint_ms),
                # the console's heartbeat keeper beside the video, against its period and the slave's watchdog
                "heartbeat_interval": {**ms(beats), "nominal_ms": round(1000.0 / model.cfg.heartbeat_hz, 2),
                                       "slave_watchdog_ms": model.info.watchdog_ms if model.info else None}}
    finally:
        win.close()
        model.close()


def _nav_to_screen(endpoint: str, robot_id: str, seconds: float) -> dict:
    """The real window's navigation map at the tracker's 40 Hz with the full tree drawn: EM sample → the
    registered tip painted (p50/p99), the map's paint cost against the same map without the tree, and the
    navigation update (registration, localisation, guidance) per sample. The registration is set from the
    simulator's truth channel (benchmark set-up only; the console's normal path never reads it)."""
    import zenoh

    from console.config import ConsoleConfig
    from console.nav.kinematics import matrix_from_quaternion
    from console.wire.link import ZenohLink
    from console.model import ConsoleModel
    from console.wire.zenoh_config import session_config
    from ui.app import build_window, make_app
    from ui.nav_map import NavMap
    from ui.tour import pump, wait_until

    make_app(headless=True)
    truth: list[p.EmTruth] = []
    session = zenoh.open(session_config(connect=[endpoint]))
    sub = session.declare_subscriber(p.Keys(robot_id).sim_em_truth,
                                     lambda s: truth.append(p.decode(p.EmTruth, s.payload.to_bytes())))
    model = ConsoleModel(ConsoleConfig.load(robot_id=robot_id, connect=endpoint), ZenohLink(endpoint))
    model.start()
    win = build_window(model)
    win.show()
    try:
        if not wait_until(lambda: truth and model.em.tip_ok, 15):
            raise RuntimeError("no EM samples or truth from the simulator")
        reg = model.registration
        reg.R, reg.t = matrix_from_quaternion(truth[-1].rotation), np.array(truth[-1].translation)
        reg.state, reg.fre_mm = "landmark", 0.0
        if not wait_until(lambda: len(win.nav_panel.map.latency_ms) > 5, 10):
            raise RuntimeError(f"the registered tip never reached the map: {model.navigation.frame.problem!r}, "
                               f"tip {model.navigation.frame.tip}, paints {len(win.nav_panel.map.paint_ms)}")
        nav_map = win.nav_panel.map
        for q in (nav_map.latency_ms, nav_map.paint_ms, model.navigation.update_ms):
            q.clear()
        received = model.em.received
        pump(int(seconds * 1000))
        live = {"em_to_map_painted": {**_stats([v / 1e3 for v in nav_map.latency_ms]),
                                      "samples_received": model.em.received - received, "seconds": seconds},
                "map_paint_live": _stats([v / 1e3 for v in nav_map.paint_ms]),
                "navigation_update": _stats([v / 1e3 for v in model.navigation.update_ms])}
        size = nav_map.size()
    finally:
        win.close()
        model.close()
        sub.undeclare()
        session.close()

    def repaint_ms(view: NavMap, frames: int = 80) -> dict:
        """ms per full repaint at 40 Hz content changes: the tip moves along the route every frame."""
        route = model.navigation.plan.route_points
        view.resize(size)
        view.show()
        pump(100)
        times = []
        for k in range(frames):
            i = 20 + k % (len(route) - 40)
            view.set_tip(route[i], np.array([0.0, 0.0, 1.0]), route[max(0, i - 800): i])
            t0 = time.perf_counter()
            view.grab()  # renders the whole view now, as a paint would
            times.append(time.perf_counter() - t0)
        view.close()
        return _stats(times)

    full = NavMap(model.airway, vertical=True)
    bare = NavMap(model.airway, vertical=True)
    for v in bare.views.values():  # the baseline: the same view without the tree's two line items
        for item in v.plot.listDataItems()[:2]:
            v.plot.removeItem(item)
    return {"nav_map": {**live, "repaint_full_tree": repaint_ms(full), "repaint_without_tree": repaint_ms(bare),
                        "branches_drawn": len(model.airway.branches), "target_repaint_ms": 5.0}}


def _plots_redraw(seconds: float = 30.0, hz: float = 250.0, frames: int = 60) -> dict:
    """The Plots page with a full history (30 s of 250 Hz × 5 axes, synthetic): ms per frame to set
    the curves and to paint them, all five axes shown, at the window's left-pane size."""
    from types import SimpleNamespace

    from console.history import JointHistory
    from ui.app import make_app
    from ui.plots_view import PlotsView

    make_app(headless=True)
    history = JointHistory()
    n = int(seconds * hz)
    for k in range(n):
        t = k / hz
        axes = [p.AxisState(name=a, commanded=10 * np.sin(t + i), measured=10 * np.sin(t + i - 0.002),
                            velocity=0.0, at_min=False, at_max=False) for i, a in enumerate(p.AXES)]
        history.append(p.JointState(v=p.PROTOCOL_VERSION, seq=k, stamp=1e9 + t, axes=axes, echo_master="",
                                    echo_seq=-1, coil_turns=0.0))
    view = PlotsView(SimpleNamespace(history=history, limits={}))
    view.resize(670, 450)  # about the left pane at 1280×800
    view.show()
    set_ms, paint_ms = [], []
    for _ in range(frames):
        t0 = time.perf_counter()
        view.redraw()
        t1 = time.perf_counter()
        view.graphics.grab()  # renders the scene now, as a paint would
        set_ms.append(t1 - t0)
        paint_ms.append(time.perf_counter() - t1)
    view.close()
    return {"plots_redraw": {"samples_per_curve": n, "curves": 3 * len(p.AXES), "ring_mib": round(history.nbytes / 2**20, 2),
                             "set_data": _stats(set_ms), "paint": _stats(paint_ms),
                             "frame_budget_ms_at_30_hz": round(1000 / 30, 1)}}


def synthetic_recording(path, seconds: float, start: float = 1.7e9, image_side: int = 400) -> int:
    """A recording of a full-rate session that never ran, written as fast as the disk takes it:
    200 Hz joints (axial 300 ± 200 mm over a 20 s period, the other axes in step), 50 Hz heartbeats,
    jogs and tip, 40 Hz EM, 30 fps camera (a pool of noisy JPEGs), 10 Hz status. The recorder's clock is the
    session's, so log times are `start` + t. Returns the messages written."""
    import cv2

    from console.recording.recorder import OperatorEvent, Recorder

    rng = np.random.default_rng(1)
    y, x = np.mgrid[0:image_side, 0:image_side] * (400 / image_side)
    smooth = np.stack([x * 0.3 + 50, y * 0.3 + 40, (x + y) * 0.15 + 60], -1)

    def jpeg(k: int) -> bytes:  # about the simulator's frames: ~7 kB at 400 × 400
        image = cv2.GaussianBlur((smooth + 10 * k + rng.normal(0, 5, smooth.shape)).clip(0, 255).astype(np.uint8),
                                 (5, 5), 0)
        return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    frames = [jpeg(k) for k in range(8)]
    t_ns = [int(start * 1e9)]
    rec = Recorder(path, {"software": "synthetic", "robot_id": "synthetic", "master_id": "synthetic-console"},
                   queue_bytes=1 << 40, clock=lambda: t_ns[0])
    axes_info = [p.AxisInfo(a, "mm", -1000.0, 1000.0, 100.0, 400.0, 0.001, 0.0) for a in p.AXES]
    rec.record("/info", p.RobotInfo(v=p.PROTOCOL_VERSION, robot_id="synthetic", software="synthetic", axes=axes_info,
                                    telemetry_hz=200.0, watchdog_ms=100.0, max_validity_ms=150.0,
                                    coil_turns_at_max=6.5, capabilities=[]))
    rec.record("/console/event", OperatorEvent("command", "JogPress", {"axis": "axial", "direction": 1}))
    queued, seq = 2, 0
    for k in range(int(seconds * 200)):  # one 5 ms slot: joints, and every so often the rest
        t = k / 200
        t_ns[0] = int((start + t) * 1e9)
        x = 300 + 200 * math.sin(2 * math.pi * t / 20)
        axes = [p.AxisState(a, x + i + 0.01, x + i, 1.0, False, False) for i, a in enumerate(p.AXES)]
        msgs = [("/state/joints", p.JointState(v=p.PROTOCOL_VERSION, seq=k, stamp=start + t, axes=axes, echo_master="",
                                               echo_seq=-1, coil_turns=0.0))]
        if k % 4 == 0:
            seq += 1
            header = p.Header("synthetic-console", 1, seq, start + t, 150.0)
            msgs += [("/cmd/heartbeat", p.Heartbeat(v=p.PROTOCOL_VERSION, header=header)),
                     ("/cmd/jog", p.Jog(v=p.PROTOCOL_VERSION, header=header, velocity={"axial": 10.0})),
                     ("/state/tip", p.TipState(v=p.PROTOCOL_VERSION, seq=k, stamp=start + t, position=[0.0, 0.0, x],
                                               direction=[0.0, 0.0, 1.0], bend=0.0, contact_force=[0.0] * 3,
                                               force=0.0, deflection=0.0, solve_ms=1.0))]
        if k % 5 == 0:
            msgs.append(("/state/em", p.EmSample(v=p.PROTOCOL_VERSION, seq=k // 5, stamp=start + t, sensors=[
                p.EmSensor("tip", "ok", [0.0, 0.0, x], [1.0, 0.0, 0.0, 0.0]),
                p.EmSensor("reference", "ok", [50.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])])))
        if k % 20 == 0:
            msgs.append(("/state/status", p.Status(v=p.PROTOCOL_VERSION, seq=k, stamp=start + t, state="MOVING", homed=True,
                                                   holder="synthetic-console", reason="jogging", faults=[],
                                                   last_refusal=None, rejected={}, loop_period_p99_us=1000.0)))
        if k % 20 in (0, 7, 13):  # 30 fps
            jpeg = frames[(k // 7) % len(frames)]
            msgs.append(("/state/camera", p.CameraFrame(v=p.PROTOCOL_VERSION, seq=k, stamp=start + t, width=image_side,
                                                        height=image_side, jpeg=jpeg)))
        for topic, msg in msgs:
            rec.record(topic, msg, 200)
        queued += len(msgs)
        if k % 200 == 0:
            while rec.written + rec.errors < queued - 5000 and rec.state == "recording":  # bound what waits in memory
                time.sleep(0.005)
    rec.close(timeout=60)
    if rec.state != "stopped":
        raise RuntimeError(f"synthetic recording failed: {rec.message}")
    return rec.written


def _thread_cpu_s(native_id: int) -> float | None:
    """CPU seconds one thread of this process has used (Linux /proc); None where that is not there."""
    try:
        fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def _recording_cost(endpoint: str, robot_id: str, seconds: float = 5.0, cycles: int = 3) -> dict:
    """A console model (no window) on the simulator's full-rate streams, holding a rotation jog:
    phases of `seconds` alternately not recording and recording. Per condition: the console's CPU,
    what was written, and every command → echo round trip (jog refreshes and heartbeats, 100/s)."""
    import tempfile
    from collections import deque

    from console import commands as c
    from console.config import ConsoleConfig
    from console.wire.link import ZenohLink
    from console.model import ConsoleModel

    model = ConsoleModel(ConsoleConfig.load(robot_id=robot_id, connect=endpoint), ZenohLink(endpoint))
    model.start()

    def poll_until(cond, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            model.poll()  # as the GUI's 60 Hz timer does
            if cond():
                return True
            time.sleep(1 / 60)
        return cond()

    phases: dict[str, dict] = {name: {"wall_s": 0.0, "cpu_s": 0.0, "latency_s": [], "writer_cpu_s": 0.0,
                                      "messages": 0, "bytes": 0, "dropped": 0, "states": []}
                               for name in ("off", "on")}
    try:
        _make_ready(model, poll_until)
        model.submit(c.SetSpeed("fine"))
        model.latency_ms = deque(maxlen=1_000_000)  # every sample, not the status strip's last 100
        model.submit(c.JogPress("rotation", 1))
        poll_until(lambda: False, 2.0)  # warm-up, not counted
        model.submit(c.JogRelease("rotation", 1))
        with tempfile.TemporaryDirectory() as folder:
            for k in range(2 * cycles):
                name, direction = ("on", 1) if k % 2 else ("off", -1)  # back and forth: stays in its stroke
                if model.state not in ("READY", "MOVING"):  # a protective stop (a loaded machine): again
                    _make_ready(model, poll_until)
                rec = model.start_recording(Path(folder) / f"bench-{k}.mcap") if name == "on" else None
                model.submit(c.JogPress("rotation", direction))
                poll_until(lambda: False, 0.3)  # settle into the phase
                model.latency_ms.clear()
                writer = rec._thread.native_id if rec else None  # the recorder's writer thread
                w0, c0, t0 = time.perf_counter(), time.process_time(), _thread_cpu_s(writer) if writer else 0.0
                written0 = rec.written if rec else 0
                ph = phases[name]
                poll_until(lambda: ph["states"].append(model.state), seconds)  # (append: None, so never true)
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                ph["latency_s"] += [ms / 1e3 for ms in model.latency_ms]
                ph["wall_s"] += wall
                ph["cpu_s"] += cpu
                if rec:
                    t1 = _thread_cpu_s(writer)
                    ph["writer_cpu_s"] += (t1 - t0) if (t0 is not None and t1 is not None) else float("nan")
                    ph["messages"] += rec.written - written0
                model.submit(c.JogRelease("rotation", direction))
                if rec:
                    model.stop_recording(wait_s=60)  # the size of the complete file (stopping no longer waits)
                    ph["bytes"] += rec.path.stat().st_size
                    ph["dropped"] += rec.dropped
    finally:
        model.close()

    def figures(name: str) -> dict:
        ph = phases[name]
        out = {"seconds": round(ph["wall_s"], 1), "console_cpu_fraction_of_one_core": round(ph["cpu_s"] / ph["wall_s"], 4),
               "command_to_echo": _stats(ph["latency_s"]),
               "moving_fraction": round(ph["states"].count("MOVING") / max(1, len(ph["states"])), 3)}
        if name == "on":
            out.update({"messages_per_s": round(ph["messages"] / ph["wall_s"], 1),
                        "kB_per_s_on_disk": round(ph["bytes"] / ph["wall_s"] / 1e3, 1),
                        "writer_thread_cpu_fraction": round(ph["writer_cpu_s"] / ph["wall_s"], 4),
                        "dropped": ph["dropped"]})
        return out
    off, on = figures("off"), figures("on")
    return {"recording_cost": {
        "not_recording": off, "recording": on,
        "cpu_added_fraction_of_one_core": round(on["console_cpu_fraction_of_one_core"]
                                                - off["console_cpu_fraction_of_one_core"], 4),
        "p99_ratio_recording_over_not": round(on["command_to_echo"]["p99_ms"] / off["command_to_echo"]["p99_ms"], 2),
        "phases": f"{2 * cycles} × {seconds:g} s alternating, rotation jog held at Fine"}}


def _recorder_capacity(seconds: float = 60.0) -> dict:
    """The recorder flat out: a synthetic full-rate session of `seconds` written as fast as it goes
    (producer and writer thread in this process, sharing the GIL as in the console)."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "capacity.mcap"
        w0, c0 = time.perf_counter(), time.process_time()
        n = synthetic_recording(path, seconds)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        size = path.stat().st_size
    return {"recorder_capacity": {"session_seconds": seconds, "messages": n, "wall_s": round(wall, 2),
                                  "messages_per_s": round(n / wall), "MB_per_s": round(size / wall / 1e6, 2),
                                  "times_real_time": round(seconds / wall, 1), "cpu_s": round(cpu, 2)}}


def _replay_figures(minutes: float = 10.0, seeks: int = 20) -> dict:
    """A synthetic full-rate recording of `minutes`: opening (the index), seeking to random places
    (until the console model shows the joint state there), and playing at 1× and 4× (CPU)."""
    import tempfile

    from console.config import ConsoleConfig
    from console.model import ConsoleModel
    from console.recording.replay import open_replay

    start = 1.7e9
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "ten-minutes.mcap"
        synthetic_recording(path, minutes * 60, start=start)
        size = path.stat().st_size
        t0 = time.perf_counter()
        link, settings = open_replay(path)
        open_s = time.perf_counter() - t0
        rec = link.recording
        index_mb = sum(a.nbytes for a in (rec.times, rec.channel, rec.chunk, rec.offset, rec.length, rec.ordinal)) / 1e6
        model = ConsoleModel(ConsoleConfig.load(**settings), link, clock=link.clock.now, wall_clock=link.clock.now)
        model.start()
        try:
            rng = np.random.default_rng(7)
            seek_s = []
            for at in rng.uniform(0, minutes * 60 - 1, seeks):
                want = int(at * 200)  # the synthetic session's joint sample at or before `at`
                t0 = time.perf_counter()
                link.seek(float(at))
                while model.joints is None or model.joints.seq != want:
                    model.poll()
                    time.sleep(0.001)
                    if time.perf_counter() - t0 > 10:
                        raise RuntimeError(f"seek to {at:.1f} s not shown within 10 s")
                seek_s.append(time.perf_counter() - t0)
            playing = {}
            link.seek(60.0)
            while model.joints.seq != 60 * 200:  # the seek's own delivery is not counted as playing
                model.poll()
                time.sleep(0.001)
            for speed in (1.0, 4.0):
                link.set_speed(speed)
                link.play()
                delivered, w0, c0 = link.delivered, time.perf_counter(), time.process_time()
                end = w0 + 3.0
                while time.perf_counter() < end:
                    model.poll()
                    time.sleep(1 / 60)
                wall = time.perf_counter() - w0
                playing[f"{speed:g}x"] = {"cpu_fraction_of_one_core": round((time.process_time() - c0) / wall, 4),
                                          "messages_delivered_per_s": round((link.delivered - delivered) / wall)}
                link.pause()
        finally:
            model.close()
    return {"replay": {"recording_minutes": minutes, "messages": len(rec), "file_MB": round(size / 1e6, 1),
                       "open_and_index_s": round(open_s, 2), "index_MB": round(index_mb, 1),
                       "seek_to_shown": _stats(seek_s), "playing": playing}}


_IDLE_CONSOLE = """
import sys, time, resource
from PySide6 import QtCore
from console.config import ConsoleConfig
from console.model import ConsoleModel
from console.wire.link import ZenohLink
from ui.app import build_window, make_app
ep, rid, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
app = make_app(headless=True)
model = ConsoleModel(ConsoleConfig.load(robot_id=rid, connect=ep), ZenohLink(ep)); model.start()
win = build_window(model); win.show()
marks = {}
def mark(name):
    marks[name] = (time.perf_counter(), time.process_time(), model.telemetry_count)
QtCore.QTimer.singleShot(2000, lambda: mark("start"))
QtCore.QTimer.singleShot(int(2000 + seconds * 1000), lambda: (mark("end"), app.quit()))
app.exec()
model.close()
(w0, c0, s0), (w1, c1, s1) = marks["start"], marks["end"]
print((c1 - c0) / (w1 - w0), (s1 - s0) / (w1 - w0), model.connected)
"""


def idle_cpu(endpoint: str, robot_id: str, seconds: float = 5.0) -> dict:
    """CPU of a separate console process (offscreen window, poll timer, telemetry streaming)."""
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    out = subprocess.run([sys.executable, "-c", _IDLE_CONSOLE, endpoint, robot_id, str(seconds)],
                         env=env, capture_output=True, text=True, timeout=seconds + 60)
    line = out.stdout.strip().splitlines()[-1].split()
    return {"cpu_fraction_of_one_core": round(float(line[0]), 4), "telemetry_hz_received": round(float(line[1]), 1),
            "seconds": seconds}


def _in_subprocess(name: str, *args, timeout_s: float = 300.0) -> dict:
    """Run one Qt measurement in a fresh process, so this one never holds a QApplication."""
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    code = f"import json, sys; from ui import bench; print(json.dumps(bench._{name}(*{args!r})))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout_s)
    if out.returncode != 0:
        raise RuntimeError(f"{name} failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _poll_until(model, cond, timeout_s: float) -> float | None:
    """Poll `model` as the GUI timer would until `cond()`; the seconds it took, or None."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        model.poll()
        if cond():
            return time.monotonic() - t0
        time.sleep(0.002)
    return None


def safety_delays(trials: int = 5) -> dict:
    """How soon the robot stops for a frozen console (the GUI thread stops polling with a rotation jog
    held: the jog expires and the axis stops; the keeper falls silent after gui_stall_ms and the
    slave's watchdog latches a protective stop), and how soon a console sees a killed robot as
    disconnected and a restarted one again, each over `trials`, against the real simulator."""
    from console import commands as c
    from console.config import ConsoleConfig
    from console.wire.link import ZenohLink
    from console.model import ConsoleModel

    frozen, still, lost, back = [], [], [], []
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sim = start_simulator(endpoint, "safety", log_level="ERROR")
    watcher = zenoh.open(session_config(connect=[endpoint]))
    stops: list[float] = []  # when the watcher saw PROTECTIVE_STOP
    rotation: list[tuple[float, float]] = []  # (when the watcher saw it, the rotation axis's velocity)
    keys = p.Keys("safety")
    subs = [watcher.declare_subscriber(keys.status, lambda smp: stops.append(time.monotonic())
                                       if p.decode(p.Status, smp.payload.to_bytes()).state == "PROTECTIVE_STOP"
                                       else None),
            watcher.declare_subscriber(keys.joints, lambda smp: rotation.append(
                (time.monotonic(), p.decode(p.JointState, smp.payload.to_bytes()).axes[1].velocity)))]
    model = ConsoleModel(ConsoleConfig.load(robot_id="safety", connect=endpoint), ZenohLink(endpoint))
    model.start()
    try:
        _poll_until(model, lambda: model.has_control and model.info is not None, 20)
        model.submit(c.RequestAction(p.ActionName.ENABLE))
        _poll_until(model, lambda: model.state == "READY", 5)
        model.submit(c.RequestAction(p.ActionName.HOME))  # jogs need a homed robot
        _poll_until(model, lambda: model.status.homed and model.state == "READY", 20)
        for _ in range(trials):
            model.submit(c.RequestAction(p.ActionName.ENABLE))
            _poll_until(model, lambda: model.state == "READY", 5)
            model.submit(c.JogPress("rotation", 1))
            if _poll_until(model, lambda: abs(model.axes["rotation"].velocity) > 1.0, 5) is None:
                raise RuntimeError(f"the rotation jog did not move the robot ({model.state}: {model.status.reason})")
            _poll_until(model, lambda: False, 0.3)
            stops.clear()
            model.poll()
            last_poll = time.monotonic()
            speed = abs(model.axes["rotation"].velocity)
            rotation.clear()
            deadline = last_poll + 3.0
            while not stops and time.monotonic() < deadline:
                time.sleep(0.001)  # the GUI thread frozen, the finger still down: no poll
            if stops:
                frozen.append(stops[0] - last_poll)
            standing = next((t for t, v in list(rotation) if abs(v) < 0.01 * speed), None)  # below 1 %
            if standing is not None:
                still.append(standing - last_poll)
            model.submit(c.JogRelease("rotation", 1))
            _poll_until(model, lambda: model.connected, 5)  # what came during the freeze, taken in
        for _ in range(trials):
            _poll_until(model, lambda: model.connected, 20)
            t0 = time.monotonic()
            sim.kill()
            sim.wait()
            took = _poll_until(model, lambda: not model.connected, 5)
            if took is not None:
                lost.append(time.monotonic() - t0)
            sim = start_simulator(endpoint, "safety", log_level="ERROR")
            _poll_until(model, lambda: model.slave_alive, 30)
            alive = time.monotonic()
            if _poll_until(model, lambda: model.connected, 10) is not None:
                back.append(time.monotonic() - alive)
    finally:
        for sub in subs:
            sub.undeclare()
        watcher.close()
        model.close()
        stop_simulator(sim)
    watchdog = model.info.watchdog_ms if model.info else None
    return {"frozen_console_to_held_axis_below_1_percent": {**_stats(still), "jog_validity_ms": model.cfg.jog_validity_ms},
            "frozen_console_to_protective_stop": {**_stats(frozen), "gui_stall_ms": model.cfg.gui_stall_ms,
                                                   "slave_watchdog_ms": watchdog},
            "killed_robot_to_shown_disconnected": {**_stats(lost), "telemetry_stale_ms": model.cfg.telemetry_stale_ms},
            "restarted_robot_seen_to_connected": _stats(back)}


def busy_machine(minutes: float, n_burners: int = 4) -> dict:
    """The console's session on a quiet machine, then beside `n_burners` CPU burners at normal priority
    for `minutes`, each against a fresh simulator: protective stops and heartbeat intervals."""
    out = {}
    for name, seconds, n in (("quiet", max(60.0, minutes * 12.0), 0), ("loaded", minutes * 60.0, n_burners)):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        sim = start_simulator(endpoint, "busy", log_level="WARNING")
        try:
            out[name] = _in_subprocess("busy_session", endpoint, "busy", seconds, n, timeout_s=seconds + 300)
        finally:
            stop_simulator(sim)
    return out


def run(args: argparse.Namespace, mechanics=None) -> int:
    """The link and console figures; `mechanics` (from the composition root) adds the simulator's
    model figures without this module importing the simulator."""
    robot_id = "bench"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    truth_config = Path(tempfile.mkdtemp()) / "em-truth.toml"  # the navigation figures register from the truth
    truth_config.write_text("[em]\ntruth = true\n")
    sim = start_simulator(endpoint, robot_id, truth_config, log_level="WARNING")
    result: dict = {"machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                                "eclipse-zenoh": importlib.metadata.version("eclipse-zenoh")}}
    try:
        result["raw_tcp_round_trip_64B"] = raw_tcp_round_trip(args.samples)
        peer = _Peer(endpoint, robot_id)
        try:
            deadline = time.monotonic() + 10
            while peer.status is None and time.monotonic() < deadline:
                time.sleep(0.05)
            samples, lost = peer.round_trips(args.samples)
            rt = _stats(samples)
            rt["lost"] = lost
            rt["p99_over_raw_floor_p99"] = round(rt["p99_ms"] / result["raw_tcp_round_trip_64B"]["p99_ms"], 2)
            result["jog_to_telemetry_echo"] = rt
            time.sleep(0.3)
            loop = peer.status.loop_period_p99_us if peer.status else float("nan")
            result["slave_loop"] = {"nominal_period_us": 1000.0, "period_p99_us": round(loop, 1),
                                    "jitter_p99_us": round(loop - 1000.0, 1)}
        finally:
            peer.close()
        result["console_idle"] = idle_cpu(endpoint, robot_id)
        result.update(_in_subprocess("button_to_wire", endpoint, robot_id, 60))
        result.update(_in_subprocess("estop_to_wire", endpoint, robot_id, 40))
        result.update(_in_subprocess("camera_to_screen", endpoint, robot_id, 5.0))
        result.update(_in_subprocess("nav_to_screen", endpoint, robot_id, 5.0))
        result.update(_in_subprocess("plots_redraw"))
        result.update(_in_subprocess("recording_cost", endpoint, robot_id, 5.0))
        result.update(_in_subprocess("recorder_capacity"))
        result.update(_in_subprocess("replay_figures"))
        from console import igtl
        from console.nav.guidance import guidance_bench
        from console.nav.registration import registration_bench

        result["registration_solve"] = registration_bench()
        result["igtl"] = igtl.benchmark()  # --igtl: packing and serving, beside a plain socket's floor
        result["guidance"] = guidance_bench()
        result["targets"] = {"round_trip_p99_ms": 5.0, "round_trip_over_floor": 25.0, "button_to_wire_ms": 16.0,
                             "idle_cpu_fraction": 0.15, "camera_to_screen_p99_ms": 100.0}
    finally:
        stop_simulator(sim)
    result["round_trip_mtls_versus_tcp"] = tls_versus_tcp(args.samples)
    result["safety_delays"] = safety_delays()
    if args.busy_minutes > 0:
        result["busy_machine"] = busy_machine(args.busy_minutes)
    if mechanics is not None:
        result["mechanics"] = mechanics()
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0
