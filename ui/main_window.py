"""The console's main window: status strip, axis readouts, robot controls and the jog pad.

A view only: it shows the ConsoleModel and turns touches, clicks and keys into commands.
Whether a button is enabled is the model's `permission()`; the slave has the final word.
"""

from __future__ import annotations

from dataclasses import dataclass

from PySide6 import QtCore, QtGui, QtWidgets

from console import commands as c
from console.model import ConsoleModel
from console.wire.protocol import AXES, ActionName
from ui.camera_view import CameraView
from ui.nav_panel import NavigationControls, NavPanel
from ui.plots_view import PlotsView
from ui.trials_view import TrialsView
from ui.widgets import ForceBar, HoldButton, StrokeBar, restyle, set_tooltip


@dataclass(frozen=True)
class JogSpec:
    axis: str
    direction: int
    label: str
    key: QtCore.Qt.Key


# The jog pad, row by row: (minus button, plus button). Keys are for desktop use.
JOG_ROWS: tuple[tuple[JogSpec, JogSpec], ...] = (
    (JogSpec("axial", -1, "◀  Retract", QtCore.Qt.Key_Down), JogSpec("axial", 1, "Advance  ▶", QtCore.Qt.Key_Up)),
    (JogSpec("rotation", -1, "↺  Rotate CCW", QtCore.Qt.Key_Left), JogSpec("rotation", 1, "Rotate CW  ↻", QtCore.Qt.Key_Right)),
    (JogSpec("bend", -1, "▼  Bend down", QtCore.Qt.Key_S), JogSpec("bend", 1, "Bend up  ▲", QtCore.Qt.Key_W)),
    (JogSpec("forceps", -1, "◀  Withdraw", QtCore.Qt.Key_A), JogSpec("forceps", 1, "Deliver  ▶", QtCore.Qt.Key_D)),
    (JogSpec("jaw", -1, "▶◀  Close jaw", QtCore.Qt.Key_C), JogSpec("jaw", 1, "Open jaw  ◀▶", QtCore.Qt.Key_O)),
)
AXIS_TITLES = {
    "axial": "Scope advance", "rotation": "Scope rotation", "bend": "Scope bending",
    "forceps": "Forceps delivery", "jaw": "Forceps jaw",
}
ACTION_KEYS = {QtCore.Qt.Key_E: ActionName.ENABLE, QtCore.Qt.Key_H: ActionName.HOME, QtCore.Qt.Key_R: ActionName.RESET}
ESTOP_KEYS = (QtCore.Qt.Key_Escape, QtCore.Qt.Key_Space)

_STATE_LEVEL = {
    "READY": "ok", "MOVING": "busy", "HOMING": "busy", "DISABLED": "off",
    "PROTECTIVE_STOP": "warn", "FAULT": "danger", "ESTOP": "danger", "OFFLINE": "danger",
}


def _panel(title: str) -> tuple[QtWidgets.QFrame, QtWidgets.QVBoxLayout]:
    frame = QtWidgets.QFrame(objectName="panel")
    box = QtWidgets.QVBoxLayout(frame)
    box.setContentsMargins(14, 10, 14, 14)
    box.setSpacing(8)
    box.addWidget(QtWidgets.QLabel(title, objectName="panelTitle"))
    return frame, box


class _Readout:
    """Three grid rows: title, flag, big value and unit; a full-width bar; a line of detail."""

    def __init__(self, grid: QtWidgets.QGridLayout, row: int, title: str, unit: str, bar: QtWidgets.QWidget):
        self.title = QtWidgets.QLabel(title, objectName="axisName")
        self.value = QtWidgets.QLabel("—", objectName="axisValue")
        self.value.setAlignment(QtCore.Qt.AlignRight | QtCore.Qt.AlignVCenter)
        self.unit = QtWidgets.QLabel(unit, objectName="axisUnit")
        self.unit.setMinimumWidth(34)
        self.bar = bar
        self.detail = QtWidgets.QLabel("", objectName="axisDetail")
        self.flag = QtWidgets.QLabel("", objectName="axisFlag")
        self.flag.setAlignment(QtCore.Qt.AlignCenter)
        self.flag.setMinimumWidth(64)
        grid.addWidget(self.title, row, 0, QtCore.Qt.AlignBottom)
        grid.addWidget(self.flag, row, 1, QtCore.Qt.AlignBottom)
        grid.addWidget(self.value, row, 2)
        grid.addWidget(self.unit, row, 3)
        grid.addWidget(self.bar, row + 1, 0, 1, 4)
        grid.addWidget(self.detail, row + 2, 0, 1, 4)


