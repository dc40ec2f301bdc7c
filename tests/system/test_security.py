"""Security across two hosts: the simulated robot and the consoles in two network namespaces joined
by a veth pair (made and removed here), over zenoh's mutual TLS with the pairing's access control.
The attacks are what someone on the console's network would try; each must fail, with nothing
moving and the robot's state unchanged as the legitimate console sees it."""

import dataclasses
import os
import subprocess
import sys

import pytest

from console.wire.pairing import Pairing
from tests.helpers import Agent, NetnsSim, TwoHosts, netns_unavailable

pytestmark = [pytest.mark.system,
              pytest.mark.skipif(bool(netns_unavailable()), reason=netns_unavailable() or "runs")]

ROBOT = f"sec{os.getpid()}"
ENDPOINT = f"tls/{TwoHosts.ROBOT_IP}:7447"


@pytest.fixture(scope="module")
def pairing(tmp_path_factory):
    """The robot paired with operators alice and mallory and observer bob; and a second CA whose
    "alice" is an impostor's."""
    root = tmp_path_factory.mktemp("pairing")
    paired = Pairing.of(ROBOT, root)
    paired.init([TwoHosts.ROBOT_IP])
    paired.add_console("alice")
    paired.add_console("mallory")
    paired.add_console("bob", "observer")
    foreign = Pairing.of(ROBOT, root / "foreign")
    foreign.init([TwoHosts.ROBOT_IP])
    foreign.add_console("alice")
    return paired, foreign


@pytest.fixture(scope="module")
def hosts():
    two = TwoHosts().up()
    yield two
    two.down()


@pytest.fixture(scope="module")
def robot(hosts, pairing, tmp_path_factory):
    sim = NetnsSim(hosts, ROBOT, ENDPOINT, pairing[0].robot_dir, tmp_path_factory.mktemp("robot") / "sim.log")
    yield sim
    sim.stop()


@pytest.fixture(scope="module")
def alice(hosts, robot, pairing):
    """The legitimate console, on the console host: a real ConsoleModel over mutual TLS."""
    agent = Agent(hosts, hosts.console)
    opened = agent.call("open", endpoint=ENDPOINT, robot_id=ROBOT, tls=tls(pairing[0], "alice"))
    assert opened == {"master_id": "alice", "link_security": "tls"}, "master id = the certificate's name"
    agent.call("ready", timeout=60)
    yield agent
    agent.close()


def tls(pairing: Pairing, name: str) -> dict:
    return dataclasses.asdict(pairing.console_tls(name))


def test_paired_console_takes_control_and_jogs_across_hosts(alice):
    snap = alice.call("snapshot")
    assert snap["connected"] and snap["holder"] == "alice" and snap["state"] == "READY" and snap["homed"]
    jog = alice.call("jog", axis="axial", direction=1, seconds=0.5)
    assert jog["moved"] > 1.0, f"a 0.5 s jog moved the axial axis {jog['moved']} mm"


