"""The real window on the real simulator, driven by simulated touch (offscreen)."""

import json
import os
import re
import subprocess
import sys

from PySide6 import QtCore
from PySide6.QtTest import QTest

from console.wire.protocol import ActionName
from tests.helpers import FAST_DRIVES
from ui.tour import Touch, pump, wait_until




def wait(cond, timeout_ms=5000):
    # Not qtbot.waitUntil: QTest.qWait keeps the GIL, starving the link and heartbeat threads.
    assert wait_until(cond, timeout_ms / 1000), f"timed out after {timeout_ms} ms"


def ready(win):
    m = win.model
    wait(lambda: win.action_buttons[ActionName.ENABLE].isEnabled(), 10000)
    assert not win.jog_buttons[("axial", 1)].isEnabled(), "no jogging before enable and home"
    assert not win.action_buttons[ActionName.HOME].isEnabled(), "no homing before enable"
    touch = Touch(win)
    touch.tap(win.action_buttons[ActionName.ENABLE])
    wait(lambda: win.action_buttons[ActionName.HOME].isEnabled())
    assert m.state == "READY"
    assert not win.jog_buttons[("axial", 1)].isEnabled(), "no jogging before homing"
    touch.tap(win.action_buttons[ActionName.HOME])
    wait(lambda: m.status.homed and m.state == "READY", 10000)
    wait(lambda: win.jog_buttons[("axial", 1)].isEnabled())
    return touch


def settled(m):
    return m.state == "READY" and all(abs(a.velocity) < 1e-9 for a in m.axes.values())


def test_window_fits_1280_by_800(window):
    hint = window.minimumSizeHint()
    assert hint.width() <= 1280 and hint.height() <= 800, hint
    assert all(b.height() >= 56 for b in window.jog_buttons.values()), "touch targets >= 56 px"
    assert window.estop.isVisible() and window.estop.isEnabled()
    # the widest state and a long refusal do not widen the window either
    window.state_badge.setText("PROTECTIVE STOP")
    window.show_notice("refused: protective stop (no heartbeat from console-with-a-long-name for 101 ms): re-enable",
                       "warning")
    window.reason.setText("No heartbeat from console-with-a-long-name for 101 ms " * 3)
    hint = window.minimumSizeHint()
    assert hint.width() <= 1280 and hint.height() <= 800, hint


def test_touch_hold_jogs_and_release_stops(qtbot, window):
    m = window.model
    touch = ready(window)
    advance = window.jog_buttons[("axial", 1)]
    touch.press(advance)
    wait(lambda: m.axes["axial"].measured > 2.0)
    assert advance.property("held") is True
    touch.release(advance)
    wait(lambda: settled(m))
    at = m.axes["axial"].measured
    pump(300)
    assert m.axes["axial"].measured == at
    assert window.axis_rows["axial"].value.text() == f"{at:.2f}"


def test_two_fingers_jog_two_axes(qtbot, window):
    m = window.model
    touch = ready(window)
    rot, bend = window.jog_buttons[("rotation", -1)], window.jog_buttons[("bend", 1)]
    touch.press(rot, bend)
    wait(lambda: m.axes["rotation"].measured < -3.0 and m.axes["bend"].measured > 3.0)
    touch.release(rot, bend)
    wait(lambda: settled(m))


def test_estop_button_latches_and_reset_clears(qtbot, window):
    m = window.model
    touch = ready(window)
    touch.tap(window.estop)
    wait(lambda: window.state_badge.text() == "ESTOP")
    assert not any(b.isEnabled() for b in window.jog_buttons.values())
    assert window.action_buttons[ActionName.RESET].isEnabled()
    assert not window.action_buttons[ActionName.ENABLE].isEnabled()
    touch.tap(window.action_buttons[ActionName.RESET])
    wait(lambda: m.state == "DISABLED")
    wait(lambda: window.action_buttons[ActionName.ENABLE].isEnabled())


