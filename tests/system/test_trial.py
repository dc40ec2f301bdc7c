"""The tracking trial through the whole stack: the console model, zenoh, the simulator as a real process."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from console import commands as c
from console.trial import TrackingTrial, drive, load_recording, report, trial_profiles
from console.wire import protocol as p
from tests.helpers import make_model, ready_model, wait_for

pytestmark = pytest.mark.system


def commanded_by_hand(sent, velocity, validity_s, p0, t):
    """The commanded position at each t, summed jog by jog (independent of commanded_knots)."""
    out = np.full(len(t), p0)
    for i, (s, v) in enumerate(zip(sent, velocity)):
        acts = min(validity_s, sent[i + 1] - s) if i + 1 < len(sent) else validity_s
        out += v * np.clip(t - s, 0.0, acts)
    return out


def test_a_quick_trial_reports_ranges_computed_from_its_data_and_its_recording_repeats_them(sim, tmp_path):
    m = ready_model(sim)
    try:
        trial = TrackingTrial(m, trial_profiles(quick=True), record_to=tmp_path / "trial.mcap")
        trial.start()
        drive(m, lambda: trial.finished, 60, "the trial", step=trial.step)
    finally:
        m.close()
    assert trial.state == "done", trial.message
    assert [r.profile.axis for r in trial.runs] == ["rotation", "axial"]
    for run in trial.runs:
        pr, tr = run.profile, run.tracking
        t = np.array(run.stamp)
        inside = (t >= run.t0) & (t <= run.t_end + trial.settle_s)
        error = np.array(run.measured)[inside] - commanded_by_hand(run.sent, run.velocity, trial.validity_s,
                                                                   run.p0, t[inside])
        assert tr.samples == inside.sum() > 200 * pr.duration_s, "200 Hz telemetry over the whole run"
        assert (tr.error_min, tr.error_max) == (pytest.approx(error.min(), abs=1e-9),
                                                pytest.approx(error.max(), abs=1e-9))
        assert tr.error_rms == pytest.approx(np.sqrt(np.mean(error**2)), abs=1e-9)
        # the whole stroke was travelled: to where the slave was told, and that is the profile's end, short by
        # at most 10 ms of travel (a jog that arrives after its predecessor expired holds the axis meanwhile:
        # 0.07 mm once in a CI run on this shared machine)
        assert max(run.measured) == pytest.approx(max(run.slave_commanded), abs=0.05)
        late = 0.010 * max(abs(v) for v in run.velocity)
        assert pr.end - late - 0.05 <= max(run.measured) <= pr.end + 0.05, "the whole stroke was travelled"
        # ... and back, to rest where the slave's jogs put it (on a busy machine a jog that arrives late
        # moves the end a little)
        assert run.velocity[-1] == 0.0 and abs(run.measured[-1] - run.slave_commanded[-1]) < 0.01, "at rest"
        assert run.measured[-1] == pytest.approx(pr.start, abs=0.01 * abs(pr.end - pr.start)), "back at the start"
        assert 0.0 <= run.link_delay_ms < tr.delay_ms
    rotation, axial = (r.tracking for r in trial.runs)
    # the simulator's defaults: lags of 20 ms (rotation) and 3 ms (axial) at 20 °/s and 15 mm/s,
    # near the seed's −0.472…0.365° and ±0.06 mm
    assert 15.0 < rotation.delay_ms < 30.0 and -0.6 < rotation.error_min < -0.3 < 0.3 < rotation.error_max < 0.6
    assert 2.0 < axial.delay_ms < 12.0 and -0.2 < axial.error_min < -0.03 < 0.03 < axial.error_max < 0.2
    again = load_recording(trial.recording)
    assert again.state == "done" and [r.profile for r in again.runs] == [r.profile for r in trial.runs]
    for run, recorded in zip(trial.runs, again.runs):
        assert recorded.sent == run.sent and recorded.velocity == run.velocity, "every jog is in the recording"
        assert recorded.tracking == pytest.approx(run.tracking), "the recording alone gives the same figures"
        assert recorded.link_delay_ms == pytest.approx(run.link_delay_ms)
    result = report(trial)
    tables = {t.name: t for t in result.tables}
    assert len(tables["tracking-rotation"].rows) == len(trial.runs[0].stamp)
    assert [row[0] for row in tables["tracking-summary"].rows] == ["rotation", "axial"]
    assert result.numbers["axial"]["error_max"] == pytest.approx(axial.error_max, abs=1e-6)


def test_the_trial_needs_a_homed_ready_robot_and_stops_when_its_host_stalls_or_at_an_estop(sim):
    m = make_model(sim)
    try:
        wait_for(m, lambda: m.has_control, 30, "control")  # generous: a busy machine
        trial = TrackingTrial(m, trial_profiles(quick=True))
        assert not trial.can_start() and "READY" in trial.can_start().reason
        with pytest.raises(RuntimeError, match="READY"):
            trial.start()
        m.submit(c.RequestAction(p.ActionName.ENABLE))
        wait_for(m, lambda: m.state == "READY", 5, "READY")
        assert trial.can_start().reason == "home the robot first"
        m.submit(c.RequestAction(p.ActionName.HOME))
        wait_for(m, lambda: m.status.homed and m.state == "READY", 10, "homed")
        assert trial.can_start()
        trial.start()
        drive(m, lambda: trial.phase == "running" and m.axes["rotation"].measured > 5.0, 10, "rotating",
              step=trial.step)
        time.sleep(0.2)  # the host holds up its loop beyond a jog's validity: the slave brakes on its own
        trial.step()
        assert trial.state == "stopped" and "sent no jog for" in trial.message and "void" in trial.message
        wait_for(m, lambda: m.state == "READY", 3, "the lapsed jog braked to a stop")

        trial = TrackingTrial(m, trial_profiles(quick=True))
        trial.start()
        drive(m, lambda: trial.phase == "running" and m.axes["rotation"].measured > 5.0, 10, "rotating again",
              step=trial.step)
        m.submit(c.RequestAction(p.ActionName.ESTOP))
        drive(m, lambda: trial.finished, 2, "the trial to stop", step=trial.step)
        assert trial.state == "stopped" and trial.message.startswith("robot ESTOP: e-stop by")
        wait_for(m, lambda: abs(m.axes["rotation"].velocity) < 1e-9, 3, "rotation stopped")
        assert not trial.runs[0].tracking, "no figures from a stopped run"
    finally:
        m.close()


def test_experiment_tracking_cli_runs_the_quick_trial_on_the_bundled_simulator(tmp_path):
    out = tmp_path / "trial"
    proc = subprocess.run([sys.executable, "-m", "console.cli", "--log-level", "WARNING", "experiment", "tracking",
                           "--quick", "--out", str(out)], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    numbers = json.loads(proc.stdout)
    assert numbers["state"] == "done"
    for axis in ("rotation", "axial"):
        assert numbers[axis]["error_min"] < 0 < numbers[axis]["error_max"] and numbers[axis]["delay_ms"] > 0
        for part in ("position", "error", "hysteresis"):
            assert (out / f"tracking-{axis}-{part}.png").stat().st_size > 10_000
        assert (out / f"tracking-{axis}.csv").is_file()
    assert numbers["recording"] == str(out / "tracking.mcap") and (out / "tracking.mcap").stat().st_size > 0
    assert "Radial rotation" in (out / "summary.md").read_text()
    # a colleague with the recording alone: the same figures, no robot
    again = tmp_path / "again"
    proc = subprocess.run([sys.executable, "-m", "console.cli", "experiment", "tracking", "--recording",
                           numbers["recording"], "--out", str(again)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    recorded = json.loads(proc.stdout)
    for axis in ("rotation", "axial"):
        for key in ("error_min", "error_max", "error_rms", "delay_ms"):
            assert recorded[axis][key] == pytest.approx(numbers[axis][key], abs=1e-6), (axis, key)
    assert (again / "tracking-axial-error.png").is_file()
    proc = subprocess.run([sys.executable, "-m", "console.cli", "experiment", "tracking", "--recording",
                           str(out / "summary.md"), "--out", str(again)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "bronchoconsole:" in proc.stderr and "Traceback" not in proc.stderr