class AxisRow(_Readout):
    """One axis's readout: measured value and unit, a stroke bar, the commanded position and range."""

    def __init__(self, axis: str, grid: QtWidgets.QGridLayout, row: int):
        super().__init__(grid, row, AXIS_TITLES[axis], "", StrokeBar())
        self.axis = axis

    def show(self, model: ConsoleModel) -> None:
        info = model.limits.get(self.axis)
        state = model.axes.get(self.axis) if model.connected else None
        if info is not None:
            self.unit.setText(info.unit)
            self.bar.set_range(info.min, info.max)
        if state is None or info is None:
            self.value.setText("—")
            self.detail.setText("no telemetry")
            self.bar.set_values(None, None, False)
            self.flag.setText("")
            return
        self.value.setText(f"{state.measured:.2f}")
        extra = f"    passive coil {model.joints.coil_turns:.2f} turns" if self.axis == "forceps" else ""
        self.detail.setText(f"commanded {state.commanded:.2f}    stroke {info.min:g} … {info.max:g} {info.unit}{extra}")
        at_limit = state.at_min or state.at_max
        self.bar.set_values(state.measured, state.commanded, at_limit)
        self.flag.setText("◀ MIN" if state.at_min else "MAX ▶" if state.at_max else "")
        restyle(self.flag, active=at_limit)


class TipRow(_Readout):
    """The slave's rod model: the most loaded wall contact's force against the warning and limit, how many
    contacts the wall makes, the deflection they cause, and the tip position."""

    def __init__(self, grid: QtWidgets.QGridLayout, row: int):
        super().__init__(grid, row, "Tip contact force", "N", ForceBar())

    def show(self, model: ConsoleModel) -> None:
        tip, robot = model.tip, model.robot
        if tip is None or robot is None or not model.connected:
            self.value.setText("—")
            self.detail.setText("no tip model from the robot")
            self.bar.set_force(None, None, None, "ok")
            self.flag.setText("")
            return
        level = model.force_level
        self.value.setText(f"{tip.force:.3f}")
        x, y, z = tip.position
        where = f"in {tip.branch}    " if tip.branch else ""
        n = len(tip.contacts)
        wall = f"{n} wall contact{'' if n == 1 else 's'}    " if n else ""
        self.detail.setText(f"{where}{wall}deflection {tip.deflection:.2f} mm    tip ({x:.1f}, {y:.1f}, {z:.1f}) mm    "
                            f"warn {robot.force_warning:g} / limit {robot.force_limit:g} N")
        self.bar.set_force(tip.force, robot.force_warning, robot.force_limit, level)
        self.flag.setText({"ok": "", "warning": "WARNING", "limit": "LIMIT"}[level])
        restyle(self.flag, active=level != "ok", level={"ok": "", "warning": "warn", "limit": "danger"}[level])


