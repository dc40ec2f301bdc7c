"""Hostile input on every command key: the slave rejects and counts it, keeps running, moves nothing."""

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from console import protocol as p
from tests.helpers import RawPeer, SimProcess, positions

pytestmark = pytest.mark.system


@pytest.fixture(scope="module")
def armed_robot():
    """A robot enabled and homed by a raw master that keeps its heartbeat going from the test."""
    sim = SimProcess("fuzz")
    sim.start()
    peer = RawPeer(sim, "fuzz-master")
    try:
        peer.announce()
        peer.wait(lambda: peer.latest_status() is not None, 10, "status")
        assert peer.action(p.ActionName.TAKE_CONTROL).ok
        peer.start_heartbeats()
        assert peer.action(p.ActionName.ENABLE).ok
        assert peer.action(p.ActionName.HOME).ok
        peer.wait(lambda: peer.latest_status().homed and peer.latest_status().state == "READY", 10, "homed")
        yield sim, peer
    finally:
        peer.close()
        sim.stop()


def _valid_header():
    return {"master": "fuzz-master", "epoch": 1, "seq": 10**9, "sent": 0.0, "validity_ms": 100.0}


payloads = st.one_of(
    st.binary(max_size=300),  # garbage
    st.builds(lambda d, n: p.encode(d)[:n], st.sampled_from([
        p.Jog(v=p.PROTOCOL_VERSION, header=p.Header(**_valid_header()), velocity={"axial": 20.0}),
        p.MoveTo(v=p.PROTOCOL_VERSION, header=p.Header(**_valid_header()), target={"bend": 100.0}, speed=1.0),
    ]), st.integers(0, 40)),  # truncated
    st.builds(lambda v: msgspec.msgpack.encode({"v": v, "header": _valid_header(), "velocity": {"axial": 20.0},
                                               "target": {"axial": 300.0}, "action": "home"}),
              st.integers(-2**63, 2**64 - 1).filter(lambda v: v != p.PROTOCOL_VERSION)),  # wrong version
    st.builds(lambda x: msgspec.msgpack.encode({"v": p.PROTOCOL_VERSION, "header": _valid_header(), "velocity": {"axial": x},
                                               "target": {"axial": x}}),
              st.sampled_from([float("nan"), float("inf"), 1e9, -1e9, 700.0])),  # out of range
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=payloads, key_name=st.sampled_from(["jog", "move", "heartbeat", "action"]))
def test_bad_payloads_are_rejected_and_nothing_moves(armed_robot, data, key_name):
    sim, peer = armed_robot
    before = positions(peer.latest_joints())
    key = peer.keys.command(key_name, peer.master)
    if key_name == "action":
        reply = peer.ask_raw(data, timeout=1.0)
        assert reply is not None and not reply.ok and reply.reason.startswith("rejected:")
    else:
        peer.put(key, data)
    assert sim.alive()
    assert positions(peer.latest_joints()) == before
    assert peer.latest_status().state == "READY"


def test_rejections_were_counted_per_key_and_the_robot_still_answers(armed_robot):
    sim, peer = armed_robot
    n = len(peer.joints)
    jog = peer.keys.command("jog", peer.master)
    peer.put(jog, b"\x00\x01")
    peer.wait(lambda: len(peer.joints) > n + 20, 2, "telemetry still flowing")
    peer.wait(lambda: peer.latest_status().rejected.get(jog, 0) >= 1, 2, "jog rejections counted")
    rejected = peer.latest_status().rejected
    assert set(rejected) <= {peer.keys.command(name, peer.master) for name in p.COMMANDS}
    assert peer.latest_status().state == "READY"
    assert peer.action(p.ActionName.DISABLE).ok
