"""Pairing a robot with its consoles: a CA of the robot's own, the robot's certificate, console
certificates, and the zenoh access control the robot enforces. All kept in the per-user settings
folder, `<config>/pairing/<robot_id>/`:

    ca.pem, ca.key          the robot's CA (the key never leaves this folder; it signs new consoles)
    pairing.json            robot id, the robot's names/addresses, each console's role
    robot/                  what to install on the robot: ca.pem, robot.pem, robot.key,
                            access_control.json5 (zenoh ACL) and zenoh-slave.json5 (a whole config)
    consoles/NAME.pem/.key  one console each; its certificate's common name is its master id

Private keys are written readable by the user only (0600). docs/security.md says what this buys.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from console import logs
from console.wire.protocol import Keys
from console.wire.zenoh_config import TlsSettings

ROLES = ("operator", "observer")
DEFAULT_PORT = 7447
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")  # a console name: a master id, a file name, a CN
_DNS = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_CA_DAYS, _LEAF_DAYS = 3650, 1825
# What the robot declares to each console (egress needs a policy too under "deny").
_DECLARATIONS = ["declare_subscriber", "declare_queryable", "declare_liveliness_subscriber", "liveliness_token",
                 "liveliness_query"]


class PairingError(ValueError):
    """Bad input or a pairing that is not there; the text says what to do."""


def pairing_root() -> Path:
    return logs.user_config_dir() / "pairing"


def check_console_name(name: str) -> str:
    if not _NAME.match(name or ""):
        raise PairingError(f"console name {name!r} must be 1-64 letters, digits, '.', '_' or '-' "
                           "(it becomes the console's master id)")
    return name


def check_host(host: str) -> str:
    """An address or a DNS name a console will connect to (it goes into the robot's certificate)."""
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        if not _DNS.match(host):
            raise PairingError(f"robot host {host!r} is neither an IP address nor a host name") from None
        return host.lower()
    if ip.is_unspecified:
        raise PairingError(f"robot host {host!r}: give the address consoles connect to, not {ip}")
    return str(ip)


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _write(path: Path, data: bytes, private: bool = False) -> None:
    """Write atomically; a private file is created 0600 from the start (never readable by others)."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _certificate(subject: x509.Name, key, issuer: x509.Certificate | None, issuer_key, days: int,
                 extensions: list[tuple[x509.ExtensionType, bool]]) -> x509.Certificate:
    now = datetime.datetime.now(datetime.timezone.utc)
    builder = (x509.CertificateBuilder()
               .subject_name(subject)
               .issuer_name(issuer.subject if issuer else subject)
               .public_key(key.public_key())
               .serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(hours=1))  # a little clock skew between machines
               .not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False))
    if issuer is not None:
        builder = builder.add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer.public_key()), critical=False)
    for ext, critical in extensions:
        builder = builder.add_extension(ext, critical=critical)
    return builder.sign(issuer_key, hashes.SHA256())


def _leaf_usage() -> x509.KeyUsage:
    return x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
                         encipher_only=False, decipher_only=False)


def make_ca(common_name: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    usage = x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                          encipher_only=False, decipher_only=False)
    cert = _certificate(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]), key, None, key,
                        _CA_DAYS, [(x509.BasicConstraints(ca=True, path_length=0), True), (usage, True)])
    return cert, key


def make_robot_certificate(ca: x509.Certificate, ca_key, robot_id: str, hosts: list[str]):
    """The robot's server certificate: SAN = `hosts` plus 127.0.0.1 and localhost (a console on the
    robot itself); server use only, so it cannot pose as a console."""
    key = ec.generate_private_key(ec.SECP256R1())
    names = list(dict.fromkeys([*hosts, "127.0.0.1", "localhost"]))
    cert = _certificate(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"robot {robot_id}")]), key, ca, ca_key,
                        _LEAF_DAYS, [(x509.BasicConstraints(ca=False, path_length=None), True),
                                     (_leaf_usage(), True),
                                     (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), False),
                                     (x509.SubjectAlternativeName([_san(h) for h in names]), False)])
    return cert, key


def make_console_certificate(ca: x509.Certificate, ca_key, name: str, role: str):
    """A console's client certificate: CN = its master id (what zenoh's access control matches),
    OU = its role (informative: the robot's access control decides what the role may do), the name
    again as a URI (strict verifiers want a SAN); client use only, so it cannot pose as the robot."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role)])
    san = x509.SubjectAlternativeName([x509.UniformResourceIdentifier(f"urn:bronchoconsole:console:{name}")])
    cert = _certificate(subject, key, ca, ca_key, _LEAF_DAYS,
                        [(x509.BasicConstraints(ca=False, path_length=None), True), (_leaf_usage(), True),
                         (x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), False), (san, False)])
    return cert, key


