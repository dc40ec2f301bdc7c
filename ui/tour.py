"""Headless scenarios: drive the real window by simulated touch, screenshot each step, report JSON.

`bronchoconsole demo --headless --out DIR` runs the tour against the bundled simulator and exits
non-zero if any step fails. Every step acts only through the widgets, as an operator would.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from PySide6 import QtCore, QtWidgets
from PySide6.QtTest import QTest

from console.model import ConsoleModel
from console.nav.airway import Airway
from console.wire.protocol import ActionName

log = logging.getLogger(__name__)


class Touch:
    """Simulated fingers on one top-level window. Each finger down keeps its own touch id, and the
    fingers already down are reported (as moves) in every later event, as a touch screen does."""

    def __init__(self, window: QtWidgets.QWidget):
        self.window = window
        self.device = QTest.createTouchDevice()
        self._down: dict[int, QtWidgets.QWidget] = {}  # touch id -> widget under that finger

    def _point(self, widget: QtWidgets.QWidget) -> QtCore.QPoint:
        return widget.mapTo(self.window, widget.rect().center())

    def _commit(self, pressed=(), released=()) -> None:
        seq = QTest.touchEvent(self.window, self.device)
        for tid, w in self._down.items():
            if w in released:
                seq.release(tid, self._point(w), self.window)
            else:
                seq.move(tid, self._point(w), self.window)
        for w in pressed:
            tid = next(i for i in range(10) if i not in self._down)
            self._down[tid] = w
            seq.press(tid, self._point(w), self.window)
        seq.commit()
        for tid in [t for t, w in self._down.items() if w in released]:
            del self._down[tid]

    def press(self, *widgets: QtWidgets.QWidget) -> None:
        self._commit(pressed=widgets)

    def release(self, *widgets: QtWidgets.QWidget) -> None:
        self._commit(released=widgets)

    def hold(self, seconds: float, *widgets: QtWidgets.QWidget) -> None:
        self.press(*widgets)
        pump(int(seconds * 1000))
        self.release(*widgets)

    def tap(self, widget: QtWidgets.QWidget) -> None:
        self.press(widget)
        pump(40)
        self.release(widget)

    def tap_at(self, widget: QtWidgets.QWidget, pos: QtCore.QPoint) -> None:
        """A finger (while no other is down) on `pos` of `widget` and off again: a place on a map."""
        point = widget.mapTo(self.window, pos)
        QTest.touchEvent(self.window, self.device).press(0, point, self.window).commit()
        pump(40)
        QTest.touchEvent(self.window, self.device).release(0, point, self.window).commit()


def pump(ms: int) -> None:
    """Run the event loop for `ms`. Unlike QTest.qWait, QEventLoop.exec releases the GIL, so the
    link's threads are not held up (qWait here added ~10 ms to every telemetry delivery)."""
    loop = QtCore.QEventLoop()
    QtCore.QTimer.singleShot(ms, loop.quit)
    loop.exec()


