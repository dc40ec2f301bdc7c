"""Cosserat rod statics of the bronchoscope's bending section (pure numpy).

Centerline p(s), frame R(s) (columns d1, d2, d3 = tangent in the unloaded rod), internal force
n(s) and moment m(s) in the global frame, for s in [0, L]:

    p' = R v,   R' = R û,   n' = -f,   m' = -p' × n - l
    v = S⁻¹ Rᵀn + v*,  u = B⁻¹ Rᵀm + u*        (n = S(σ - σ0), τ = B(κ - κ0), in the body frame)
    B = diag(E I1, E I2, G I3),  S = diag(αc G A, αc G A, E A),  v* = (0, 0, 1)

u* is the reference curvature: pre-curvature plus the tendon drive, which asks for a uniform
curvature β/L about d1, bending the tip toward +d2 by β (the seed's bend with α = 0). Point forces
at any s, a tip force and moment, and distributed gravity in any direction are loads.

The clamped end p(0) = 0, R(0) = I is integrated with RK4; n(0), m(0) are found by Newton shooting
so that n(L), m(L) equal the tip load. The Jacobian comes from 6 perturbed shots integrated in the
same batched pass, so one Newton iteration costs one vectorized integration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class RodParams:
    length: float = 50.0  # mm
    diameter: float = 5.2  # mm, solid circular section unless inner_diameter > 0
    inner_diameter: float = 0.0  # mm
    youngs_modulus: float = 19e3  # N/mm² (19 GPa, the seed's value)
    poisson: float = 0.3
    shear_coefficient: float = 0.9  # αc (Timoshenko, ~0.9 for a solid circle)
    density: float = 1.2e-6  # kg/mm³
    steps: int = 100  # RK4 steps along the rod
    shear_stiffness_scale: float = 1.0  # >> 1 makes the rod inextensible and unshearable (elastica)

    @property
    def area(self) -> float:
        return math.pi / 4 * (self.diameter**2 - self.inner_diameter**2)

    @property
    def second_moment(self) -> float:  # I1 = I2
        return math.pi / 64 * (self.diameter**4 - self.inner_diameter**4)

    @property
    def shear_modulus(self) -> float:
        return self.youngs_modulus / (2 * (1 + self.poisson))

    @property
    def bending_stiffness(self) -> np.ndarray:  # B = diag(EI1, EI2, GI3), N·mm²
        E, G, I = self.youngs_modulus, self.shear_modulus, self.second_moment
        return np.array([E * I, E * I, G * 2 * I])

    @property
    def shear_stiffness(self) -> np.ndarray:  # S = diag(αc GA, αc GA, EA), N
        A, G = self.area, self.shear_modulus
        k = self.shear_stiffness_scale
        return k * np.array([self.shear_coefficient * G * A, self.shear_coefficient * G * A, self.youngs_modulus * A])


@dataclass
class Loads:
    tip_force: np.ndarray = field(default_factory=lambda: np.zeros(3))  # N, global frame
    tip_moment: np.ndarray = field(default_factory=lambda: np.zeros(3))  # N·mm
    point_forces: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (s in mm, N)
    gravity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # mm/s², e.g. (0, -9810, 0)
    bend: float = 0.0  # tendon-commanded bend β, rad
    precurvature: np.ndarray = field(default_factory=lambda: np.zeros(3))  # κ0 in the body frame, 1/mm


@dataclass
class RodState:
    s: np.ndarray  # (N+1,)
    p: np.ndarray  # (N+1, 3) centerline, mm
    R: np.ndarray  # (N+1, 3, 3) frames
    n: np.ndarray  # (N+1, 3) internal force, N
    m: np.ndarray  # (N+1, 3) internal moment, N·mm
    iterations: int
    residual: float

    @property
    def tip_position(self) -> np.ndarray:
        return self.p[-1]

    @property
    def tip_frame(self) -> np.ndarray:
        return self.R[-1]


class NotConverged(RuntimeError):
    pass


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b for (batch, 3) arrays (np.cross is slow on small arrays)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _rhs(R, n, m, Binv, Sinv, u_star, f):
    Rt = R.transpose(0, 2, 1)
    v = (Rt @ n[:, :, None])[:, :, 0] * Sinv
    v[:, 2] += 1.0
    u = (Rt @ m[:, :, None])[:, :, 0] * Binv + u_star
    dp = (R @ v[:, :, None])[:, :, 0]
    # R û, column by column: (R û)[:, :, j] = R (u × e_j)
    c0, c1, c2 = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    u0, u1, u2 = u[:, 0:1], u[:, 1:2], u[:, 2:3]
    dR = np.stack([c1 * u2 - c2 * u1, c2 * u0 - c0 * u2, c0 * u1 - c1 * u0], axis=2)
    dn = np.broadcast_to(-f, n.shape)
    dm = -_cross(dp, n)
    return dp, dR, dn, dm


def _integrate(params: RodParams, loads: Loads, n0: np.ndarray, m0: np.ndarray, keep: bool = False):
    """Shoot from the clamp for a batch of initial (n0, m0); returns tip (n, m) and, with keep, the path."""
    L, N = params.length, params.steps
    Binv, Sinv = 1.0 / params.bending_stiffness, 1.0 / params.shear_stiffness
    u_star = np.asarray(loads.precurvature, dtype=float) + np.array([-loads.bend / L, 0.0, 0.0])
    f = params.density * params.area * np.asarray(loads.gravity, dtype=float) * 1e-3  # kg·mm/s² → N
    b = n0.shape[0]
    p = np.zeros((b, 3))
    R = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
    n, m = n0.copy(), m0.copy()
    # Segment boundaries: RK4 steps of ~L/N, breaking exactly at point loads (where n jumps).
    cuts = sorted({0.0, L, *(min(max(s, 0.0), L) for s, _ in loads.point_forces)})
    path = [] if keep else None
    s_now = 0.0
    if keep:
        path.append((s_now, p[0].copy(), R[0].copy(), n[0].copy(), m[0].copy()))
    for a, z in zip(cuts[:-1], cuts[1:]):
        for s_pf, F in loads.point_forces:
            if s_pf == a and a > 0:
                n = n - np.asarray(F, dtype=float)
        k = max(1, round(N * (z - a) / L))
        h = (z - a) / k
        for _ in range(k):
            k1 = _rhs(R, n, m, Binv, Sinv, u_star, f)
            k2 = _rhs(R + h / 2 * k1[1], n + h / 2 * k1[2], m + h / 2 * k1[3], Binv, Sinv, u_star, f)
            k3 = _rhs(R + h / 2 * k2[1], n + h / 2 * k2[2], m + h / 2 * k2[3], Binv, Sinv, u_star, f)
            k4 = _rhs(R + h * k3[1], n + h * k3[2], m + h * k3[3], Binv, Sinv, u_star, f)
            p = p + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            R = R + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            n = n + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            m = m + h / 6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3])
            s_now += h
            if keep:
                path.append((s_now, p[0].copy(), R[0].copy(), n[0].copy(), m[0].copy()))
    for s_pf, F in loads.point_forces:  # a point force exactly at the tip
        if s_pf >= L:
            n = n - np.asarray(F, dtype=float)
    return n, m, path


def solve(params: RodParams, loads: Loads, guess: tuple[np.ndarray, np.ndarray] | None = None,
          tol: float = 1e-12, max_iter: int = 30) -> RodState:
    """The static equilibrium of the clamped rod under `loads`."""
    F_tip = np.asarray(loads.tip_force, dtype=float)
    M_tip = np.asarray(loads.tip_moment, dtype=float)
    L = params.length
    if guess is None:
        # Straight-rod statics: n0 = all external forces, m0 = their moment about the clamp.
        grav = params.density * params.area * np.asarray(loads.gravity, dtype=float) * 1e-3 * L
        n0 = F_tip + grav + sum((np.asarray(F, float) for _, F in loads.point_forces), np.zeros(3))
        m0 = M_tip + np.cross([0, 0, L], F_tip) + np.cross([0, 0, L / 2], grav)
        m0 = m0 + sum((np.cross([0, 0, s], F) for s, F in loads.point_forces), np.zeros(3))
        m0 = m0 - params.bending_stiffness * np.array([-loads.bend / L, 0, 0])
        x = np.concatenate([n0, m0])
    else:
        x = np.concatenate(guess)
    force_scale = max(1e-6, float(np.abs(x[:3]).max()), float(np.abs(F_tip).max()))
    moment_scale = max(1e-6 * L, float(np.abs(x[3:]).max()))
    scale = np.array([force_scale] * 3 + [moment_scale] * 3)
    target = np.concatenate([F_tip, M_tip])
    for it in range(1, max_iter + 1):
        eps = 1e-7 * scale
        X = np.vstack([x, x + np.diag(eps)])
        n_end, m_end, _ = _integrate(params, loads, X[:, :3], X[:, 3:])
        res = np.concatenate([n_end, m_end], axis=1) - target
        r0 = res[0] / scale
        err = float(np.abs(r0).max())
        if err < tol:
            break
        J = ((res[1:] - res[0]) / eps[:, None]).T / scale[:, None]
        dx = np.linalg.solve(J, r0)
        # Backtracking: large deflections start far from the straight-rod guess.
        step = 1.0
        for _ in range(8):
            with np.errstate(over="ignore", invalid="ignore"):  # a wild trial step may blow up
                n_try, m_try, _ = _integrate(params, loads, (x - step * dx)[None, :3], (x - step * dx)[None, 3:])
                r_try = (np.concatenate([n_try[0], m_try[0]]) - target) / scale
            if np.abs(r_try).max() < err:
                break
            step *= 0.5
        x = x - step * dx
    else:
        raise NotConverged(f"rod shooting did not converge in {max_iter} iterations (residual {err:.2e})")
    n_end, m_end, path = _integrate(params, loads, x[None, :3], x[None, 3:], keep=True)
    s, p, R, n, m = (np.array(v) for v in zip(*path))
    return RodState(s, p, R, n, m, it, err)
