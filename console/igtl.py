"""OpenIGTLink out: what the console knows, served to 3D Slicer or any OpenIGTLink client
(`--igtl [PORT]` on demo, connect and replay; docs/slicer.md).

Device names and what they carry (positions in mm):

| device | type | what | when |
|---|---|---|---|
| `TipToAirway` | TRANSFORM | the registered tip pose in the airway (CT) frame: z the view direction, y the bend side | each EM sample, once registered |
| `TrackerToAirway` | TRANSFORM | the registration: tracker frame → airway frame | when it changes |
| `<Sensor>ToTracker` | TRANSFORM | each EM sensor's pose as the tracker measured it (`TipToTracker`, `ReferenceToTracker`) | each EM sample, sensors reported "ok" |
| `Target` | POINT | the target's centre, its diameter | when the plan changes |
| `Plan` | POINT | the planned route, trachea → target, a point every `PLAN_STEP_MM`; then the scope's stop and the forceps' end | when the plan changes |
| `Camera` | IMAGE | the bronchoscope video, RGB, one pixel per mm | each frame |

A device name has at most 20 bytes (OpenIGTLink's limit): a longer sensor name is cut to fit.

Every client gets each message at the rate they come, in the order they came. A client slower than that
skips ahead: each device keeps only its newest few (`EM_KEPT` transforms, one picture), so nothing
piles up behind it; one that takes more than `SEND_TIMEOUT_S` to accept a message is dropped. A
client that connects later gets what each device kept. Messages from clients are read and ignored.

The server listens on loopback only: OpenIGTLink has no encryption or authentication, and this is the
patient's navigation and video. Packing (and the camera's JPEG decode) happens on the server's threads,
and only while a client is connected.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from fastcrc import crc64

from console import IGTL_PORT
from console.nav.kinematics import matrix_from_quaternion

log = logging.getLogger(__name__)

HEADER = struct.Struct(">H12s20sIIQQ")  # version, type, device name, stamp (s, 2^-32 s), body size, CRC-64
NAME_BYTES = 20
VERSION = 1
SEND_TIMEOUT_S = 2.0
PLAN_STEP_MM = 2.0
EM_KEPT = 16  # EM transforms queued per device: a poll that takes a burst of samples sends them all
_POINT = struct.Struct(">64s32s4B3ff20s")
_IMAGE_HEADER = struct.Struct(">HBBBB3H12f3H3H")
_UINT8, _LITTLE, _RAS = 3, 2, 1


def message(kind: str, device: str, body: bytes, stamp: float) -> bytes:
    """One OpenIGTLink (version 1) message: the 58-byte header, then the body."""
    name = device.encode("utf-8")
    if len(name) > NAME_BYTES:
        raise ValueError(f"device name {device!r} is longer than OpenIGTLink's {NAME_BYTES} bytes")
    seconds = int(stamp)
    fraction = min(int((stamp - seconds) * 2**32), 2**32 - 1)
    head = HEADER.pack(VERSION, kind.encode("ascii"), name, seconds, fraction, len(body), crc64.ecma_182(body))
    return head + body


def transform(device: str, matrix: np.ndarray, stamp: float) -> bytes:
    """A 4×4 homogeneous transform: the rotation's columns, then the translation (float32)."""
    m = np.asarray(matrix, dtype=float)
    body = struct.pack(">12f", *m[:3, 0], *m[:3, 1], *m[:3, 2], *m[:3, 3])
    return message("TRANSFORM", device, body, stamp)


@dataclass(frozen=True)
class Point:
    name: str
    position: tuple[float, float, float]
    diameter: float = 0.0
    rgba: tuple[int, int, int, int] = (255, 255, 0, 255)
    group: str = ""
    owner: str = ""


def points(device: str, rows: list[Point], stamp: float) -> bytes:
    body = b"".join(_POINT.pack(p.name.encode("utf-8")[:64], p.group.encode("utf-8")[:32], *p.rgba, *p.position,
                                p.diameter, p.owner.encode("utf-8")[:20]) for p in rows)
    return message("POINT", device, body, stamp)


def image(device: str, rgb: np.ndarray, stamp: float, ijk_to_ras: np.ndarray) -> bytes:
    """An 8-bit RGB picture (rows × columns × 3) as a one-slice volume: i along a row, j down the
    rows. OpenIGTLink places an image by its centre."""
    h, w, components = rgb.shape
    m = np.asarray(ijk_to_ras, dtype=float)
    centre = m @ np.array([(w - 1) / 2.0, (h - 1) / 2.0, 0.0, 1.0])
    head = _IMAGE_HEADER.pack(1, components, _UINT8, _LITTLE, _RAS, w, h, 1,
                              *m[:3, 0], *m[:3, 1], *m[:3, 2], *centre[:3], 0, 0, 0, w, h, 1)
    return message("IMAGE", device, head + np.ascontiguousarray(rgb, dtype=np.uint8).tobytes(), stamp)


