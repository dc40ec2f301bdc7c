import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend_sim.config import SimConfig
from console import protocol as p

LIMITS = {name: a.info() for name, a in SimConfig.load().axes.items()}


def header(**kw):
    base = dict(master="m1", epoch=1, seq=1, sent=1.0, validity_ms=100.0)
    base.update(kw)
    return p.Header(**base)


def jog(**vel):
    return p.Jog(v=p.PROTOCOL_VERSION, header=header(), velocity=vel)


def test_every_message_round_trips():
    msgs = [
        jog(axial=3.0),
        p.MoveTo(v=p.PROTOCOL_VERSION, header=header(), target={"bend": 10.0}, speed=0.5),
        p.Action(v=p.PROTOCOL_VERSION, header=header(), action="enable"),
        p.Heartbeat(v=p.PROTOCOL_VERSION, header=header()),
        p.ActionReply(v=p.PROTOCOL_VERSION, action="enable", ok=False, reason="x", state="DISABLED"),
        p.JointState(v=p.PROTOCOL_VERSION, seq=3, stamp=2.0, axes=[p.AxisState("axial", 1.0, 1.0, 0.0, False, False)],
                     echo_master="m1", echo_seq=7, coil_turns=0.0),
        p.Status(v=p.PROTOCOL_VERSION, seq=1, stamp=1.0, state="READY", homed=True, holder="m1", reason="", faults=[],
                 last_refusal=p.Refusal("m2", 4, "held"), rejected={"k": 2}, loop_period_p99_us=1000.0),
        p.RobotInfo(v=p.PROTOCOL_VERSION, robot_id="r", software="s", axes=list(LIMITS.values()), telemetry_hz=200.0,
                    watchdog_ms=100.0, max_validity_ms=150.0, coil_turns_at_max=6.5, capabilities=["jog"]),
    ]
    for msg in msgs:
        assert p.decode(type(msg), p.encode(msg), LIMITS) == msg


@pytest.mark.parametrize("payload, fragment", [
    (b"", "malformed"),
    (b"\xff\x00garbage", "malformed"),
    (p.encode(jog(axial=1.0))[:-3], "malformed"),
    (msgspec.msgpack.encode({"v": 99, "header": {}, "velocity": {}}), "unsupported version 99"),
    (msgspec.msgpack.encode({"velocity": {}}), "malformed"),
    (p.encode(jog(elbow=1.0)), "unknown axis 'elbow'"),
    (p.encode(jog(axial=math.nan)), "not a finite number"),
    (p.encode(jog(axial=1e6)), "exceeds max"),
    (p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=header(validity_ms=500.0), velocity={})), "exceeds 150"),
    (p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=header(validity_ms=0.0), velocity={})), "validity_ms must be > 0"),
    (p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=header(master=""), velocity={})), "header.master"),
    (p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=header(seq=-1), velocity={})), "seq"),
])
def test_bad_jogs_are_rejected_with_a_reason(payload, fragment):
    with pytest.raises(p.ProtocolError, match=fragment):
        p.decode(p.Jog, payload, LIMITS)


def test_move_targets_outside_the_stroke_are_rejected():
    bad = p.MoveTo(v=p.PROTOCOL_VERSION, header=header(), target={"bend": -131.0}, speed=1.0)
    with pytest.raises(p.ProtocolError, match=r"outside \[-130.0, 160.0\]"):
        p.decode(p.MoveTo, p.encode(bad), LIMITS)
    with pytest.raises(p.ProtocolError, match="speed"):
        p.decode(p.MoveTo, p.encode(p.MoveTo(v=p.PROTOCOL_VERSION, header=header(), target={}, speed=0.0)), LIMITS)


def test_unknown_action_is_rejected():
    with pytest.raises(p.ProtocolError, match="unknown action 'fly'"):
        p.decode(p.Action, p.encode(p.Action(v=p.PROTOCOL_VERSION, header=header(), action="fly")))


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_protocol_error(data):
    for kind in (p.Jog, p.MoveTo, p.Action, p.Heartbeat):
        try:
            p.decode(kind, data, LIMITS)
        except p.ProtocolError:
            pass


def test_keys_live_under_the_robot_prefix():
    k = p.Keys("r7")
    assert k.command("jog", "c1") == "tbr/r7/cmd/c1/jog" and k.commands("jog") == "tbr/r7/cmd/*/jog" and k.info == "tbr/r7/info" and k.master_alive("c1") == "tbr/r7/alive/master/c1"
    with pytest.raises(ValueError):
        p.Keys("a/b")


def test_video_feed_keeps_the_newest_frame_and_counts_what_it_drops():
    import time

    import cv2
    import numpy as np

    from console.video import VideoFeed

    feed = VideoFeed()
    try:
        img = np.zeros((40, 40, 3), np.uint8)
        jpeg = cv2.imencode(".jpg", img)[1].tobytes()
        for seq in range(1, 201):  # a burst faster than decoding
            feed.offer(p.CameraFrame(v=p.PROTOCOL_VERSION, seq=seq, stamp=time.time(), width=40, height=40, jpeg=jpeg))
        deadline = time.time() + 2
        while (feed.latest is None or feed.latest.seq != 200) and time.time() < deadline:
            time.sleep(0.01)
        assert feed.latest.seq == 200, "the newest frame is the one shown"
        assert feed.received == 200 and feed.decoded + feed.dropped == 200
        feed.offer(p.CameraFrame(v=p.PROTOCOL_VERSION, seq=201, stamp=time.time(), width=40, height=40, jpeg=b"not a jpeg"))
        while feed.bad == 0 and time.time() < deadline:
            time.sleep(0.01)
        assert feed.bad == 1 and feed.latest.seq == 200, "a bad frame is counted and changes nothing"
    finally:
        feed.close()
