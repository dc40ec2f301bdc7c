import sys

import pytest

from backend_sim.config import SimConfig
from console.cli import main
from console.config import ConsoleConfig
from resources import ConfigError


def write(tmp_path, text):
    f = tmp_path / "c.toml"
    f.write_text(text)
    return f


def test_defaults_carry_the_seed_strokes():
    axes = SimConfig.load().axes
    assert (axes["axial"].min, axes["axial"].max) == (0.0, 600.0)
    assert (axes["rotation"].min, axes["rotation"].max) == (-180.0, 180.0)
    assert (axes["bend"].min, axes["bend"].max) == (-130.0, 160.0)
    assert (axes["forceps"].min, axes["forceps"].max) == (0.0, 2300.0)
    assert (axes["jaw"].min, axes["jaw"].max) == (0.0, 15.0)


def test_unknown_key_is_named(tmp_path):
    with pytest.raises(ConfigError, match="'heartbeat_hzz'"):
        ConsoleConfig.load(write(tmp_path, "heartbeat_hzz = 10\n"))
    with pytest.raises(ConfigError, match="'axes.bend.maxx'"):
        SimConfig.load(write(tmp_path, "[axes.bend]\nmaxx = 10\n"))


def test_wrong_type_and_bad_values_are_named(tmp_path):
    with pytest.raises(ConfigError, match="'heartbeat_hz': expected `float`, got `str`"):
        ConsoleConfig.load(write(tmp_path, 'heartbeat_hz = "fast"\n'))
    with pytest.raises(ConfigError, match=r"'jog_validity_ms': expected `float` <= 150.0"):
        ConsoleConfig.load(write(tmp_path, "jog_validity_ms = 400\n"))
    with pytest.raises(ConfigError, match=r"'axes.jaw.min': 20.0 must be below max 15.0"):
        SimConfig.load(write(tmp_path, "[axes.jaw]\nmin = 20.0\n"))
    with pytest.raises(ConfigError, match="'connect': endpoint 'localhost:7447' is not of the form"):
        ConsoleConfig.load(write(tmp_path, 'connect = "localhost:7447"\n'))
    with pytest.raises(ConfigError, match=r"'speed_presets.fast': must be in \(0, 1\], got 2.0"):
        ConsoleConfig.load(write(tmp_path, "[speed_presets]\nfast = 2.0\n"))
    with pytest.raises(ConfigError, match="'camera.render_size': 8 must be 0 .the renderer's default. or at least 16"):
        SimConfig.load(write(tmp_path, "[camera]\nrender_size = 8\n"))
    with pytest.raises(ConfigError, match="'camera.render_size': expected `int` >= 0"):
        SimConfig.load(write(tmp_path, "[camera]\nrender_size = -1\n"))
    with pytest.raises(ConfigError, match="'rod.steps': expected `int`, got `float`"):
        SimConfig.load(write(tmp_path, "[rod]\nsteps = 2.5\n"))
    with pytest.raises(ConfigError, match="'rod': expected a table, got `int`"):
        SimConfig.load(write(tmp_path, "rod = 3\n"))
    with pytest.raises(ConfigError, match=r"'rod.gravity': expected a list of length >= 3"):
        SimConfig.load(write(tmp_path, "[rod]\ngravity = [0.0, 1.0]\n"))
    with pytest.raises(ConfigError, match="'axes' must have one table for each of axial"):
        SimConfig.load(write(tmp_path, "[axes.extra]\nunit = 'mm'\n"))


def test_a_new_speed_preset_is_a_config_key_of_its_own(tmp_path):
    cfg = ConsoleConfig.load(write(tmp_path, "[speed_presets]\nturbo = 0.9\n"))
    assert cfg.speed_presets == {"fine": 0.1, "normal": 0.35, "fast": 1.0, "turbo": 0.9}


