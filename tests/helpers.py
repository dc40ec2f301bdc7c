"""Test helpers: the simulator as a real process, a console model on real zenoh, a raw peer."""

from __future__ import annotations

import json
import math
import os
import subprocess
import threading
import time
from pathlib import Path
from typing import Callable

import zenoh

from console.config import ConsoleConfig
from console.model import ConsoleModel
from console.simproc import free_port, start_simulator, stop_simulator
from console.wire import protocol as p
from console.wire.heartbeat import Heartbeats, HeartbeatSpec
from console.wire.link import ZenohLink
from console.wire.zenoh_config import session_config


class SimProcess:
    """`bronchoconsole sim` as a child process on a free 127.0.0.1 port."""

    def __init__(self, robot_id: str, port: int | None = None, config=None, robot=None):
        self.robot_id = robot_id
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.config, self.robot = config, robot
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = start_simulator(self.endpoint, self.robot_id, self.config, log_level="WARNING", robot=self.robot)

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
            states = ", ".join(f"{m.state}: {m.status.reason}{_heartbeats_seen(m)}" if m.status else m.state
                               for m in models) or "?"
            raise AssertionError(f"timed out after {timeout} s waiting for {what} (state {states})")
        time.sleep(0.005)


def _heartbeats_seen(model: ConsoleModel) -> str:
    """For a watchdog stop: what the console's keeper sent meanwhile (its longest recent interval and
    whether it fell silent for a stalled GUI thread), to tell a silent console from a slow link."""
    if model.state != "PROTECTIVE_STOP" or model.heartbeats is None:
        return ""
    recent = model.heartbeat_intervals_ms(250)
    longest = f"{max(recent):.0f} ms" if recent else "none"
    return f"; the keeper's longest of its last {len(recent)} intervals {longest}, GUI stalls {model.stalls}"


def run_for(model: ConsoleModel | tuple, seconds: float) -> None:
    """Keep polling, as a live GUI does, for `seconds`."""
    end = time.monotonic() + seconds
    wait_for(model, lambda: time.monotonic() >= end, seconds + 1.0)


def ready_model(sim: SimProcess, also_connect: tuple[str, ...] = (), **overrides) -> ConsoleModel:
    """A console holding control of an enabled, homed robot."""
    from console import commands as c

    model = make_model(sim, also_connect, **overrides)
    # Generous: on a busy machine the simulator's models and the heartbeat keeper take seconds to start.
    wait_for(model, lambda: model.has_control, 30, "control")
    model.submit(c.RequestAction(p.ActionName.ENABLE))
    wait_for(model, lambda: model.state == "READY", 10, "READY")
    model.submit(c.RequestAction(p.ActionName.HOME))
    wait_for(model, lambda: model.status.homed and model.state == "READY", 30, "homed")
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
        self.endpoint = sim.endpoint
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
        self._keeper: Heartbeats | None = None

    def start_heartbeats(self, hz: float = 50.0) -> None:
        """Keep this master's heartbeat going from a keeper process, as a console does (but whether
        or not this test's thread is busy: a thread here shares the test process's GIL and its
        collections, and under load fell silent past the watchdog)."""
        self._keeper = Heartbeats(HeartbeatSpec((self.endpoint,), self.keys.command("heartbeat", self.master),
                                                self.master, self.epoch, hz, 150.0, stall_ms=math.inf))
        deadline = time.monotonic() + 30
        while not self._keeper.started and time.monotonic() < deadline:
            time.sleep(0.01)

    def announce(self) -> None:
        self.token = self.session.liveliness().declare_token(self.keys.master_alive(self.master))

    def header(self, validity_ms: float = 150.0) -> p.Header:
        with self._seq_lock:
            self.seq += 1
            return p.Header(master=self.master, epoch=self.epoch, seq=self.seq, sent=time.time(),
                            validity_ms=validity_ms)

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def action(self, name: p.ActionName, timeout: float = 10.0) -> p.ActionReply:
        msg = p.Action(v=p.PROTOCOL_VERSION, header=self.header(1000.0), action=name.value)
        return self.ask_raw(p.encode(msg), timeout)

    def ask_raw(self, payload: bytes, timeout: float = 2.0) -> p.ActionReply | None:
        for reply in self.session.get(self.keys.command("action", self.master), payload=payload, timeout=timeout):
            body = reply.ok.payload.to_bytes() if reply.ok is not None else reply.err.payload.to_bytes()
            try:
                return p.decode(p.ActionReply, body)
            except p.ProtocolError:  # zenoh's own error reply (a timeout), not the slave's
                raise AssertionError(f"no action reply within {timeout} s: {body!r}") from None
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
        if self._keeper is not None:
            self._keeper.close()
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