class _Item:
    """One message of a device, packed on first demand (by whichever client wants it first)."""

    def __init__(self, version: int, make: Callable[[], bytes | None]):
        self.version, self._make = version, make
        self._lock = threading.Lock()
        self._data: bytes | None = None
        self._made = False

    def data(self) -> bytes | None:
        with self._lock:
            if not self._made:
                self._made = True
                try:
                    self._data = self._make()
                except Exception:  # a bad frame is skipped, never the server
                    log.exception("OpenIGTLink: could not pack a message")
            return self._data


class Server:
    """A TCP server for OpenIGTLink clients on `host:port` (0: a free port; see `.port`)."""

    def __init__(self, port: int = IGTL_PORT, host: str = "127.0.0.1"):
        self._listener = socket.create_server((host, port))
        self.host, self.port = host, self._listener.getsockname()[1]
        self._cond = threading.Condition()
        self._items: dict[str, deque[_Item]] = {}
        self._version = 0
        self._closed = False
        self._clients: list[socket.socket] = []
        self.sent = 0  # messages sent, all clients
        self._accept_thread = threading.Thread(target=self._accept_loop, name="igtl-accept", daemon=True)
        self._accept_thread.start()
        log.info("OpenIGTLink server on %s:%d", host, self.port)

    @property
    def clients(self) -> int:
        with self._cond:
            return len(self._clients)

    def offer(self, device: str, make: Callable[[], bytes | None], keep: int = 1) -> None:
        """`make()` gives one message of `device`; it runs only if a client will be sent it. The device's
        newest `keep` stay queued (a burst of small messages all goes out; a picture only the newest), and
        a client that connects later gets them too."""
        with self._cond:
            self._version += 1
            queue = self._items.get(device)
            if queue is None or queue.maxlen != keep:
                queue = self._items[device] = deque(queue or (), maxlen=keep)
            queue.append(_Item(self._version, make))
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            clients, self._clients = self._clients, []
            self._cond.notify_all()
        try:
            self._listener.close()
        except OSError:
            pass
        for c in clients:
            _close(c)

    # -- threads -------------------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        while not self._closed:
            try:
                conn, addr = self._listener.accept()
            except OSError:
                return  # closed
            conn.settimeout(SEND_TIMEOUT_S)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._cond:
                if self._closed:
                    _close(conn)
                    return
                self._clients.append(conn)
            log.info("OpenIGTLink client %s:%d connected", *addr[:2])
            threading.Thread(target=self._serve, args=(conn, addr), name="igtl-client", daemon=True).start()

    def _serve(self, conn: socket.socket, addr) -> None:
        sent = 0  # the newest version sent to this client
        why = "closed"
        try:
            while True:
                with self._cond:
                    self._cond.wait_for(lambda: self._closed or self._version > sent, timeout=0.5)
                    if self._closed:
                        return
                    due = sorted((it for q in self._items.values() for it in q if it.version > sent),
                                 key=lambda it: it.version)  # in the order offered
                    sent = self._version
                if not _drain(conn):
                    return
                for item in due:
                    data = item.data()
                    if data is not None:
                        conn.sendall(data)
                        self.sent += 1
        except OSError as exc:  # the client went, or stopped reading for SEND_TIMEOUT_S
            why = f"dropped ({exc})"
        finally:
            with self._cond:
                if conn in self._clients:
                    self._clients.remove(conn)
            _close(conn)
            log.info("OpenIGTLink client %s:%d %s", addr[0], addr[1], why)


def _drain(conn: socket.socket) -> bool:
    """Read and ignore what the client sent; False once it has closed."""
    while select.select([conn], [], [], 0)[0]:
        if not conn.recv(65536):
            return False
    return True


def _close(conn: socket.socket) -> None:
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    conn.close()


CAMERA_IJK_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])  # 1 mm a pixel; upright in Slicer's axial view


