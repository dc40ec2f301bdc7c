"""The simulated EM tracker (NDI Aurora-like): a 6-DOF sensor at the scope's tip and an optional
reference sensor fixed on the patient, sampled at 40 Hz, reported in the tracker's own frame.

Model and choices:
- The tracker's frame is the field generator's. The airway frame (console.nav.airway) sits in it by a
  rigid transform p_tracker = R p_airway + T that the console does not know: given in `[em]`
  (rotation_deg, translation) or drawn from `seed` (any rotation; the chest near the volume's centre).
- The tip sensor's pose is the tip model's (backend_sim.lumen through instruments.tip_handler): position,
  tangent and up in the airway frame, the newest answer (50 Hz), so a sample is at most ~20 ms
  behind the drive. Its frame: z along the tangent, y toward up. The reference sensor's frame is the
  airway frame's orientation at `reference_position`.
- Noise: independent per sample, isotropic Gaussian, scaled so the 3-D position error's RMS is
  `position_noise_mm` and the orientation error's angle RMS is `orientation_noise_deg` (a random
  rotation vector). No field distortion, no latency beyond the tip model's.
- States: "out_of_volume" when the true position is outside the measurement box, "missing" when
  configured so (an unplugged coil) or before the tip model's first answer; then the pose is NaN,
  as real trackers report it.
- Cost: a handful of small numpy operations per 40 Hz sample; the 1 kHz loop calls `sample`.
"""

from __future__ import annotations

import math

import numpy as np

from backend_sim.config import EmConfig
from console.nav.kinematics import matrix_from_quaternion, quaternion_from_matrix, rotation_from_vector
from console.wire import protocol as p

# The middle of the region the scope works in (airway frame, mm: around the main carina); a seeded
# transform puts it near the measurement volume's centre.
WORK_CENTRE = np.array([0.0, 0.0, 130.0])
SEEDED_OFFSET_MM = 40.0  # ± on each axis, from the volume's centre
_NAN3, _NAN4 = [math.nan] * 3, [math.nan] * 4


def hidden_transform(cfg: EmConfig) -> tuple[np.ndarray, np.ndarray]:
    """(R, T) with p_tracker = R p_airway + T, from the config or drawn from its seed."""
    rng = np.random.default_rng(cfg.seed)
    if cfg.rotation_deg:
        rx, ry, rz = (math.radians(a) for a in cfg.rotation_deg)
        R = rotation_from_vector([0, 0, rz]) @ rotation_from_vector([0, ry, 0]) @ rotation_from_vector([rx, 0, 0])
    else:
        q = rng.normal(size=4)  # a uniformly distributed rotation
        R = matrix_from_quaternion(q)
    if cfg.translation:
        T = np.array(cfg.translation, dtype=float)
    else:
        centre = 0.5 * (np.array(cfg.volume_min) + np.array(cfg.volume_max))
        T = centre + rng.uniform(-SEEDED_OFFSET_MM, SEEDED_OFFSET_MM, 3) - R @ WORK_CENTRE
    return R, T


