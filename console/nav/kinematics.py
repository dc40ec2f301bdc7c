"""Forward and inverse kinematics of the bronchoscope, exactly as the seed prints them.

Joint variables: L0 axial advance (mm), alpha rotation (rad), beta bend (rad), with l0 the active
deflection length (mm). T05 = T01 T12 T23 T34 T45 has rotation

    [[c²a + cb s²a,  ca sa (cb-1),  sa sb],
     [ca sa (cb-1),  cb c²a + s²a,  ca sb],
     [-sa sb,        -ca sb,        cb   ]]

(orthonormal, det +1, third column = tip tangent) and position

    ( l0/b sa (1-cb),  l0/b ca (1-cb),  L0 + l0/b sb ).

The b -> 0 limit is evaluated exactly through (1-cos b)/b = (b/2) sinc²(b/2) and sin b / b = sinc b,
so every function here is smooth through a straight section. Pure numpy; arrays broadcast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# (1 - cos b)/b rises from 0 to its maximum at b* (tan(b*/2) = b*... solved below) and falls after:
# the tip radius r = l0 (1 - cos b)/b cannot exceed RHO_MAX * l0, and just below it two bends give it.
_B = 2.3311223704144226  # argmax of (1 - cos b)/b, rad (133.56°)
BETA_AT_MAX_RADIUS = _B
RHO_MAX = (1.0 - math.cos(_B)) / _B  # 0.7246...


def _sinc(x):
    return np.sinc(np.asarray(x, dtype=float) / np.pi)  # sin(x)/x, exact at 0


def _bend_radius_factor(beta):
    """(1 - cos b) / b, exact at b = 0."""
    b = np.asarray(beta, dtype=float)
    return 0.5 * b * _sinc(0.5 * b) ** 2


def tip_position(L0, alpha, beta, l0: float):
    """Tip position (x, y, z) in mm; arguments broadcast, result has a trailing axis of 3."""
    a = np.asarray(alpha, dtype=float)
    rho = l0 * _bend_radius_factor(beta)
    z = np.asarray(L0, dtype=float) + l0 * _sinc(beta)
    x, y, z = np.broadcast_arrays(rho * np.sin(a), rho * np.cos(a), z)
    return np.stack([x, y, z], axis=-1)


def tip_rotation(alpha, beta):
    """The seed's rotation block of T05 (..., 3, 3)."""
    a, b = np.broadcast_arrays(np.asarray(alpha, dtype=float), np.asarray(beta, dtype=float))
    ca, sa, cb, sb = np.cos(a), np.sin(a), np.cos(b), np.sin(b)
    return np.stack([
        np.stack([ca**2 + cb * sa**2, ca * sa * (cb - 1), sa * sb], axis=-1),
        np.stack([ca * sa * (cb - 1), cb * ca**2 + sa**2, ca * sb], axis=-1),
        np.stack([-sa * sb, -ca * sb, cb], axis=-1),
    ], axis=-2)


def tip_transform(L0: float, alpha: float, beta: float, l0: float) -> np.ndarray:
    """The homogeneous transform T05 (4x4) from the base to the tip frame."""
    T = np.eye(4)
    T[:3, :3] = tip_rotation(alpha, beta)
    T[:3, 3] = tip_position(L0, alpha, beta, l0)
    return T


@dataclass(frozen=True)
class Joints:
    L0: float  # mm
    alpha: float  # rad
    beta: float  # rad


class Unreachable(ValueError):
    """No joint values put the tip there; the message says why."""


def _solve_bend(rho: float, upper: bool) -> float:
    """beta in [0, b*] (or [b*, pi] when `upper`) with (1 - cos b)/b = rho, to machine precision."""
    lo, hi = (_B, math.pi) if upper else (0.0, _B)
    b = 2.0 * rho if not upper else 0.5 * (lo + hi)
    for _ in range(100):  # safeguarded Newton
        f = float(_bend_radius_factor(b)) - rho
        df = (math.sin(b) * b - (1.0 - math.cos(b))) / (b * b) if b > 1e-6 else 0.5 - b * b / 8.0
        if (f > 0) != upper:
            hi = b
        else:
            lo = b
        step = b - f / df if df != 0 else 0.5 * (lo + hi)
        nb = step if lo < step < hi else 0.5 * (lo + hi)
        if abs(nb - b) <= 1e-16 * max(1.0, b):
            return nb
        b = nb
    return b


