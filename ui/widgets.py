"""Small touch widgets: a press-and-hold jog button, an axis stroke bar, chip buttons."""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets

_TOUCH_EVENTS = (QtCore.QEvent.TouchBegin, QtCore.QEvent.TouchUpdate, QtCore.QEvent.TouchEnd,
                 QtCore.QEvent.TouchCancel)


class HoldButton(QtWidgets.QPushButton):
    """A button that is 'held' while a finger (or the mouse, or its key) is down on it.

    It takes its own touch events, so several of them can be held by several fingers at once.
    `held` and `released` fire once per hold.
    """

    held = QtCore.Signal()
    released = QtCore.Signal()

    def __init__(self, text: str, parent: QtWidgets.QWidget | None = None):
        super().__init__(text, parent)
        self.setAttribute(QtCore.Qt.WA_AcceptTouchEvents)
        self.setFocusPolicy(QtCore.Qt.NoFocus)
        self._sources: set[str] = set()  # "touch", "mouse", "key": down while any is

    @property
    def is_held(self) -> bool:
        return bool(self._sources)

    def hold(self, source: str) -> None:
        if not self.isEnabled() or source in self._sources:
            return
        first = not self._sources
        self._sources.add(source)
        if first:
            self._show(True)
            self.held.emit()

    def let_go(self, source: str | None = None) -> None:
        """Release one source, or all of them (None)."""
        if not self._sources:
            return
        if source is None:
            self._sources.clear()
        else:
            self._sources.discard(source)
        if not self._sources:
            self._show(False)
            self.released.emit()

    def _show(self, down: bool) -> None:
        self.setProperty("held", down)
        self.style().unpolish(self)
        self.style().polish(self)

    def event(self, e: QtCore.QEvent) -> bool:
        if e.type() in _TOUCH_EVENTS:
            if e.type() == QtCore.QEvent.TouchBegin:
                self.hold("touch")
            elif e.type() in (QtCore.QEvent.TouchEnd, QtCore.QEvent.TouchCancel):
                self.let_go("touch")
            e.accept()
            return True
        return super().event(e)

    def mousePressEvent(self, e: QtGui.QMouseEvent) -> None:
        if e.button() == QtCore.Qt.LeftButton:
            self.hold("mouse")
        e.accept()

    def mouseReleaseEvent(self, e: QtGui.QMouseEvent) -> None:
        if e.button() == QtCore.Qt.LeftButton:
            self.let_go("mouse")
        e.accept()

    def changeEvent(self, e: QtCore.QEvent) -> None:
        if e.type() == QtCore.QEvent.EnabledChange and not self.isEnabled():
            self.let_go()  # a button that becomes unavailable lets go of its jog
        super().changeEvent(e)


