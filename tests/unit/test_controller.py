"""The slave's safety rules, in simulated time (the controller is pure logic with a clock)."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backend_sim.config import SimConfig
from backend_sim.controller import Controller
from console.wire import protocol as p
from console.wire.protocol import ActionName, State

CFG = SimConfig.load()
DT = 1.0 / CFG.loop_hz


class Rig:
    """A controller, a clock and a master that keeps its heartbeat going."""

    def __init__(self, master: str = "m1"):
        self.t = 0.0
        self.c = Controller(CFG, self.t)
        self.master = master
        self.seq = 0
        self.heartbeats = True
        self.replies: list[p.ActionReply] = []
        self.c.master_alive(master, True)

    def header(self, master=None, validity_ms=150.0):
        self.seq += 1
        return p.Header(master=master or self.master, epoch=1, seq=self.seq, sent=0.0, validity_ms=validity_ms)

    def send(self, msg):
        self.c.submit(self.t, msg, self.replies.append if isinstance(msg, p.Action) else None)

    def action(self, name: ActionName, master=None) -> p.ActionReply:
        self.send(p.Action(v=p.PROTOCOL_VERSION, header=self.header(master, 1000.0), action=name.value))
        self.run(DT)
        return self.replies[-1]

    def jog(self, master=None, **vel):
        self.send(p.Jog(v=p.PROTOCOL_VERSION, header=self.header(master), velocity=vel))

    def run(self, seconds: float, jog: dict | None = None):
        end = self.t + seconds
        n = 0
        while self.t < end - 1e-12:
            if self.heartbeats and n % 20 == 0:
                self.send(p.Heartbeat(v=p.PROTOCOL_VERSION, header=self.header()))
            if jog is not None and n % 20 == 0:
                self.jog(**jog)
            self.c.tick(self.t)
            self.t += DT
            n += 1

    def pos(self, axis):
        return self.c.axes[axis].measured

    def ready(self):
        assert self.action(ActionName.TAKE_CONTROL).ok
        assert self.action(ActionName.ENABLE).ok
        assert self.action(ActionName.HOME).ok
        self.run(3.0)
        assert self.c.state is State.READY and self.c.homed
        return self


def test_hold_to_jog_moves_and_release_stops():
    r = Rig().ready()
    r.run(1.0, jog={"axial": 10.0})
    moved = r.pos("axial")
    assert 9.0 < moved < 10.5
    r.jog()  # release: an empty jog stops the jogging axes
    r.run(0.3)
    stopped = r.pos("axial")
    r.run(0.5)
    assert r.pos("axial") == stopped and r.c.state is State.READY


def test_an_unrefreshed_jog_expires_and_decelerates():
    r = Rig().ready()
    r.jog(axial=10.0)
    r.run(0.15 + 10.0 / CFG.axes["axial"].max_accel + 0.02)  # validity, then braking
    at = r.pos("axial")
    r.run(0.5)
    assert r.pos("axial") == at and at < 2.0


def test_heartbeat_silence_trips_a_latched_protective_stop_within_the_watchdog():
    r = Rig().ready()
    r.run(0.5, jog={"rotation": 20.0})
    r.heartbeats = False
    last_hb = r.t - (r.t % (20 * DT))
    while r.c.state is not State.PROTECTIVE_STOP:
        r.run(DT, jog={"rotation": 20.0})
    assert r.t - last_hb <= 0.150
    assert "no heartbeat" in r.c.reason
    r.heartbeats = True
    r.run(1.0, jog={"rotation": 20.0})
    assert r.c.state is State.PROTECTIVE_STOP, "latched: heartbeats alone do not clear it"
    held = r.pos("rotation")
    r.run(0.5, jog={"rotation": 20.0})
    assert r.pos("rotation") == held and r.c.last_refusal.reason.startswith("protective stop")
    assert r.action(ActionName.ENABLE).ok and r.c.state is State.READY


def test_estop_latches_until_reset_and_drives_go_off():
    r = Rig().ready()
    r.run(0.5, jog={"axial": 20.0})
    assert r.action(ActionName.ESTOP, master="someone-else").ok, "anyone may e-stop"
    r.run(0.5, jog={"axial": 20.0})
    assert r.c.state is State.ESTOP and not r.c.drives_on
    held = r.pos("axial")
    r.run(0.5, jog={"axial": 20.0})
    assert r.pos("axial") == held
    assert not r.action(ActionName.ENABLE).ok
    assert r.action(ActionName.RESET).ok and r.c.state is State.DISABLED
    assert r.action(ActionName.ENABLE).ok and r.c.state is State.READY


def estop(master: str, seq: int, epoch: int = 1) -> p.EStop:
    return p.EStop(v=p.PROTOCOL_VERSION, header=p.Header(master=master, epoch=epoch, seq=seq, sent=0.0,
                                                         validity_ms=1000.0))


@pytest.mark.parametrize("case", ["stale seq", "old epoch", "duplicate", "observer", "as a stale action"])
def test_an_estop_is_obeyed_whatever_its_sequence_epoch_or_sender(case):
    r = Rig().ready()
    r.run(0.3, jog={"axial": 20.0})
    assert r.c.state is State.MOVING
    last = r.seq  # the holder's newest sequence number: every rule below would drop another command
    if case == "stale seq":
        r.send(estop("m1", seq=1))
    elif case == "old epoch":
        r.send(estop("m1", seq=last + 1, epoch=0))
    elif case == "duplicate":
        r.send(estop("m1", seq=last + 1))
        r.send(estop("m1", seq=last + 1))
    elif case == "observer":  # a console that does not hold control, with no liveliness token either
        r.send(estop("watcher", seq=1))
    else:  # the action form, stale: refused before wire v2
        r.send(p.Action(v=p.PROTOCOL_VERSION, header=p.Header("m1", 1, 1, 0.0, 1000.0), action="estop"))
    r.run(0.5, jog={"axial": 20.0})
    assert r.c.state is State.ESTOP, case
    if case == "as a stale action":
        assert r.replies[-1].ok and r.replies[-1].action == "estop"
    held = r.pos("axial")
    r.run(0.3, jog={"axial": 20.0})
    assert r.pos("axial") == held, "latched: the jogs that follow move nothing"


def test_an_estop_overtakes_commands_ahead_of_it_and_a_repeat_keeps_the_first_reason():
    r = Rig().ready()
    r.send(p.Action(v=p.PROTOCOL_VERSION, header=r.header(validity_ms=1000.0), action="home"))  # pending
    r.send(estop("other", seq=5))
    r.send(estop("m1", seq=r.seq + 1))
    r.run(0.5)
    assert r.c.state is State.ESTOP and r.c.reason == "e-stop by other"
    assert not r.action(ActionName.ENABLE).ok, "latched until reset"
    assert r.action(ActionName.RESET).ok and r.c.state is State.DISABLED


def test_only_the_holder_moves_the_robot():
    r = Rig().ready()
    r.c.master_alive("m2", True)
    reply = r.action(ActionName.TAKE_CONTROL, master="m2")
    assert not reply.ok and reply.reason == "control is held by m1"
    r.jog(master="m2", axial=10.0)
    r.run(0.5)
    assert r.pos("axial") == 0.0 and r.c.last_refusal.reason == "control is held by m1"
    r.c.master_alive("m1", False)  # holder vanished
    r.run(DT)
    assert r.c.state is State.PROTECTIVE_STOP and r.c.holder == ""
    assert r.action(ActionName.TAKE_CONTROL, master="m2").ok


def test_stale_sequence_numbers_are_dropped():
    r = Rig().ready()
    new = p.Jog(v=p.PROTOCOL_VERSION, header=r.header(), velocity={})
    old = p.Jog(v=p.PROTOCOL_VERSION, header=p.Header("m1", 1, new.header.seq - 1, 0.0, 150.0), velocity={"axial": 10.0})
    r.send(new)
    r.send(old)
    r.run(0.5)
    assert r.pos("axial") == 0.0 and r.c.counters.stale >= 1


commands = st.one_of(
    st.tuples(st.just("jog"), st.sampled_from(p.AXES), st.floats(-1.0, 1.0)),
    st.tuples(st.just("move"), st.sampled_from(p.AXES), st.floats(0.0, 1.0)),
    st.tuples(st.just("action"), st.sampled_from([ActionName.ENABLE, ActionName.HOME, ActionName.ESTOP,
                                                  ActionName.RESET, ActionName.DISABLE]), st.just(0.0)),
    st.tuples(st.just("wait"), st.just(""), st.floats(0.0, 1.0)),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(commands, min_size=1, max_size=25))
def test_random_command_sequences_never_exceed_a_limit(seq):
    r = Rig().ready()
    for kind, axis, x in seq:
        if kind == "jog":
            r.jog(**{axis: x * CFG.axes[axis].max_speed})
        elif kind == "move":
            a = CFG.axes[axis]
            r.send(p.MoveTo(v=p.PROTOCOL_VERSION, header=r.header(validity_ms=10_000.0), target={axis: a.min + x * (a.max - a.min)}, speed=1.0))
        elif kind == "action":
            r.action(axis)
        end = r.t + (x * 3.0 if kind == "wait" else 0.2)
        while r.t < end:
            r.run(0.02, jog={axis: x * CFG.axes[axis].max_speed} if kind == "jog" else None)
            for name, ax in r.c.axes.items():
                lim = CFG.axes[name]
                assert lim.min <= ax.cmd_pos <= lim.max, name
                assert lim.min <= ax.measured <= lim.max, name


@pytest.mark.parametrize("axis, direction", [("axial", 1), ("bend", -1), ("bend", 1), ("jaw", 1)])
def test_jogging_into_a_limit_stops_at_it(axis, direction):
    r = Rig().ready()
    lim = CFG.axes[axis]
    target = lim.max if direction > 0 else lim.min
    r.send(p.MoveTo(v=p.PROTOCOL_VERSION, header=r.header(validity_ms=10_000.0), target={axis: target - direction * 2.0}, speed=1.0))
    r.run(abs(target) / lim.max_speed * 0.6 + 30.0 if axis == "axial" else 12.0)
    r.run(1.0, jog={axis: direction * lim.max_speed})
    assert r.c.axes[axis].cmd_pos == pytest.approx(target)
    assert (r.c.axes[axis].at_max if direction > 0 else r.c.axes[axis].at_min)