class Feed:
    """Offers the console's news to a `Server`: each EM sample and each camera frame as it arrives, the
    registration and the plan when they change. Cheap where it runs (the GUI thread, the link's): only
    closures are made, each binding its values; the packing is the server's."""

    def __init__(self, model, server: Server):
        self.model, self.server = model, server
        self._plan_version = None
        self._registration: np.ndarray | None = None
        model.changed.connect(self.update)
        model.em_sample.connect(self.em_sample)
        model.video.arrived.connect(self.camera_frame)
        self.update()

    def update(self) -> None:
        m, offer = self.model, self.server.offer
        reg = m.registration
        if reg.registered and (self._registration is None or not np.array_equal(reg.transform, self._registration)):
            self._registration = T = reg.transform
            offer("TrackerToAirway", lambda T=T: transform("TrackerToAirway", T, time.time()))
        elif not reg.registered:
            self._registration = None
        nav = m.navigation
        if nav.plan_version != self._plan_version:
            self._plan_version, plan = nav.plan_version, nav.plan
            offer("Target", lambda plan=plan: points("Target", [_target(plan)], time.time()))
            offer("Plan", lambda plan=plan: points("Plan", _plan_points(plan), time.time()))

    def em_sample(self, sample) -> None:
        offer, stamp, reg = self.server.offer, sample.stamp, self.model.registration
        for s in sample.sensors:
            if s.state == "ok":
                name = sensor_device(s.name)
                offer(name, lambda s=s, name=name: transform(name, _pose(s.position, s.orientation), stamp), EM_KEPT)
                if s.name == "tip" and reg.registered:
                    T = reg.transform @ _pose(s.position, s.orientation)
                    offer("TipToAirway", lambda T=T: transform("TipToAirway", T, stamp), EM_KEPT)

    def camera_frame(self, frame) -> None:
        self.server.offer("Camera", lambda: _camera(frame))


def sensor_device(sensor: str) -> str:
    """`tip` → `TipToTracker`; cut to fit the 20 bytes."""
    suffix = "ToTracker"
    name = sensor[:1].upper() + sensor[1:]
    while len((name + suffix).encode("utf-8")) > NAME_BYTES:
        name = name[:-1]
    return name + suffix


def _pose(position, quaternion) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = matrix_from_quaternion(quaternion), position
    return T


def _target(plan) -> Point:
    return Point("target", tuple(plan.target), 2.0 * plan.target_radius, (230, 40, 40, 255), "target")


def _plan_points(plan) -> list[Point]:
    s = plan.route_s
    along = np.append(np.arange(0.0, s[-1], PLAN_STEP_MM), s[-1])
    route = np.column_stack([np.interp(along, s, plan.route_points[:, j]) for j in range(3)])
    rows = [Point(f"route {i}", tuple(p), 0.0, (40, 200, 90, 255), "route") for i, p in enumerate(route)]
    rows.append(Point("scope stop", tuple(plan.aim_point), plan.scope_diameter, (40, 140, 230, 255), "stop"))
    rows.append(Point("forceps end", tuple(plan.forceps_end_point), plan.forceps_diameter, (230, 160, 40, 255),
                      "stop"))
    return rows


def _camera(frame) -> bytes | None:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        return None
    return image("Camera", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), frame.stamp, CAMERA_IJK_TO_RAS)


def benchmark(frames: int = 200, side: int = 400) -> dict:
    """`bronchoconsole bench`'s figures: packing a camera frame (JPEG decode + RGB + message) and a
    transform, and a frame from `offer` to a loopback client's last byte, beside the same bytes sent
    over a plain socket pair (the floor)."""
    import cv2

    rng = np.random.default_rng(0)
    picture = cv2.GaussianBlur(rng.integers(0, 256, (side, side, 3), dtype=np.uint8), (9, 9), 3)
    jpeg = cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    frame = type("Frame", (), {"jpeg": jpeg, "stamp": time.time()})()

    def timed(fn, n):
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t0) * 1e3)
        return {"p50_ms": round(float(np.median(out)), 3), "p99_ms": round(float(np.percentile(out, 99)), 3)}

    data = _camera(frame)
    figures = {"camera_frame_bytes": len(data), "pack_camera": timed(lambda: _camera(frame), frames),
               "pack_transform": timed(lambda: transform("TipToAirway", np.eye(4), 0.0), 2000)}

    def receive(sock, n):
        left = n
        while left:
            left -= len(sock.recv(min(left, 1 << 20)))

    server = Server(0)
    client = socket.create_connection(("127.0.0.1", server.port))
    try:
        while server.clients < 1:
            time.sleep(0.01)
        figures["frame_offer_to_client"] = timed(lambda: (server.offer("Camera", lambda: data),
                                                          receive(client, len(data))), frames)
    finally:
        client.close()
        server.close()
    listener = socket.create_server(("127.0.0.1", 0))  # the floor: a thread that sends when told, over TCP
    reader = socket.create_connection(listener.getsockname())
    writer, _ = listener.accept()
    go, stop = threading.Semaphore(0), threading.Event()

    def send_when_told():
        while go.acquire() and not stop.is_set():
            writer.sendall(data)

    threading.Thread(target=send_when_told, daemon=True).start()
    try:
        floor = timed(lambda: (go.release(), receive(reader, len(data))), frames)
    finally:
        stop.set()
        go.release()
        listener.close()
        reader.close()
        writer.close()
    figures["raw_socket_same_bytes"] = floor
    figures["offer_over_raw_p50"] = round(figures["frame_offer_to_client"]["p50_ms"] / floor["p50_ms"], 2)
    return figures
