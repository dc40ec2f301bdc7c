"""Test helpers: the simulator as a real process, a console model on real zenoh, a raw peer."""

from __future__ import annotations

import subprocess
import threading
import time
from typing import Callable

import zenoh

from console import protocol as p
from console.config import ConsoleConfig
from console.link import ZenohLink
from console.model import ConsoleModel
from console.simproc import free_port, start_simulator, stop_simulator
from console.zenoh_config import session_config


class SimProcess:
    """`bronchoconsole sim` as a child process on a free 127.0.0.1 port."""

    def __init__(self, robot_id: str, port: int | None = None, config=None):
        self.robot_id = robot_id
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.config = config
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = start_simulator(self.endpoint, self.robot_id, self.config, log_level="WARNING")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        if self.proc is not None:
            stop_simulator(self.proc)


def make_model(sim: SimProcess, also_connect: tuple[str, ...] = (), **overrides) -> ConsoleModel:
    """A started console model on the simulator (and on `also_connect`: zenoh peers do not relay, so a
    test's own peer that must reach the console listens there)."""
    cfg = ConsoleConfig.load(robot_id=sim.robot_id, connect=sim.endpoint, **overrides)
    model = ConsoleModel(cfg, ZenohLink(sim.endpoint, *also_connect))
    model.start()
    return model


def wait_for(model: ConsoleModel | tuple | None, cond: Callable[[], bool], timeout: float = 5.0,
             what: str = "condition") -> float:
    """Poll the model(s) (as the GUI timer would) until `cond()`; return the seconds it took."""
    models = model if isinstance(model, tuple) else (() if model is None else (model,))
    t0 = time.monotonic()
    while True:
        for m in models:
            m.poll()
        if cond():
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            states = ", ".join(f"{m.state}: {m.status.reason}" if m.status else m.state for m in models) or "?"
            raise AssertionError(f"timed out after {timeout} s waiting for {what} (state {states})")
        time.sleep(0.005)


def run_for(model: ConsoleModel | tuple, seconds: float) -> None:
    """Keep polling, as a live GUI does, for `seconds`."""
    end = time.monotonic() + seconds
    wait_for(model, lambda: time.monotonic() >= end, seconds + 1.0)


def ready_model(sim: SimProcess, also_connect: tuple[str, ...] = (), **overrides) -> ConsoleModel:
    """A console holding control of an enabled, homed robot."""
    from console import commands as c

    model = make_model(sim, also_connect, **overrides)
    wait_for(model, lambda: model.has_control, 10, "control")
    model.submit(c.RequestAction(p.ActionName.ENABLE))
    wait_for(model, lambda: model.state == "READY", 5, "READY")
    model.submit(c.RequestAction(p.ActionName.HOME))
    wait_for(model, lambda: model.status.homed and model.state == "READY", 10, "homed")
    return model


# The rotation (deg) that points a bent tip at the main carina into each main bronchus, in the default
# phantom (backend_sim.lumen.ScopeInLumen.aim; a unit test keeps them in step).
LANDMARK_AIM = {"RMB": -98.53, "LMB": 101.31}


def landmark_procedure(airway, entry_offset: float) -> list[tuple[str, list[dict]]]:
    """The scripted registration drive in the default phantom, one continuous run: for each landmark
    in turn, the MoveTo targets in order; the last leaves the straight tip on the division. Into a
    main bronchus: 30 mm above the carina, turn toward it and bend 10° (the wall force stays below
    0.12 N), advance 15 mm past the carina, straighten; the insertion tube then follows the lumen."""
    carina = entry_offset + airway.branch("trachea").length

    def into(side: str) -> list[dict]:
        return [{"axial": carina - 30.0}, {"rotation": LANDMARK_AIM[side], "bend": 10.0},
                {"axial": carina + 15.0}, {"bend": 0.0}]

    def end_of(*names: str) -> dict:
        return {"axial": entry_offset + sum(airway.branch(n).length for n in names)}

    return [
        ("main_carina", [{"rotation": 0.0, "bend": 0.0}, end_of("trachea")]),
        ("right_upper_carina", into("RMB") + [end_of("trachea", "RMB")]),
        ("right_middle_carina", [end_of("trachea", "RMB", "BI")]),
        ("left_secondary_carina", into("LMB") + [end_of("trachea", "LMB")]),
    ]


