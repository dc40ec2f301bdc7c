"""The bronchoscope camera's lens and orientation: the one definition the simulator's renderer
(backend_sim/camera.py) and the console's overlays (guidance arrow, target marker) share, so they
cannot disagree. Qt-free, numpy only.

Camera frame: x right in the image, y down, z the view direction (right-handed). The tip pose gives
it: the view axis is the tip's direction, the image's top is the tip's `up` (the bending section's
+bend side, so "bend up" moves the view toward the top of the image).

Lens: the generalized fisheye r ∝ tan(kθ)/k with k = 1 − distortion, θ the angle from the view axis.
distortion 0 is a pinhole, 1 (default) the equidistant f-θ lens of wide-angle endoscopes (r ∝ θ).
The field of view spans the image's inscribed circle.

Normalised image coordinates (what `project` returns and `ray` takes): x right, y down, (0, 0) the
image centre, radius 1 the image circle's rim (the half field of view). For a W × H image the pixel is
((1 + x) · W/2, (1 + y) · H/2). An angle in the image (`image_angle`) is in degrees, 0 = up, positive
clockwise on screen (90 = right).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def camera_frame(direction, up) -> np.ndarray:
    """The camera → world rotation (3, 3) whose columns are the image's right, down and the view
    direction. Both vectors are normalized and `up` is made perpendicular to `direction`; a zero
    direction, an `up` that is zero or parallel to it, or a non-finite or non-3-vector input raise
    ValueError."""
    d = np.asarray(direction, dtype=float)
    u = np.asarray(up, dtype=float)
    for name, v in (("direction", d), ("up", u)):
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    nd = math.sqrt(d @ d)
    if nd < 1e-9:
        raise ValueError("direction must not be zero")
    d = d / nd
    u_perp = u - (u @ d) * d
    nu, np_ = math.sqrt(u @ u), math.sqrt(u_perp @ u_perp)
    if np_ < 1e-6 * max(nu, 1e-300) or nu < 1e-9:
        raise ValueError("up must be non-zero and not parallel to direction (it sets the roll)")
    u_perp /= np_
    right = np.array([d[1] * u_perp[2] - d[2] * u_perp[1], d[2] * u_perp[0] - d[0] * u_perp[2],
                      d[0] * u_perp[1] - d[1] * u_perp[0]])  # d × up, written out (np.cross costs 20 µs)
    return np.column_stack([right, -u_perp, d])


def check_position(position) -> np.ndarray:
    o = np.asarray(position, dtype=float)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise ValueError(f"position must be 3 finite numbers, got {o!r}")
    return o


def to_camera(position, direction, up, points) -> np.ndarray:
    """World points (..., 3) in the camera frame of a tip pose (x right, y down, z ahead; mm)."""
    o = check_position(position)
    return (np.asarray(points, dtype=float) - o) @ camera_frame(direction, up)


def image_angle(xy) -> np.ndarray:
    """Degrees of a normalised image direction (x right, y down): 0 = up, 90 = right, ±180 = down."""
    xy = np.asarray(xy, dtype=float)
    return np.degrees(np.arctan2(xy[..., 0], -xy[..., 1]))


@dataclass(frozen=True)
class Lens:
    """The camera's projection: field of view (degrees across the image circle) and distortion."""

    fov_deg: float = 120.0
    distortion: float = 1.0

    def __post_init__(self):
        if not (0.0 < self.fov_deg < 180.0):
            raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg}")
        if not 0.0 <= self.distortion <= 1.0:
            raise ValueError(f"distortion must be in [0, 1], got {self.distortion}")

    @property
    def half_fov(self) -> float:
        """Radians from the view axis to the image circle's rim."""
        return math.radians(self.fov_deg) / 2.0

    @property
    def k(self) -> float:
        return 1.0 - self.distortion

    def theta_of_rho(self, rho) -> np.ndarray:
        """Angle from the view axis (rad) at normalised image-circle radius rho (0 centre, 1 rim)."""
        rho, half, k = np.asarray(rho), self.half_fov, self.k
        if k < 1e-6:
            return rho * half
        return np.arctan(rho * math.tan(k * half)) / k

    def rho_of_theta(self, theta) -> np.ndarray:
        """Normalised image radius at angle theta (rad) from the view axis (the inverse)."""
        theta, half, k = np.asarray(theta), self.half_fov, self.k
        if k < 1e-6:
            return theta / half
        return np.tan(k * np.minimum(theta, math.pi / 2 / k - 1e-6)) / math.tan(k * half)

    def project(self, v) -> np.ndarray:
        """Normalised image coordinates (..., 2) of camera-frame directions or points v (..., 3);
        NaN where v is behind the lens or outside the field of view."""
        v = np.asarray(v, dtype=float)
        theta = np.arctan2(np.hypot(v[..., 0], v[..., 1]), v[..., 2])
        rho = self.rho_of_theta(theta)
        phi = np.arctan2(v[..., 1], v[..., 0])
        xy = np.stack([rho * np.cos(phi), rho * np.sin(phi)], -1)
        xy[theta > self.half_fov] = np.nan
        return xy

    def ray(self, xy) -> np.ndarray:
        """Unit camera-frame directions (..., 3) seen at normalised image coordinates xy (..., 2)
        inside the image circle (rho <= 1)."""
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        rho = np.hypot(x, y)
        theta = self.theta_of_rho(rho)
        s = np.sin(theta) / np.maximum(rho, 1e-12)
        return np.stack([x * s, y * s, np.cos(theta)], axis=-1)

    def in_view(self, v) -> np.ndarray:
        """Whether camera-frame directions v (..., 3) are inside the field of view."""
        v = np.asarray(v, dtype=float)
        return np.arctan2(np.hypot(v[..., 0], v[..., 1]), v[..., 2]) <= self.half_fov

    def to_pixels(self, xy, width: int, height: int) -> np.ndarray:
        """Normalised image coordinates → pixel coordinates of a width × height image."""
        xy = np.asarray(xy, dtype=float)
        return np.stack([(1 + xy[..., 0]) * width / 2, (1 + xy[..., 1]) * height / 2], -1)