class StrokeBar(QtWidgets.QWidget):
    """An axis's stroke: the range, the measured position, the commanded one and the limits."""

    def __init__(self, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.setMinimumHeight(22)
        self.setSizePolicy(QtWidgets.QSizePolicy.Expanding, QtWidgets.QSizePolicy.Fixed)
        self._range = (0.0, 1.0)
        self._measured = None
        self._commanded = None
        self._zero = None
        self._at_limit = False

    def set_range(self, lo: float, hi: float) -> None:
        self._range = (lo, hi)
        self._zero = 0.0 if lo < 0.0 < hi else None
        self.update()

    def set_values(self, measured: float | None, commanded: float | None, at_limit: bool) -> None:
        values = (measured, commanded, at_limit)
        if values != (self._measured, self._commanded, self._at_limit):
            self._measured, self._commanded, self._at_limit = values
            self.update()

    def _x(self, value: float, r: QtCore.QRectF) -> float:
        lo, hi = self._range
        frac = (value - lo) / (hi - lo) if hi > lo else 0.0
        return r.left() + max(0.0, min(1.0, frac)) * r.width()

    def paintEvent(self, _e: QtGui.QPaintEvent) -> None:
        qp = QtGui.QPainter(self)
        qp.setRenderHint(QtGui.QPainter.Antialiasing)
        r = QtCore.QRectF(self.rect()).adjusted(2, 5, -2, -5)
        qp.setPen(QtCore.Qt.NoPen)
        qp.setBrush(QtGui.QColor("#0d1117"))
        qp.drawRoundedRect(r, 4, 4)
        if self._measured is not None:
            start = self._x(self._zero if self._zero is not None else self._range[0], r)
            end = self._x(self._measured, r)
            fill = QtCore.QRectF(min(start, end), r.top(), abs(end - start), r.height())
            qp.setBrush(QtGui.QColor("#f85149" if self._at_limit else "#2f81f7"))
            qp.drawRoundedRect(fill, 3, 3)
        if self._zero is not None:
            qp.setPen(QtGui.QPen(QtGui.QColor("#8b98a9"), 1))
            x = self._x(self._zero, r)
            qp.drawLine(QtCore.QPointF(x, r.top() - 3), QtCore.QPointF(x, r.bottom() + 3))
        if self._commanded is not None:
            qp.setPen(QtGui.QPen(QtGui.QColor("#e3b341"), 2))
            x = self._x(self._commanded, r)
            qp.drawLine(QtCore.QPointF(x, r.top() - 4), QtCore.QPointF(x, r.bottom() + 4))
        qp.end()


class ForceBar(QtWidgets.QWidget):
    """Tip contact force: a bar from 0 to 1.25× the limit, green / amber past the warning / red at the
    limit, with ticks at both thresholds."""

    COLORS = {"ok": "#3fb950", "warning": "#d29922", "limit": "#f85149"}

    def __init__(self, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.setMinimumHeight(22)
        self._force: float | None = None
        self._warning: float | None = None  # the robot's thresholds (None: no robot yet)
        self._limit: float | None = None
        self._level = "ok"

    def set_force(self, force: float | None, warning: float | None, limit: float | None, level: str) -> None:
        values = (force, warning, limit, level)
        if values != (self._force, self._warning, self._limit, self._level):
            self._force, self._warning, self._limit, self._level = values
            self.update()

    def paintEvent(self, _e: QtGui.QPaintEvent) -> None:
        qp = QtGui.QPainter(self)
        qp.setRenderHint(QtGui.QPainter.Antialiasing)
        r = QtCore.QRectF(self.rect()).adjusted(2, 5, -2, -5)
        full = 1.25 * self._limit
        qp.setPen(QtCore.Qt.NoPen)
        qp.setBrush(QtGui.QColor("#0d1117"))
        qp.drawRoundedRect(r, 4, 4)
        if self._limit is None:
            qp.end()
            return
        if self._force is not None:
            fill = QtCore.QRectF(r.left(), r.top(), r.width() * min(1.0, self._force / full), r.height())
            qp.setBrush(QtGui.QColor(self.COLORS[self._level]))
            qp.drawRoundedRect(fill, 3, 3)
        for value, color in ((self._warning, "#d29922"), (self._limit, "#f85149")):
            x = r.left() + r.width() * value / full
            qp.setPen(QtGui.QPen(QtGui.QColor(color), 2))
            qp.drawLine(QtCore.QPointF(x, r.top() - 4), QtCore.QPointF(x, r.bottom() + 4))
        qp.end()


def chip(text: str, checkable: bool = False) -> QtWidgets.QPushButton:
    """A small page-control button (a "chip"), never taking the keyboard focus."""
    b = QtWidgets.QPushButton(text, objectName="chip", checkable=checkable)
    b.setFocusPolicy(QtCore.Qt.NoFocus)
    return b


def chip_group(parent: QtWidgets.QWidget, row: QtWidgets.QBoxLayout, choices: dict[str, str], checked: str,
               on_choice) -> dict[str, QtWidgets.QPushButton]:
    """Exclusive chips in `row`, one per key of `choices` (key -> text); `on_choice(key)` when one is tapped."""
    group = QtWidgets.QButtonGroup(parent)
    buttons = {}
    for key, text in choices.items():
        b = chip(text, checkable=True)
        b.setChecked(key == checked)
        b.clicked.connect(lambda _=False, k=key: on_choice(k))
        group.addButton(b)
        buttons[key] = b
        row.addWidget(b)
    return buttons


def set_tooltip(w: QtWidgets.QWidget, text: str) -> None:
    """setToolTip only on a change: each call posts an event, and the window refreshes at 30 Hz."""
    if w.toolTip() != text:
        w.setToolTip(text)


def restyle(w: QtWidgets.QWidget, **props) -> None:
    """Set dynamic properties the stylesheet selects on, re-polishing only when one changed."""
    changed = False
    for k, v in props.items():
        if w.property(k) != v:
            w.setProperty(k, v)
            changed = True
    if changed:
        w.style().unpolish(w)
        w.style().polish(w)