def test_cli_typo_prints_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["dmeo"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: bronchoconsole" in err and "invalid choice: 'dmeo'" in err


def test_cli_bad_endpoint_is_one_line(capsys):
    with pytest.raises(SystemExit):
        main(["connect", "192.168.1.2"])
    assert "endpoint '192.168.1.2' is not of the form tcp/HOST:PORT" in capsys.readouterr().err


def test_cli_bad_config_value_is_one_line(tmp_path, capsys):
    f = write(tmp_path, "[axes.axial]\nmax_speed = -1.0\n")
    assert main(["sim", "--config", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "bronchoconsole: config error: config key 'axes.axial.max_speed': expected `float` > 0.0"


def test_a_robot_file_describes_another_robot_and_only_that(tmp_path):
    thin = SimConfig.load(robot_file="resources/robots/thin-scope.toml")
    assert (thin.rod.diameter, thin.lumen.forceps_diameter, thin.camera.fov_deg) == (3.0, 1.0, 110.0)
    assert (thin.axes["bend"].min, thin.axes["bend"].max) == (-90.0, 90.0)
    assert thin.axes["axial"] == SimConfig.load().axes["axial"], "what it does not say stays the default"
    with pytest.raises(ConfigError, match="'watchdog_ms' does not describe the robot"):
        SimConfig.load(robot_file=write(tmp_path, "watchdog_ms = 500.0\n"))
    with pytest.raises(ConfigError, match="'rod.diamter'"):
        SimConfig.load(robot_file=write(tmp_path, "[rod]\ndiamter = 3.0\n"))


def test_cli_missing_robot_file_prints_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--robot", "no-such-robot.toml"])
    assert exc.value.code == 2 and "no-such-robot.toml" in capsys.readouterr().err


def test_cli_conformance_needs_an_endpoint_and_whole_trials(capsys):
    for argv in (["conformance"], ["conformance", "localhost:7447"], ["conformance", "tcp/127.0.0.1:7447", "--trials", "0"],
                 ["conformance", "tcp/127.0.0.1:7447", "--only", "estop,wachdog"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2, argv
    err = capsys.readouterr().err
    assert "'0' is not a whole number of at least 1" in err and "unknown group 'wachdog'" in err


def test_the_per_user_folders_follow_the_platform_and_the_overrides(monkeypatch, tmp_path):
    from console import logs

    for name in ("BRONCHOCONSOLE_LOG_DIR", "BRONCHOCONSOLE_DATA_DIR", "BRONCHOCONSOLE_CONFIG_DIR"):
        monkeypatch.delenv(name, raising=False)
    for name in ("XDG_STATE_HOME", "XDG_DATA_HOME", "XDG_CONFIG_HOME"):
        monkeypatch.setenv(name, str(tmp_path / name))
    # the documented places: the last parts of each path, per platform
    documented = {
        "win32": (("BronchoConsole", "Logs"), ("BronchoConsole", "Recordings"), ("Roaming", "BronchoConsole")),
        "darwin": (("Logs", "BronchoConsole"), ("Application Support", "BronchoConsole", "Recordings"),
                   ("Application Support", "BronchoConsole")),
    }.get(sys.platform)
    folders = (logs.user_log_dir(), logs.user_recordings_dir(), logs.user_config_dir())
    if documented is None:  # Linux and the other XDG systems: under the XDG folders set above
        assert folders == (tmp_path / "XDG_STATE_HOME" / "bronchoconsole" / "log",
                           tmp_path / "XDG_DATA_HOME" / "bronchoconsole" / "recordings",
                           tmp_path / "XDG_CONFIG_HOME" / "bronchoconsole")
    else:
        for folder, tail in zip(folders, documented):
            assert folder.parts[-len(tail):] == tail, folder
    monkeypatch.setenv("BRONCHOCONSOLE_DATA_DIR", str(tmp_path / "mine"))
    assert logs.user_recordings_dir() == tmp_path / "mine" / "recordings"
    assert logs.new_recording_path(0).parent == tmp_path / "mine" / "recordings"


@pytest.mark.parametrize("flag", ["--igtl", "--foxglove"])
def test_a_taken_port_is_a_one_line_error_before_anything_starts(flag):
    import socket
    import subprocess

    held = socket.create_server(("127.0.0.1", 0))
    port = held.getsockname()[1]
    try:
        done = subprocess.run([sys.executable, "-m", "console.cli", "demo", "--headless", flag, str(port)],
                              capture_output=True, text=True, timeout=60)
    finally:
        held.close()
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith(
        f"bronchoconsole: {flag} {port}: cannot listen on 127.0.0.1:{port}"), done.stderr
