"""Recording a live session: the real simulator, the console model, a real MCAP file."""

import base64
import json
from collections import Counter

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from console import commands as c
from console.wire import protocol as p
from tests.helpers import make_model, ready_model, run_for, wait_for
from tests.recording_helpers import full_disk, slow_disk

pytestmark = pytest.mark.system


def test_a_live_session_is_recorded_on_every_channel(sim, tmp_path):
    m = make_model(sim)
    rec = m.start_recording(tmp_path / "live.mcap")  # before connecting: the whole session
    try:
        wait_for(m, lambda: m.has_control, 30, "control")  # generous: a busy machine
        m.submit(c.RequestAction(p.ActionName.ENABLE))
        wait_for(m, lambda: m.state == "READY", 5, "READY")
        m.submit(c.RequestAction(p.ActionName.HOME))
        wait_for(m, lambda: m.status.homed and m.state == "READY", 10, "homed")
        m.submit(c.JogPress("axial", 1))
        run_for(m, 2.0)
        m.submit(c.JogRelease("axial", 1))
        m.submit(c.RequestAction(p.ActionName.ESTOP))
        wait_for(m, lambda: m.state == "ESTOP", 2, "ESTOP")
        m.submit(c.SetRecording(False))
    finally:
        m.close()
    assert rec.state == "stopped" and rec.dropped == 0 and rec.errors == 0
    with open(rec.path, "rb") as f:
        reader = make_reader(f)
        messages = [(ch.topic, json.loads(msg.data), msg.log_time) for _, ch, msg in reader.iter_messages()]
        metadata = {md.name: md.metadata for md in reader.iter_metadata()}
        schemas = {ch.topic: s.name for s, ch, _ in reader.iter_messages()}
    count = Counter(topic for topic, _, _ in messages)
    span_s = (messages[-1][2] - messages[0][2]) * 1e-9
    for topic in ("/state/joints", "/state/status", "/state/tip", "/state/camera", "/state/em", "/cmd/jog",
                  "/cmd/heartbeat", "/cmd/estop", "/cmd/action", "/cmd/action/reply", "/info", "/console/event"):
        assert count[topic] > 0, f"nothing on {topic}: {count}"
    jog_s = 2.0
    assert count["/state/joints"] >= 150 * jog_s, count  # 200 Hz telemetry, plus command echoes
    assert count["/state/camera"] >= 2 * jog_s, count  # 30 fps quiet; the renderer runs 10 below the loop
    assert count["/state/em"] >= 30 * jog_s, count  # 40 Hz
    assert count["/cmd/heartbeat"] >= 40 * jog_s, count
    actions = [d["action"] for t, d, _ in messages if t == "/cmd/action"]
    assert actions[:3] == ["take_control", "enable", "home"] and "estop" not in actions  # it has its own path
    beats = [d["header"]["seq"] for t, d, _ in messages if t == "/cmd/heartbeat"]
    assert all(b % 2 == 1 for b in beats) and beats == sorted(set(beats)), "the keeper's, each once, in order"
    assert [d["state"] for t, d, _ in messages if t == "/state/status"][-1] == "ESTOP"
    commands = [d["name"] for t, d, _ in messages if t == "/console/event" and d["kind"] == "command"]
    assert commands == ["RequestAction", "RequestAction", "JogPress", "JogRelease", "RequestAction",
                        "SetRecording"]
    frame = next(d for t, d, _ in messages if t == "/state/camera")
    assert schemas["/state/camera"] == "foxglove.CompressedImage" and frame["format"] == "jpeg"
    image = cv2.imdecode(np.frombuffer(base64.b64decode(frame["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and image.ndim == 3
    session = metadata["session"]
    assert session["robot_id"] == sim.robot_id and session["phantom_seed"] == "1"
    assert json.loads(session["config"])["robot_id"] == sim.robot_id
    assert metadata["robot"]["robot_id"] == sim.robot_id and json.loads(metadata["robot"]["axes"])
    size = rec.path.stat().st_size
    print(f"\nrecorded {span_s:.1f} s: {len(messages) / span_s:.0f} messages/s, {size / span_s / 1e3:.0f} kB/s; {count}")


def test_a_full_disk_warns_and_the_robot_keeps_jogging(sim, tmp_path):
    m = ready_model(sim)
    notices = []
    m.notice.connect(lambda text, level: notices.append((text, level)))
    try:
        rec = m.start_recording(tmp_path / "full.mcap", opener=full_disk(50_000))
        start = m.axes["axial"].measured
        m.submit(c.JogPress("axial", 1))
        wait_for(m, lambda: rec.state == "error", 5, "the disk to fill")
        run_for(m, 1.0)  # still holding, after the recording stopped
        assert m.state == "MOVING" and m.axes["axial"].measured > start + 5
        m.submit(c.JogRelease("axial", 1))
        wait_for(m, lambda: m.state == "READY", 2, "stopped")
        assert ("Recording: disk full — recording stopped, robot unaffected", "error") in notices
        assert not m.recording
    finally:
        m.close()


def test_a_slow_disk_drops_recording_data_not_commands(sim, tmp_path):
    m = ready_model(sim)
    try:
        rec = m.start_recording(tmp_path / "slow.mcap", opener=slow_disk(0.5), queue_bytes=200_000)
        start = m.axes["rotation"].measured
        m.submit(c.JogPress("rotation", 1))
        run_for(m, 2.0)
        assert m.state == "MOVING" and m.axes["rotation"].measured > start + 10
        m.submit(c.JogRelease("rotation", 1))
        wait_for(m, lambda: m.state == "READY", 2, "stopped")
        assert rec.dropped > 0 and rec.state == "recording", "the queue filled; the recording goes on"
        assert m.round_trip_ms is not None and m.round_trip_ms < 100
    finally:
        m.close()
