"""Hostile input on every command key: the slave rejects and counts each payload, answers a hostile action
with the error reply, keeps running, and moves nothing."""

import gc
import itertools

import msgspec
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from console.wire import protocol as p
from tests.helpers import RawPeer, SimProcess, positions

pytestmark = pytest.mark.system

MASTER = "fuzz-master"
HOSTILE_SEQ = 10**9  # hostile headers count up from here, a fresh one for every payload
_seqs = itertools.count(HOSTILE_SEQ)


@pytest.fixture(scope="module")
def armed_robot():
    """A robot enabled and homed by a raw master that keeps its heartbeat going from the test, and the
    axes' positions once settled at home."""
    sim = SimProcess("fuzz")
    sim.start()
    peer = RawPeer(sim, MASTER)
    try:
        peer.announce()
        peer.wait(lambda: peer.latest_status() is not None, 10, "status")
        assert peer.action(p.ActionName.TAKE_CONTROL).ok
        # A full collection of this process's heap (pytest, hypothesis, zenoh, numpy) held up the heartbeat
        # thread up 60-190 ms on a busy 2-core machine (measured), a protective stop in about one run in three;
        # frozen, collections scan only what the test allocates.
        gc.collect()
        gc.freeze()
        peer.start_heartbeats()
        assert peer.action(p.ActionName.ENABLE).ok
        assert peer.action(p.ActionName.HOME).ok
        peer.wait(lambda: peer.latest_status().homed and peer.latest_status().state == "READY", 10, "homed")
        peer.wait(lambda: all(a.measured == a.commanded for a in peer.latest_joints().axes), 5, "axes settled")
        yield sim, peer, positions(peer.latest_joints())
    finally:
        gc.unfreeze()
        peer.close()
        sim.stop()


def _header(**change):
    # An epoch far ahead of the peer's and a new seq: were a hostile command obeyed, no ordering rule would
    # drop it (and an obeyed heartbeat would leave the peer's own ones stale: a protective stop).
    return {"master": MASTER, "epoch": 2**62, "seq": next(_seqs), "sent": 0.0, "validity_ms": 100.0, **change}


def _body(**change):
    """A map every command key would obey, each visibly (the jog and the move move, the action disables,
    the estop latches), but for what a strategy changes."""
    return {"v": p.PROTOCOL_VERSION, "header": _header(), "velocity": {"axial": 20.0}, "target": {"bend": 100.0},
            "speed": 1.0, "action": "disable", **change}


def _without(field: str, in_header: bool) -> bytes:
    body = _body()
    del (body["header"] if in_header else body)[field]
    return msgspec.msgpack.encode(body)


def _deep(depth: int, opener: bytes, where: str) -> bytes:
    nest = msgspec.Raw(opener * depth + b"\xc0")
    if where == "top":
        return bytes(nest)
    if where == "header":
        return msgspec.msgpack.encode(_body(header={**_header(), "newer": nest}))
    return msgspec.msgpack.encode(_body(**{where: nest}))  # an unknown field, or the value of a known one


_VALID = msgspec.msgpack.encode(_body())
pick = st.sampled_from

