"""Pairing: the files it writes and their permissions, the certificates' chain, names and common
names, the access control it generates, the TLS session config; the liveliness rule of take_control."""

import ipaddress
import json
import pickle
import stat

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

from backend_sim.config import SimConfig
from backend_sim.controller import Controller
from console.config import ConsoleConfig
from console.wire import protocol as p
from console.wire.pairing import Pairing, PairingError, access_control, certificate_identity, installed_robot_tls
from console.wire.zenoh_config import TlsSettings, link_security, session_config
from resources import ConfigError


def load(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def paired(tmp_path) -> Pairing:
    pairing = Pairing.of("r7", tmp_path)
    pairing.init(["10.77.0.1", "Robot.Local"])
    pairing.add_console("alice")
    pairing.add_console("bob", "observer")
    return pairing


def test_files_and_permissions(paired):
    for key in (paired.ca_key, paired.robot_key, paired.console_key("alice"), paired.console_key("bob")):
        assert mode(key) == 0o600, f"{key} is {oct(mode(key))}"
        assert key.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")
    for folder in (paired.folder, paired.robot_dir, paired.consoles_dir):
        assert mode(folder) == 0o700
    assert {f.name for f in paired.robot_dir.iterdir()} == {
        "ca.pem", "robot.pem", "robot.key", "access_control.json5", "zenoh-slave.json5"}
    assert paired.robot_ca.read_bytes() == paired.ca_cert.read_bytes()
    assert json.loads(paired.manifest_path.read_text()) == {
        "robot_id": "r7", "hosts": ["10.77.0.1", "robot.local"], "consoles": {"alice": "operator", "bob": "observer"}}


def test_robot_certificate_chains_to_the_ca_with_its_names(paired):
    ca, robot = load(paired.ca_cert), load(paired.robot_cert)
    verifier = PolicyBuilder().store(Store([ca]))
    for name in (x509.IPAddress(ipaddress.ip_address("10.77.0.1")), x509.DNSName("robot.local"),
                 x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")):
        assert verifier.build_server_verifier(name).verify(robot, [])[-1] == ca
    with pytest.raises(VerificationError):  # a name it was not made for
        verifier.build_server_verifier(x509.IPAddress(ipaddress.ip_address("10.77.0.9"))).verify(robot, [])
    eku = robot.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert list(eku) == [ExtendedKeyUsageOID.SERVER_AUTH], "the robot's certificate cannot pose as a console"
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca


def test_console_certificates_chain_and_carry_the_master_id(paired):
    ca = load(paired.ca_cert)
    for name, role in (("alice", "operator"), ("bob", "observer")):
        cert = load(paired.console_cert(name))
        assert PolicyBuilder().store(Store([ca])).build_client_verifier().verify(cert, []).chain[-1] == ca
        assert certificate_identity(paired.console_cert(name)) == (name, role)
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(eku) == [ExtendedKeyUsageOID.CLIENT_AUTH], "a console's certificate cannot pose as the robot"


def test_a_new_ca_orphans_the_old_consoles(paired, tmp_path):
    old = load(paired.console_cert("alice"))
    with pytest.raises(PairingError, match="already paired.*--force"):
        paired.init(["10.77.0.1"])
    paired.init(["10.77.0.1"], force=True)
    assert paired.consoles() == {} and not paired.console_cert("alice").exists()
    with pytest.raises(VerificationError):
        PolicyBuilder().store(Store([load(paired.ca_cert)])).build_client_verifier().verify(old, [])


def test_bad_input_is_named(tmp_path, paired):
    fresh = Pairing.of("r8", tmp_path)
    with pytest.raises(PairingError, match="not 0.0.0.0"):
        fresh.init(["0.0.0.0"])
    with pytest.raises(PairingError, match="neither an IP address nor a host name"):
        fresh.init(["robot host"])
    with pytest.raises(PairingError, match="not paired.*pair init"):
        fresh.add_console("alice")
    with pytest.raises(PairingError, match="must be 1-64 letters"):
        paired.add_console("a/b")
    with pytest.raises(PairingError, match="role 'admin'"):
        paired.add_console("carol", "admin")
    with pytest.raises(PairingError, match="already paired .* as operator"):
        paired.add_console("alice")
    with pytest.raises(PairingError, match="robot id"):
        Pairing.of("r/1", tmp_path)


def test_access_control_binds_each_operator_to_its_own_keys():
    acl = access_control("r7", {"alice": "operator", "bob": "observer"})
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    puts = {rid: r["key_exprs"] for rid, r in rules.items() if "put" in r["messages"] and r["flows"] == ["ingress"]}
    assert puts == {"commands-alice": ["tbr/r7/cmd/alice/**"], "estop-bob": ["tbr/r7/cmd/bob/estop"]}, \
        "operators put on their own keys, an observer only its own e-stop"
    sent = {rid: r["key_exprs"] for rid, r in rules.items() if {"put", "reply"} & set(r["messages"]) and r["flows"] == ["egress"]}
    assert sent == {"robot-publishes": ["tbr/r7/state/**", "tbr/r7/sim/**"],
                    "replies-alice": ["tbr/r7/info", "tbr/r7/cmd/alice/action"],
                    "replies-bob": ["tbr/r7/info", "tbr/r7/cmd/bob/action"]}, "the robot relays nobody's commands"
    assert rules["alive-bob"]["key_exprs"] == ["tbr/r7/alive/master/bob"], "liveliness only under its own name"
    assert {s["id"]: s for s in acl["subjects"]} == {
        "console-alice": {"id": "console-alice", "cert_common_names": ["alice"]},
        "console-bob": {"id": "console-bob", "cert_common_names": ["bob"]}}, "identities by certificate only"
    policy = {pol["subjects"][0]: set(pol["rules"]) for pol in acl["policies"]}
    assert "commands-alice" in policy["console-alice"] and not any(r.startswith("commands") for r in policy["console-bob"])


def test_slave_config_and_installed_files(paired, tmp_path):
    text = paired.slave_config.read_text()
    cfg = json.loads(text[text.index("{"):])
    tls = cfg["transport"]["link"]["tls"]
    assert tls["enable_mtls"] and tls["verify_name_on_connect"] and cfg["listen"]["endpoints"] == ["tls/10.77.0.1:7447"]
    assert cfg["access_control"] == json.loads(paired.robot_acl.read_text())
    settings = installed_robot_tls(paired.robot_dir, "r7")
    assert settings == paired.robot_tls() and settings.access_control == str(paired.robot_acl)
    with pytest.raises(PairingError, match="is for robot r7, not 'r9'"):
        installed_robot_tls(paired.robot_dir, "r9")
    with pytest.raises(PairingError, match="missing"):
        installed_robot_tls(tmp_path, "r7")


def test_identity_and_console_config(paired):
    assert paired.identity() == "alice"  # the only operator
    paired.add_console("carol")
    with pytest.raises(PairingError, match="several consoles.*--as NAME"):
        paired.identity()
    with pytest.raises(PairingError, match="'dave' is not paired"):
        paired.identity("dave")
    cfg = ConsoleConfig.load(tls=paired.console_tls("bob"), connect="tls/10.77.0.1:7447", master_id="someone-else")
    assert cfg.master_id == "bob" and not cfg.take_control_on_connect, "the certificate names the console"
    carol = ConsoleConfig.load(tls=paired.console_tls("carol"), connect="tls/10.77.0.1:7447")
    assert carol.master_id == "carol"
    assert pickle.loads(pickle.dumps(carol)) == carol, "a child process (e.g. a heartbeat's) gets the same identity"
    with pytest.raises(ConfigError, match="needs this console's pairing certificate"):
        ConsoleConfig.load(connect="tls/10.77.0.1:7447")


def test_session_config_is_mutual_tls_or_plain_never_half():
    tls = TlsSettings("/ca.pem", "/me.pem", "/me.key")
    link = json.loads(session_config(connect=["tls/10.0.0.1:7447"], tls=tls).get_json("transport/link/tls"))
    assert link["enable_mtls"] is True and link["verify_name_on_connect"] is True
    assert (link["root_ca_certificate"], link["connect_certificate"], link["connect_private_key"]) == (
        "/ca.pem", "/me.pem", "/me.key")
    assert link["listen_certificate"] is None
    with pytest.raises(ValueError, match="needs the pairing's certificates"):
        session_config(connect=["tls/10.0.0.1:7447"])
    with pytest.raises(ValueError, match="every endpoint must be tls/"):
        session_config(connect=["tls/10.0.0.1:7447", "tcp/127.0.0.1:7448"], tls=tls)
    assert [link_security(e) for e in ("tls/10.0.0.1:1", "tcp/127.0.0.1:1", "tcp/localhost:1", "tcp/[::1]:1",
                                       "tcp/10.0.0.1:1", "tcp/0.0.0.0:1", "tcp/robot.local:1")] == [
        "tls", "loopback", "loopback", "loopback", "insecure", "insecure", "insecure"]


def test_take_control_needs_a_liveliness_token():
    c = Controller(SimConfig.load(), 0.0)
    replies = []
    h = p.Header(master="m1", epoch=1, seq=1, sent=0.0, validity_ms=1000.0)
    c.submit(0.0, p.Action(v=p.PROTOCOL_VERSION, header=h, action="take_control"), replies.append)
    c.tick(1.0)
    assert not replies[-1].ok and c.holder == ""
    assert replies[-1].reason == "no liveliness token from m1: declare alive/master/m1 before taking control"
    c.master_alive("m1", True)
    h2 = p.Header(master="m1", epoch=1, seq=2, sent=0.0, validity_ms=1000.0)
    c.submit(1.0, p.Action(v=p.PROTOCOL_VERSION, header=h2, action="take_control"), replies.append)
    c.tick(2.0)
    assert replies[-1].ok and c.holder == "m1"
