"""The navigation map in 3-D (pyqtgraph.opengl): the same items as the 2-D projections, in one rotatable view.

OpenGL needs a real display (or Xvfb); offscreen Qt cannot render it, so `available()` decides and the
console keeps the 2-D views otherwise. The airway frame's z points caudal; the view shows cranial up.
"""

from __future__ import annotations

import os

import numpy as np
from PySide6 import QtWidgets

from console.nav.airway import Airway
from ui.nav_map import COLORS, HEADING_MM

_FLIP = np.array([1.0, 1.0, -1.0])  # caudal down on screen
_CENTRE = np.array([0.0, 0.0, -150.0])  # about the carina, flipped


def available() -> bool:
    """OpenGL rendering is possible: a real platform and PyOpenGL importable."""
    if os.environ.get("QT_QPA_PLATFORM", "") in ("offscreen", "minimal"):
        return False
    try:
        import OpenGL.GL  # noqa: F401
        import pyqtgraph.opengl  # noqa: F401
    except Exception:  # no PyOpenGL or no GL library: the 2-D views stay
        return False
    return True


def _rgba(hex_color: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    h = hex_color.lstrip("#")
    return tuple(int(h[i:i + 2], 16) / 255 for i in (0, 2, 4)) + (alpha,)


def _pairs(points: np.ndarray) -> np.ndarray:
    """A polyline as GL line segments (each consecutive pair)."""
    return np.repeat(points, 2, axis=0)[1:-1]


class NavMap3D(QtWidgets.QWidget):
    def __init__(self, airway: Airway, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        import pyqtgraph as pg
        import pyqtgraph.opengl as gl

        self._gl = gl
        box = QtWidgets.QVBoxLayout(self)
        box.setContentsMargins(0, 0, 0, 0)
        self.view = gl.GLViewWidget()
        self.view.setBackgroundColor("#161b22")
        self.view.setCameraPosition(pos=pg.Vector(*_CENTRE), distance=330, elevation=12, azimuth=-90)
        box.addWidget(self.view)
        for generation_filter, color, width in ((lambda g: g > 3, COLORS["tree"], 1.0),
                                                (lambda g: g <= 3, COLORS["tree_major"], 3.0)):
            segs = [_pairs(b.points * _FLIP) for b in airway.branches if generation_filter(b.generation)]
            self.view.addItem(gl.GLLinePlotItem(pos=np.concatenate(segs), mode="lines", color=_rgba(color),
                                                width=width, antialias=True))
        self.path = gl.GLLinePlotItem(mode="line_strip", color=_rgba(COLORS["path"]), width=5)
        self.forceps_path = gl.GLLinePlotItem(mode="line_strip", color=_rgba(COLORS["forceps_path"]), width=3)
        self.trail = gl.GLLinePlotItem(mode="line_strip", color=_rgba(COLORS["trail"]), width=2)
        self.heading = gl.GLLinePlotItem(mode="lines", color=_rgba(COLORS["tip"]), width=4)
        self.target = gl.GLScatterPlotItem(color=_rgba(COLORS["target"], 0.8), pxMode=False)
        self.tip = gl.GLScatterPlotItem(color=_rgba(COLORS["tip"]), size=12)
        for item in (self.path, self.forceps_path, self.trail, self.heading, self.target, self.tip):
            item.setGLOptions("translucent")
            self.view.addItem(item)

    @staticmethod
    def _set(item, points: np.ndarray | None) -> None:
        if points is None or len(points) < 2:
            item.setVisible(False)
        else:
            item.setData(pos=np.asarray(points, dtype=float) * _FLIP)
            item.setVisible(True)

    def set_plan(self, scope_route, forceps_route, stop) -> None:
        self._set(self.path, scope_route)
        self._set(self.forceps_path, forceps_route)

    def set_target(self, center: np.ndarray, radius: float) -> None:
        self.target.setData(pos=(np.asarray(center) * _FLIP)[None, :], size=2.0 * radius)

    def set_tip(self, position, heading, trail) -> None:
        if position is None:
            self.tip.setVisible(False)
            self.heading.setVisible(False)
        else:
            self.tip.setData(pos=(np.asarray(position) * _FLIP)[None, :])
            self.tip.setVisible(True)
            self._set(self.heading, np.stack([position, position + HEADING_MM * np.asarray(heading)]))
        self._set(self.trail, trail)
