import math
import re
import sys

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from backend_sim.config import SimConfig
from console.wire import protocol as p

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
    for kind in (p.Jog, p.MoveTo, p.Action, p.Heartbeat, p.EStop, p.Contact, p.Status, p.TipState):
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


# ---------------------------------------------------------------------------------------------
# Hostile shapes: deep nesting, oversize payloads, missing fields

def _valid_commands():
    h = header(master="m1")
    return {
        p.Jog: p.Jog(v=p.PROTOCOL_VERSION, header=h, velocity={"axial": 1.0}),
        p.MoveTo: p.MoveTo(v=p.PROTOCOL_VERSION, header=h, target={"bend": 10.0}, speed=0.5),
        p.Heartbeat: p.Heartbeat(v=p.PROTOCOL_VERSION, header=h),
        p.Action: p.Action(v=p.PROTOCOL_VERSION, header=h, action="enable"),
        p.EStop: p.EStop(v=p.PROTOCOL_VERSION, header=h),
    }


def _valid_state():
    """One valid message of every kind the console decodes."""
    v = p.PROTOCOL_VERSION
    return {
        p.JointState: p.JointState(v=v, seq=3, stamp=2.0, axes=[p.AxisState("axial", 1.0, 1.0, 0.0, False, False)],
                                   echo_master="m1", echo_seq=7, coil_turns=0.0),
        p.Status: p.Status(v=v, seq=1, stamp=1.0, state="READY", homed=True, holder="m1", reason="", faults=[],
                           last_refusal=None, rejected={}, loop_period_p99_us=1000.0),
        p.TipState: p.TipState(v=v, seq=1, stamp=1.0, position=[0.0, 0.0, 50.0], direction=[0.0, 0.0, 1.0], bend=0.0,
                               contact_force=[0.0, 0.0, 0.0], force=0.0, deflection=0.0, solve_ms=1.0),
        p.CameraFrame: p.CameraFrame(v=v, seq=1, stamp=1.0, width=4, height=4, jpeg=b"\xff\xd8\xff\xd9"),
        p.EmSample: p.EmSample(v=v, seq=1, stamp=1.0, sensors=[]),
        p.ActionReply: p.ActionReply(v=v, action="enable", ok=True, reason="", state="READY"),
        p.RobotInfo: p.RobotInfo(v=v, robot_id="r", software="s", axes=list(LIMITS.values()), telemetry_hz=200.0,
                                 watchdog_ms=100.0, max_validity_ms=150.0, coil_turns_at_max=6.5, capabilities=[]),
    }


def _fields(msg) -> dict:
    return msgspec.msgpack.decode(p.encode(msg))  # as the wire map (bytes stay bytes)


def _nested(depth: int, kind: str = "array") -> bytes:
    """`depth` arrays (or single-entry maps) inside each other around a nil."""
    opener = b"\x91" if kind == "array" else b"\x81\xa1k"
    return opener * depth + b"\xc0"


def _with_extra(msg, value: bytes, in_header: bool = False) -> bytes:
    """`msg` on the wire with one more (unknown) field whose value is the msgpack `value`."""
    fields = _fields(msg)
    target = fields["header"] if in_header else fields
    target["newer_field"] = msgspec.Raw(value)
    return msgspec.msgpack.encode(fields)


DEEP = 100_000  # far past any recursion limit
KEYS = p.Keys("r1")
KIND_NAMES = {kind: name for name, kind in p.COMMANDS.items()}


@pytest.mark.parametrize("kind", list(p.COMMANDS.values()) + list(_valid_state()), ids=lambda k: k.__name__)
@pytest.mark.parametrize("depth", [DEEP, 3000])
def test_deep_nesting_is_a_protocol_error_for_every_kind(kind, depth):
    msg = {**_valid_commands(), **_valid_state()}[kind]
    payloads = [_nested(depth), _nested(depth, "map"), _with_extra(msg, _nested(depth)),
                _with_extra(msg, _nested(depth, "map"))]
    if hasattr(msg, "header"):
        payloads.append(_with_extra(msg, _nested(depth, "map"), in_header=True))
    for payload in payloads:
        if kind in KIND_NAMES:  # the slave's side: capped in size, depth-checked before decoding
            why = "bytes exceeds the 4096-byte limit" if len(payload) > p.MAX_COMMAND_BYTES else "more than 32 deep"
            with pytest.raises(p.ProtocolError, match=why):
                p.decode(kind, payload, LIMITS)
            with pytest.raises(p.ProtocolError, match=why):
                p.decode_command(KEYS, KEYS.command(KIND_NAMES[kind], "m1"), payload, LIMITS)
        else:  # the console's side: msgspec's recursion guard, reported as a ProtocolError
            with pytest.raises(p.ProtocolError, match=f"malformed {kind.__name__}"):
                p.decode(kind, payload)


@pytest.mark.parametrize("kind", list(p.COMMANDS.values()), ids=lambda k: k.__name__)
def test_nesting_up_to_the_limit_is_ignored_in_a_newer_field_and_one_more_is_rejected(kind):
    msg = _valid_commands()[kind]
    assert p.decode(kind, _with_extra(msg, _nested(p.MAX_NESTING - 1)), LIMITS) == msg  # 1 + 31 levels
    with pytest.raises(p.ProtocolError, match="more than 32 deep"):
        p.decode(kind, _with_extra(msg, _nested(p.MAX_NESTING)), LIMITS)