def common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise ValueError("the certificate has no common name")
    return names[0].value


def certificate_identity(path: str | Path) -> tuple[str, str]:
    """(common name, role) of the console certificate at `path`: its master id and the role it was
    paired as ("" if it names none; the robot's access control is what enforces the role)."""
    cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    units = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    return common_name(cert), units[0].value if units else ""


def access_control(robot_id: str, consoles: dict[str, str]) -> dict:
    """zenoh access control for the robot's session, deny by default. Each paired console (by its
    certificate's common name) may subscribe to anything of this robot, query its info, watch
    liveliness and declare its OWN liveliness token; an operator may also put and query on its OWN
    command keys, tbr/<robot>/cmd/<its name>/**, and nowhere else; an observer may put only its own
    e-stop, tbr/<robot>/cmd/<its name>/estop. The robot sends each console its
    declarations, its telemetry (state/**, sim/**) and replies to its info and its own action queries."""
    prefix = Keys(robot_id).prefix
    rules = [
        {"id": "robot-declares", "messages": _DECLARATIONS, "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{prefix}/**"]},
        {"id": "robot-publishes", "messages": ["put"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{prefix}/state/**", f"{prefix}/sim/**"]},
        {"id": "read", "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "flows": ["ingress"], "permission": "allow", "key_exprs": [f"{prefix}/**"]},
        {"id": "info", "messages": ["query"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{prefix}/info"]},
    ]
    subjects, policies = [], []
    for name, role in sorted(consoles.items()):
        keys = Keys(robot_id)
        rules.append({"id": f"alive-{name}", "messages": ["liveliness_token"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": [keys.master_alive(name)]})
        rules.append({"id": f"replies-{name}", "messages": ["reply"], "flows": ["egress"], "permission": "allow",
                      "key_exprs": [keys.info, keys.command("action", name)]})
        own = ["robot-declares", "robot-publishes", "read", "info", f"alive-{name}", f"replies-{name}"]
        if role == "operator":
            rules.append({"id": f"commands-{name}", "messages": ["put", "query"], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": [f"{prefix}/cmd/{name}/**"]})
            own.append(f"commands-{name}")
        else:  # the one command an observer may give: the e-stop, on its own key
            rules.append({"id": f"estop-{name}", "messages": ["put"], "flows": ["ingress"],
                          "permission": "allow", "key_exprs": [keys.command("estop", name)]})
            own.append(f"estop-{name}")
        subjects.append({"id": f"console-{name}", "cert_common_names": [name]})
        policies.append({"rules": own, "subjects": [f"console-{name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True)
class Pairing:
    """One robot's pairing folder (see the module's text)."""

    folder: Path
    robot_id: str

    @classmethod
    def of(cls, robot_id: str, root: Path | None = None) -> "Pairing":
        try:
            Keys(robot_id)
        except ValueError as exc:
            raise PairingError(str(exc)) from None
        return cls((root or pairing_root()) / robot_id, robot_id)

    # -- where things are --------------------------------------------------------------------------
    ca_cert = property(lambda self: self.folder / "ca.pem")
    ca_key = property(lambda self: self.folder / "ca.key")
    manifest_path = property(lambda self: self.folder / "pairing.json")
    robot_dir = property(lambda self: self.folder / "robot")
    robot_cert = property(lambda self: self.robot_dir / "robot.pem")
    robot_key = property(lambda self: self.robot_dir / "robot.key")
    robot_ca = property(lambda self: self.robot_dir / "ca.pem")
    robot_acl = property(lambda self: self.robot_dir / "access_control.json5")
    slave_config = property(lambda self: self.robot_dir / "zenoh-slave.json5")
    consoles_dir = property(lambda self: self.folder / "consoles")

    def console_cert(self, name: str) -> Path:
        return self.consoles_dir / f"{check_console_name(name)}.pem"

    def console_key(self, name: str) -> Path:
        return self.consoles_dir / f"{check_console_name(name)}.key"

    @property
    def exists(self) -> bool:
        return self.manifest_path.is_file()

    def manifest(self) -> dict:
        if not self.exists:
            raise PairingError(f"robot {self.robot_id!r} is not paired ({self.folder}): "
                               "run `bronchoconsole pair init --robot-host HOST` first")
        return json.loads(self.manifest_path.read_text(encoding="utf-8"))

    def consoles(self) -> dict[str, str]:
        return dict(self.manifest()["consoles"])

    # -- making --------------------------------------------------------------------------------------
    def init(self, hosts: list[str], force: bool = False) -> None:
        """A new CA and robot certificate for `hosts` (the robot's addresses or names)."""
        hosts = [check_host(h) for h in hosts]
        if not hosts:
            raise PairingError("give the robot's address or name: --robot-host HOST")
        if self.folder.exists() and any(self.folder.iterdir()):
            if not force:
                raise PairingError(f"robot {self.robot_id!r} is already paired ({self.folder}); --force makes a "
                                   "new CA, and every console and the robot must then be paired again")
            shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.chmod(self.folder, 0o700)
        ca, ca_key = make_ca(f"BronchoConsole pairing CA, robot {self.robot_id}")
        robot, robot_key = make_robot_certificate(ca, ca_key, self.robot_id, hosts)
        ca_pem = ca.public_bytes(serialization.Encoding.PEM)
        _write(self.ca_key, _key_pem(ca_key), private=True)
        _write(self.ca_cert, ca_pem)
        _write(self.robot_key, _key_pem(robot_key), private=True)
        _write(self.robot_cert, robot.public_bytes(serialization.Encoding.PEM))
        _write(self.robot_ca, ca_pem)
        self._save({"robot_id": self.robot_id, "hosts": hosts, "consoles": {}})

    def add_console(self, name: str, role: str = "operator", force: bool = False) -> None:
        check_console_name(name)
        if role not in ROLES:
            raise PairingError(f"role {role!r} must be one of {', '.join(ROLES)}")
        manifest = self.manifest()
        if name in manifest["consoles"] and not force:
            raise PairingError(f"console {name!r} is already paired with robot {self.robot_id!r} "
                               f"as {manifest['consoles'][name]}; --force issues a new certificate")
        ca = x509.load_pem_x509_certificate(self.ca_cert.read_bytes())
        ca_key = serialization.load_pem_private_key(self.ca_key.read_bytes(), password=None)
        cert, key = make_console_certificate(ca, ca_key, name, role)
        _write(self.console_key(name), _key_pem(key), private=True)
        _write(self.console_cert(name), cert.public_bytes(serialization.Encoding.PEM))
        manifest["consoles"][name] = role
        self._save(manifest)

    def remove_console(self, name: str) -> None:
        """Drop a console from the robot's access control (its certificate still passes TLS, but the
        robot lets it do nothing once it runs the new ACL) and delete its files here."""
        manifest = self.manifest()
        if manifest["consoles"].pop(check_console_name(name), None) is None:
            raise PairingError(f"no console {name!r} is paired with robot {self.robot_id!r}")
        self.console_cert(name).unlink(missing_ok=True)
        self.console_key(name).unlink(missing_ok=True)
        self._save(manifest)

    def _save(self, manifest: dict) -> None:
        _write(self.manifest_path, (json.dumps(manifest, indent=2) + "\n").encode())
        acl = access_control(self.robot_id, manifest["consoles"])
        _write(self.robot_acl, (json.dumps(acl, indent=2) + "\n").encode())
        _write(self.slave_config, self.slave_zenoh_config(manifest).encode())

    # -- using ---------------------------------------------------------------------------------------
    def robot_tls(self) -> TlsSettings:
        """The listening side (the simulator, run where these files are)."""
        self.manifest()
        return installed_robot_tls(self.robot_dir, self.robot_id)

    def identity(self, name: str | None = None) -> str:
        """The console to be: `name`, or the only operator paired (else a clear error)."""
        consoles = self.consoles()
        if name is not None:
            if check_console_name(name) not in consoles:
                raise PairingError(f"console {name!r} is not paired with robot {self.robot_id!r} "
                                   f"(paired: {', '.join(consoles) or 'none'}): `bronchoconsole pair console {name}`")
            return name
        operators = [n for n, r in consoles.items() if r == "operator"]
        if len(operators) == 1:
            return operators[0]
        if not consoles:
            raise PairingError(f"no console is paired with robot {self.robot_id!r}: "
                               "run `bronchoconsole pair console NAME`")
        raise PairingError(f"several consoles are paired with robot {self.robot_id!r} "
                           f"({', '.join(consoles)}): choose one with --as NAME")

    def console_tls(self, name: str) -> TlsSettings:
        if name not in self.consoles():
            self.identity(name)  # raises, naming what to do
        return TlsSettings(str(self.ca_cert), str(self.console_cert(name)), str(self.console_key(name)))

    def default_listen(self, manifest: dict | None = None) -> str:
        host = (manifest or self.manifest())["hosts"][0]
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            return f"tls/0.0.0.0:{DEFAULT_PORT}"  # a name: listen on every interface (mTLS guards it)
        return f"tls/[{ip}]:{DEFAULT_PORT}" if ip.version == 6 else f"tls/{ip}:{DEFAULT_PORT}"

    def slave_zenoh_config(self, manifest: dict | None = None, install_dir: str = "/etc/bronchoconsole") -> str:
        """A whole zenoh config (JSON5) for a real embedded slave, its files installed in `install_dir`."""
        manifest = manifest or self.manifest()
        d = install_dir.rstrip("/")
        cfg = {
            "mode": "peer",
            "listen": {"endpoints": [self.default_listen(manifest)]},
            "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {"link": {"tls": {
                "root_ca_certificate": f"{d}/ca.pem", "listen_certificate": f"{d}/robot.pem",
                "listen_private_key": f"{d}/robot.key", "enable_mtls": True, "verify_name_on_connect": True}}},
            "access_control": access_control(self.robot_id, manifest["consoles"]),
        }
        head = (f"// zenoh config for robot {self.robot_id!r}, written by `bronchoconsole pair`.\n"
                f"// Install ca.pem, robot.pem and robot.key (0600) in {d}/; restart the slave after every change\n"
                "// (zenoh reads access_control once, at session start).\n")
        return head + json.dumps(cfg, indent=2) + "\n"

    def describe(self) -> str:
        """What `pair show` prints: the files, the consoles, what to install on the robot."""
        m = self.manifest()
        lines = [f"Robot {self.robot_id!r}, paired in {self.folder}",
                 f"  robot certificate names: {', '.join(m['hosts'])}, 127.0.0.1, localhost",
                 f"  CA: {self.ca_cert} (its key {self.ca_key} signs new consoles: keep it on this machine)"]
        if m["consoles"]:
            lines.append("  consoles (certificate common name = master id):")
            for name, role in sorted(m["consoles"].items()):
                lines.append(f"    {name:<24} {role:<9} {self.console_cert(name)}")
        else:
            lines.append("  no console yet: bronchoconsole pair console NAME [--observer]")
        lines += ["",
                  "On the robot, install (private key readable by the slave's user only, 0600):",
                  f"  {self.robot_ca}", f"  {self.robot_cert}", f"  {self.robot_key}",
                  f"and run its zenoh session with {self.slave_config} (paths assume /etc/bronchoconsole/),",
                  f"or the simulator: bronchoconsole sim --robot-id {self.robot_id} --listen {self.default_listen(m)}"
                  f" --tls-dir {self.robot_dir}",
                  "Restart the robot after pairing or removing a console: zenoh reads its access control at start.",
                  f"Console: bronchoconsole connect {self.default_listen(m).replace('0.0.0.0', m['hosts'][0])}"
                  f" --robot-id {self.robot_id} [--as NAME]"]
        return "\n".join(lines)


def installed_robot_tls(folder: Path, robot_id: str) -> TlsSettings:
    """The TLS settings of a robot's installed files (the pairing's `robot/` folder, copied to the
    robot), checked to be robot `robot_id`'s: an ACL for another robot would deny every command."""
    files = [folder / n for n in ("ca.pem", "robot.pem", "robot.key", "access_control.json5")]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise PairingError(f"TLS folder {folder}: missing {', '.join(missing)} "
                           "(copy the pairing's robot/ folder; `bronchoconsole pair show` says where it is)")
    try:
        acl = json.loads(files[3].read_text(encoding="utf-8"))
        prefixes = {ke.split("/")[1] for rule in acl["rules"] for ke in rule["key_exprs"]}
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise PairingError(f"{files[3]} is not an access control the pairing wrote: {exc}") from None
    if prefixes != {robot_id}:
        raise PairingError(f"{files[3]} is for robot {', '.join(sorted(prefixes))}, not {robot_id!r}: "
                           f"pass --robot-id or pair robot {robot_id!r}")
    return TlsSettings(*(str(f) for f in files))
