"""The Trials page in the real window on the real simulator, driven by simulated touch (offscreen)."""

import numpy as np
import pytest

from console.wire.protocol import ActionName
from ui.tour import Touch, wait_until


def wait(cond, timeout_s=10.0, what="condition"):
    assert wait_until(cond, timeout_s), f"timed out after {timeout_s} s waiting for {what}"


def open_trials(win) -> tuple[Touch, object]:
    touch = Touch(win)
    touch.tap(win.view_buttons["Trials"])
    assert win.left_views.currentWidget().widget() is win.trials_view and win.trials_view.isVisible()
    return touch, win.trials_view


def enable_and_home(win, touch):
    wait(lambda: win.action_buttons[ActionName.ENABLE].isEnabled(), 10, "Enable")
    touch.tap(win.action_buttons[ActionName.ENABLE])
    wait(lambda: win.action_buttons[ActionName.HOME].isEnabled(), 5, "Home")
    touch.tap(win.action_buttons[ActionName.HOME])
    wait(lambda: win.model.status.homed and win.model.state == "READY", 15, "homed")


def test_a_quick_trial_started_by_touch_shows_its_figures_and_plots_and_writes_its_report(window, tmp_path):
    m = window.model
    touch, view = open_trials(window)
    view.out_dir = lambda: tmp_path / "trial"
    wait(lambda: m.has_control, 10, "control")
    wait(lambda: "the robot must be READY (it is DISABLED)" in view.status.text(), 2, "why it cannot start")
    assert not view.start_button.isEnabled(), "no trial before enable and home"
    enable_and_home(window, touch)
    touch.tap(view.quick_button)
    touch.tap(view.choice_buttons["rotation"])
    assert "rotation 0 → 30 deg and back" in view.plan.text() and "moves by itself" in view.plan.text()
    wait(view.start_button.isEnabled, 2, "Start enabled")
    touch.tap(view.start_button)
    assert view.running() and view.stop_button.isEnabled() and not view.quick_button.isEnabled()
    wait(lambda: view.trial.finished, 40, "the trial")
    trial = view.trial
    assert trial.state == "done", trial.message
    wait(lambda: "Done" in view.status.text() and view.progress.value() == 1000, 2, "done shown")
    (run,) = trial.runs
    assert run.profile.axis == "rotation" and run.tracking.samples > 800
    assert f"{run.tracking.error_min:+.3f} … {run.tracking.error_max:+.3f} deg" in view.results.text()
    assert f"{run.tracking.delay_ms:.1f} ms" in view.results.text() and "-0.472 … 0.365 deg" in view.results.text()
    t, error = view.curve_data("rotation", "error")
    _, measured = view.curve_data("rotation", "measured")
    assert np.array_equal(measured, run.measured), "the plot is the run's telemetry, sample by sample"
    assert error.min() <= run.tracking.error_min and error.max() >= run.tracking.error_max  # dwell included
    assert t[-1] == pytest.approx(run.stamp[-1] - run.t0)
    wait(lambda: view.report_proc is None and view.files.text().startswith("Report:"), 90, "the report")
    out = tmp_path / "trial"
    for name in ("summary.md", "tracking-rotation.csv", "tracking-rotation-error.png", "tracking.mcap"):
        assert (out / name).stat().st_size > 0, name
    assert f"{run.tracking.error_min:+.3f}" in (out / "summary.md").read_text()


def test_stop_and_the_estop_end_a_running_trial(window, tmp_path):
    m = window.model
    touch, view = open_trials(window)
    view.out_dir = lambda: tmp_path / f"trial{len(list(tmp_path.iterdir()))}"
    wait(lambda: m.has_control, 10, "control")
    enable_and_home(window, touch)
    touch.tap(view.quick_button)
    touch.tap(view.start_button)
    wait(lambda: view.trial.phase == "running" and m.axes["rotation"].measured > 3.0, 10, "rotating")
    touch.tap(view.stop_button)
    assert view.trial.state == "stopped" and view.trial.message == "stopped by the operator"
    wait(lambda: m.state == "READY" and abs(m.axes["rotation"].velocity) < 1e-9, 3, "rotation stopped")
    assert "Stopped: stopped by the operator" in view.status.text() and view.report_proc is None

    wait(view.start_button.isEnabled, 2, "Start enabled again")
    touch.tap(view.start_button)
    wait(lambda: view.trial.phase == "running" and abs(m.axes["rotation"].velocity) > 5.0, 10, "rotating again")
    touch.tap(window.estop)
    wait(lambda: view.trial.finished, 2, "the trial to stop")
    assert view.trial.state == "stopped" and view.trial.message.startswith("robot ESTOP")
    wait(lambda: "Stopped: robot ESTOP" in view.status.text(), 1, "stop shown")
    assert not view.start_button.isEnabled() and not view.stop_button.isEnabled()
    assert m.state == "ESTOP"
