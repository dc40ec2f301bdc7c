"""Telemetry plots: commanded and measured position of each axis and their difference (tracking error),
scrolling over the last 30 s, x = seconds before the newest sample.

The model's JointHistory records at the telemetry rate; this page redraws from it on its own timer
(≤ 30 Hz) only while it is shown. Pause freezes the curves (recording goes on). Zoom: mouse wheel,
drag, or a two-finger pinch; all plots share the time axis; Reset zoom returns to the full window.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from console.model import ConsoleModel
from console.wire.protocol import AXES
from ui.widgets import chip, chip_group

BACKGROUND = "#161b22"  # the panels' colour in resources/dark.qss
COLORS = {"commanded": "#e3b341", "measured": "#58a6ff", "error": "#d2a8ff", "axis": "#8b98a9", "grid": 0.12}
AXIS_LABELS = {"axial": "Advance", "rotation": "Rotation", "bend": "Bend", "forceps": "Forceps", "jaw": "Jaw"}
_FONT_PX = 13
# At most this share of the GUI thread goes to redrawing the plots, however slow a busy machine makes a
# frame: that thread's polls keep the console's heartbeats going.
MAX_SHARE = 0.5


class _PinchView(pg.GraphicsLayoutWidget):
    """A GraphicsLayoutWidget that also zooms the plot under two fingers (QPinchGesture)."""

    def __init__(self):
        super().__init__()
        self.setBackground(BACKGROUND)
        self.viewport().setAttribute(QtCore.Qt.WA_AcceptTouchEvents)
        self.viewport().grabGesture(QtCore.Qt.PinchGesture)

    paint_s = 0.0  # how long the last paint took

    def paintEvent(self, e) -> None:
        t0 = time.perf_counter()
        super().paintEvent(e)
        self.paint_s = time.perf_counter() - t0

    def viewportEvent(self, e: QtCore.QEvent) -> bool:
        if e.type() == QtCore.QEvent.Gesture:
            pinch = e.gesture(QtCore.Qt.PinchGesture)
            if pinch is not None and pinch.scaleFactor() > 0:
                self.zoom_at(self.mapFromGlobal(pinch.centerPoint().toPoint()), pinch.scaleFactor())
                return True
        return super().viewportEvent(e)

    def zoom_at(self, pos: QtCore.QPoint, factor: float) -> None:
        """Zoom the plot under `pos` (viewport pixels) by `factor` (> 1: closer), about that point."""
        scene_pos = self.mapToScene(pos)
        for item in self.scene().items(scene_pos):
            if isinstance(item, pg.ViewBox):
                item.scaleBy(s=(1 / factor, 1 / factor), center=item.mapSceneToView(scene_pos))
                return


class PlotsView(QtWidgets.QFrame):
    def __init__(self, model: ConsoleModel, seconds: float = 30.0, redraw_hz: float = 30.0,
                 parent: QtWidgets.QWidget | None = None):
        super().__init__(parent, objectName="panel")
        self.model = model
        self.seconds = seconds
        self.paused = False
        self.redraws = 0  # frames whose curves were set from the history
        self._next_redraw = 0.0  # perf_counter: not before (the last frame's cost / MAX_SHARE after it began)
        self.shown_axes: tuple[str, ...] = AXES
        self._units: dict[str, str] = {}
        self._warmed_at = QtCore.QSize()

        box = QtWidgets.QVBoxLayout(self)
        box.setContentsMargins(10, 8, 10, 10)
        box.setSpacing(6)
        box.addLayout(self._build_controls())
        legend = QtWidgets.QLabel(
            f"<span style='color:{COLORS['commanded']}'>━ commanded</span>&nbsp;&nbsp; "
            f"<span style='color:{COLORS['measured']}'>━ measured</span>&nbsp;&nbsp; "
            f"<span style='color:{COLORS['error']}'>━ error = measured − commanded</span>"
            f"&nbsp;&nbsp; last {seconds:g} s", objectName="axisDetail")
        box.addWidget(legend)
        self.graphics = _PinchView()
        self.graphics.ci.setSpacing(2)
        box.addWidget(self.graphics, 1)

        self.position_plots: dict[str, pg.PlotItem] = {}
        self.error_plots: dict[str, pg.PlotItem] = {}
        self.curves: dict[str, dict[str, pg.PlotDataItem]] = {}
        self.titles: dict[str, tuple[pg.LabelItem, pg.LabelItem]] = {}
        for axis in AXES:
            pos, err = self._plot(), self._plot()
            err.addLine(y=0, pen=pg.mkPen(COLORS["axis"], width=1, style=QtCore.Qt.DotLine))
            self.curves[axis] = {"commanded": self._curve(pos, "commanded"), "measured": self._curve(pos, "measured"),
                                 "error": self._curve(err, "error")}
            self.position_plots[axis], self.error_plots[axis] = pos, err
            self.titles[axis] = (self._corner_title(pos), self._corner_title(err))
            self._label(axis)
        first = self.position_plots[AXES[0]]
        for plot in self._all_plots():
            if plot is not first:
                plot.setXLink(first)  # one time axis for every plot
        self._arrange()
        self.reset_zoom()

        # rounded up and precise, so the rate never exceeds redraw_hz (a coarse timer may fire 5 % early)
        self._timer = QtCore.QTimer(self, interval=math.ceil(1000 / redraw_hz), timerType=QtCore.Qt.PreciseTimer)
        self._timer.timeout.connect(self.redraw)

    # -- construction ------------------------------------------------------------------------
    def _build_controls(self) -> QtWidgets.QHBoxLayout:
        row = QtWidgets.QHBoxLayout()
        row.setSpacing(6)
        self.axis_buttons = chip_group(self, row, {"all": "All", **AXIS_LABELS}, "all",
                                       lambda k: self.show_axes(AXES if k == "all" else (k,)))
        row.addStretch(1)
        self.pause_button = chip("Pause", checkable=True)
        self.pause_button.toggled.connect(self.set_paused)
        self.reset_button = chip("Reset zoom")
        self.reset_button.clicked.connect(self.reset_zoom)
        row.addWidget(self.pause_button)
        row.addWidget(self.reset_button)
        return row

    def _plot(self) -> pg.PlotItem:
        plot = pg.PlotItem()
        plot.setMenuEnabled(False)
        plot.hideButtons()
        plot.showGrid(x=True, y=True, alpha=COLORS["grid"])
        plot.setClipToView(True)  # draw only what is in view ...
        plot.setDownsampling(auto=True, mode="peak")  # ... at most a few points per pixel, peaks kept
        plot.getViewBox().setAutoVisible(y=True)  # y fits the samples in the visible time span
        for side in ("left", "bottom"):
            ax = plot.getAxis(side)
            ax.setPen(COLORS["axis"])
            ax.setTextPen(COLORS["axis"])
            ax.setStyle(tickFont=self.font())
            ax.enableAutoSIPrefix(False)  # an error axis reads in the axis's own unit, never "x0.001"
        plot.getAxis("left").setWidth(52)  # the same for every row, so the time axes line up
        return plot

    @staticmethod
    def _curve(plot: pg.PlotItem, kind: str) -> pg.PlotDataItem:
        # commanded is drawn wider, under measured: where they agree it shows as an amber rim
        width = 3 if kind == "commanded" else 1
        return plot.plot(pen=pg.mkPen(COLORS[kind], width=width), antialias=False, skipFiniteCheck=True,
                         autoDownsampleFactor=1.0)  # peak mode: ~2 points per pixel column

    def _all_plots(self):
        for axis in AXES:
            yield self.position_plots[axis]
            yield self.error_plots[axis]

    def _arrange(self) -> None:
        """All axes: one row each, position (wide) beside error. One axis: position above error."""
        layout = self.graphics.ci
        layout.clear()
        single = len(self.shown_axes) == 1
        for r, axis in enumerate(self.shown_axes):
            pos, err = self.position_plots[axis], self.error_plots[axis]
            if single:
                layout.addItem(pos, row=0, col=0)
                layout.addItem(err, row=1, col=0)
            else:
                layout.addItem(pos, row=r, col=0)
                layout.addItem(err, row=r, col=1)
            bottom_edge = (err,) if single else (pos, err) if r == len(self.shown_axes) - 1 else ()
            for plot in (pos, err):  # time tick labels only along the bottom edge
                plot.getAxis("bottom").setStyle(showValues=plot in bottom_edge)
            err.setLabel("bottom", "s before now")
            err.getAxis("bottom").showLabel(err in bottom_edge)
        grid = layout.layout
        for r in range(len(AXES)):
            grid.setRowStretchFactor(r, (3 if r == 0 else 2 if r == 1 else 0) if single else 1)
        grid.setColumnStretchFactor(0, 3)
        grid.setColumnStretchFactor(1, 0 if single else 2)

    def _label(self, axis: str) -> None:
        unit = self._units.get(axis, "")
        self.titles[axis][0].setText(f"{AXIS_LABELS[axis]}  {unit}")
        self.titles[axis][1].setText(f"error  {unit}")

    @staticmethod
    def _corner_title(plot: pg.PlotItem) -> pg.LabelItem:
        """A title inside the plot's top-left corner, fixed on screen (rows are too short for axis labels)."""
        title = pg.LabelItem("", color=COLORS["axis"], size=f"{_FONT_PX}px", justify="left")
        title.setParentItem(plot.getViewBox())
        title.setPos(4, -2)
        title.setZValue(10)
        return title

    # -- operator ----------------------------------------------------------------------------
    def show_axes(self, axes: tuple[str, ...]) -> None:
        self.shown_axes = tuple(axes)
        self.axis_buttons["all" if len(axes) > 1 else axes[0]].setChecked(True)
        self._arrange()

    def set_paused(self, paused: bool) -> None:
        self.paused = paused
        self.pause_button.setChecked(paused)
        self.pause_button.setText("Resume" if paused else "Pause")
        if not paused:
            self.redraw()

    def reset_zoom(self) -> None:
        for plot in self._all_plots():
            plot.setXRange(-self.seconds, 0.0, padding=0.0)
            plot.enableAutoRange(axis="y")

    # -- drawing -------------------------------------------------------------------------------
    def warm_up(self, size: QtCore.QSize) -> None:
        """Paint the hidden page once at `size`, the size it will open at. Its first paint at a size lays out
        the plots and caches their axes; done here, the first open costs the GUI thread what later ones do."""
        if self.isVisible() or size == self._warmed_at:
            return
        self._warmed_at = size
        self.resize(size)
        self.grab()

    def showEvent(self, e) -> None:
        super().showEvent(e)
        self._timer.start()  # its first frame in a pass of the event loop of its own, after the page's first paint

    def hideEvent(self, e) -> None:
        self._timer.stop()  # no redraws for a page nobody sees
        super().hideEvent(e)

    def redraw(self) -> None:
        """One frame from the model's history (the timer calls it); nothing while paused, nor while the
        last frame's setting and painting, over MAX_SHARE, has not yet passed."""
        start = time.perf_counter()
        if self.paused or start < self._next_redraw:
            return
        self._draw()
        self._next_redraw = start + (time.perf_counter() - start + self.graphics.paint_s) / MAX_SHARE

    def _draw(self) -> None:
        for axis, info in self.model.limits.items():
            if self._units.get(axis) != info.unit:
                self._units[axis] = info.unit
                self._label(axis)
        history = self.model.history
        for axis in AXES:  # hidden ones too: what a paused page shows is one moment for every axis
            w = history.window(axis, self.seconds)
            if len(w.stamp) == 0:
                continue
            t = w.stamp - w.stamp[-1]
            curves = self.curves[axis]
            curves["commanded"].setData(t, w.commanded)
            curves["measured"].setData(t, w.measured)
            curves["error"].setData(t, w.measured - w.commanded)
        self.redraws += 1

    def curve_data(self, axis: str, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """What a curve was last given (x, y), before clipping and downsampling for display."""
        curve = self.curves[axis][kind]
        return curve.xData, curve.yData
