"""The EM tracker as the console sees it: the newest sample, each sensor's health, a stale-data
watchdog and the recent trail of the tip sensor. Qt-free; fed from ConsoleModel.poll() on the GUI
thread, like the tip and the status.

Positions stay in the tracker's frame (mm) here; console.nav.registration maps them to the airway.
"""

from __future__ import annotations

import math
import time

import numpy as np

from console.nav.kinematics import matrix_from_quaternion
from console.wire import protocol as p

STALE_S = 0.5  # no sample for longer than this → stale (issue 5)
TRAIL_S = 60.0  # the trail keeps this much history
_TRAIL_CAPACITY_HZ = 250  # rows per second the ring can hold (a 40 Hz Aurora uses a sixth of it)
_STATE_WORDS = {"missing": "missing (not detected)", "out_of_volume": "outside the field generator's volume"}


class EmTrack:
    """Latest EM sample, sensor health, watchdog and trail. `clock` is the model's monotonic clock."""

    def __init__(self, clock=time.monotonic, stale_s: float = STALE_S, trail_s: float = TRAIL_S,
                 sensor: str = "tip"):
        self._clock = clock
        self.stale_s = stale_s
        self.trail_s = trail_s
        self.sensor_name = sensor  # the sensor the trail follows
        self.sample: p.EmSample | None = None
        self.sensors: dict[str, p.EmSensor] = {}
        self.received = 0
        self.lost = 0  # frames missing between received frame numbers
        self.last_arrival = -math.inf
        self._arrivals = np.full(41, -math.inf)  # for the measured rate
        n = int(trail_s * _TRAIL_CAPACITY_HZ)
        self._t = np.empty(n)  # sample stamps (slave clock, UNIX s)
        self._xyz = np.empty((n, 3))
        self._n = 0  # rows written in all (the ring index is _n % capacity)

    # -- input (GUI thread) ---------------------------------------------------------------------
    def take(self, sample: p.EmSample, arrival: float) -> None:
        if self.sample is not None and sample.seq > self.sample.seq + 1:
            self.lost += sample.seq - self.sample.seq - 1
        self.sample = sample
        self.sensors = {s.name: s for s in sample.sensors}
        self.received += 1
        self.last_arrival = arrival
        self._arrivals[self.received % len(self._arrivals)] = arrival
        s = self.sensors.get(self.sensor_name)
        if s is not None and s.state == "ok":
            if self._n and sample.stamp < self._t[(self._n - 1) % len(self._t)]:
                self._n = 0  # time went back (a replay seeked): the trail starts over
            k = self._n % len(self._t)
            self._t[k] = sample.stamp
            self._xyz[k] = s.position
            self._n += 1

    def clear_trail(self) -> None:
        self._n = 0

    # -- health ---------------------------------------------------------------------------------
    @property
    def age_s(self) -> float:
        """Seconds since the newest sample arrived (inf before any)."""
        return self._clock() - self.last_arrival

    @property
    def stale(self) -> bool:
        return self.age_s > self.stale_s

    @property
    def stale_reason(self) -> str:
        """Why the data is stale, "" when it is not."""
        if self.sample is None:
            return "no EM samples yet"
        age = self.age_s
        return f"no EM sample for {age:.1f} s" if age > self.stale_s else ""

    @property
    def health(self) -> dict[str, str]:
        """Sensor name → its state ("ok", "missing", "out_of_volume") in the newest sample."""
        return {name: s.state for name, s in self.sensors.items()}

    @property
    def tip(self) -> p.EmSensor | None:
        """The followed sensor in the newest sample, whatever its state."""
        return self.sensors.get(self.sensor_name)

    @property
    def tip_ok(self) -> bool:
        """A fresh, valid pose of the followed sensor."""
        return not self.stale and self.tip is not None and self.tip.state == "ok"

    @property
    def problem(self) -> str:
        """What the operator must know about the tracker now, "" when all is well."""
        if self.stale:
            return self.stale_reason
        if self.tip is None:
            return f"EM sensor {self.sensor_name!r} not reported"
        bad = [f"{name} sensor {_STATE_WORDS[st]}" for name, st in self.health.items() if st != "ok"]
        return "; ".join(bad)

    @property
    def rate_hz(self) -> float:
        """Samples per second over the last 40 arrivals (0 before two)."""
        got = self._arrivals[np.isfinite(self._arrivals)]
        if len(got) < 2 or got.max() <= got.min():
            return 0.0
        return (len(got) - 1) / (got.max() - got.min())

    # -- pose and trail -------------------------------------------------------------------------
    def tip_pose(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(position (3,), rotation 3×3: sensor → tracker) of the followed sensor, or None unless tip_ok."""
        if not self.tip_ok:
            return None
        return np.array(self.tip.position), matrix_from_quaternion(self.tip.orientation)

    def trail(self, seconds: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(stamps (n,), positions (n, 3)) of the followed sensor's valid samples, oldest first, within
        `seconds` (default: the whole trail, `trail_s`) before the newest one; copies."""
        cap = len(self._t)
        n = min(self._n, cap)
        if n == 0:
            return np.empty(0), np.empty((0, 3))
        order = (np.arange(self._n - n, self._n)) % cap
        t, xyz = self._t[order], self._xyz[order]
        keep = t >= t[-1] - (self.trail_s if seconds is None else min(seconds, self.trail_s))
        return t[keep], xyz[keep]

    def average(self, seconds: float = 0.5) -> tuple[np.ndarray, float, int]:
        """(mean position, RMS spread about it in mm, samples) of the followed sensor over the last
        `seconds`: a landmark is recorded from this, with the scope held still. Raises ValueError
        when there is no fresh, valid pose."""
        if not self.tip_ok:
            raise ValueError(self.problem or f"EM sensor {self.sensor_name!r} has no pose")
        _, xyz = self.trail(seconds)
        mean = xyz.mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum((xyz - mean) ** 2, axis=1))))
        return mean, spread, len(xyz)