class MainWindow(QtWidgets.QMainWindow):
    def __init__(self, model: ConsoleModel, view_hz: float = 30.0, replay=None):
        """`replay`: the ReplayLink when the console replays a recording (a transport bar takes the
        ROBOT panel's place)."""
        super().__init__()
        self.model = model
        self.replay = replay
        self.setWindowTitle(f"BronchoConsole — robot {model.cfg.robot_id}" if replay is None else
                            f"BronchoConsole — REPLAY {replay.recording.path.name} (robot {model.cfg.robot_id})")
        central = QtWidgets.QWidget(objectName="central")
        self.setCentralWidget(central)
        root = QtWidgets.QVBoxLayout(central)
        root.setContentsMargins(0, 0, 0, 12)
        root.setSpacing(12)
        root.addWidget(self._build_status_strip())
        body = QtWidgets.QHBoxLayout()
        body.setContentsMargins(12, 0, 12, 0)
        body.setSpacing(12)
        left = QtWidgets.QVBoxLayout()
        left.setSpacing(12)
        left.addLayout(self._build_view_switch())
        self.left_views = QtWidgets.QStackedWidget()
        self.camera_view = CameraView(model)
        self.nav_panel = NavPanel(model)
        self.scope_page = QtWidgets.QWidget()  # the camera and the navigation map side by side: the main view
        row = QtWidgets.QHBoxLayout(self.scope_page)
        row.setContentsMargins(0, 0, 0, 0)
        row.setSpacing(8)
        row.addWidget(self.camera_view, 5)
        row.addWidget(self.nav_panel, 4)
        self.left_views.addWidget(self.scope_page)
        axes = QtWidgets.QScrollArea(widgetResizable=True, frameShape=QtWidgets.QFrame.NoFrame)
        axes.setWidget(self._build_axes())  # scrolls only on screens smaller than the Surface Pro's
        self.left_views.addWidget(axes)
        self.plots_view = PlotsView(model)  # redraws itself on its own timer while shown
        self.left_views.addWidget(self.plots_view)
        self.trials_view = TrialsView(model)  # the seed's tracking trial: steps itself while it runs
        trials = QtWidgets.QScrollArea(widgetResizable=True, frameShape=QtWidgets.QFrame.NoFrame)
        trials.setWidget(self.trials_view)  # scrolls only on screens smaller than the Surface Pro's
        self.left_views.addWidget(trials)
        left.addWidget(self.left_views, 1)
        self.robot_panel = self._build_robot_controls()
        left.addWidget(self.robot_panel)
        if replay is not None:
            from ui.replay_bar import TransportBar

            self.robot_panel.hide()
            self.transport = TransportBar(replay, view_hz)
            left.addWidget(self.transport)
        body.addLayout(left, 14)
        body.addWidget(self._build_jog_pad(), 6)
        root.addLayout(body, 1)

        # Once the window has kept a size for a moment, the hidden Plots page paints itself at it (warm_up).
        self._warm_plots = QtCore.QTimer(self, singleShot=True, interval=200)
        self._warm_plots.timeout.connect(lambda: self.plots_view.warm_up(self.left_views.size()))
        self._notice_timer = QtCore.QTimer(self, singleShot=True, interval=5000)
        self._notice_timer.timeout.connect(lambda: self.notice.setText(""))
        # The model may change at every poll; the view redraws on its own timer when it did.
        self._dirty = True
        model.changed.connect(self._mark_dirty)
        model.notice.connect(self.show_notice)
        self._view_timer = QtCore.QTimer(self, interval=int(1000 / view_hz))
        self._view_timer.timeout.connect(self._refresh_if_dirty)
        self._view_timer.start()
        QtWidgets.QApplication.instance().installEventFilter(self)
        self.refresh()

    # -- construction ----------------------------------------------------------------------------
    def _build_status_strip(self) -> QtWidgets.QFrame:
        strip = QtWidgets.QFrame(objectName="statusStrip")
        outer = QtWidgets.QVBoxLayout(strip)
        outer.setContentsMargins(12, 6, 12, 4)
        outer.setSpacing(4)
        row = QtWidgets.QHBoxLayout()
        row.setSpacing(10)
        self.link_label = QtWidgets.QLabel("", objectName="statusValue")
        # How the link is protected (model.link_security): a red badge for plain tcp beyond loopback.
        self.insecure_badge = QtWidgets.QLabel("INSECURE LINK", objectName="stateBadge")
        restyle(self.insecure_badge, level="danger")
        self.insecure_badge.hide()
        self.security_label = QtWidgets.QLabel("", objectName="statusValue")
        self.state_badge = QtWidgets.QLabel("OFFLINE", objectName="stateBadge")
        self.control_label = QtWidgets.QLabel("", objectName="statusValue")
        self.latency_label = QtWidgets.QLabel("", objectName="statusValue")
        # A HoldButton takes its own touch events, so a second finger stops the robot even while
        # the first is still holding a jog (a plain button only sees the first finger's synthesized
        # mouse press). It acts on touch-down.
        self.estop = HoldButton("E-STOP")
        self.estop.setObjectName("estop")
        self.estop.held.connect(lambda: self.model.submit(c.RequestAction(ActionName.ESTOP)))
        row.addWidget(self.link_label, 0, QtCore.Qt.AlignVCenter)
        row.addWidget(self.insecure_badge, 0, QtCore.Qt.AlignVCenter)
        row.addWidget(self.security_label, 0, QtCore.Qt.AlignVCenter)
        row.addWidget(self.state_badge, 0, QtCore.Qt.AlignVCenter)
        row.addStretch(1)
        row.addWidget(self.control_label, 0, QtCore.Qt.AlignVCenter)
        row.addWidget(self.latency_label, 0, QtCore.Qt.AlignVCenter)
        row.addWidget(self.estop)
        outer.addLayout(row)
        # Second line: why the robot is in its state, and the latest notice (refusals, errors).
        messages = QtWidgets.QHBoxLayout()
        self.reason = QtWidgets.QLabel("", objectName="reason")
        self.notice = QtWidgets.QLabel("", objectName="notice")
        for label in (self.reason, self.notice):  # long texts are cut, they never widen the window
            label.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Preferred)
        self.notice.setAlignment(QtCore.Qt.AlignRight | QtCore.Qt.AlignVCenter)
        for label in (self.reason, self.notice):  # long texts must not widen the window
            label.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Preferred)
        messages.addWidget(self.reason, 1)
        messages.addWidget(self.notice, 1)
        outer.addLayout(messages)
        return strip

    def _build_view_switch(self) -> QtWidgets.QHBoxLayout:
        """Camera, axes, telemetry plots or trials in the left pane (the camera by default)."""
        row = QtWidgets.QHBoxLayout()
        group = QtWidgets.QButtonGroup(self)
        self.view_buttons = {}
        for i, name in enumerate(("Camera", "Axes", "Plots", "Trials")):
            b = QtWidgets.QPushButton(name, objectName="view", checkable=True)
            b.setChecked(i == 0)
            b.setFocusPolicy(QtCore.Qt.NoFocus)
            group.addButton(b, i)
            row.addWidget(b)
            self.view_buttons[name] = b
        group.idClicked.connect(lambda i: self.left_views.setCurrentIndex(i))
        row.addStretch(1)
        row.addWidget(self._build_record_button())
        return row

    def _build_record_button(self) -> QtWidgets.QPushButton:
        """Record the session: "● REC 00:12  1.2 MB" while it runs, the dropped count if the disk lags;
        "● SAVING…" (disabled) after a stop until the file is complete."""
        self.record_button = QtWidgets.QPushButton("● Record", objectName="record", checkable=True)
        self.record_button.setFocusPolicy(QtCore.Qt.NoFocus)
        self.record_button.clicked.connect(lambda on: self.model.submit(c.SetRecording(on)))
        return self.record_button

    def _build_axes(self) -> QtWidgets.QFrame:
        frame, box = _panel("AXES")
        grid = QtWidgets.QGridLayout()
        grid.setHorizontalSpacing(10)
        grid.setVerticalSpacing(2)
        grid.setColumnStretch(0, 1)
        self.axis_rows = {}
        for i, axis in enumerate(AXES):
            self.axis_rows[axis] = AxisRow(axis, grid, 4 * i)
            grid.setRowMinimumHeight(4 * i + 3, 3)  # gap between axes
        self.tip_row = TipRow(grid, 4 * len(AXES))
        box.addLayout(grid)
        box.addStretch(1)
        return frame

    def _build_robot_controls(self) -> QtWidgets.QFrame:
        frame, box = _panel("ROBOT")
        row = QtWidgets.QHBoxLayout()
        self.action_buttons: dict[ActionName, QtWidgets.QPushButton] = {}
        for action, text in ((ActionName.TAKE_CONTROL, "Take control"), (ActionName.ENABLE, "Enable"),
                             (ActionName.DISABLE, "Disable"), (ActionName.HOME, "Home"), (ActionName.RESET, "Reset")):
            b = QtWidgets.QPushButton(text)
            b.setFocusPolicy(QtCore.Qt.NoFocus)
            b.clicked.connect(lambda _=False, a=action: self._on_action(a))
            self.action_buttons[action] = b
            row.addWidget(b)
        box.addLayout(row)
        return frame

    def _build_jog_pad(self) -> QtWidgets.QFrame:
        frame = QtWidgets.QFrame(objectName="panel")
        box = QtWidgets.QVBoxLayout(frame)
        box.setContentsMargins(14, 10, 14, 14)
        box.setSpacing(8)
        grid = QtWidgets.QGridLayout()
        grid.setSpacing(8)
        self.jog_buttons: dict[tuple[str, int], HoldButton] = {}
        self._jog_keys: dict[int, HoldButton] = {}
        r = 0
        for i, pair in enumerate(JOG_ROWS):
            if i in (0, 3):
                grid.addWidget(QtWidgets.QLabel("BRONCHOSCOPE — press and hold" if i == 0 else "BIOPSY FORCEPS",
                                                objectName="panelTitle"), r, 0, 1, 2)
                r += 1
            for col, spec in enumerate(pair):
                b = HoldButton(spec.label)
                b.setObjectName("jog")
                b.setProperty("key_hint", f"key: {QtGui.QKeySequence(spec.key).toString()}")
                b.held.connect(lambda s=spec: self.model.submit(c.JogPress(s.axis, s.direction)))
                b.released.connect(lambda s=spec: self.model.submit(c.JogRelease(s.axis, s.direction)))
                self.jog_buttons[(spec.axis, spec.direction)] = b
                self._jog_keys[int(spec.key)] = b
                grid.addWidget(b, r, col)
            r += 1
        box.addLayout(grid)
        box.addStretch(1)
        self.navigation_controls = NavigationControls(self.model)
        box.addWidget(self.navigation_controls)
        box.addStretch(1)

        box.addWidget(QtWidgets.QLabel("SPEED", objectName="panelTitle"))
        speeds = QtWidgets.QHBoxLayout()
        self.speed_group = QtWidgets.QButtonGroup(frame)
        self.speed_buttons: dict[str, QtWidgets.QPushButton] = {}
        for name in self.model.cfg.speed_presets:
            b = QtWidgets.QPushButton(name.capitalize(), objectName="speed", checkable=True)
            b.setFocusPolicy(QtCore.Qt.NoFocus)
            b.clicked.connect(lambda _=False, n=name: self.model.submit(c.SetSpeed(n)))
            self.speed_group.addButton(b)
            self.speed_buttons[name] = b
            speeds.addWidget(b)
        self.step_button = QtWidgets.QPushButton("Step mode", objectName="speed", checkable=True)
        self.step_button.setFocusPolicy(QtCore.Qt.NoFocus)
        self.step_button.toggled.connect(lambda on: self.model.submit(c.SetStepMode(on)))
        speeds.addSpacing(8)
        speeds.addWidget(self.step_button)
        box.addLayout(speeds)
        return frame

    # -- model -> view ------------------------------------------------------------------------
    def _mark_dirty(self) -> None:
        self._dirty = True

    def _refresh_if_dirty(self) -> None:
        if self._dirty:
            self._dirty = False
            self.refresh()
        self._show_recording()  # its clock and size move every tick
        self.navigation_controls.refresh()
        if self.left_views.currentWidget() is self.scope_page:
            self.camera_view.refresh()  # every view tick: frames and their age arrive without model changes
            self.nav_panel.refresh()

    def refresh(self) -> None:
        m = self.model
        state = m.state
        if self.replay is not None:
            self.link_label.setText(f"▶ REPLAY {m.cfg.robot_id}" if m.connected else
                                    f"▶ REPLAY {m.cfg.robot_id} (no telemetry here)")
            restyle(self.link_label, level="warn")
        elif m.connected:
            self.link_label.setText(f"● {m.cfg.robot_id} connected")
            restyle(self.link_label, level="ok")
        else:
            why = "robot not seen" if not m.slave_alive else "no telemetry"
            self.link_label.setText(f"○ {m.cfg.robot_id} DISCONNECTED ({why})")
            restyle(self.link_label, level="danger")
        security = m.link_security
        self.insecure_badge.setVisible(security == "insecure")
        set_tooltip(self.insecure_badge, f"{m.cfg.connect} is plain tcp beyond this machine: neither side is "
                    "authenticated, so anyone on that network can command the robot. Pair them "
                    "(bronchoconsole pair) and connect over tls/." if security == "insecure" else "")
        self.security_label.setText(f"mTLS as {m.master_id}" if security == "tls" else "")
        self.security_label.setVisible(security == "tls")
        restyle(self.security_label, level="ok")
        self.state_badge.setText(state.replace("_", " "))
        restyle(self.state_badge, level=_STATE_LEVEL.get(state, "off"))
        self.reason.setText(m.status.reason.capitalize() if (m.status and m.connected)
                            else "No telemetry at this moment of the recording" if self.replay is not None
                            else f"Connecting to {m.cfg.connect}…")
        if m.has_control:
            self.control_label.setText("Control: you")
            restyle(self.control_label, level="ok")
        elif m.holder:
            self.control_label.setText(f"Observer — {m.holder} has control")
            restyle(self.control_label, level="warn")
        else:
            self.control_label.setText("Control: free")
            restyle(self.control_label, level="warn")
        rtt = m.round_trip_ms
        self.latency_label.setText("Round trip —" if rtt is None or not m.connected else f"Round trip {rtt:.1f} ms")
        restyle(self.estop, latched=(state == "ESTOP"))
        if m.link.read_only:  # a replay: there is no robot to stop
            self.estop.setEnabled(False)
            set_tooltip(self.estop, m.link.read_only)

        for row in self.axis_rows.values():
            row.show(m)
        self.tip_row.show(m)
        jog = m.permission("jog")
        held = m.held()
        for key, b in self.jog_buttons.items():
            b.setEnabled(bool(jog))
            set_tooltip(b, b.property("key_hint") + ("" if jog else f" — {jog.reason}"))
            if b.is_held and key not in held and not m.step_mode:
                b.let_go()
        for action, b in self.action_buttons.items():
            perm = m.permission(action.value)
            b.setEnabled(bool(perm))
            set_tooltip(b, "" if perm else perm.reason)
        self.action_buttons[ActionName.TAKE_CONTROL].setText(
            "Release control" if m.has_control else "Take control")
        self.action_buttons[ActionName.TAKE_CONTROL].setEnabled(m.connected and not m.link.read_only)
        self.speed_buttons[m.speed_preset].setChecked(True)

    def _show_recording(self) -> None:
        rec, b = self.model.recorder, self.record_button
        level, tip = "", "Record the session to MCAP (opens in Foxglove)"
        if self.model.recording:
            minutes, seconds = divmod(int(rec.elapsed_s), 60)
            text = f"● REC {minutes:02d}:{seconds:02d}  {rec.bytes_written / 1e6:.1f} MB"
            tip = f"Recording to {rec.path}"
            if rec.dropped:  # the disk is not keeping up: recording data goes, control does not wait
                text += f"  {rec.dropped} dropped"
                level = "warn"
        elif self.model.saving:  # disabled until the writer has finished the file
            text, tip = "● SAVING…", f"Saving {rec.path} (the rest of the queue, the index)"
        elif rec is not None and rec.state == "error":
            text, level, tip = "● REC FAILED", "danger", f"{rec.message} ({rec.path})"
        else:
            text = "● Record"
            if rec is not None and rec.state == "stopped":
                tip += f" — last: {rec.path} ({rec.written} messages)"
        if b.text() != text:
            b.setText(text)
        record = self.model.permission("record")
        b.setEnabled(bool(record))
        set_tooltip(b, tip if record or self.model.saving else f"record: {record.reason}")
        if b.isChecked() != self.model.recording:
            b.setChecked(self.model.recording)
        restyle(b, level=level)

    def show_notice(self, text: str, level: str) -> None:
        self.notice.setText(text)
        restyle(self.notice, level="danger" if level == "error" else "warn")
        self._notice_timer.start()

    def _on_action(self, action: ActionName) -> None:
        if action is ActionName.TAKE_CONTROL and self.model.has_control:
            action = ActionName.RELEASE_CONTROL
        self.model.submit(c.RequestAction(action))

    # -- keys and focus ----------------------------------------------------------------------------
    def eventFilter(self, obj: QtCore.QObject, e: QtCore.QEvent) -> bool:
        t = e.type()
        if t in (QtCore.QEvent.KeyPress, QtCore.QEvent.KeyRelease) and not e.isAutoRepeat():
            key = e.key()
            if key in ESTOP_KEYS:
                if t == QtCore.QEvent.KeyPress:
                    self.model.submit(c.RequestAction(ActionName.ESTOP))
                return True
            button = self._jog_keys.get(key)
            if button is not None:
                button.hold("key") if t == QtCore.QEvent.KeyPress else button.let_go("key")
                return True
            if key in ACTION_KEYS and t == QtCore.QEvent.KeyPress:
                self._on_action(ACTION_KEYS[key])
                return True
        elif t == QtCore.QEvent.ApplicationDeactivate:
            self.release_all()
        return False

    def release_all(self) -> None:
        for b in self.jog_buttons.values():
            b.let_go()
        self.model.submit(c.ReleaseAllJogs())

    def resizeEvent(self, e: QtGui.QResizeEvent) -> None:
        super().resizeEvent(e)
        self._warm_plots.start()

    def closeEvent(self, e: QtGui.QCloseEvent) -> None:
        self.trials_view.stop("the console window closed")
        self.release_all()
        QtWidgets.QApplication.instance().removeEventFilter(self)
        super().closeEvent(e)
