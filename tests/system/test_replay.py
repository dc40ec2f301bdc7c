"""Replay of a real session: recorded from the real simulator over zenoh, then played back into a
console model with no robot; what the model holds (joints, tip, camera, EM) is compared with the
file, read independently."""

import base64
import json

import cv2
import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from console import commands as c
from console.recording.replay import NO_ROBOT
from tests.helpers import ready_model, run_for, wait_for
from tests.unit.test_replay import last_at, replay_model

pytestmark = pytest.mark.system


@pytest.fixture
def session(sim, tmp_path):
    """~4 s of a real session: advance, rotate and bend while recording (camera and tip included)."""
    m = ready_model(sim)
    try:
        rec = m.start_recording(tmp_path / "session.mcap")
        for axis, direction, seconds in (("axial", 1, 1.5), ("rotation", 1, 1.0), ("bend", 1, 1.0)):
            m.submit(c.JogPress(axis, direction))
            run_for(m, seconds)
            m.submit(c.JogRelease(axis, direction))
        run_for(m, 0.5)
        m.submit(c.SetRecording(False))
    finally:
        m.close()
    assert rec.state == "stopped" and rec.dropped == 0
    return rec.path, m.master_id, sim.robot_id


def read(path):
    with open(path, "rb") as f:
        by_topic = {}
        for _, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            by_topic.setdefault(ch.topic, []).append((msg.log_time, json.loads(msg.data)))
    return by_topic


def test_replay_reproduces_the_recorded_positions_tip_and_camera(session):
    path, master, robot_id = session
    recorded = read(path)
    joints, tips, frames, ems = (recorded[t] for t in ("/state/joints", "/state/tip", "/state/camera", "/state/em"))
    link, m = replay_model(path)
    try:
        assert (m.cfg.master_id, m.cfg.robot_id) == (master, robot_id), "the console that recorded it"
        start, duration = link.recording.start_ns, link.clock.duration_s
        assert duration > 3.5
        moved = {}
        for frac in (0.3, 0.55, 0.8, 1.0, 0.1):
            link.seek(frac * duration)
            t = start + round(frac * duration * 1e9)
            want = last_at(joints, t)
            wait_for(m, lambda: m.joints is not None and m.joints.seq == want["seq"], 5, f"joints at {frac:.0%}")
            assert msgspec.to_builtins(m.joints) == want
            assert {a.name: a.measured for a in m.axes.values()} == {a["name"]: a["measured"] for a in want["axes"]}
            moved[frac] = m.axes["axial"].measured
            tip = last_at(tips, t)
            wait_for(m, lambda: m.tip is not None and m.tip.seq == tip["seq"], 2, "tip")
            assert m.tip.position == tip["position"] and m.tip.branch == tip["branch"]
            frame, seq = last_at(frames, t), sum(lt <= t for lt, _ in frames) - 1  # the frame's place
            wait_for(m, lambda: m.video.latest is not None and m.video.latest.seq == seq, 2, "camera frame")
            stamp = frame["timestamp"]["sec"] + frame["timestamp"]["nsec"] * 1e-9
            assert m.video.latest.stamp == pytest.approx(stamp, abs=1e-6)
            image = cv2.imdecode(np.frombuffer(base64.b64decode(frame["data"]), np.uint8), cv2.IMREAD_COLOR)
            assert np.array_equal(m.video.latest.image, image), "the very frame the operator saw"
            em = last_at(ems, t)  # the EM tracker's newest sample and the map's trail (60 s: all of it here)
            wait_for(m, lambda: m.em.sample is not None and m.em.sample.seq == em["seq"], 2, "EM sample")
            assert json.loads(msgspec.json.encode(m.em.sample)) == em, "NaN poses read back as NaN"
            trail = [d["sensors"][0]["position"] for lt, d in ems if lt <= t and d["sensors"][0]["state"] == "ok"]
            assert m.em.trail()[1].tolist() == trail
            # shown connected while replayed telemetry flows (a busy machine may hold it past the stale limit
            # for a moment: waited for), yet no jog: there is no robot
            wait_for(m, lambda: m.connected, 5, "replayed telemetry flowing")
            assert m.permission("jog").reason == NO_ROBOT
        assert moved[0.1] < moved[0.3] < moved[0.55], "the scope advanced during the first part"

        # Played at 4× from 20 %, every joint sample arrives, in order, as recorded.
        link.seek(0.2 * duration)
        link.set_speed(4.0)
        link.play()
        wait_for(m, lambda: link.clock.at_end, duration / 4 + 5, "the end")
        wait_for(m, lambda: m.joints.seq == joints[-1][1]["seq"], 2, "the last sample")
        w = m.history.window("axial", 30.0)
        assert list(w.measured) == [d["axes"][0]["measured"] for _, d in joints], "all of them: 30 s > the session"
        assert link.refused == 0 and link.undecodable == 0
    finally:
        m.close()
