"""The simulator's tip comes from the rod model: telemetry rate, shape, the contact input and the 0.2 N block."""

import time

import numpy as np
import pytest
import zenoh

from backend_sim.config import SimConfig
from backend_sim.tip import TipModel
from console import commands as c
from console.nav import kinematics
from console.wire import protocol as p
from console.wire.zenoh_config import session_config
from tests.helpers import RawPeer, SimProcess, ready_model, run_for, wait_for

pytestmark = pytest.mark.system


@pytest.fixture
def sim(robot_id, tmp_path):
    """The simulator with the lumen off: the bending section in free space, loaded by sim/contact."""
    override = tmp_path / "free.toml"
    override.write_text("[lumen]\nenabled = false\n")
    proc = SimProcess(robot_id, config=override)
    proc.start()
    yield proc
    proc.stop()


class ContactProbe:
    """Puts sim/contact forces and records the tip telemetry."""

    def __init__(self, sim):
        self.keys = p.Keys(sim.robot_id)
        self.session = zenoh.open(session_config(connect=[sim.endpoint]))
        self.tips: list[tuple[float, p.TipState]] = []
        self.sub = self.session.declare_subscriber(self.keys.tip, lambda s: self.tips.append(
            (time.monotonic(), p.decode(p.TipState, s.payload.to_bytes()))))

    def push(self, force, at=-1.0):
        self.session.put(self.keys.sim_contact, p.encode(p.Contact(v=p.PROTOCOL_VERSION, force=list(force), at=at)))

    def close(self):
        self.sub.undeclare()
        self.session.close()


@pytest.fixture
def probe_and_peer(sim):
    probe, peer = ContactProbe(sim), RawPeer(sim)
    try:
        wait_for(None, lambda: len(probe.tips) > 5 and peer.latest_joints() is not None, 10, "tip telemetry")
        yield probe, peer
    finally:
        probe.close()
        peer.close()


def test_tip_telemetry_at_50_hz_follows_the_seed_kinematics_without_contact(probe_and_peer):
    probe, peer = probe_and_peer
    n0, t0 = len(probe.tips), time.monotonic()
    time.sleep(1.0)
    rate = (len(probe.tips) - n0) / (time.monotonic() - t0)
    assert rate >= 45, f"tip model at {rate:.1f} Hz"
    tip = probe.tips[-1][1]
    j = {a.name: a.measured for a in peer.latest_joints().axes}
    fk = kinematics.tip_position(j["axial"], np.radians(j["rotation"]), np.radians(j["bend"]), 50.0)
    # gravity sags the 50 mm section a few hundredths of a millimetre; no contact, no deflection
    assert np.linalg.norm(np.array(tip.position) - fk) < 0.1
    assert tip.force == 0.0 and tip.deflection == 0.0
    shape = np.array(tip.shape)
    assert shape.shape == (11, 3) and shape[-1] == pytest.approx(tip.position, abs=1e-3)
    assert shape[0] == pytest.approx([0.0, 0.0, j["axial"]], abs=1e-9), "the section starts at the advance"


def test_contact_force_deflects_the_tip_as_the_rod_model_says(probe_and_peer):
    probe, peer = probe_and_peer
    probe.push([0.0, -0.1, 0.0])
    wait_for(None, lambda: probe.tips[-1][1].force > 0.09, 2, "contact applied")
    tip = probe.tips[-1][1]
    j = {a.name: a.measured for a in peer.latest_joints().axes}
    expected = TipModel(SimConfig.load().rod).sample(j["axial"], j["rotation"], j["bend"], [0.0, -0.1, 0.0])
    assert tip.position == pytest.approx(expected.position.tolist(), abs=1e-6)
    assert tip.deflection == pytest.approx(expected.deflection, abs=1e-6)
    assert 0.5 < tip.deflection < 3.0, "the effective modulus gives the seed's millimetre deflections"
    probe.session.put(probe.keys.sim_contact, b"\x93\x01\x02")  # malformed: rejected and counted
    peer.wait(lambda: peer.latest_status() and peer.latest_status().rejected.get(probe.keys.sim_contact), 2,
              "rejection counted")
    assert probe.tips[-1][1].force == pytest.approx(0.1), "the bad message changed nothing"


def test_advance_is_blocked_at_the_force_limit_and_retract_still_works(sim):
    probe = ContactProbe(sim)
    m = ready_model(sim)
    try:
        assert m.info.force_limit == pytest.approx(0.2) and m.info.force_warning == pytest.approx(0.15)
        notices = []
        m.notice.connect(lambda text, level: notices.append(text))
        m.submit(c.JogPress("axial", 1))
        wait_for(m, lambda: m.axes["axial"].measured > 3.0, 3, "advancing")
        probe.push([0.0, 0.0, -0.25])  # the wall pushes back on the tip mid-advance
        wait_for(m, lambda: m.force_level == "limit", 2, "limit shown")
        wait_for(m, lambda: abs(m.axes["axial"].velocity) < 1e-9, 2, "advance stopped by the slave")
        stopped_at = m.axes["axial"].measured
        run_for(m, 0.5)  # the finger is still on Advance
        assert m.axes["axial"].measured == stopped_at
        assert any("advance blocked" in t for t in notices)
        m.submit(c.JogRelease("axial", 1))
        m.submit(c.JogPress("axial", -1))
        wait_for(m, lambda: m.axes["axial"].measured < stopped_at - 0.5, 3, "retracting")
        m.submit(c.JogRelease("axial", -1))
        probe.push([0.0, 0.0, -0.16])
        wait_for(m, lambda: m.force_level == "warning", 2, "warning shown")
    finally:
        m.close()
        probe.close()