class EmTracker:
    def __init__(self, cfg: EmConfig):
        self.cfg = cfg
        self.R, self.T = hidden_transform(cfg)
        self._rng = np.random.default_rng([cfg.seed, 1])
        self._sigma_p = cfg.position_noise_mm / math.sqrt(3.0)
        self._sigma_r = math.radians(cfg.orientation_noise_deg) / math.sqrt(3.0)
        self._lo, self._hi = np.array(cfg.volume_min, dtype=float), np.array(cfg.volume_max, dtype=float)
        self._tip: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # airway frame
        ref = np.array(cfg.reference_position, dtype=float)
        self._reference = (self.R @ ref + self.T, quaternion_from_matrix(self.R))  # tracker frame
        self.seq = 0
        truth_q = quaternion_from_matrix(self.R.T).tolist()  # tracker → airway
        self._truth_rt = (truth_q, (-self.R.T @ self.T).tolist())

    def set_tip(self, position, direction, up) -> None:
        """The tip model's newest pose, airway frame."""
        self._tip = (np.asarray(position, dtype=float), np.asarray(direction, dtype=float),
                     np.asarray(up, dtype=float))
        (ux, uy, uz), (dx, dy, dz) = up, direction
        x = np.array([uy * dz - uz * dy, uz * dx - ux * dz, ux * dy - uy * dx])  # up × direction (np.cross: 40 µs)
        frame = self.R @ np.column_stack([x / math.sqrt(x @ x), self._tip[2], self._tip[1]])
        self._tip_pose = (self.R @ self._tip[0] + self.T, quaternion_from_matrix(frame))

    def _measure(self, name: str, position: np.ndarray, q: np.ndarray) -> p.EmSensor:
        """A sensor's reading of its true pose (tracker frame; orientation as a quaternion)."""
        if name in self.cfg.missing:
            return p.EmSensor(name, "missing", _NAN3, _NAN4)
        if np.any(position < self._lo) or np.any(position > self._hi):
            return p.EmSensor(name, "out_of_volume", _NAN3, _NAN4)
        noise = self._rng.normal(0.0, 1.0, 6)
        # the orientation error: a rotation by the vector noise[3:] σ, applied in the tracker frame
        vx, vy, vz = (float(c) * self._sigma_r for c in noise[3:])
        angle = math.sqrt(vx * vx + vy * vy + vz * vz)
        s = math.sin(0.5 * angle) / angle if angle > 1e-12 else 0.5
        a, b, c, d = math.cos(0.5 * angle), s * vx, s * vy, s * vz
        w, x, y, z = (float(e) for e in q)
        noisy_q = [a * w - b * x - c * y - d * z, a * x + b * w + c * z - d * y,
                   a * y - b * z + c * w + d * x, a * z + b * y - c * x + d * w]
        return p.EmSensor(name, "ok", (position + self._sigma_p * noise[:3]).tolist(), noisy_q)

    def sample(self, stamp: float) -> tuple[p.EmSample, p.EmTruth | None]:
        """One tracker frame, and its truth (None until the tip model has answered)."""
        self.seq += 1
        sensors, truth = [], None
        if self._tip is None:
            sensors.append(p.EmSensor("tip", "missing", _NAN3, _NAN4))
        else:
            pos, direction, up = self._tip
            sensors.append(self._measure("tip", *self._tip_pose))
            truth = p.EmTruth(v=p.PROTOCOL_VERSION, seq=self.seq, stamp=stamp, rotation=self._truth_rt[0],
                              translation=self._truth_rt[1], tip_position=pos.tolist(),
                              tip_direction=direction.tolist(), tip_up=up.tolist())
        if self.cfg.reference:
            sensors.append(self._measure("reference", *self._reference))
        return p.EmSample(v=p.PROTOCOL_VERSION, seq=self.seq, stamp=stamp, sensors=sensors), truth


def benchmark(n: int = 4000) -> dict:
    """What the EM tracker costs the 1 kHz loop (µs per call): a 40 Hz sample (noise, quaternion,
    message) and its encoding, a 50 Hz new tip pose; beside them the floor, one numpy normal draw."""
    import time

    from backend_sim.config import SimConfig

    tracker = EmTracker(SimConfig.load().em)
    rng = np.random.default_rng(0)

    def us(fn) -> float:
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return round(float(np.median(times)) * 1e6, 2)

    tip = ([1.0, -2.0, 120.0], [0.0, 0.6, 0.8], [0.0, 0.8, -0.6])
    tracker.set_tip(*tip)
    msg = tracker.sample(0.0)[0]
    return {"sample_us": us(lambda: tracker.sample(0.0)), "encode_us": us(lambda: p.encode(msg)),
            "set_tip_us": us(lambda: tracker.set_tip(*tip)), "floor_numpy_normal_us": us(lambda: rng.normal(0, 1, 6)),
            "loop_budget_us": 1000.0}
