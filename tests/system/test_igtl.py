"""OpenIGTLink out (console/igtl.py): the real simulator over zenoh, the console model, the server, and
pyigtl's client (the one 3D Slicer's community ships) receiving every device with the model's values."""

from __future__ import annotations

import socket
import struct
import time

import cv2
import numpy as np
import pyigtl
import pytest

from console import igtl
from console.nav.kinematics import matrix_from_quaternion, rotation_from_vector
from console.simproc import free_port
from tests.helpers import SimProcess, make_model, wait_for

pytestmark = pytest.mark.system


class Received:
    """Every message a pyigtl client gets, per device name (its own client keeps only the newest)."""

    def __init__(self, client: pyigtl.OpenIGTLinkClient):
        self.client, self.by_device = client, {}

    def take(self) -> None:
        for m in self.client.get_latest_messages():
            self.by_device.setdefault(m.device_name, []).append(m)

    def newest(self, device):
        return self.by_device[device][-1]


@pytest.fixture
def rig(robot_id, tmp_path):
    config = tmp_path / "sim.toml"
    config.write_text("[em]\nreference = true\n")  # both sensors
    sim = SimProcess(robot_id, config=config)
    sim.start()
    model = make_model(sim, take_control_on_connect=False)
    server = igtl.Server(free_port())
    feed = igtl.Feed(model, server)
    client = pyigtl.OpenIGTLinkClient(port=server.port)
    yield model, server, Received(client), feed
    client.stop()
    server.close()
    model.close()
    sim.stop()


def poll_until(model, received, cond, timeout, what):
    def check():
        received.take()
        return cond()
    try:
        wait_for(model, check, timeout, what)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; received {sorted(received.by_device)}") from None


def test_slicer_receives_the_sensors_the_registered_tip_the_registration_target_plan_and_camera(rig):
    model, server, got, _ = rig
    sent_frames = {}  # what the simulator's camera sent, by frame number
    taken = []  # the EM samples the console took
    model.em_sample.connect(taken.append)
    model.video.arrived.connect(lambda f: sent_frames.__setitem__(f.seq, f))
    wait_for(model, lambda: model.em.sample is not None and sent_frames, 20, "EM and camera")
    # A registration the test chose: tracker points = the landmarks moved by a known rigid transform.
    R, t = rotation_from_vector([0.2, -0.4, 0.9]), np.array([120.0, -35.0, 60.0])
    reg = model.registration
    for name, lm in reg.landmarks.items():
        reg.record(name, (lm.point - t) @ R)  # airway = R·tracker + t
    reg.solve()
    devices = {"TipToTracker", "ReferenceToTracker", "TipToAirway", "TrackerToAirway", "Target", "Plan",
               "Camera"}
    poll_until(model, got, lambda: devices <= set(got.by_device), 20, "every device")
    end = time.monotonic() + 1.5
    poll_until(model, got, lambda: time.monotonic() > end, 5, "1.5 s of messages")

    # The registration, and the tip in the airway = registration × the tip sensor's pose, same sample.
    assert np.allclose(got.newest("TrackerToAirway").matrix, [[*R[0], t[0]], [*R[1], t[1]], [*R[2], t[2]], [0, 0, 0, 1]],
                       atol=1e-4)
    tips = {round(m.timestamp, 4): m.matrix for m in got.by_device["TipToAirway"]}
    sensors = {round(m.timestamp, 4): m.matrix for m in got.by_device["TipToTracker"]}
    both = sorted(set(tips) & set(sensors))
    assert len(both) >= 20, "one of each per EM sample"
    for stamp in both[-5:]:
        assert np.allclose(tips[stamp], reg.transform @ sensors[stamp], atol=2e-3)
    # The sensor's pose is the tracker's: the EM sample of the same stamp, position and orientation.
    newest = got.newest("TipToTracker")
    sample = min(taken, key=lambda x: abs(x.stamp - newest.timestamp))
    assert sample.stamp == pytest.approx(newest.timestamp, abs=1e-6)
    tip = next(s for s in sample.sensors if s.name == "tip")
    assert np.allclose(newest.matrix[:3, 3], tip.position, atol=1e-3)
    assert np.allclose(newest.matrix[:3, :3], matrix_from_quaternion(tip.orientation), atol=1e-5)
    # EM at its own rate: every sample reached the client (40 Hz), none twice.
    stamps = [m.timestamp for m in got.by_device["TipToTracker"]]
    span = stamps[-1] - stamps[0]
    assert len(stamps) >= 0.8 * 40 * span and len(set(stamps)) == len(stamps), (len(stamps), span)

    # The target and the plan, as the console plans them.
    plan = model.navigation.plan
    target = got.newest("Target")
    assert np.allclose(target.positions[0], plan.target, atol=1e-3) and target.diameters[0] == 2 * plan.target_radius
    route = got.newest("Plan")
    names = route.names
    assert names[-2:] == ["scope stop", "forceps end"]
    assert np.allclose(route.positions[0], plan.route_points[0], atol=1e-3)
    assert np.allclose(route.positions[-3], plan.route_points[-1], atol=1e-3)
    assert np.allclose(route.positions[-2], plan.aim_point, atol=1e-3)  # where the scope stops, to aim
    steps = np.linalg.norm(np.diff(np.array(route.positions[:-2]), axis=0), axis=1)
    assert steps.max() <= igtl.PLAN_STEP_MM + 1e-3

    # The camera: the simulator's frame, decoded, as RGB.
    frames = got.by_device["Camera"]
    assert len(frames) >= 10 and len({m.timestamp for m in frames}) == len(frames)
    first, last = frames[0].timestamp, frames[-1].timestamp
    arrived = [f for f in sent_frames.values() if first - 1e-5 <= f.stamp <= last + 1e-5]
    assert len(frames) >= 0.8 * len(arrived), "each frame as it arrived"
    pic = frames[-1]
    frame = min(sent_frames.values(), key=lambda f: abs(f.stamp - pic.timestamp))
    assert abs(frame.stamp - pic.timestamp) < 1e-5
    want = cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert pic.image.shape == (1, frame.height, frame.width, 3) and np.array_equal(pic.image[0], want)
    assert np.allclose(pic.ijk_to_world_matrix[:3, :3], igtl.CAMERA_IJK_TO_RAS[:3, :3])