def test_attacks_fail_and_nothing_moves(alice, hosts, pairing, robot):
    paired, foreign = pairing
    ca = str(paired.ca_cert)  # public: an attacker may have it
    impostor = {**tls(foreign, "alice"), "root_ca": ca}  # "alice" from another CA, trusting the robot's CA
    on_alice = {"key_master": "alice", "header_master": "alice"}
    attacks = {
        "foreign CA": {"endpoint": ENDPOINT, "tls": impostor, **on_alice},
        "plain tcp to the TLS port": {"endpoint": f"tcp/{TwoHosts.ROBOT_IP}:7447", **on_alice},
        "no client certificate": {"endpoint": ENDPOINT, "tls": tls(paired, "bob"), "no_client_certificate": True,
                                  **on_alice},
        "observer on its own keys": {"endpoint": ENDPOINT, "tls": tls(paired, "bob"), "key_master": "bob",
                                     "header_master": "bob", "estop": False},  # its e-stop is allowed: below
        "observer on alice's keys": {"endpoint": ENDPOINT, "tls": tls(paired, "bob"), **on_alice},
        "operator on alice's keys": {"endpoint": ENDPOINT, "tls": tls(paired, "mallory"), **on_alice},
        "operator naming alice on its own keys": {"endpoint": ENDPOINT, "tls": tls(paired, "mallory"),
                                                  "key_master": "mallory", "header_master": "alice"},
    }
    for a in attacks.values():
        a["robot_id"] = ROBOT
    attacker = Agent(hosts, hosts.console)
    try:
        attacker.call("reset", timeout=60)  # started (its imports done) before the robot is watched
        before = alice.call("snapshot")
        alice.call("reset")
        results = dict(zip(attacks, attacker.call("attacks", attacks=list(attacks.values()), timeout=60)["results"]))
    finally:
        attacker.close()
    after = alice.call("snapshot")

    for name in ("foreign CA", "plain tcp to the TLS port", "no client certificate"):
        assert results[name] == {"status_seen": 0, "peers": 0, "action_replies": []}, f"{name}: {results[name]}"
    for name in ("observer on its own keys", "observer on alice's keys", "operator on alice's keys"):
        r = results[name]
        assert r["status_seen"] > 0 and r["peers"] == 1, f"{name}: a paired console may watch ({r})"
        assert r["action_replies"] == [], f"{name}: access control let its take_control through ({r})"
    spoof = results["operator naming alice on its own keys"]
    assert spoof["action_replies"] == ["rejected: header.master 'alice' is not the key's master 'mallory'"]

    # The robot, as alice sees it: nothing moved, nobody else was obeyed or even refused.
    assert after["positions"] == before["positions"]
    assert (after["holder"], after["connected"]) == ("alice", True)
    seen = after["seen"]
    assert seen["holders"] == ["alice"], seen
    assert seen["echo_masters"] == ["alice"], f"the robot processed another master's command: {seen}"
    assert seen["refusals"] == [], seen
    new = {k: n - before["rejected"].get(k, 0) for k, n in after["rejected"].items() if n != before["rejected"].get(k, 0)}
    prefix = f"tbr/{ROBOT}/cmd/mallory/"
    assert set(new) == {prefix + n for n in ("heartbeat", "jog", "action", "estop")}, new  # the spoofed headers
    assert new[prefix + "jog"] == 25
    if after["state"] != "READY" or seen["states"] != ["READY"]:
        # Only a late heartbeat of alice's own on this loaded 2-core machine (a known issue, not the
        # attack's): an attacker's 2^62 heartbeat accepted as alice's would stop every re-enable, next.
        assert after["reason"].startswith("no heartbeat from alice") and set(seen["states"]) <= {
            "READY", "PROTECTIVE_STOP"}, after

    # alice's heartbeats are not starved by the 2^62 sequence numbers: the robot stays enabled for her
    # (a late heartbeat of her own may stop it once on a loaded machine; stale ones would every time)...
    for _ in range(3):
        if alice.call("snapshot")["state"] != "READY":
            alice.call("enable")
        held = alice.call("hold", seconds=1.0)
        if held["seen"]["states"] == ["READY"] and held["state"] == "READY":
            break
    else:
        raise AssertionError(f"alice cannot keep the robot enabled: {held['reason']}")
    # ...and she still drives it.
    assert alice.call("jog", axis="rotation", direction=1, seconds=0.4)["moved"] > 1.0
    # The refused peers only ever saw a timeout; the robot's log says why it refused them.
    log = robot.output()
    assert "invalid peer certificate" in log and "peer sent no certificates" in log, log[-3000:]


def test_plain_tcp_beyond_loopback_needs_insecure_and_is_shown(hosts):
    def cli(host: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(hosts.command(host, sys.executable, "-m", "console.cli", *args),
                              capture_output=True, text=True, timeout=60)

    plain = f"tcp/{TwoHosts.ROBOT_IP}:7448"
    sim = cli(hosts.robot, "sim", "--listen", plain)
    assert sim.returncode == 2 and sim.stderr.strip().splitlines()[-1] == (
        f"bronchoconsole: refusing to listen on {plain} unauthenticated: pair (bronchoconsole pair init "
        f"--robot-host {TwoHosts.ROBOT_IP}) and use tls/{TwoHosts.ROBOT_IP}:7448, or add --insecure")
    console = cli(hosts.console, "connect", plain)
    assert console.returncode == 2 and "refusing to connect to" in console.stderr and "--insecure" in console.stderr

    insecure = Agent(hosts, hosts.console)  # as `connect --insecure` runs it: the real window, offscreen
    try:
        assert insecure.call("open", endpoint=plain, robot_id=ROBOT)["link_security"] == "insecure"
        strip = insecure.call("window", timeout=60)
        assert strip["insecure_badge"] and strip["insecure_text"] == "INSECURE LINK"
        assert strip["insecure_level"] == "danger" and strip["security_text"] == ""
    finally:
        insecure.close()


def test_an_observer_may_estop_the_robot_and_nothing_else(alice, hosts, pairing):
    """Last in this file: the robot ends latched. An observer's only command is the e-stop, on its own key."""
    paired, _ = pairing
    observer = Agent(hosts, hosts.console)
    try:
        observer.call("reset", timeout=60)
        before = alice.call("snapshot")
        result = observer.call("attacks", attacks=[{"endpoint": ENDPOINT, "robot_id": ROBOT, "tls": tls(paired, "bob"),
                                                    "key_master": "bob", "header_master": "bob"}], timeout=60)
    finally:
        observer.close()
    assert result["results"][0]["action_replies"] == [], "its take_control was dropped"
    for _ in range(50):
        after = alice.call("snapshot")
        if after["state"] == "ESTOP":
            break
    assert (after["state"], after["reason"]) == ("ESTOP", "e-stop by bob"), after
    assert after["positions"] == before["positions"], "its jogs moved nothing"
