"""The bronchoscope video with the console's overlays (drawn here, never baked into the frames):
centre mark, bend direction and angle, roll, forceps state, contact force, fps and frame age with a
stale-video warning."""

from __future__ import annotations

import math
import time
from collections import deque

from PySide6 import QtCore, QtGui, QtWidgets

from console.model import ConsoleModel
from console.video import STALE_MS
from console.wire import protocol as p

_FONT = "DejaVu Sans"
_LEVEL_COLOR = {"ok": "#3fb950", "warning": "#d29922", "limit": "#f85149"}


class CameraView(QtWidgets.QWidget):
    def __init__(self, model: ConsoleModel, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.model = model
        self.setMinimumSize(360, 360)
        self.painted_seq = -1  # the frame number last painted
        self._image: QtGui.QImage | None = None
        self._image_seq = -1
        self.latency_ms: deque[float] = deque(maxlen=2000)  # capture → painted, per new frame
        self.paint_ms: deque[float] = deque(maxlen=2000)

    def showEvent(self, e: QtGui.QShowEvent) -> None:
        self.model.video.set_active(True)
        super().showEvent(e)

    def hideEvent(self, e: QtGui.QHideEvent) -> None:
        self.model.video.set_active(False)  # another page is shown: nobody would see the frames decoded
        super().hideEvent(e)

    def refresh(self) -> None:
        """Called at the window's view rate: repaint for a new frame, or to age the readouts."""
        self.update()

    def _frame(self) -> QtGui.QImage | None:
        pic = self.model.video.latest
        if pic is None:
            return None
        if pic.seq != self._image_seq:
            h, w, _ = pic.image.shape
            self._image = QtGui.QImage(pic.image.data, w, h, 3 * w, QtGui.QImage.Format_BGR888).copy()
            self._image_seq = pic.seq
        return self._image

    def paintEvent(self, _e: QtGui.QPaintEvent) -> None:
        t0 = time.perf_counter()
        qp = QtGui.QPainter(self)
        qp.setRenderHint(QtGui.QPainter.Antialiasing)
        qp.fillRect(self.rect(), QtGui.QColor("#000000"))
        side = min(self.width() - 40, self.height())
        box = QtCore.QRectF((self.width() - 40 - side) / 2, (self.height() - side) / 2, side, side)
        image = self._frame()
        if image is not None:  # at its own aspect (a real camera's 4:3 too), centred in the square
            scale = side / max(image.width(), image.height())
            w, h = image.width() * scale, image.height() * scale
            qp.drawImage(QtCore.QRectF(box.center().x() - w / 2, box.center().y() - h / 2, w, h), image)
            if self._image_seq != self.painted_seq:
                self.latency_ms.append((time.time() - self.model.video.latest.stamp) * 1e3)
            self.painted_seq = self._image_seq
        m = self.model
        self._centre_mark(qp, box)
        if m.connected and m.axes:
            self._bend(qp, box, m.axes["bend"].measured, m.limits.get("bend"))
            self._roll(qp, box, m.axes["rotation"].measured)
            self._forceps(qp, box, m)
        self._force(qp, QtCore.QRectF(self.width() - 30, box.top() + 20, 14, box.height() - 40), m)
        self._airway(qp, box, m)
        self._guidance(qp, box, m)
        self._video_health(qp, box, m)
        qp.end()
        self.paint_ms.append((time.perf_counter() - t0) * 1e3)

    def _text(self, qp, x, y, text, color="#f0f4f8", size=13, bold=False, align=QtCore.Qt.AlignLeft) -> None:
        qp.setFont(QtGui.QFont(_FONT, size, QtGui.QFont.Bold if bold else QtGui.QFont.Normal))
        rect = QtCore.QRectF(x, y, 10000, 24)
        if align == QtCore.Qt.AlignRight:
            rect.moveRight(x)
        qp.setPen(QtGui.QColor(0, 0, 0, 200))  # a shadow keeps text legible on the bright mucosa
        qp.drawText(rect.translated(1, 1), align | QtCore.Qt.AlignVCenter, text)
        qp.setPen(QtGui.QColor(color))
        qp.drawText(rect, align | QtCore.Qt.AlignVCenter, text)

    def _centre_mark(self, qp, box) -> None:
        c = box.center()
        qp.setPen(QtGui.QPen(QtGui.QColor(255, 255, 255, 170), 1.5))
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            qp.drawLine(c + QtCore.QPointF(6 * dx, 6 * dy), c + QtCore.QPointF(16 * dx, 16 * dy))

    def _bend(self, qp, box, bend_deg: float, stroke: p.AxisInfo | None) -> None:
        # The image's top is the bend's side (the simulator's camera up): the arrow shows how far and which
        # way, full length at the end of the robot's bend stroke on that side.
        c = box.center()
        end = (stroke.max if bend_deg >= 0 else -stroke.min) if stroke else 0.0
        length = box.height() * 0.3 * (min(1.0, abs(bend_deg) / end) if end > 0 else 0.0)
        sign = -1.0 if bend_deg >= 0 else 1.0
        tip = c + QtCore.QPointF(0, sign * (22 + length))
        qp.setPen(QtGui.QPen(QtGui.QColor("#e3b341"), 3))
        qp.drawLine(c + QtCore.QPointF(0, sign * 22), tip)
        qp.drawLine(tip, tip + QtCore.QPointF(-7, -sign * 9))
        qp.drawLine(tip, tip + QtCore.QPointF(7, -sign * 9))
        self._text(qp, tip.x() + 10, tip.y() - 12, f"bend {bend_deg:+.0f}°", "#e3b341", 13, True)

    def _roll(self, qp, box, rotation_deg: float) -> None:
        # The horizon: where the patient's anterior lies in the image, turned by the scope's rotation.
        c, r = box.center(), box.width() / 2
        a = math.radians(rotation_deg)
        ux, uy = math.sin(a), -math.cos(a)
        qp.setPen(QtGui.QPen(QtGui.QColor("#79c0ff"), 3))
        for sgn in (1, -1):
            qp.drawLine(c + QtCore.QPointF(sgn * uy * (r - 26), -sgn * ux * (r - 26)),
                        c + QtCore.QPointF(sgn * uy * (r - 6), -sgn * ux * (r - 6)))
        mark = c + QtCore.QPointF(ux * (r - 14), uy * (r - 14))
        qp.setBrush(QtGui.QColor("#79c0ff"))
        qp.drawEllipse(mark, 5, 5)
        self._text(qp, box.left() + 8, box.top() + 6, f"roll {rotation_deg:+.0f}°", "#79c0ff", 13, True)

    def _forceps(self, qp, box, m: ConsoleModel) -> None:
        delivered, jaw = m.axes["forceps"].measured, m.axes["jaw"].measured
        channel = m.robot.channel_length if (m.robot and m.robot.channel_length > 0) else None
        if channel is None:
            out = ""
        elif delivered <= channel:
            out = f"   in the channel (exits at {channel:.0f} mm)"
        else:
            out = f"   +{delivered - channel:.1f} mm beyond the tip"
        line = f"forceps {delivered:.0f} mm{out}   jaw {jaw:.1f} mm"
        room = self.width() - 38 - (box.left() + 8)  # up to the force bar
        if channel is not None and QtGui.QFontMetricsF(QtGui.QFont(_FONT, 13)).horizontalAdvance(line) > room:
            line = line.replace(f" (exits at {channel:.0f} mm)", "")  # the short form where it would not fit
        self._text(qp, box.left() + 8, box.bottom() - 30, line, "#f0f4f8", 13)

    def _force(self, qp, bar, m: ConsoleModel) -> None:
        qp.setPen(QtCore.Qt.NoPen)
        qp.setBrush(QtGui.QColor("#21262d"))
        qp.drawRoundedRect(bar, 4, 4)
        tip, robot = m.tip, m.robot
        if tip is None or robot is None:
            return
        full = 1.25 * robot.force_limit
        h = bar.height() * min(1.0, tip.force / full)
        qp.setBrush(QtGui.QColor(_LEVEL_COLOR[m.force_level]))
        qp.drawRoundedRect(QtCore.QRectF(bar.left(), bar.bottom() - h, bar.width(), h), 3, 3)
        for value, color in ((robot.force_warning, "#d29922"), (robot.force_limit, "#f85149")):
            y = bar.bottom() - bar.height() * value / full
            qp.setPen(QtGui.QPen(QtGui.QColor(color), 2))
            qp.drawLine(QtCore.QPointF(bar.left() - 4, y), QtCore.QPointF(bar.right() + 4, y))
        self._text(qp, bar.right() + 2, bar.top() - 22, f"{tip.force:.2f} N", _LEVEL_COLOR[m.force_level], 11,
                   True, QtCore.Qt.AlignRight)

    def _airway(self, qp, box, m: ConsoleModel) -> None:
        tip = m.tip
        if tip is None or not tip.branch:
            return
        self._text(qp, box.center().x() - 24, box.top() + 26, tip.branch, "#f0f4f8", 14, True, QtCore.Qt.AlignRight)
        if tip.reason:
            self._text(qp, box.left() + 8, box.bottom() - 56, tip.reason, "#d29922", 13, True)
        if tip.touches_nodule:
            self._text(qp, box.left() + 8, box.bottom() - 82, "forceps at the nodule", "#3fb950", 14, True)

    def _guidance(self, qp, box, m: ConsoleModel) -> None:
        """From the registered EM pose (console.nav.guidance): the way to go and the target when in view.
        Normalised image coordinates: (0, 0) the centre, 1 the image circle's rim, y down."""
        g = m.navigation.frame.guidance
        if g is None:
            return
        c, r = box.center(), box.width() / 2

        def at(xy) -> QtCore.QPointF:
            return c + QtCore.QPointF(xy[0] * r, xy[1] * r)

        green = QtGui.QColor("#3fb950")
        if g.aim_xy is not None:  # the next airway's opening
            qp.setPen(QtGui.QPen(green, 3))
            qp.setBrush(QtCore.Qt.NoBrush)
            qp.drawEllipse(at(g.aim_xy), 16, 16)
        if g.arrow_deg is not None:
            a = math.radians(g.arrow_deg)
            ux, uy = math.sin(a), -math.cos(a)
            start, end = c + QtCore.QPointF(ux * 40, uy * 40), c + QtCore.QPointF(ux * r * 0.55, uy * r * 0.55)
            qp.setPen(QtGui.QPen(green, 6, QtCore.Qt.SolidLine, QtCore.Qt.RoundCap))
            qp.drawLine(start, end)
            for side in (1, -1):  # the head
                b = a + side * math.radians(150)
                qp.drawLine(end, end + QtCore.QPointF(math.sin(b) * 18, -math.cos(b) * 18))
            if g.next_name:
                self._text(qp, end.x() + 10, end.y() - 12, g.next_name, "#3fb950", 15, True)
        if g.target_in_view and g.target_xy is not None:
            p = at(g.target_xy)
            qp.setPen(QtGui.QPen(QtGui.QColor("#f85149"), 3))
            qp.setBrush(QtCore.Qt.NoBrush)
            qp.drawEllipse(p, 12, 12)
            qp.drawLine(p + QtCore.QPointF(-18, 0), p + QtCore.QPointF(18, 0))
            qp.drawLine(p + QtCore.QPointF(0, -18), p + QtCore.QPointF(0, 18))
        self._text(qp, box.right() - 8, box.bottom() - 56, f"target {g.tip_to_target_mm:.0f} mm", "#f85149", 14,
                   True, QtCore.Qt.AlignRight)

    def _video_health(self, qp, box, m: ConsoleModel) -> None:
        video = m.video
        age = video.age_ms()
        if age is None:
            words = "this robot has no camera" if m.robot and "camera" not in m.robot.instruments else "no video"
            self._text(qp, box.center().x() - 80, box.center().y() + 30, words, "#8b98a9", 16, True)
            return
        self._text(qp, box.right() - 8, box.top() + 6, f"{video.fps():.0f} fps   {age:.0f} ms",
                   "#f0f4f8", 12, align=QtCore.Qt.AlignRight)
        if video.stale:
            banner = QtCore.QRectF(box.left() + 40, box.top() + 40, box.width() - 80, 40)
            qp.setPen(QtCore.Qt.NoPen)
            qp.setBrush(QtGui.QColor(182, 35, 36, 220))
            qp.drawRoundedRect(banner, 8, 8)
            qp.setPen(QtGui.QColor("#ffffff"))
            qp.setFont(QtGui.QFont(_FONT, 16, QtGui.QFont.Bold))
            qp.drawText(banner, QtCore.Qt.AlignCenter, f"VIDEO STALE — newest frame {age:.0f} ms old (> {STALE_MS:.0f})")
