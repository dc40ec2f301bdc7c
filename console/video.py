"""The bronchoscope video on the console side: newest frame wins.

The link callback only stores the newest encoded frame; one decoder thread decodes it (OpenCV
releases the GIL while it decodes); the GUI takes the newest decoded image. A frame that arrives
before the previous one was decoded replaces it: under load the view drops frames, it never queues
them, so what is shown is at most one decode old. While nobody shows the video (`active` off: the
camera page is hidden) frames are still received and counted but not decoded; the newest one is
decoded as soon as it is shown again.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from console.events import Signal
from console.wire import protocol as p

STALE_MS = 200.0  # the newest frame older than this: the operator is warned (issue 4)


@dataclass(frozen=True)
class Picture:
    image: np.ndarray  # (h, w, 3) uint8, BGR
    seq: int  # the slave's frame number
    stamp: float  # capture time, UNIX s
    decoded_at: float  # UNIX s


class VideoFeed:
    def __init__(self, clock=time.time):
        self._clock = clock
        self._pending: p.CameraFrame | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self.active = True  # decode what arrives (see set_active)
        self.latest: Picture | None = None
        self.arrived = Signal()  # (frame) every frame as it arrives, on the link's thread
        self.received = 0
        self.decoded = 0
        self.dropped = 0  # replaced before they were decoded
        self.bad = 0  # did not decode as JPEG
        self._arrivals: deque[float] = deque(maxlen=120)
        self.decode_ms: deque[float] = deque(maxlen=2000)  # per decoded frame, for the benchmark
        self._thread = threading.Thread(target=self._decode_loop, name="video-decode", daemon=True)
        self._thread.start()

    def offer(self, frame: p.CameraFrame) -> None:
        """From the link thread: keep only the newest."""
        with self._lock:
            if self._pending is not None and self.active:
                self.dropped += 1
            self._pending = frame
            self.received += 1
            self._arrivals.append(self._clock())
        self._wake.set()
        self.arrived.emit(frame)

    def set_active(self, active: bool) -> None:
        """Decode frames (the video is on screen) or only keep the newest (it is not: ~3 % of a core saved)."""
        self.active = active
        self._wake.set()

    def _decode_loop(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._stop:
                return
            if not self.active:
                continue
            with self._lock:
                frame, self._pending = self._pending, None
            if frame is None:
                continue
            t0 = time.perf_counter()
            image = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
            self.decode_ms.append((time.perf_counter() - t0) * 1e3)
            if image is None:
                self.bad += 1
                continue
            self.latest = Picture(image, frame.seq, frame.stamp, self._clock())
            self.decoded += 1

    def fps(self) -> float:
        """Frames received over the last second."""
        now = self._clock()
        with self._lock:
            return float(sum(1 for t in self._arrivals if now - t <= 1.0))

    def age_ms(self) -> float | None:
        """How old the newest decoded frame is (capture → now), or None before the first."""
        pic = self.latest
        return None if pic is None else (self._clock() - pic.stamp) * 1e3

    @property
    def stale(self) -> bool:
        age = self.age_ms()
        return age is None or age > STALE_MS

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=1.0)