def inverse_position(p, l0: float, beta_max: float = math.pi) -> list[Joints]:
    """All (L0, alpha, beta >= 0) with tip_position == p, nearest-straight first.

    One solution below the radius maximum; two for r/l0 between (1-cos beta_max)/beta_max and
    RHO_MAX when beta_max exceeds b* (133.56°); Unreachable beyond RHO_MAX * l0 or when only bends
    above `beta_max` would do. On the axis (r = 0) alpha is arbitrary and reported as 0.
    """
    x, y, z = (float(v) for v in p)
    r = math.hypot(x, y)
    rho = r / l0
    if rho > RHO_MAX * (1 + 1e-15):
        raise Unreachable(f"tip {r:.4f} mm off the axis exceeds the bending section's reach "
                          f"{RHO_MAX * l0:.4f} mm (l0 = {l0} mm)")
    rho = min(rho, RHO_MAX)
    alpha = math.atan2(x, y) if r > 0 else 0.0
    betas = [_solve_bend(rho, upper=False)]
    if beta_max > _B and rho >= float(_bend_radius_factor(beta_max)):
        betas.append(_solve_bend(rho, upper=True))
    sols = [Joints(z - l0 * float(_sinc(b)), alpha, b) for b in betas if b <= beta_max + 1e-12]
    if not sols:
        raise Unreachable(f"radius {r:.4f} mm needs a bend above the {math.degrees(beta_max):.1f}° limit")
    return sols


def inverse_pose(p, tangent, l0: float, tol_mm: float = 1e-6) -> Joints:
    """(L0, alpha, beta >= 0) from a sensor pose: tip position and tip direction (unit tangent).

    The direction fixes alpha and beta uniquely (beta in [0, pi]); the position must then agree
    (within `tol_mm` off the axis), else the pose is not one this mechanism can take.
    """
    t = np.asarray(tangent, dtype=float)
    n = np.linalg.norm(t)
    if not n > 0:
        raise Unreachable("tip direction is zero or not finite")
    tx, ty, tz = t / n
    s = math.hypot(tx, ty)
    beta = math.atan2(s, tz)
    if s > 1e-12:
        alpha = math.atan2(tx, ty)
    else:
        x, y = float(p[0]), float(p[1])
        alpha = math.atan2(x, y) if math.hypot(x, y) > 0 else 0.0
    L0 = float(p[2]) - l0 * float(_sinc(beta))
    expected = tip_position(L0, alpha, beta, l0)
    off = float(np.hypot(expected[0] - p[0], expected[1] - p[1]))
    if off > tol_mm:
        raise Unreachable(f"position is {off:.4f} mm off the arc its direction implies")
    return Joints(L0, alpha, beta)


def to_joint_range(j: Joints, bend_min: float, bend_max: float) -> Joints:
    """Express a beta >= 0 solution with the robot's signed bend: (alpha, -beta) is the same pose as
    (alpha + pi, beta). Prefers the positive bend; raises Unreachable outside [bend_min, bend_max]."""
    if j.beta <= bend_max:
        return j
    if -j.beta >= bend_min:
        a = j.alpha + math.pi
        return Joints(j.L0, math.atan2(math.sin(a), math.cos(a)), -j.beta)
    raise Unreachable(f"bend {math.degrees(j.beta):.2f}° is outside "
                      f"[{math.degrees(bend_min):.0f}°, {math.degrees(bend_max):.0f}°]")


# -- rotations as unit quaternions (w, x, y, z), the EM tracker's poses ------------------------

def quaternion_from_matrix(R) -> np.ndarray:
    """The unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method: the
    largest of the four squared components is taken first, so it is exact near 180° too)."""
    R = np.asarray(R, dtype=float)
    t = np.trace(R)
    sq = np.array([1.0 + t, 1.0 + 2 * R[0, 0] - t, 1.0 + 2 * R[1, 1] - t, 1.0 + 2 * R[2, 2] - t])
    k = int(np.argmax(sq))
    s = 2.0 * math.sqrt(sq[k])  # = 4 × the k-th component
    if k == 0:
        q = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        q = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    q = np.array(q)
    return -q if q[0] < 0 else q


def matrix_from_quaternion(q) -> np.ndarray:
    """The rotation matrix of a quaternion (w, x, y, z); it is normalised first."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotation_from_vector(v) -> np.ndarray:
    """The rotation matrix of a rotation vector (axis × angle in rad; Rodrigues)."""
    x, y, z = (float(c) for c in v)
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.eye(3)
    x, y, z = x / angle, y / angle, z / angle
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
