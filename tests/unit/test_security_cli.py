"""The pair subcommand and the rules for plain links beyond loopback, as the command line states them."""

import pytest

from console.cli import main
from console.wire.pairing import Pairing


@pytest.fixture(autouse=True)
def settings_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("BRONCHOCONSOLE_CONFIG_DIR", str(tmp_path / "config"))
    return tmp_path / "config"


def last_error(capsys) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_pair_typo_and_missing_host_print_usage(capsys):
    for argv, said in ((["pair", "int"], "invalid choice: 'int'"),
                       (["pair", "init"], "the following arguments are required: --robot-host"),
                       (["pair"], "the following arguments are required: ACTION")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "usage: bronchoconsole pair" in err and said in err


def test_pair_init_console_show(capsys, settings_folder):
    assert main(["pair", "init", "--robot-host", "10.77.0.1", "--robot-id", "r1"]) == 0
    out = capsys.readouterr().out
    assert "robot certificate names: 10.77.0.1, 127.0.0.1, localhost" in out
    assert main(["pair", "console", "alice", "--robot-id", "r1"]) == 0
    assert main(["pair", "console", "bob", "--observer", "--robot-id", "r1"]) == 0
    capsys.readouterr()
    assert main(["pair", "show", "--robot-id", "r1"]) == 0
    out = capsys.readouterr().out
    pairing = Pairing.of("r1", settings_folder / "pairing")
    for shown in (str(pairing.robot_cert), str(pairing.robot_key), str(pairing.robot_ca), '"enable_mtls": true',
                  '"cert_common_names"', "tbr/r1/cmd/alice/**", "bob                      observer"):
        assert shown in out, shown
    assert "tbr/r1/cmd/bob/**" not in out
    assert main(["pair", "remove", "bob", "--robot-id", "r1"]) == 0
    assert pairing.consoles() == {"alice": "operator"}


def test_pair_bad_input_is_one_line(capsys):
    assert main(["pair", "init", "--robot-host", "0.0.0.0"]) == 2
    assert last_error(capsys) == "bronchoconsole: robot host '0.0.0.0': give the address consoles connect to, not 0.0.0.0"
    assert main(["pair", "console", "alice"]) == 2
    assert "is not paired" in last_error(capsys)
    assert main(["pair", "init", "--robot-host", "10.0.0.2"]) == 0
    assert main(["pair", "console", "bad name"]) == 2
    assert "console name 'bad name' must be" in last_error(capsys)


def test_plain_beyond_loopback_needs_insecure(capsys):
    assert main(["sim", "--listen", "tcp/0.0.0.0:7447"]) == 2
    assert last_error(capsys) == ("bronchoconsole: refusing to listen on tcp/0.0.0.0:7447 unauthenticated: pair "
                                  "(bronchoconsole pair init --robot-host ROBOT_ADDRESS) and use tls/0.0.0.0:7447, "
                                  "or add --insecure")
    assert main(["connect", "tcp/192.168.1.20:7447"]) == 2
    assert last_error(capsys) == ("bronchoconsole: refusing to connect to tcp/192.168.1.20:7447 unauthenticated: pair "
                                  "(bronchoconsole pair init --robot-host 192.168.1.20) and use tls/192.168.1.20:7447, "
                                  "or add --insecure")
    assert main(["sim", "--listen", "tcp/127.0.0.1:7447", "--tls-dir", "."]) == 2
    assert "--tls-dir needs a tls/ endpoint" in last_error(capsys)


def test_tls_needs_a_pairing_that_names_the_robot(capsys):
    assert main(["connect", "tls/10.0.0.2:7447"]) == 2
    assert "robot 'tbr1' is not paired" in last_error(capsys)
    assert main(["sim", "--listen", "tls/10.0.0.2:7447"]) == 2
    assert "missing" in last_error(capsys)
    assert main(["pair", "init", "--robot-host", "10.0.0.2"]) == 0
    assert main(["connect", "tls/10.0.0.2:7447"]) == 2
    assert "no console is paired with robot 'tbr1'" in last_error(capsys)
    assert main(["pair", "console", "alice"]) == 0
    assert main(["connect", "tls/10.0.0.3:7447"]) == 2
    assert last_error(capsys).startswith("bronchoconsole: the certificate of robot 'tbr1' names 10.0.0.2, "
                                         "127.0.0.1, localhost, not 10.0.0.3")
    assert main(["connect", "tls/10.0.0.2:7447", "--as", "zed"]) == 2
    assert "console 'zed' is not paired" in last_error(capsys)
    assert main(["connect", "tcp/127.0.0.1:7447", "--as", "alice"]) == 2
    assert "--as needs a tls/ endpoint" in last_error(capsys)
