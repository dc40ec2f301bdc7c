"""The replay's transport bar: play/pause, a seek slider with the time, speed buttons.

A view of a `ReplayLink` (console/recording/replay.py): it shows the clock and hands the operator's touches
to the link's play / pause / seek / set_speed. Shown in the ROBOT panel's place when the console
replays a recording.
"""

from __future__ import annotations

from PySide6 import QtCore, QtWidgets

from console.recording.replay import SPEEDS, ReplayLink

_SLIDER_STEPS_PER_S = 10  # the slider's resolution: 0.1 s


def clock_text(seconds: float) -> str:
    minutes, s = divmod(max(0.0, seconds), 60)
    return f"{int(minutes):02d}:{s:04.1f}"


class SeekSlider(QtWidgets.QSlider):
    """A slider whose handle jumps to where it is touched (a plain one only steps by a page)."""

    def __init__(self):
        super().__init__(QtCore.Qt.Horizontal)
        self.setMinimumHeight(56)

    def mousePressEvent(self, e) -> None:
        if e.button() == QtCore.Qt.LeftButton:
            opt = QtWidgets.QStyleOptionSlider()
            self.initStyleOption(opt)
            handle = self.style().subControlRect(QtWidgets.QStyle.CC_Slider, opt, QtWidgets.QStyle.SC_SliderHandle, self)
            span = self.width() - handle.width()
            x = int(e.position().x() - handle.width() / 2)
            self.setValue(QtWidgets.QStyle.sliderValueFromPosition(self.minimum(), self.maximum(), x, span))
        super().mousePressEvent(e)  # the handle is under the finger now: pressing starts a drag


class TransportBar(QtWidgets.QFrame):
    def __init__(self, replay: ReplayLink, view_hz: float = 30.0, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent, objectName="panel")
        self.replay = replay
        box = QtWidgets.QVBoxLayout(self)
        box.setContentsMargins(14, 10, 14, 14)
        box.setSpacing(8)
        title = QtWidgets.QLabel(f"REPLAY — {replay.recording.path.name} — no robot: jogging and robot actions are off",
                                 objectName="panelTitle")
        title.setToolTip(str(replay.recording.path))
        title.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Preferred)  # a long name is cut
        box.addWidget(title)

        row = QtWidgets.QHBoxLayout()
        self.play_button = QtWidgets.QPushButton("▶ Play", objectName="preset")
        self.play_button.setFocusPolicy(QtCore.Qt.NoFocus)
        self.play_button.clicked.connect(self._play_pause)
        self.slider = SeekSlider()
        self.slider.setRange(0, max(1, round(replay.clock.duration_s * _SLIDER_STEPS_PER_S)))
        self.slider.setFocusPolicy(QtCore.Qt.NoFocus)
        for sig in (self.slider.sliderPressed, self.slider.sliderMoved, self.slider.sliderReleased):
            sig.connect(self._seek_to_slider)
        self.time_label = QtWidgets.QLabel("", objectName="statusValue")
        self.time_label.setMinimumWidth(150)
        row.addWidget(self.play_button)
        row.addWidget(self.slider, 1)
        row.addWidget(self.time_label)
        box.addLayout(row)

        speeds = QtWidgets.QHBoxLayout()
        self.speed_group = QtWidgets.QButtonGroup(self)
        self.speed_buttons: dict[float, QtWidgets.QPushButton] = {}
        for speed in SPEEDS:
            b = QtWidgets.QPushButton(f"{speed:g}×", objectName="preset", checkable=True)
            b.setFocusPolicy(QtCore.Qt.NoFocus)
            b.clicked.connect(lambda _=False, s=speed: self.replay.set_speed(s))
            self.speed_group.addButton(b)
            self.speed_buttons[speed] = b
            speeds.addWidget(b)
        speeds.addStretch(1)
        box.addLayout(speeds)

        self._timer = QtCore.QTimer(self, interval=int(1000 / view_hz))
        self._timer.timeout.connect(self.refresh)
        self._timer.start()
        self.refresh()

    def _play_pause(self) -> None:
        self.replay.pause() if self.replay.clock.playing else self.replay.play()
        self.refresh()

    def _seek_to_slider(self) -> None:
        self.replay.seek(self.slider.value() / _SLIDER_STEPS_PER_S)
        self.refresh()

    def refresh(self) -> None:
        clock = self.replay.clock
        playing = clock.playing
        text = "❚❚ Pause" if playing else ("↺ Again" if clock.at_end else "▶ Play")
        if self.play_button.text() != text:
            self.play_button.setText(text)
        elapsed = clock.elapsed_s
        if not self.slider.isSliderDown():  # the finger on the handle wins
            self.slider.blockSignals(True)
            self.slider.setValue(round(elapsed * _SLIDER_STEPS_PER_S))
            self.slider.blockSignals(False)
        self.time_label.setText(f"{clock_text(elapsed)} / {clock_text(clock.duration_s)}")
        button = self.speed_buttons.get(clock.speed)
        if button is not None and not button.isChecked():
            button.setChecked(True)