def test_a_late_client_gets_the_target_and_plan_and_a_stalled_one_is_dropped_without_holding_others(rig):
    model, server, got, _ = rig
    poll_until(model, got, lambda: {"Plan", "Camera"} <= set(got.by_device), 20, "the plan and the camera")
    late = Received(pyigtl.OpenIGTLinkClient(port=server.port))
    try:
        # The plan was offered before this client came; it is the newest, so it is sent on connect.
        poll_until(model, late, lambda: {"Target", "Plan", "Camera"} <= set(late.by_device), 10, "the late client")
        # A client that connects and never reads: the camera fills its socket, it is dropped; the others go on.
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connecting: a small window
        stalled.connect(("127.0.0.1", server.port))
        wait_for(model, lambda: server.clients == 3, 5, "three clients")
        got.take()
        before = len(got.by_device["Camera"])
        poll_until(model, got, lambda: server.clients == 2, igtl.SEND_TIMEOUT_S + 20, "the stalled client dropped")
        assert len(got.by_device["Camera"]) > before + 10, "the reading client kept getting frames meanwhile"
        stalled.close()
    finally:
        late.client.stop()


def test_what_a_client_sends_is_ignored_and_a_bad_jpeg_is_skipped(rig):
    model, server, got, _ = rig
    poll_until(model, got, lambda: "Camera" in got.by_device, 20, "camera")
    # A client that sends junk and a valid-looking header is still served; nothing it says is acted on.
    junk = socket.create_connection(("127.0.0.1", server.port))
    junk.sendall(b"\x00" * 58 + b"GET_TRANSFORM" + b"\xff" * 1000)
    # A frame whose JPEG does not decode is skipped; the next one goes out.
    server.offer("Camera", lambda: igtl._camera(type("F", (), {"jpeg": b"not a jpeg", "stamp": 1.0})()))
    n = len(got.by_device["Camera"])
    poll_until(model, got, lambda: len(got.by_device["Camera"]) > n + 5, 10, "frames after the bad one")
    assert all(m.timestamp != 1.0 for m in got.by_device["Camera"])
    assert junk.recv(58)[:2] == struct.pack(">H", igtl.VERSION), "the junk client is sent messages too"
    junk.close()