# ---------------------------------------------------------------------------------------------
# Two hosts on one machine: network namespaces joined by a veth pair (root only), and processes
# driven inside them. The addresses exist only inside the namespaces the test makes.

def netns_unavailable() -> str:
    """Why this process cannot make network namespaces ("" if it can)."""
    import os
    import shutil

    if shutil.which("ip") is None:
        return "needs the ip command (iproute2) to make network namespaces"
    if os.geteuid() != 0:
        return "needs root to make network namespaces (ip netns add)"
    return ""


class TwoHosts:
    """A robot host and a console host: namespaces `bcr<pid>` and `bcc<pid>`, veth robot 10.77.0.1/24
    ↔ console 10.77.0.2/24, loopback up in both. `down()` removes both (the veth goes with them)."""

    ROBOT_IP, CONSOLE_IP = "10.77.0.1", "10.77.0.2"

    def __init__(self) -> None:
        import os

        tag = os.getpid()
        self.robot, self.console = f"bcr{tag}", f"bcc{tag}"
        self._veth = (f"bcr{tag}v", f"bcc{tag}v")

    @staticmethod
    def _ip(*args: str, check: bool = True) -> None:
        subprocess.run(["ip", *args], check=check, timeout=10, capture_output=True)

    def up(self) -> "TwoHosts":
        self.down()  # a namespace left by a killed run of this pid
        rv, cv = self._veth
        try:
            for ns in (self.robot, self.console):
                self._ip("netns", "add", ns)
            self._ip("link", "add", rv, "type", "veth", "peer", "name", cv)
            for ns, dev, ip in ((self.robot, rv, self.ROBOT_IP), (self.console, cv, self.CONSOLE_IP)):
                self._ip("link", "set", dev, "netns", ns)
                self._ip("-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
                self._ip("-n", ns, "link", "set", dev, "up")
                self._ip("-n", ns, "link", "set", "lo", "up")
        except Exception:
            self.down()
            raise
        return self

    def down(self) -> None:
        for ns in (self.robot, self.console):
            self._ip("netns", "del", ns, check=False)
        self._ip("link", "del", self._veth[0], check=False)  # only if it never left the root namespace

    def command(self, host: str, *cmd: str) -> list[str]:
        return ["ip", "netns", "exec", host, *cmd]


class NetnsSim:
    """`bronchoconsole sim` inside a namespace; its output (zenoh's TLS refusals included) in a file."""

    def __init__(self, hosts: TwoHosts, robot_id: str, listen: str, tls_dir, log_path) -> None:
        import sys

        self.log_path = log_path
        cmd = hosts.command(hosts.robot, sys.executable, "-m", "console.cli", "--log-level", "INFO", "sim",
                            "--robot-id", robot_id, "--listen", listen, "--tls-dir", str(tls_dir),
                            "--exit-with-parent")
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        stop_simulator(self.proc)
        self._log.close()


class Agent:
    """A Python process on one of the hosts, driven by JSON lines (`agent_main` below): a console
    (a real ConsoleModel on a real ZenohLink) or an attacker's raw zenoh sessions."""

    def __init__(self, hosts: TwoHosts, host: str) -> None:
        import queue
        import sys

        code = "from tests.helpers import agent_main; agent_main()"
        self.proc = subprocess.Popen(hosts.command(host, sys.executable, "-c", code), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [self._lines.put(line) for line in self.proc.stdout], daemon=True).start()

    def call(self, op: str, timeout: float = 30.0, **args) -> dict:
        import json
        import queue

        self.proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
        self.proc.stdin.flush()
        try:
            reply = json.loads(self._lines.get(timeout=timeout))
        except queue.Empty:
            raise AssertionError(f"agent gave no answer to {op} within {timeout} s") from None
        if not reply.pop("ok"):
            raise AssertionError(f"agent {op}: {reply['error']}")
        return reply

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("close", timeout=10)
            except (AssertionError, OSError, ValueError):
                pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _tls_settings(tls: dict | None):
    from console.wire.zenoh_config import TlsSettings

    return TlsSettings(**tls) if tls else None


class _ConsoleAgent:
    """The console side of an agent: a ConsoleModel polled continuously, as the GUI's timer does, and
    what it saw of the robot between resets (echo masters, states, holders, refusals)."""

    def __init__(self) -> None:
        self.model: ConsoleModel | None = None
        self.window = None
        self.seen: dict[str, set] = {}
        self._seen_lock = threading.Lock()  # filled on zenoh threads, read on the agent's

    def open(self, endpoint: str, robot_id: str, tls: dict | None = None, **overrides) -> dict:
        settings = _tls_settings(tls)
        cfg = ConsoleConfig.load(tls=settings, robot_id=robot_id, connect=endpoint, **overrides)
        self.model = ConsoleModel(cfg, ZenohLink(endpoint, tls=settings))
        self.model.start()
        self.reset()
        self.model.link.subscribe(self.model.keys.joints, self._on_joints)
        self.model.link.subscribe(self.model.keys.status, self._on_status)
        return {"master_id": self.model.master_id, "link_security": self.model.link_security}

    def reset(self) -> dict:
        with self._seen_lock:
            self.seen = {"echo_masters": set(), "states": set(), "holders": set(), "refusals": set()}
        return {}

    def _on_joints(self, key: str, payload: bytes) -> None:
        echo = p.decode(p.JointState, payload).echo_master
        with self._seen_lock:
            self.seen["echo_masters"].add(echo)

    def _on_status(self, key: str, payload: bytes) -> None:
        st = p.decode(p.Status, payload)
        with self._seen_lock:
            self.seen["states"].add(st.state)
            self.seen["holders"].add(st.holder)
            if st.last_refusal is not None:
                self.seen["refusals"].add(f"{st.last_refusal.master}: {st.last_refusal.reason}")

    def poll(self) -> None:
        if self.model is not None and self.window is None:  # with a window its timer polls
            self.model.poll()

    def snapshot(self) -> dict:
        m = self.model
        m.poll()
        st = m.status
        return {"connected": m.connected, "state": m.state, "reason": st.reason if st else "", "holder": m.holder,
                "master_id": m.master_id,
                "homed": bool(st and st.homed), "positions": {n: a.measured for n, a in m.axes.items()},
                "rejected": dict(st.rejected) if st else {}, "link_security": m.link_security,
                "seen": self._seen()}

    def _seen(self) -> dict:
        with self._seen_lock:
            return {k: sorted(v) for k, v in self.seen.items()}

    def ready(self) -> dict:
        from console import commands as c

        m = self.model
        wait_for(m, lambda: m.has_control, 20, "control")
        for attempt in range(3):  # a late heartbeat on a loaded machine may stop the robot: again
            m.submit(c.RequestAction(p.ActionName.ENABLE))
            wait_for(m, lambda: m.state == "READY", 5, "READY")
            m.submit(c.RequestAction(p.ActionName.HOME))
            wait_for(m, lambda: (m.status.homed and m.state == "READY") or m.state == "PROTECTIVE_STOP", 15, "homed")
            if m.state == "READY":
                return self.snapshot()
        raise AssertionError(f"not homed after 3 attempts: {m.status.reason}")

    def enable(self) -> dict:
        from console import commands as c

        self.model.submit(c.RequestAction(p.ActionName.ENABLE))
        wait_for(self.model, lambda: self.model.state == "READY", 5, "READY")
        return self.snapshot()

    def hold(self, seconds: float) -> dict:
        """Keep polling (heartbeats going) for `seconds`; what was seen meanwhile."""
        self.reset()
        run_for(self.model, seconds)
        return self.snapshot()

    def jog(self, axis: str, direction: int, seconds: float) -> dict:
        from console import commands as c

        m = self.model
        start = m.axes[axis].measured
        m.submit(c.JogPress(axis, direction))
        run_for(m, seconds)
        m.submit(c.JogRelease(axis, direction))
        wait_for(m, lambda: m.state == "READY" and abs(m.axes[axis].velocity) < 1e-9, 3, "stopped")
        return {"moved": m.axes[axis].measured - start, **self.snapshot()}

    def show_window(self) -> dict:
        """The real main window, offscreen: what its status strip says about the link."""
        from ui.app import build_window, make_app
        from ui.tour import pump

        make_app(headless=True)
        self.window = build_window(self.model)
        self.window.show()
        pump(400)
        w = self.window
        return {"insecure_badge": w.insecure_badge.isVisible(), "insecure_text": w.insecure_badge.text(),
                "insecure_level": w.insecure_badge.property("level"), "security_text": w.security_label.text(),
                "link_text": w.link_label.text()}

    def close(self) -> None:
        if self.window is not None:
            self.window.close()
        if self.model is not None:
            self.model.close()


def attack(endpoint: str, robot_id: str, key_master: str, header_master: str, tls: dict | None = None,
           no_client_certificate: bool = False, connect_s: float = 2.0, estop: bool = True) -> dict:
    """What an attacker on the network tries, on one zenoh session: watch the robot's status; send a
    heartbeat with epoch and seq 2^62 (it would starve the real master's later heartbeats as stale),
    jogs at full speed for 0.5 s, take_control, and (with `estop`) an e-stop, all on `key_master`'s
    command keys with `header_master` in the header. Returns what it could see and what answered."""
    import json
    import time

    import zenoh

    keys = p.Keys(robot_id)
    settings = _tls_settings(tls)
    cfg = session_config(connect=[endpoint], tls=settings)
    if no_client_certificate:  # it trusts the robot's (public) CA but has no certificate to show
        cfg.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": settings.root_ca}))
    session = zenoh.open(cfg)
    statuses: list[p.Status] = []
    sub = session.declare_subscriber(keys.status, lambda s: statuses.append(p.decode(p.Status, s.payload.to_bytes())))
    try:
        deadline = time.monotonic() + connect_s
        while not statuses and time.monotonic() < deadline:
            time.sleep(0.02)
        huge = 2 ** 62

        def header(seq: int, validity_ms: float = 150.0) -> p.Header:
            return p.Header(master=header_master, epoch=huge, seq=seq, sent=time.time(), validity_ms=validity_ms)

        session.put(keys.command("heartbeat", key_master), p.encode(p.Heartbeat(v=p.PROTOCOL_VERSION, header=header(huge))))
        for k in range(25):
            jog = p.Jog(v=p.PROTOCOL_VERSION, header=header(huge + 1 + k), velocity={"axial": 20.0, "rotation": 30.0})
            session.put(keys.command("jog", key_master), p.encode(jog))
            time.sleep(0.02)
        ask = p.encode(p.Action(v=p.PROTOCOL_VERSION, header=header(huge + 100, 1000.0), action="take_control"))
        replies = []
        for reply in session.get(keys.command("action", key_master), payload=ask, timeout=1.0):
            body = reply.ok.payload.to_bytes() if reply.ok is not None else reply.err.payload.to_bytes()
            replies.append(p.decode(p.ActionReply, body).reason or "ok")
        if estop:
            session.put(keys.command("estop", key_master),
                        p.encode(p.EStop(v=p.PROTOCOL_VERSION, header=header(huge + 101))))
        time.sleep(0.1)
        return {"status_seen": len(statuses), "peers": len(list(session.info.peers_zid())),
                "action_replies": replies}
    finally:
        sub.undeclare()
        session.close()


def agent_main() -> None:
    """The agent process: one JSON command per stdin line, one JSON reply per stdout line; the
    console's model is polled between commands (its heartbeats stop if the poll does)."""
    import json
    import queue
    import sys
    from concurrent.futures import ThreadPoolExecutor

    out = sys.stdout
    sys.stdout = sys.stderr  # only replies on the pipe
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in sys.stdin] + [lines.put("")], daemon=True).start()
    console = _ConsoleAgent()
    ops = {"open": console.open, "ready": console.ready, "enable": console.enable, "hold": console.hold,
           "jog": console.jog, "snapshot": console.snapshot, "reset": console.reset, "window": console.show_window}
    try:
        while True:
            try:
                line = lines.get(timeout=0.01)
            except queue.Empty:
                console.poll()
                continue
            if not line or json.loads(line)["op"] == "close":
                out.write(json.dumps({"ok": True}) + "\n")
                out.flush()
                return
            cmd = json.loads(line)
            op = cmd.pop("op")
            try:
                if op == "attacks":  # several attackers at once, each on its own session
                    with ThreadPoolExecutor(len(cmd["attacks"])) as pool:
                        done = [pool.submit(attack, **a) for a in cmd["attacks"]]
                        result = {"results": [f.result() for f in done]}
                else:
                    result = ops[op](**cmd)
                reply = {"ok": True, **result}
            except Exception as exc:  # the test sees why
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            out.write(json.dumps(reply) + "\n")
            out.flush()
    finally:
        console.close()


