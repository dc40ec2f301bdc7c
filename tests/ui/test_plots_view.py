"""The Plots page in the real window, fed by the real simulator's telemetry over zenoh."""

import time

import numpy as np
import pytest
from PySide6 import QtCore, QtGui, QtWidgets

from console import commands as c
from console.wire.protocol import ActionName
from ui.tour import Touch, pump, wait_until




def ready(model):
    assert wait_until(lambda: model.has_control, 10)
    model.submit(c.RequestAction(ActionName.ENABLE))
    assert wait_until(lambda: model.state == "READY", 5)
    model.submit(c.RequestAction(ActionName.HOME))
    assert wait_until(lambda: model.status.homed and model.state == "READY", 10)


def open_plots(win):
    Touch(win).tap(win.view_buttons["Plots"])
    assert win.left_views.currentWidget() is win.plots_view
    return win.plots_view


def test_curves_follow_the_real_telemetry_and_redraw_at_most_30_times_a_second(window):
    m = window.model
    view = window.plots_view
    ready(m)
    pump(300)
    assert view.redraws == 0, "a hidden page is not redrawn"
    # ... but it was painted once at the size it opens at (warm_up), so its first open costs no more than later ones
    assert view.size() == window.left_views.size() and not view.isVisible()
    view = open_plots(window)
    start = m.axes["axial"].measured
    m.submit(c.JogPress("axial", 1))
    frames, samples, t0 = view.redraws, m.telemetry_count, time.monotonic()
    pump(1000)  # may run a little longer on a busy machine: rates are per measured second
    seconds = time.monotonic() - t0
    frame_hz, telemetry_hz = (view.redraws - frames) / seconds, (m.telemetry_count - samples) / seconds
    assert telemetry_hz >= 200
    # at most the 30 Hz cap however fast telemetry comes; how many fewer is the machine's (a page takes at
    # most half the GUI thread: 1.9 redraws/s once in CI beside a CPU-bound test) and a figure of the bench
    assert frame_hz <= 31, f"{frame_hz:.1f} redraws/s at {telemetry_hz:.0f} Hz telemetry"
    assert view.redraws - frames >= 1, "the page stopped drawing"
    m.submit(c.JogRelease("axial", 1))
    assert wait_until(lambda: m.state == "READY", 5), (m.state, m.status.reason)
    pump(200)
    done = view.redraws
    assert wait_until(lambda: view.redraws >= done + 2, 5), "a frame drawn at rest"

    t, measured = view.curve_data("axial", "measured")
    _, commanded = view.curve_data("axial", "commanded")
    _, error = view.curve_data("axial", "error")
    history = m.history.window("axial", 30.0)
    assert len(history.stamp) == len(m.history), "< 30 s recorded: every sample is in the window"
    # The newest frame is behind the history by the polls since it was drawn: how many depends on the machine.
    drawn = len(t)
    assert 0 < drawn <= len(m.history)
    assert np.array_equal(measured, history.measured[:drawn]), "the curve is the real telemetry, sample by sample"
    assert t[-1] == 0.0 and -30.0 <= t[0] < -2.0 and np.all(np.diff(t) >= 0), "seconds before now, in order"
    assert measured[-1] == m.axes["axial"].measured > start + 2.0, "the measured curve rose with the jog"
    assert measured.max() > start + 2.0
    assert np.allclose(error, measured - commanded)
    # The simulator tracks the way the seed's robot does (axial error within ±0.06 mm there)
    assert np.abs(error).max() < 0.1, f"tracking error up to {np.abs(error).max():.3f} mm"
    assert view.titles["axial"][0].text.endswith("mm") and view.titles["rotation"][1].text.endswith("deg")


def wheel(view, plot, steps: int) -> None:
    vp = view.graphics.viewport()
    centre = view.graphics.mapFromScene(plot.getViewBox().sceneBoundingRect().center())
    event = QtGui.QWheelEvent(QtCore.QPointF(centre), QtCore.QPointF(vp.mapToGlobal(centre)), QtCore.QPoint(0, 0),
                              QtCore.QPoint(0, 120 * steps), QtCore.Qt.NoButton, QtCore.Qt.NoModifier,
                              QtCore.Qt.NoScrollPhase, False)
    QtWidgets.QApplication.sendEvent(vp, event)


def test_pause_freezes_the_curves_while_recording_goes_on_and_zoom_resets(window):
    m = window.model
    view = open_plots(window)
    assert wait_until(lambda: len(m.history) > 100 and view.redraws > 3, 10)
    Touch(window).tap(view.pause_button)
    assert view.paused and view.pause_button.text() == "Resume"
    frozen = [a.copy() for a in view.curve_data("rotation", "measured")]
    recorded, frames = m.history.count, view.redraws
    assert wait_until(lambda: m.history.count >= recorded + 100, 10), "telemetry keeps being recorded"
    assert view.redraws == frames
    now = view.curve_data("rotation", "measured")
    assert all(np.array_equal(a, b) for a, b in zip(frozen, now)), "the curves are frozen"

    plot = view.position_plots["axial"]
    full = plot.viewRange()[0]
    assert full == pytest.approx([-30.0, 0.0])
    wheel(view, plot, 3)  # zooming works on a paused page too
    zoomed = plot.viewRange()[0]
    assert zoomed[1] - zoomed[0] < 25.0, zoomed
    assert view.error_plots["jaw"].viewRange()[0] == pytest.approx(zoomed), "one time axis for all plots"
    Touch(window).tap(view.reset_button)
    assert plot.viewRange()[0] == pytest.approx([-30.0, 0.0])

    Touch(window).tap(view.pause_button)
    pump(200)
    assert not view.paused and view.redraws > frames
    assert len(view.curve_data("rotation", "measured")[0]) > len(frozen[0]), "resumed at the newest sample"

    Touch(window).tap(view.axis_buttons["bend"])
    assert view.shown_axes == ("bend",)
    assert view.graphics.ci.getItem(0, 0) is view.position_plots["bend"]
    assert view.graphics.ci.getItem(1, 0) is view.error_plots["bend"]
