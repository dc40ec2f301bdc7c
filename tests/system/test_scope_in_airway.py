"""The simulator's scope in the airway phantom: the bend picks the bronchus, a narrow airway stops the advance."""


import numpy as np
import pytest
import zenoh

from backend_sim.config import SimConfig
from backend_sim.lumen import ScopeInLumen
from console.nav.airway import Airway
from console.wire import protocol as p
from console.wire.zenoh_config import session_config
from tests.helpers import RawPeer, SimProcess, wait_for

pytestmark = pytest.mark.system


@pytest.fixture
def sim(robot_id, tmp_path):
    override = tmp_path / "fast.toml"  # a faster axial drive keeps the drive down the airways short
    override.write_text("[axes.axial]\nmax_speed = 150.0\nmax_accel = 600.0\n")
    proc = SimProcess(robot_id, config=override)
    proc.start()
    yield proc
    proc.stop()


def test_bend_chooses_the_main_bronchus_and_a_narrow_airway_stops_the_scope(sim):
    keys = p.Keys(sim.robot_id)
    tips: list[p.TipState] = []
    session = zenoh.open(session_config(connect=[sim.endpoint]))
    sub = session.declare_subscriber(keys.tip, lambda s: tips.append(p.decode(p.TipState, s.payload.to_bytes())))
    peer = RawPeer(sim, master="driver")
    try:
        peer.announce()
        peer.wait(lambda: peer.latest_status() is not None, 60, "the simulator's loop running")  # busy: slow start
        peer.start_heartbeats()
        for action in (p.ActionName.TAKE_CONTROL, p.ActionName.ENABLE, p.ActionName.HOME):
            assert peer.action(action).ok
        peer.wait(lambda: peer.latest_status() and peer.latest_status().homed
                  and peer.latest_status().state == "READY", 10, "homed")
        wait_for(None, lambda: tips and tips[-1].frame == "airway", 5, "tip in the airway frame")

        cfg, airway = SimConfig.load(), Airway.load()
        lumen = ScopeInLumen.from_config(airway, cfg.rod)
        carina = cfg.lumen.entry_offset + airway.branch("trachea").length

        def move(**target):
            peer.put(keys.command("move", peer.master), p.encode(p.MoveTo(v=p.PROTOCOL_VERSION, header=peer.header(1000.0), target=target, speed=1.0)))

        # A gentle 12° toward each main bronchus picks it (a hard bend in the trachea would press the wall)
        for name in ("LMB", "RMB"):
            rotation, _ = lumen.aim(name)
            move(rotation=rotation, bend=12.0, axial=carina - 30.0)
            peer.wait(lambda: abs(peer.latest_joints().axes[1].measured - rotation) < 0.5, 15,
                      f"aimed at {rotation:.1f}° (status {peer.latest_status()})")
            move(axial=carina + 15.0)
            wait_for(None, lambda: tips[-1].branch == name, 15, f"tip in {name}")
            assert tips[-1].force < 0.2 and np.all(np.isfinite(tips[-1].position))
            move(axial=carina - 30.0)  # back above the carina: the next advance chooses again
            wait_for(None, lambda: tips[-1].branch == "trachea", 15, "back in the trachea")
        move(axial=carina + 15.0)
        wait_for(None, lambda: tips[-1].branch == "RMB", 15, "in RMB again")

        move(bend=0.0)  # straight: the insertion tube follows the lumen on its own
        peer.wait(lambda: abs(peer.latest_joints().axes[2].measured) < 0.5, 10, "straightened")
        free = len(tips)
        move(axial=600.0)  # on toward the periphery, until an airway is too narrow for the scope
        wait_for(None, lambda: tips[-1].advance_limit > 0, 15, "the scope stopped by an airway")
        assert "narrower than the 5.2 mm scope" in tips[-1].reason
        peer.wait(lambda: abs(peer.latest_joints().axes[0].velocity) < 1e-9, 5, "axial at rest")
        axial = peer.latest_joints().axes[0].measured
        # The drive brakes once the stop is reported: its braking distance (2 mm at the default 20 mm/s;
        # 19 mm at this test's 150 mm/s) plus its travel from the model's last free sample to the one that
        # reports the stop (20 ms apart; more on a busy machine, where the worker answers later) and until
        # the loop has that sample (its computing, 20 ms quiet; beside 4 CPU burners once 26 ms, so up to
        # 100 ms is allowed: far from the stroke's end, which a drive that ignored the stop would reach).
        stop = next(i for i in range(free, len(tips)) if tips[i].advance_limit > 0)
        between = tips[stop].stamp - tips[stop - 1].stamp
        braking = 150.0**2 / (2 * 600.0) + 150.0 * (between + 0.1)
        assert axial <= tips[-1].advance_limit + braking, ("stopped at the airway, not at the stroke's end",
                                                           axial, tips[-1].advance_limit, between)
        assert axial < 590.0
        status = peer.latest_status()
        assert status.last_refusal and "advance blocked" in status.last_refusal.reason
        move(axial=axial - 20.0)  # retracting is free
        peer.wait(lambda: peer.latest_joints().axes[0].measured < axial - 15.0, 5, "retracted")
    finally:
        peer.close()
        sub.undeclare()
        session.close()