def test_the_depth_check_does_not_rely_on_the_recursion_limit():
    """With the limit raised, msgspec would skip a 3000-deep unknown field and accept the jog."""
    payload = _with_extra(jog(axial=1.0), _nested(3000))
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(50_000)
    try:
        with pytest.raises(p.ProtocolError, match="more than 32 deep"):
            p.decode(p.Jog, payload, LIMITS)
    finally:
        sys.setrecursionlimit(limit)


def test_the_depth_scan_measures_what_msgpack_nests():
    big = {"s": "x" * 70_000, "b": b"y" * 300, "i": [2**40, -2**40, 1.5, None, True],
           "m": {str(i): i for i in range(20)}}
    for value, depth in [(1, 0), ([], 1), ({"a": []}, 2), ([[[]]], 3), ([[], [[], [1]]], 3), (big, 2),
                         ([big, [big]], 4), ([list(range(70_000))], 2), (msgspec.msgpack.Ext(5, b"\x91" * 40), 0)]:
        data = msgspec.msgpack.encode(value)
        assert not p._nests_deeper(data, depth) and (depth == 0 or p._nests_deeper(data, depth - 1)), value


def _depth(value) -> int:
    if isinstance(value, dict):
        return 1 + max(map(_depth, value.values()), default=0)
    if isinstance(value, list):
        return 1 + max(map(_depth, value), default=0)
    return 0


_values = st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=40)
                       | st.binary(max_size=40),
                       lambda inner: st.lists(inner, max_size=4)
                       | st.dictionaries(st.text(max_size=3), inner, max_size=4),
                       max_leaves=30)


@settings(max_examples=150, deadline=None)
@given(_values)
def test_the_depth_scan_agrees_with_the_nesting_of_any_value(value):
    data, depth = msgspec.msgpack.encode(value), _depth(value)
    assert not p._nests_deeper(data, depth) and (depth == 0 or p._nests_deeper(data, depth - 1))


@pytest.mark.parametrize("kind", list(p.COMMANDS.values()), ids=lambda k: k.__name__)
def test_commands_above_the_size_cap_are_rejected_before_decoding(kind):
    msg = _valid_commands()[kind]
    base = len(_with_extra(msg, msgspec.msgpack.encode(b"")))
    pad = p.MAX_COMMAND_BYTES - base - 1  # the padding's bin header: 3 bytes, the empty one's 2
    at_cap = _with_extra(msg, msgspec.msgpack.encode(b"\0" * pad))
    assert len(at_cap) == p.MAX_COMMAND_BYTES and p.decode(kind, at_cap, LIMITS) == msg
    over = _with_extra(msg, msgspec.msgpack.encode(b"\0" * (pad + 1)))
    with pytest.raises(p.ProtocolError, match=f"{kind.__name__} of 4097 bytes exceeds the 4096-byte limit"):
        p.decode(kind, over, LIMITS)
    with pytest.raises(p.ProtocolError, match="exceeds"):  # checked first: garbage that size says so too
        p.decode(kind, b"\xc1" * 10**6, LIMITS)


def test_the_largest_legal_command_is_far_below_the_cap():
    h = header(master="m" * 64, epoch=2**63 - 1, seq=2**63 - 1)
    largest = [p.MoveTo(v=p.PROTOCOL_VERSION, header=h, target={a: -123.456 for a in p.AXES}, speed=0.5),
               p.Jog(v=p.PROTOCOL_VERSION, header=h, velocity={a: -1.5 for a in p.AXES}),
               p.Action(v=p.PROTOCOL_VERSION, header=h, action="release_control")]
    assert max(len(p.encode(m)) for m in largest) * 16 <= p.MAX_COMMAND_BYTES


def test_state_has_its_own_larger_cap():
    def frame(n):
        return p.encode(p.CameraFrame(v=p.PROTOCOL_VERSION, seq=1, stamp=1.0, width=1920, height=1080, jpeg=b"\0" * n))
    assert p.decode(p.CameraFrame, frame(2 * 1024 * 1024)).width == 1920  # a 2 MB frame is fine
    with pytest.raises(p.ProtocolError, match="exceeds the 8388608-byte limit"):
        p.decode(p.CameraFrame, frame(p.MAX_STATE_BYTES))


def _required(kind):
    """(path, field) of every field of `kind` and of its header."""
    out = [((), f.name) for f in msgspec.structs.fields(kind)]
    if any(name == "header" for _, name in out):
        out += [(("header",), f.name) for f in msgspec.structs.fields(p.Header)]
    return out


@pytest.mark.parametrize("kind", list(p.COMMANDS.values()) + [p.Header], ids=lambda k: k.__name__)
def test_every_command_field_is_required(kind):
    """No silent defaults on commands: a field the sender left out is never made up."""
    assert [f.name for f in msgspec.structs.fields(kind) if not f.required] == []


@pytest.mark.parametrize("kind", list(p.COMMANDS.values()), ids=lambda k: k.__name__)
def test_a_command_missing_a_required_field_is_rejected_naming_it(kind):
    for path, name in _required(kind):
        fields = _fields(_valid_commands()[kind])
        del (fields[path[0]] if path else fields)[name]
        where = " - at `$.header`" if path else ""
        with pytest.raises(p.ProtocolError, match=re.escape(f"missing required field `{name}`{where}")):
            p.decode(kind, msgspec.msgpack.encode(fields), LIMITS)