def wait_until(cond: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        pump(10)
    return cond()


@dataclass
class StepResult:
    name: str
    passed: bool
    detail: str
    positions: dict[str, float] = field(default_factory=dict)
    state: str = ""
    screenshot: str = ""
    seconds: float = 0.0


class Tour:
    """Every control by touch, then (unless `drive_airways` is off: the "controls" scenario) a drive
    from the trachea into a segmental bronchus."""

    def __init__(self, window, model: ConsoleModel, out: Path, drive_airways: bool = True):
        self.window, self.model, self.out = window, model, out
        self.drive_airways = drive_airways
        self.touch = Touch(window)
        self.results: list[StepResult] = []
        self.shots: list[tuple[str, object]] = []

    def pos(self, axis: str) -> float:
        a = self.model.axes.get(axis)
        return a.measured if a else float("nan")

    def positions(self) -> dict[str, float]:
        return {n: round(a.measured, 4) for n, a in self.model.axes.items()}

    def settled(self) -> bool:
        return self.model.state == "READY" and all(abs(a.velocity) < 1e-6 for a in self.model.axes.values())

    def step(self, name: str, action: Callable[[], tuple[bool, str]], camera: bool = False) -> bool:
        """Run one step; screenshot the window after it (and, with `camera`, the camera view alone)."""
        t0 = time.monotonic()
        try:
            ok, detail = action()
        except Exception as exc:  # a scripted step that crashes is a failed step, with its reason
            log.exception("step %s crashed", name)
            ok, detail = False, f"{type(exc).__name__}: {exc}"
        pump(120)  # let the last telemetry reach the screen before the screenshot
        shot = f"{len(self.results) + 1:02d}_{name}.png"
        # Encoded after the tour: PNG encoding holds the GIL for 100-160 ms here, long enough to
        # starve the heartbeat thread into a protective stop on a busy machine. Copied from what was
        # painted last (3 ms), not painted anew: a window's grab() painted every pane again (14-27 ms
        # quiet) and, beside 2 CPU burners, once held the GUI thread past the stall limit.
        screen, window = self.window.screen(), self.window
        self.shots.append((shot, screen.grabWindow(window.winId())))
        if camera:
            cam = window.camera_view
            at = cam.mapTo(window, QtCore.QPoint(0, 0))
            self.shots.append((shot.replace(".png", "_camera.png"),
                               screen.grabWindow(window.winId(), at.x(), at.y(), cam.width(), cam.height())))
        result = StepResult(name, ok, detail, self.positions(), self.model.state, shot, round(time.monotonic() - t0, 3))
        self.results.append(result)
        log.info("tour step %-16s %s  %s", name, "PASS" if ok else "FAIL", detail)
        return ok

    # -- steps ---------------------------------------------------------------------------------------
    def tap_action(self, action: ActionName, until: Callable[[], bool], what: str) -> tuple[bool, str]:
        button = self.window.action_buttons[action]
        if not wait_until(button.isEnabled, 3.0):
            return False, f"{button.text()} button stayed disabled"
        self.touch.tap(button)
        ok = wait_until(until, 15.0)
        return ok, what if ok else f"{what} not reached (state {self.model.state})"

    def jog(self, axis: str, direction: int, seconds: float = 1.0) -> tuple[bool, str]:
        button = self.window.jog_buttons[(axis, direction)]
        if not button.isEnabled():
            return False, f"jog button {button.text()} disabled: {self.model.permission('jog').reason}"
        before = self.pos(axis)
        self.touch.hold(seconds, button)
        if not wait_until(self.settled, 3.0):
            return False, f"{axis} did not stop after release"
        moved = self.pos(axis) - before
        ok = moved * direction > 0.5
        unit = self.model.limits[axis].unit
        return ok, f"{axis} moved {moved:+.2f} {unit} in {seconds:.1f} s hold, stopped on release"

    def two_axes(self) -> tuple[bool, str]:
        a = self.window.jog_buttons[("axial", 1)]
        f = self.window.jog_buttons[("forceps", 1)]
        before = (self.pos("axial"), self.pos("forceps"))
        self.touch.hold(1.0, a, f)
        wait_until(self.settled, 3.0)
        da, df = self.pos("axial") - before[0], self.pos("forceps") - before[1]
        return da > 0.5 and df > 0.5, f"two fingers: axial {da:+.2f} mm and forceps {df:+.2f} mm together"

    def estop(self) -> tuple[bool, str]:
        advance = self.window.jog_buttons[("axial", 1)]
        self.touch.press(advance)
        pump(400)
        self.touch.tap(self.window.estop)
        latched = wait_until(lambda: self.model.state == "ESTOP", 2.0)
        self.touch.release(advance)
        if not latched:
            return False, f"state {self.model.state} after E-STOP"
        wait_until(lambda: all(abs(x.velocity) < 1e-6 for x in self.model.axes.values()), 3.0)
        before = self.pos("axial")
        refused = wait_until(lambda: not advance.isEnabled(), 1.0)  # the screen shows it at its next refresh
        self.touch.hold(0.5, advance)
        pump(200)
        still = abs(self.pos("axial") - before) < 1e-9
        return latched and refused and still, (
            f"E-STOP latched while advancing; jog disabled={refused}, no motion after={still}")

    # -- the drive into the airways (operator's eyes: the camera and the tip readout) ----------------
    def hold_until(self, axis: str, direction: int, done: Callable[[], bool], timeout_s: float) -> bool:
        """Hold a jog button until `done()` (the operator watching the screen), then let go."""
        button = self.window.jog_buttons[(axis, direction)]
        self.touch.press(button)
        try:
            return wait_until(done, timeout_s)
        finally:
            self.touch.release(button)
            wait_until(self.settled, 3.0)

    def tip(self):
        return self.model.tip

    def drive_down_trachea(self, airway: Airway) -> tuple[bool, str]:
        self.touch.tap(self.window.speed_buttons["fast"])
        short_of_carina = airway.branch("trachea").length - 25.0  # the carina in full view ahead
        ok = self.hold_until("axial", 1, lambda: self.tip() is not None and self.tip().position[2] >= short_of_carina,
                             20.0)
        t = self.tip()
        return ok and t.branch == "trachea", f"tip {t.position[2]:.0f} mm down the trachea, carina ahead"

    def aim_at(self, airway: Airway, name: str, bend_deg: float) -> tuple[bool, str]:
        """Roll the bending plane toward `name` and bend gently (rotation 0 bends toward +y, anterior,
        +90° toward the patient's left: the airway frame's convention)."""
        self.touch.tap(self.window.speed_buttons["normal"])  # fine enough to stop on the angle
        d = airway.branch(name).direction
        rotation = math.degrees(math.atan2(d[0], d[1]))
        direction = 1 if rotation > self.pos("rotation") else -1
        ok = self.hold_until("rotation", direction,
                             lambda: (self.pos("rotation") - rotation) * direction >= -1.0, 10.0)
        ok &= self.hold_until("bend", 1, lambda: self.pos("bend") >= bend_deg, 5.0)
        return ok, f"rotation {self.pos('rotation'):+.0f}° (toward {name} at {rotation:+.0f}°), bend {self.pos('bend'):+.0f}°"

    def enter(self, name: str) -> tuple[bool, str]:
        self.touch.tap(self.window.speed_buttons["fast"])
        ok = self.hold_until("axial", 1, lambda: self.tip().branch == name, 15.0)
        return ok, f"tip in {self.tip().branch}, {self.tip().force:.3f} N on the wall"

    def straighten(self) -> tuple[bool, str]:
        self.touch.tap(self.window.speed_buttons["normal"])
        ok = self.hold_until("bend", -1, lambda: self.pos("bend") <= 0.5, 10.0)
        return ok, f"bend {self.pos('bend'):+.1f}°: the insertion tube follows the lumen"

    def advance_to_stop(self, airway: Airway) -> tuple[bool, str]:
        """On until an airway narrower than the scope stops it: a segmental bronchus, as in the seed."""
        self.touch.tap(self.window.speed_buttons["fast"])
        ok = self.hold_until("axial", 1, lambda: self.tip().advance_limit > 0, 30.0)
        t = self.tip()
        b = airway.branch(t.branch)
        named = b.kind == "segmental" or b.generation >= 3
        return ok and named, f"stopped in {b.name} (generation {b.generation}, {b.kind}): {t.reason}"

    def airway_drive(self) -> None:
        airway = self.model.airway
        self.step("down_trachea", lambda: self.drive_down_trachea(airway), camera=True)
        self.step("aim_right_main", lambda: self.aim_at(airway, "RMB", 12.0))
        self.step("enter_right_main", lambda: self.enter("RMB"), camera=True)
        self.step("straighten", self.straighten)
        self.step("segmental_bronchus", lambda: self.advance_to_stop(airway), camera=True)
        self.step("disable", lambda: self.tap_action(ActionName.DISABLE, lambda: self.model.state == "DISABLED",
                                                     "DISABLED at the end of the drive"))

    def report(self) -> dict:
        """What the scenario adds to report.json beside its steps."""
        return {}

    def run(self) -> bool:
        self.step("connect", lambda: (wait_until(lambda: self.model.has_control, 15.0),
                                      f"connected to {self.model.cfg.connect}, holder {self.model.holder}"))
        self.step("enable", lambda: self.tap_action(ActionName.ENABLE, lambda: self.model.state == "READY", "READY"))
        self.step("home", lambda: self.tap_action(
            ActionName.HOME, lambda: self.model.status.homed and self.settled(), "homed, READY"))
        for name, axis, direction in (
            ("advance", "axial", 1), ("retract", "axial", -1), ("rotate_cw", "rotation", 1),
            ("rotate_ccw", "rotation", -1), ("bend_up", "bend", 1), ("bend_down", "bend", -1),
            ("forceps_deliver", "forceps", 1), ("forceps_withdraw", "forceps", -1),
            ("jaw_open", "jaw", 1), ("jaw_close", "jaw", -1),
        ):
            self.step(name, lambda a=axis, d=direction: self.jog(a, d))
        self.step("two_axes", self.two_axes)
        self.step("estop", self.estop)
        self.step("reset", lambda: self.tap_action(ActionName.RESET, lambda: self.model.state == "DISABLED",
                                                   "reset to DISABLED"))
        self.step("re_enable", lambda: self.tap_action(ActionName.ENABLE, lambda: self.model.state == "READY",
                                                       "READY again after reset"))
        if self.drive_airways:
            self.airway_drive()
        return all(r.passed for r in self.results)


def run_scenario(name: str, window, model: ConsoleModel, out: Path | None) -> int:
    out = Path(out or "tour-out")
    out.mkdir(parents=True, exist_ok=True)
    pump(200)
    if name == "navigate":
        from ui.navigate import Navigate

        tour = Navigate(window, model, out)
    else:
        tour = Tour(window, model, out, drive_airways=name != "controls")
    passed = tour.run()
    round_trip = model.round_trip_ms  # the tour's: the saves below hold the GUI thread, and the echoes with it
    for shot, pixmap in tour.shots:
        pixmap.save(str(out / shot))
        pump(1)  # each save takes tens of ms: keep the heartbeat going between them
    report = {
        "scenario": name, "passed": passed, "robot": model.cfg.robot_id, "endpoint": model.cfg.connect,
        "round_trip_ms_median": round_trip,
        "steps": [asdict(r) for r in tour.results],
        **tour.report(),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    failed = [r.name for r in tour.results if not r.passed]
    print(f"headless {name}: {len(tour.results) - len(failed)}/{len(tour.results)} steps passed"
          + (f"; failed: {', '.join(failed)}" if failed else "") + f"; report {out / 'report.json'}")
    window.close()
    return 0 if passed else 1