# Payloads every command key must reject.
common = st.one_of(
    st.binary(max_size=300),  # garbage
    st.integers(0, len(_VALID) - 1).map(lambda n: _VALID[:n]),  # truncated
    st.integers(-2**63, 2**64 - 1).filter(lambda v: v != p.PROTOCOL_VERSION).map(
        lambda v: msgspec.msgpack.encode(_body(v=v))),  # wrong version
    pick([("master", ""), ("master", "x" * 65), ("master", "other-master"), ("master", 7), ("epoch", -1),
          ("seq", -1), ("seq", "1"), ("sent", float("nan")), ("sent", float("inf")), ("validity_ms", 0.0),
          ("validity_ms", -1.0), ("validity_ms", float("nan"))]).map(
        lambda kv: msgspec.msgpack.encode(_body(header=_header(**{kv[0]: kv[1]})))),  # bad header
    st.builds(_deep, st.one_of(st.integers(p.MAX_NESTING, 1200), st.just(100_000)), pick([b"\x91", b"\x81\xa1k"]),
              pick(["top", "newer", "header", "velocity", "target"])),  # deep nesting
    st.integers(p.MAX_COMMAND_BYTES, 2**20).map(
        lambda n: msgspec.msgpack.encode(_body(newer=bytes(n)))),  # oversize, otherwise obeyed
)
# What a key must reject on top: out-of-range values and missing fields of its own message.
special = {
    "jog": st.one_of(
        pick([{"axial": x} for x in (float("nan"), float("inf"), 1e9, -1e9, 20.5)] + [{"elbow": 1.0}, {"axial": "1"}]
             ).map(lambda v: msgspec.msgpack.encode(_body(velocity=v))),
        st.just(msgspec.msgpack.encode(_body(header=_header(validity_ms=151.0))))),  # a jog acts for 150 ms at most
    "move": st.one_of(
        pick([{"axial": x} for x in (float("nan"), float("inf"), 1e9, -1e9, 600.5, -0.5)] + [{"elbow": 1.0}]).map(
            lambda t: msgspec.msgpack.encode(_body(target=t))),
        pick([0.0, -1.0, 1.5, float("nan"), float("inf")]).map(lambda s: msgspec.msgpack.encode(_body(speed=s)))),
    "action": pick(["fly", "", "DISABLE", 3]).map(lambda a: msgspec.msgpack.encode(_body(action=a))),
}
missing = {name: pick([(f.name, False) for f in msgspec.structs.fields(kind)]
                      + [(f.name, True) for f in msgspec.structs.fields(p.Header)]).map(lambda m: _without(*m))
           for name, kind in p.COMMANDS.items()}
hostile = pick(list(p.COMMANDS)).flatmap(lambda name: st.tuples(
    st.just(name), st.one_of(common, missing[name], *([special[name]] if name in special else []))))


def _ask(peer: RawPeer, payload: bytes):
    """The slave's reply to an action query: (whether it is an error reply, the ActionReply), or None."""
    for reply in peer.session.get(peer.keys.command("action", MASTER), payload=payload, timeout=5.0):
        sample = reply.err if reply.err is not None else reply.ok
        return reply.err is not None, p.decode(p.ActionReply, sample.payload.to_bytes())
    return None


# No shrinking: a payload the slave obeyed leaves the robot changed, and smaller examples would then fail
# for that, not for themselves; the first failing example is reported as generated.
@settings(max_examples=300, deadline=None, phases=(Phase.explicit, Phase.reuse, Phase.generate))
@given(case=hostile)
def test_hostile_payloads_are_rejected_counted_and_move_nothing(armed_robot, case):
    sim, peer, start = armed_robot
    name, data = case
    key = peer.keys.command(name, MASTER)
    counted = peer.latest_status().rejected.get(key, 0)
    n_joints = len(peer.joints)
    if name == "action":
        answer = _ask(peer, data)
        assert answer is not None, "no reply to a hostile action"
        is_error, reply = answer
        assert is_error and not reply.ok and reply.action == "" and reply.reason.startswith("rejected: "), reply
    else:
        peer.put(key, data)

    # The slave has processed it once it counts it, or (a failure) once it echoes it as obeyed.
    def rejected() -> int:
        return peer.latest_status().rejected.get(key, 0)

    def obeyed() -> bool:
        return any(js.echo_seq >= HOSTILE_SEQ for _, js in peer.joints[n_joints:])

    peer.wait(lambda: rejected() > counted or obeyed(), 5, "the slave to process the payload")
    assert rejected() == counted + 1, f"the slave processed a hostile payload on {name} without rejecting it"
    assert sim.alive()
    assert positions(peer.latest_joints()) == start
    assert peer.latest_status().state == "READY", peer.latest_status().reason


def test_rejections_were_counted_per_key_and_the_robot_still_answers(armed_robot):
    sim, peer, start = armed_robot
    n = len(peer.joints)
    jog = peer.keys.command("jog", MASTER)
    peer.put(jog, b"\x00\x01")
    peer.wait(lambda: len(peer.joints) > n + 20, 2, "telemetry still flowing")
    peer.wait(lambda: peer.latest_status().rejected.get(jog, 0) >= 1, 2, "jog rejections counted")
    rejected = peer.latest_status().rejected
    assert set(rejected) <= {peer.keys.command(name, MASTER) for name in p.COMMANDS}
    assert positions(peer.latest_joints()) == start
    assert peer.latest_status().state == "READY", peer.latest_status().reason
    assert peer.action(p.ActionName.DISABLE).ok