def test_second_finger_on_estop_stops_while_the_first_still_jogs(qtbot, window):
    m = window.model
    touch = ready(window)
    advance = window.jog_buttons[("axial", 1)]
    touch.press(advance)
    wait(lambda: m.state == "MOVING")
    touch.tap(window.estop)  # finger 2, finger 1 still down
    wait(lambda: m.state == "ESTOP", 1000)
    touch.release(advance)
    wait(lambda: window.estop.property("latched") is True)
    touch.tap(window.action_buttons[ActionName.RESET])
    wait(lambda: window.estop.property("latched") is False)
    assert not window.estop.is_held and window.estop.property("held") is False, "E-STOP shows released"


def test_keyboard_jog_for_desktop_use(qtbot, window):
    m = window.model
    ready(window)
    QTest.keyPress(window, QtCore.Qt.Key_Up)
    wait(lambda: m.axes["axial"].measured > 2.0)
    QTest.keyRelease(window, QtCore.Qt.Key_Up)
    wait(lambda: settled(m))
    QTest.keyPress(window, QtCore.Qt.Key_Escape)
    wait(lambda: m.state == "ESTOP")


def test_killed_robot_shows_disconnected_and_disables_jogging(qtbot, window, sim):
    touch = ready(window)
    advance = window.jog_buttons[("axial", 1)]
    touch.press(advance)
    sim.kill()
    wait(lambda: "DISCONNECTED" in window.link_label.text(), 500)
    assert not advance.isEnabled() and not advance.is_held
    assert window.state_badge.text() == "OFFLINE"
    touch.release(advance)


def test_headless_tour_passes(tmp_path):
    out = tmp_path / "tour"
    sim_config = tmp_path / "fast.toml"
    sim_config.write_text(FAST_DRIVES)
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    run = subprocess.run([sys.executable, "-m", "console.cli", "--log-level", "WARNING", "demo", "--headless",
                          "--sim-config", str(sim_config), "--out", str(out)],
                         env=env, capture_output=True, text=True, timeout=150)
    assert run.returncode == 0, run.stdout + run.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    assert report["passed"] and len(report["steps"]) == 23
    steps = {s["name"]: s for s in report["steps"]}
    for step in ("advance", "retract", "rotate_cw", "rotate_ccw", "bend_up", "bend_down", "forceps_deliver",
                 "forceps_withdraw", "jaw_open", "jaw_close", "two_axes", "estop", "reset",
                 "down_trachea", "enter_right_main", "segmental_bronchus"):
        assert step in steps
    assert all((out / s["screenshot"]).stat().st_size > 10_000 for s in report["steps"])
    # the drive ends stopped by a too-narrow airway inside a named segmental bronchus of the right lung
    assert re.search(r"stopped in RB\d+ \(generation 3, segmental\): RB\d+\w+ \([\d.]+ mm\) is narrower",
                     steps["segmental_bronchus"]["detail"]), steps["segmental_bronchus"]["detail"]
    # the camera saw different things on the way: the trachea with the carina ahead vs the segmental bronchus
    import cv2
    frames = [cv2.imread(str(out / steps[n]["screenshot"].replace(".png", "_camera.png")), cv2.IMREAD_GRAYSCALE)
              for n in ("down_trachea", "enter_right_main", "segmental_bronchus")]
    assert all(f is not None and f.std() > 20 for f in frames)
    assert min(float(abs(a.astype(int) - b.astype(int)).mean()) for a, b in zip(frames, frames[1:])) > 10


def test_record_button_records_and_stops(window, tmp_path):
    from console.recording.recorder import Contents, stream

    touch = Touch(window)
    m = window.model
    wait(lambda: m.connected, 10000)
    touch.tap(window.record_button)
    wait(lambda: m.recording)
    wait(lambda: m.recorder.bytes_written > 0 and window.record_button.text().startswith("● REC"))
    assert window.record_button.isChecked()
    hint = window.minimumSizeHint()
    assert hint.width() <= 1280 and hint.height() <= 800, hint
    window.grab().save(str(tmp_path / "recording.png"))
    touch.tap(window.record_button)
    wait(lambda: not m.recording and window.record_button.text() == "● Record")
    assert not window.record_button.isChecked()
    contents = Contents()
    events = [msg for msg in stream(m.recorder.path, contents)
              if contents.channels[msg.channel_id].topic == "/console/event"]
    assert not contents.truncated and b'"SetRecording"' in events[-2].data
