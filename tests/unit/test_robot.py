"""The robot's description (console.wire.robot): what the robot-info reply gives, and the documented
defaults, named, for what a slave leaves out."""

from backend_sim.config import SimConfig
from console.wire import protocol as p
from console.wire.robot import DEFAULTS, Robot

AXES = [a.info() for a in SimConfig.load().axes.values()]


def info(**figures) -> p.RobotInfo:
    return p.decode(p.RobotInfo, p.encode(p.RobotInfo(
        v=p.PROTOCOL_VERSION, robot_id="r", software="s", axes=AXES, telemetry_hz=200.0, watchdog_ms=100.0,
        max_validity_ms=150.0, coil_turns_at_max=6.5, capabilities=["jog", "camera", "tip"], **figures)))


def test_every_figure_given_is_used_and_nothing_is_noted():
    r = Robot.from_info(info(scope_diameter=3.0, forceps_diameter=1.0, bending_length=35.0, force_warning=0.1,
                             force_limit=0.15, channel_length=500.0, lens=p.LensInfo(110.0, 0.5)))
    assert (r.scope_diameter, r.forceps_diameter, r.bending_length) == (3.0, 1.0, 35.0)
    assert (r.force_warning, r.force_limit, r.channel_length, r.lens) == (0.1, 0.15, 500.0, p.LensInfo(110.0, 0.5))
    assert r.omitted == () and r.note == ""
    assert r.instruments == {"camera", "tip"}, "no EM tracker said"
    assert r.axes["bend"].max == 160.0


def test_an_omitted_figure_takes_the_documented_default_and_is_named():
    r = Robot.from_info(info(scope_diameter=3.0))
    assert r.scope_diameter == 3.0 and r.forceps_diameter == DEFAULTS["forceps_diameter"] == 1.8
    assert r.lens == p.LensInfo(120.0, 1.0) and r.force_limit == 0.2
    assert r.omitted == ("forceps_diameter", "bending_length", "force_warning", "force_limit", "channel_length",
                         "lens")
    assert r.note == ("robot r omits 6 of its figures; assumed: forceps 1.8 mm, bending section 50 mm, "
                      "force warning 0.15 N, force limit 0.2 N, channel 0 mm (unknown), lens 120°, distortion 1")


def test_the_simulator_says_every_figure():
    from backend_sim.server import SimServer

    r = Robot.from_info(SimServer(SimConfig.load()).info)
    assert r.omitted == () and r.scope_diameter == 5.2 and r.bending_length == 50.0