class FoxgloveClient:
    """A Foxglove viewer: a process of its own at normal priority (as Foxglove on another machine would
    be, and so that decoding its stream never holds this process's GIL, which here stands in for the
    console's GUI thread). It speaks the `foxglove.sdk.v1` WebSocket subprotocol, reads the advertised
    channels, subscribes to `topics` and stores every message; `messages` has them per topic as (log
    time ns, JSON-decoded payload). It starts at once; `ready` says when it has subscribed (a test
    that stands in for the GUI thread polls its model meanwhile: `wait_for(model, lambda: c.ready)`)."""

    def __init__(self, port: int, topics: tuple[str, ...]):
        import multiprocessing
        import tempfile

        self.topics = topics
        self._out = Path(tempfile.mkdtemp(prefix="foxglove-client-"))
        ctx = multiprocessing.get_context("spawn")
        self._ready, self._stop = ctx.Event(), ctx.Event()
        self._proc = ctx.Process(target=_foxglove_viewer, args=(port, topics, str(self._out), self._ready,
                                                                self._stop), daemon=True)
        self._proc.start()

    @property
    def ready(self) -> bool:
        """Subscribed (AssertionError with the viewer's reason if it gave up)."""
        if not self._ready.is_set():
            return False
        if (self._out / "error.txt").is_file():
            raise AssertionError(f"Foxglove client: {(self._out / 'error.txt').read_text()}")
        return True

    def wait_ready(self, timeout_s: float = 20.0) -> None:
        """For a test with no model to poll meanwhile."""
        deadline = time.monotonic() + timeout_s
        while not self.ready:
            assert time.monotonic() < deadline, "Foxglove client: no answer"
            time.sleep(0.05)

    @property
    def channels(self) -> dict[str, dict]:
        return json.loads((self._out / "channels.json").read_text())

    @property
    def messages(self) -> dict[str, list[tuple[int, dict]]]:
        import struct

        out: dict[str, list[tuple[int, dict]]] = {t: [] for t in self.topics}
        data = (self._out / "frames.bin").read_bytes() if (self._out / "frames.bin").is_file() else b""
        at = 0
        while at + 4 <= len(data):
            (size,) = struct.unpack_from("<I", data, at)
            frame = data[at + 4:at + 4 + size]
            if len(frame) < size:
                break  # the viewer is still writing this one
            at += 4 + size
            sub, log_time = struct.unpack_from("<IQ", frame, 1)  # op, subscription id, log time, payload
            out[self.topics[sub - 1]].append((log_time, json.loads(frame[13:])))
        return out

    def close(self) -> None:
        self._stop.set()
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()


