"""The EM navigation map: the airway tree in two orthogonal projections (coronal and sagittal) with the
planned path, the target, the registered tip with its heading and its recent trail.

Drawing only: what to draw comes from console.nav.navigation. The tree is drawn once per projection as one
line item per width class (cached as a pixmap by Qt); a repaint moves only the tip, trail and labels.
Radiological conventions: the coronal view looks at the patient from the front (the patient's right on
the screen's left), the sagittal view from the patient's left (anterior on the screen's left); caudal down.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np
import pyqtgraph as pg
from PySide6 import QtCore, QtWidgets

from console.nav.airway import Airway
from ui.plots_view import BACKGROUND

COLORS = {
    "tree": "#5c6b7d", "tree_major": "#8b98a9", "path": "#3fb950", "forceps_path": "#e3b341", "stop": "#e3b341",
    "target": "#f85149", "tip": "#58a6ff", "trail": "#2f81f7", "label": "#c9d4df",
}
# (name, index of the screen's horizontal axis in the airway frame, its sign, the screen's left and right sides)
PROJECTIONS = (("coronal", 0, 1.0, ("R", "L")), ("sagittal", 1, -1.0, ("A", "P")))
HEADING_MM = 15.0  # length of the drawn heading
TOP_MM = -5.0  # the views start just above the trachea: the tip is on the map from the moment it enters


def _segments(branches, axis: int, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """Screen coordinates (horizontal, depth z) of these centerlines, NaN-separated for one line item."""
    xs, zs = [], []
    for b in branches:
        xs.extend(sign * b.points[:, axis])
        zs.extend(b.points[:, 2])
        xs.append(np.nan)
        zs.append(np.nan)
    return np.asarray(xs), np.asarray(zs)


class _Projection:
    """One view of the map: a PlotItem with the tree and the live items."""

    def __init__(self, plot: pg.PlotItem, airway: Airway, name: str, axis: int, sign: float, sides: tuple[str, str]):
        self.plot, self.axis, self.sign = plot, axis, sign
        plot.setMenuEnabled(False)
        plot.hideButtons()
        plot.hideAxis("left")
        plot.hideAxis("bottom")
        plot.setAspectLocked(True)
        plot.invertY(True)  # caudal down
        plot.getViewBox().setMouseEnabled(False, False)  # a tap picks a target; the view stays put
        major = [b for b in airway.branches if b.generation <= 3]
        minor = [b for b in airway.branches if b.generation > 3]
        for branches, color, width in ((minor, COLORS["tree"], 1.0), (major, COLORS["tree_major"], 3.0)):
            item = pg.PlotDataItem(*_segments(branches, axis, sign), connect="finite",
                                   pen=pg.mkPen(color, width=width))
            item.setCacheMode(QtWidgets.QGraphicsItem.DeviceCoordinateCache)  # the tree never changes
            plot.addItem(item)
        self.path = pg.PlotDataItem(pen=pg.mkPen(COLORS["path"], width=5))
        self.forceps_path = pg.PlotDataItem(pen=pg.mkPen(COLORS["forceps_path"], width=3, style=QtCore.Qt.DashLine))
        self.stop = pg.ScatterPlotItem(size=14, symbol="s", pen=pg.mkPen(COLORS["stop"], width=2), brush=None)
        self.target = pg.ScatterPlotItem(pxMode=False, pen=pg.mkPen(COLORS["target"], width=2),
                                         brush=pg.mkBrush(248, 81, 73, 110))
        self.trail = pg.PlotDataItem(pen=pg.mkPen(COLORS["trail"], width=2))
        self.heading = pg.PlotDataItem(pen=pg.mkPen(COLORS["tip"], width=3))
        self.tip = pg.ScatterPlotItem(size=13, pen=pg.mkPen("#ffffff", width=1.5), brush=pg.mkBrush(COLORS["tip"]))
        for item in (self.path, self.forceps_path, self.stop, self.target, self.trail, self.heading, self.tip):
            plot.addItem(item)
        x, z = _segments(airway.branches, axis, sign)
        left, right, top = np.nanmin(x) - 8, np.nanmax(x) + 8, TOP_MM
        plot.setRange(xRange=(left, right), yRange=(top, np.nanmax(z) + 4), padding=0)
        for text, x_at, anchor in ((name.upper(), left, (0, 0)), (sides[0], left, (0, 1)), (sides[1], right, (1, 1))):
            label = pg.TextItem(text, color=COLORS["label"], anchor=anchor)
            label.setPos(x_at, top if anchor == (0, 0) else np.nanmax(z))
            plot.addItem(label)

    def xy(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        return self.sign * points[:, self.axis], points[:, 2]



class NavMap(pg.GraphicsLayoutWidget):
    """Coronal and sagittal views, side by side or one above the other. `picked` carries a tap on a view:
    (projection name, the airway coordinate shown across, z), in mm; console.nav.planning.snap takes it."""

    picked = QtCore.Signal(str, float, float)

    def __init__(self, airway: Airway, vertical: bool = False, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.setBackground(BACKGROUND)
        self.ci.setSpacing(4)
        self.views: dict[str, _Projection] = {}
        for i, (name, axis, sign, sides) in enumerate(PROJECTIONS):
            if vertical and i:
                self.nextRow()
            plot = self.addPlot()
            self.views[name] = _Projection(plot, airway, name, axis, sign, sides)
        coronal = self.views["coronal"].plot
        self.message = pg.TextItem("", color=COLORS["target"], anchor=(0.5, 0.5))
        self.message.setPos(0.0, 90.0)  # over the trachea, above the lungs
        coronal.addItem(self.message)
        self.paint_ms: deque[float] = deque(maxlen=2000)  # per repaint of the view
        self.latency_ms: deque[float] = deque(maxlen=2000)  # EM sample stamp → the tip it gave painted
        self._unpainted_stamp = 0.0
        self._blank = False  # neither tip nor trail drawn
        self.scene().sigMouseClicked.connect(self._on_click)

    def paintEvent(self, e) -> None:
        t0 = time.perf_counter()
        super().paintEvent(e)
        self.paint_ms.append((time.perf_counter() - t0) * 1e3)
        if self._unpainted_stamp:
            self.latency_ms.append((time.time() - self._unpainted_stamp) * 1e3)
            self._unpainted_stamp = 0.0

    def set_message(self, text: str) -> None:
        if self.message.textItem.toPlainText() != text:
            self.message.setText(text)

    def set_plan(self, scope_route: np.ndarray | None, forceps_route: np.ndarray | None,
                 stop: np.ndarray | None) -> None:
        for v in self.views.values():
            v.path.setData(*v.xy(scope_route)) if scope_route is not None else v.path.setData([], [])
            v.forceps_path.setData(*v.xy(forceps_route)) if forceps_route is not None else v.forceps_path.setData([], [])
            v.stop.setData(*v.xy(stop)) if stop is not None else v.stop.setData([], [])

    def set_target(self, center: np.ndarray, radius: float) -> None:
        for v in self.views.values():
            x, z = v.xy(center)
            v.target.setData(x, z, size=[2.0 * radius])

    def set_tip(self, position: np.ndarray | None, heading: np.ndarray | None, trail: np.ndarray | None,
                stamp: float = 0.0) -> None:
        """The registered tip (None: not registered or no sample: nothing is drawn rather than a wrong tip);
        `stamp`, the EM sample's time (UNIX s), times it to the screen."""
        blank = position is None and (trail is None or len(trail) < 2)
        if blank and self._blank:
            return  # nothing drawn before, nothing now: no repaint (unregistered, every EM sample)
        self._blank = blank
        if position is not None and stamp:
            self._unpainted_stamp = stamp
        for v in self.views.values():
            if position is None:
                v.tip.setData([], [])
                v.heading.setData([], [])
            else:
                v.tip.setData(*v.xy(position))
                v.heading.setData(*v.xy(np.stack([position, position + HEADING_MM * heading])))
            if trail is None or len(trail) < 2:
                v.trail.setData([], [])
            else:
                v.trail.setData(*v.xy(trail))

    def _on_click(self, event) -> None:
        for name, v in self.views.items():
            vb = v.plot.getViewBox()
            if vb.sceneBoundingRect().contains(event.scenePos()):
                p = vb.mapSceneToView(event.scenePos())
                self.picked.emit(name, v.sign * p.x(), p.y())
                return
