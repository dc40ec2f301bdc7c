"""The Trials page: the seed's tracking-performance trial, run from the console on the robot it drives.

The operator picks the motions (rotation and axial, or one of them; Quick for a short version), reads
what will move, and starts it: only with control of a homed, READY robot. The trial
(console.trial.TrackingTrial) is stepped by this page's 10 ms timer on the GUI thread, like every other
command; Stop, the E-STOP, or anything that takes the robot out of READY/MOVING ends it. Afterwards the
page shows the figures per axis beside the seed's and the seed's plots (commanded and measured, error).
The run is recorded to MCAP in the per-user trials folder; its tables, PNG plots and summary are written
from that recording by a separate `bronchoconsole experiment tracking --recording` process, so
rendering them never holds up this thread (nor, through it, the heartbeat).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from console import trial as tr
from console.model import ConsoleModel
from console.simproc import self_command
from ui.plots_view import BACKGROUND, COLORS
from ui.widgets import chip, chip_group, set_tooltip

log = logging.getLogger(__name__)

CHOICES = {"both": ("Rotation + axial", ("rotation", "axial")), "rotation": ("Rotation", ("rotation",)),
           "axial": ("Axial", ("axial",))}
_REPORT_DELAY_S = 1.0  # the recording's last chunk is on disk within 250 ms of the trial's end


class TrialsView(QtWidgets.QFrame):
    def __init__(self, model: ConsoleModel, out_dir=tr.default_out_dir, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent, objectName="panel")
        self.model = model
        self.out_dir = out_dir  # () -> a new folder for one trial's files
        self.trial: tr.TrackingTrial | None = None
        self.out: Path | None = None
        self.report_proc: subprocess.Popen | None = None
        self._report_due = 0.0
        self.choice = "both"
        self.quick = False

        box = QtWidgets.QVBoxLayout(self)
        box.setContentsMargins(14, 10, 14, 14)
        box.setSpacing(8)
        box.addWidget(QtWidgets.QLabel("TRIALS — THE SEED'S TRACKING PERFORMANCE", objectName="panelTitle"))
        row = QtWidgets.QHBoxLayout()
        self.choice_buttons = chip_group(self, row, {k: text for k, (text, _) in CHOICES.items()}, self.choice,
                                         self._choose)
        row.addStretch(1)
        self.quick_button = chip("Quick", checkable=True)
        self.quick_button.toggled.connect(self._set_quick)
        row.addWidget(self.quick_button)
        box.addLayout(row)
        self.plan = QtWidgets.QLabel("", objectName="reason", wordWrap=True)
        self.plan.setProperty("level", "warn")  # it moves the robot: said in amber
        box.addWidget(self.plan)

        row = QtWidgets.QHBoxLayout()
        self.start_button = QtWidgets.QPushButton("▶  Start trial", objectName="preset")
        self.stop_button = QtWidgets.QPushButton("■  Stop", objectName="preset")
        for b in (self.start_button, self.stop_button):
            b.setFocusPolicy(QtCore.Qt.NoFocus)
            row.addWidget(b)
        self.start_button.clicked.connect(self.start)
        self.stop_button.clicked.connect(lambda: self.stop("stopped by the operator"))
        self.progress = QtWidgets.QProgressBar(textVisible=True)
        self.progress.setRange(0, 1000)
        row.addWidget(self.progress, 1)
        box.addLayout(row)
        self.status = QtWidgets.QLabel("", objectName="reason", wordWrap=True)
        box.addWidget(self.status)
        self.results = QtWidgets.QLabel("", objectName="axisDetail", textFormat=QtCore.Qt.RichText)
        box.addWidget(self.results)
        box.addWidget(QtWidgets.QLabel(
            f"<span style='color:{COLORS['commanded']}'>━ commanded</span>&nbsp;&nbsp; "
            f"<span style='color:{COLORS['measured']}'>━ measured</span>&nbsp;&nbsp; "
            f"<span style='color:{COLORS['error']}'>━ error = measured − commanded</span>&nbsp;&nbsp; "
            f"<span style='color:{COLORS['axis']}'>╌ the seed's range</span>", objectName="axisDetail"))
        self.graphics = pg.GraphicsLayoutWidget()
        self.graphics.setBackground(BACKGROUND)
        # the plots take the room that is left (their 480 px size hint would make the page scroll)
        self.graphics.setSizePolicy(QtWidgets.QSizePolicy.Expanding, QtWidgets.QSizePolicy.Ignored)
        self.graphics.setMinimumHeight(200)
        self._build_plots()
        box.addWidget(self.graphics, 1)
        self.files = QtWidgets.QLabel("", objectName="axisDetail", wordWrap=True)
        self.files.setTextInteractionFlags(QtCore.Qt.TextSelectableByMouse)
        box.addWidget(self.files)

        self._step_timer = QtCore.QTimer(self, interval=10, timerType=QtCore.Qt.PreciseTimer)
        self._step_timer.timeout.connect(self._tick)
        self._refresh_timer = QtCore.QTimer(self, interval=150)  # buttons and progress, not the trial
        self._refresh_timer.timeout.connect(self.refresh)
        self._refresh_timer.start()
        self.refresh()

    # -- operator ------------------------------------------------------------------------------
    def profiles(self) -> tuple[tr.Profile, ...]:
        return tr.trial_profiles(self.quick, CHOICES[self.choice][1])

    def _choose(self, key: str) -> None:
        self.choice = key
        self.refresh()

    def _set_quick(self, on: bool) -> None:
        self.quick = on
        self.refresh()

    def running(self) -> bool:
        return self.trial is not None and self.trial.state == "running"

    def permission(self):
        return self.trial.can_start() if self.running() else tr.can_start(self.model, self.profiles())

    def start(self) -> None:
        perm = self.permission()
        if not perm:
            self.model.notice.emit(f"trial: {perm.reason}", "warning")
            return
        self.out = self.out_dir()
        self.out.mkdir(parents=True, exist_ok=True)
        self.trial = tr.TrackingTrial(self.model, self.profiles(), record_to=self.out / "tracking.mcap")
        self.trial.start()
        self.results.setText("")
        self.files.setText("")
        for plots in self.result_plots.values():
            for plot in plots:
                plot.setVisible(False)
        self._step_timer.start()
        self.refresh()

    def stop(self, reason: str) -> None:
        if self.running():
            self.trial.stop(reason)
            self._finish()

    def _tick(self) -> None:
        self.trial.step()
        if self.trial.finished:
            self._finish()

    def _finish(self) -> None:
        self._step_timer.stop()
        self.show_results()
        if self.trial.state == "done" and self.trial.recording is not None and not self.trial.recording_error:
            self._report_due = time.monotonic() + _REPORT_DELAY_S
        self.refresh()

    # -- the report, written by a process of its own -----------------------------------------------
    def _start_report(self) -> None:
        cmd = [*self_command(), "--log-level", "WARNING", "experiment", "tracking", "--recording",
               str(self.trial.recording), "--out", str(self.out)]
        flags = (subprocess.CREATE_NO_WINDOW | subprocess.BELOW_NORMAL_PRIORITY_CLASS) if sys.platform == "win32" else 0
        self.report_proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                            creationflags=flags)
        if hasattr(os, "setpriority"):  # the robot's console and simulator win the CPU over the plots
            os.setpriority(os.PRIO_PROCESS, self.report_proc.pid, 10)
        self.files.setText(f"Writing tables, plots and summary to {self.out} …")

    def _check_report(self) -> None:
        if self._report_due and time.monotonic() >= self._report_due and self.trial.recording_complete:
            self._report_due = 0.0
            if self.trial.recording_error:
                self.files.setText(f"No report: the recording failed ({self.trial.recording_error})")
            else:
                self._start_report()
        proc = self.report_proc
        if proc is None or proc.poll() is None:
            return
        self.report_proc = None
        if proc.returncode == 0:
            self.files.setText(f"Report: {self.out} (summary.md, CSV, PNG; the run in tracking.mcap)")
        else:
            why = (proc.stderr.read() or "").strip().splitlines()[-1:] or [f"exit code {proc.returncode}"]
            self.files.setText(f"Report failed: {why[0]} — the recording is {self.trial.recording}")
            log.error("trial report failed: %s", why[0])

    # -- model -> view -----------------------------------------------------------------------------
    def refresh(self) -> None:
        m = self.model
        running = self.running()
        for b in (*self.choice_buttons.values(), self.quick_button):
            b.setEnabled(not running)
        units = {a: m.limits[a].unit if a in m.limits else "" for a in ("rotation", "axial")}
        steps = [pr.describe(units[pr.axis]) for pr in self.profiles()]
        self.plan.setText("⚠ The robot moves by itself: scope straightened (bend 0), each axis to its start, then "
                          + "; then ".join(steps) + ". E-STOP or Stop ends it at once.")
        perm = self.permission()
        self.start_button.setEnabled(bool(perm) and not running)
        set_tooltip(self.start_button, "" if perm else perm.reason)
        self.stop_button.setEnabled(running)
        t = self.trial
        if t is None:
            self.progress.setValue(0)
            self.status.setText("Ready to start." if perm else f"Cannot start: {perm.reason}.")
        else:
            self.progress.setValue(int(1000 * t.progress))
            self.progress.setFormat(f"{100 * t.progress:.0f} %")
            if running:
                self.status.setText(f"Running: {t.current_axis}, {t.phase} — the robot is moving.")
            elif t.state == "done":
                self.status.setText("Done. " + ("" if perm else f"(Next: {perm.reason}.)"))
            else:
                self.status.setText(f"Stopped: {t.message}.")
        self._check_report()

    def show_results(self) -> None:
        t = self.trial
        done = [r for r in t.runs if r.tracking is not None]
        rows = "".join(
            f"<tr><td>{tr.AXIS_TITLES.get(r.profile.axis, r.profile.axis)}</td>"
            f"<td>{r.tracking.error_min:+.3f} … {r.tracking.error_max:+.3f} {r.unit}</td>"
            f"<td>{r.tracking.error_rms:.3f}</td><td>{r.tracking.delay_ms:.1f} ms</td>"
            f"<td>{r.profile.seed_range[0]:g} … {r.profile.seed_range[1]:g} {r.unit}</td></tr>"
            for r in done if r.profile.seed_range)
        head = ("<tr><th align=left>motion</th><th align=left>error range</th><th align=left>RMS</th>"
                "<th align=left>delay</th><th align=left>seed's range</th></tr>")
        self.results.setText(f"<table cellspacing=0 cellpadding=3>{head}{rows}</table>" if done else "")
        shown = {r.profile.axis: r for r in done}
        for axis, (pos, err) in self.result_plots.items():
            run = shown.get(axis)
            for plot in (pos, err):
                plot.setVisible(run is not None)
                plot.setLabel("bottom", "s since the start" if done and axis == done[-1].profile.axis else None)
            if run is not None:
                self._plot_run(run, pos, err)

    def _build_plots(self) -> None:
        """Every result plot made once (a PlotItem takes ~0.1 s to make: at a trial's end the GUI thread
        only sets data, or it would stall the heartbeat)."""
        self.result_plots: dict[str, tuple[pg.PlotItem, pg.PlotItem]] = {}
        self.result_curves: dict[str, dict[str, pg.PlotDataItem]] = {}
        self._seed_lines: dict[str, tuple[pg.InfiniteLine, pg.InfiniteLine]] = {}
        for row, axis in enumerate(("rotation", "axial")):
            pos, err = self._plot(row, 0, axis), self._plot(row, 1, "error")
            err.setXLink(pos)
            self.result_plots[axis] = (pos, err)
            self.result_curves[axis] = {
                "commanded": pos.plot(pen=pg.mkPen(COLORS["commanded"], width=3)),
                "measured": pos.plot(pen=pg.mkPen(COLORS["measured"], width=1)),
                "error": err.plot(pen=pg.mkPen(COLORS["error"], width=1)),
            }
            dashed = pg.mkPen(COLORS["axis"], width=1, style=QtCore.Qt.DashLine)
            self._seed_lines[axis] = (err.addLine(y=0, pen=dashed), err.addLine(y=0, pen=dashed))
            for plot in (pos, err):
                plot.setVisible(False)

    def _plot_run(self, run: tr.AxisRun, pos: pg.PlotItem, err: pg.PlotItem) -> None:
        t_cmd, p_cmd = run.knots(self.trial.validity_s)
        t = np.array(run.stamp)
        measured = np.array(run.measured)
        curves = self.result_curves[run.profile.axis]
        curves["commanded"].setData(t_cmd - run.t0, p_cmd)
        curves["measured"].setData(t - run.t0, measured)
        curves["error"].setData(t - run.t0, measured - np.interp(t, t_cmd, p_cmd))
        pos.setTitle(f"{run.profile.axis}  {run.unit}", size="10pt", color=COLORS["axis"])
        err.setTitle(f"error  {run.unit}", size="10pt", color=COLORS["axis"])
        for line, y in zip(self._seed_lines[run.profile.axis], run.profile.seed_range or (np.nan, np.nan)):
            line.setValue(y)
            line.setVisible(run.profile.seed_range is not None)
        pos.setXRange(t[0] - run.t0, t[-1] - run.t0, padding=0.02)
        for plot in (pos, err):
            plot.enableAutoRange(axis="y")

    def _plot(self, row: int, col: int, title: str) -> pg.PlotItem:
        plot = self.graphics.addPlot(row=row, col=col)
        plot.setTitle(title, size="10pt", color=COLORS["axis"])
        plot.setMenuEnabled(False)
        plot.hideButtons()
        plot.showGrid(x=True, y=True, alpha=COLORS["grid"])
        plot.setClipToView(True)
        plot.setDownsampling(auto=True, mode="peak")
        for side in ("left", "bottom"):
            ax = plot.getAxis(side)
            ax.setPen(COLORS["axis"])
            ax.setTextPen(COLORS["axis"])
            ax.enableAutoSIPrefix(False)
        plot.getAxis("left").setWidth(48)  # the same for both rows, so the time axes line up
        return plot

    def curve_data(self, axis: str, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """What a result curve ("commanded", "measured", "error") of `axis` was given (x, y)."""
        item = self.result_curves[axis][kind]
        return item.xData, item.yData