class RawPeer:
    """A bare zenoh peer speaking the wire directly: a second master, a fuzzer or an observer."""

    def __init__(self, sim: SimProcess, master: str = "raw-peer"):
        self.keys = p.Keys(sim.robot_id)
        self.master = master
        self.epoch = int(time.time() * 1000)
        self.seq = 0
        self._lock = threading.Lock()  # one heartbeat leaves at a time, in sequence order
        self._seq_lock = threading.Lock()
        self.session = zenoh.open(session_config(connect=[sim.endpoint]))
        self.status: list[tuple[float, p.Status]] = []
        self.joints: list[tuple[float, p.JointState]] = []
        self._declared = [
            self.session.declare_subscriber(self.keys.status, lambda s: self.status.append(
                (time.monotonic(), p.decode(p.Status, s.payload.to_bytes())))),
            self.session.declare_subscriber(self.keys.joints, lambda s: self.joints.append(
                (time.monotonic(), p.decode(p.JointState, s.payload.to_bytes())))),
        ]
        self.token = None
        self._beating = threading.Event()
        self._beat_thread: threading.Thread | None = None

    def start_heartbeats(self, hz: float = 50.0) -> None:
        """Keep this master's heartbeat going from a thread, as a console's ticker does."""
        def beat() -> None:
            while not self._beating.wait(1.0 / hz):
                self.heartbeat()
        self._beat_thread = threading.Thread(target=beat, daemon=True)
        self._beat_thread.start()

    def announce(self) -> None:
        self.token = self.session.liveliness().declare_token(self.keys.master_alive(self.master))

    def header(self, validity_ms: float = 150.0) -> p.Header:
        with self._seq_lock:
            self.seq += 1
            return p.Header(master=self.master, epoch=self.epoch, seq=self.seq, sent=time.time(),
                            validity_ms=validity_ms)

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def action(self, name: p.ActionName, timeout: float = 2.0) -> p.ActionReply:
        msg = p.Action(v=p.PROTOCOL_VERSION, header=self.header(1000.0), action=name.value)
        return self.ask_raw(p.encode(msg), timeout)

    def ask_raw(self, payload: bytes, timeout: float = 2.0) -> p.ActionReply | None:
        for reply in self.session.get(self.keys.command("action", self.master), payload=payload, timeout=timeout):
            body = reply.ok.payload.to_bytes() if reply.ok is not None else reply.err.payload.to_bytes()
            return p.decode(p.ActionReply, body)
        return None

    def heartbeat(self) -> None:
        with self._lock:
            msg = p.Heartbeat(v=p.PROTOCOL_VERSION, header=self.header())
            self.put(self.keys.command("heartbeat", self.master), p.encode(msg))

    def jog(self, **velocity: float) -> None:
        self.put(self.keys.command("jog", self.master), p.encode(p.Jog(v=p.PROTOCOL_VERSION, header=self.header(), velocity=velocity)))

    def latest_status(self) -> p.Status | None:
        return self.status[-1][1] if self.status else None

    def latest_joints(self) -> p.JointState | None:
        return self.joints[-1][1] if self.joints else None

    def wait(self, cond: Callable[[], bool], timeout: float = 5.0, what: str = "condition") -> None:
        wait_for(None, cond, timeout, what)

    def close(self) -> None:
        self._beating.set()
        if self._beat_thread is not None:
            self._beat_thread.join()
        if self.token is not None:
            self.token.undeclare()
        for d in self._declared:
            d.undeclare()
        self.session.close()


def positions(js: p.JointState) -> dict[str, float]:
    return {a.name: a.measured for a in js.axes}


FAST_DRIVES = """# the same drives in less time: faster axes (the scripted scenarios read the screen, not the clock)
[axes.axial]
max_speed = 100.0
max_accel = 1000.0
[axes.rotation]
max_speed = 120.0
max_accel = 600.0
[axes.bend]
max_speed = 120.0
max_accel = 600.0
[axes.forceps]
max_speed = 120.0
max_accel = 600.0
[axes.jaw]
max_speed = 20.0
max_accel = 120.0
"""