def _foxglove_viewer(port: int, topics: tuple[str, ...], out: str, ready, stop) -> None:
    """FoxgloveClient's process: connect, subscribe, append each message frame to frames.bin."""
    import struct

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from console.wire.priority import lower_priority

    if hasattr(os, "getpriority") and os.getpriority(os.PRIO_PROCESS, 0) < 0:
        lower_priority(-os.getpriority(os.PRIO_PROCESS, 0))  # a viewer runs at normal priority
    folder = Path(out)
    deadline = time.monotonic() + 10
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            break
        except OSError as exc:
            if time.monotonic() > deadline:
                (folder / "error.txt").write_text(repr(exc))
                ready.set()
                return
            time.sleep(0.1)
    with ws, open(folder / "frames.bin", "ab", buffering=0) as frames:
        channels: dict[str, dict] = {}
        try:
            json.loads(ws.recv(timeout=5))  # serverInfo
            while not set(topics) <= set(channels):
                op = json.loads(ws.recv(timeout=5))
                if op["op"] == "advertise":
                    channels.update({c["topic"]: c for c in op["channels"]})
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": n, "channelId": channels[t]["id"]} for n, t in enumerate(topics, 1)]}))
        except (TimeoutError, ConnectionClosed, KeyError) as exc:
            (folder / "error.txt").write_text(repr(exc))
            ready.set()
            return
        (folder / "channels.json").write_text(json.dumps(channels))
        ready.set()
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            if isinstance(frame, bytes) and frame[0] == 1:  # message data
                frames.write(struct.pack("<I", len(frame)) + frame)