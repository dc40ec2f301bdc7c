"""Cosserat rod statics of the bronchoscope's bending section (numpy, its Newton iteration compiled).

Centerline p(s), frame R(s) (columns d1, d2, d3 = tangent in the unloaded rod), internal force
n(s) and moment m(s) in the global frame, for s in [0, L]:

    p' = R v,   R' = R û,   n' = -f,   m' = -p' × n - l
    v = S⁻¹ Rᵀn + v*,  u = B⁻¹ Rᵀm + u*        (n = S(σ - σ0), τ = B(κ - κ0), in the body frame)
    B = diag(E I1, E I2, G I3),  S = diag(αc G A, αc G A, E A),  v* = (0, 0, 1)

u* is the reference curvature: pre-curvature plus the tendon drive, which asks for a uniform
curvature β/(L − s0) about d1 on the driven section s ≥ s0 (s0 = 0 by default: the whole rod), bending
the tip toward +d2 by β (the seed's bend with α = 0). Point forces at any s, a tip force and moment,
and distributed gravity in any direction are loads.

n follows from the loads alone, so the tip force holds by construction; the frames and moments at the
RK4 nodes (the clamp's frame fixed at R(0) = I) are found by multiple shooting so that m(L) equals the
tip moment: every interval's RK4 step, with its finite-difference Jacobian, is one row block of a single
batched integration, and Newton's step is condensed to a 3×3 system (`_newton_numpy`; docs/rod.md). The
iteration runs in the C extension backend_sim._rodkernel (_rodkernel.c) when the install compiled it
(`KERNEL`), else in numpy: the same steps on the same discrete problem.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

try:
    from backend_sim import _rodkernel
except ImportError:  # built without a C compiler: the numpy iteration
    _rodkernel = None

KERNELS = ("c", "numpy") if _rodkernel is not None else ("numpy",)  # the Newton iterations built here
KERNEL = KERNELS[0]  # the one solve() runs


@dataclass(frozen=True)
class RodParams:
    length: float = 50.0  # mm
    diameter: float = 5.2  # mm, solid circular section unless inner_diameter > 0
    inner_diameter: float = 0.0  # mm
    youngs_modulus: float = 19e3  # N/mm² (19 GPa, the seed's value)
    poisson: float = 0.3
    shear_coefficient: float = 0.9  # αc (Timoshenko, ~0.9 for a solid circle)
    density: float = 1.2e-6  # kg/mm³
    steps: int = 10  # RK4 steps along the rod; 10 meet Bisshopp–Drucker to its 6 printed digits up to FL²/EI = 10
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
    bend: float = 0.0  # tendon-commanded bend β, rad, spread uniformly over the driven section
    bend_from: float = 0.0  # mm: the driven (bending) section is s ≥ bend_from; before it a passive shaft
    section_stiffness: float = 1.0  # EI of the driven section relative to the rod's (articulation softening)
    precurvature: np.ndarray = field(default_factory=lambda: np.zeros(3))  # κ0 in the body frame, 1/mm


@dataclass
class RodState:
    s: np.ndarray  # (N+1,)
    p: np.ndarray  # (N+1, 3) centerline, mm
    R: np.ndarray  # (N+1, 3, 3) frames
    n: np.ndarray  # (N+1, 3) internal force, N
    m: np.ndarray  # (N+1, 3) internal moment, N·mm
    iterations: int  # Newton steps, over all load increments
    residual: float
    load_steps: int = 1  # 1: Newton from the guess converged; more: the loads were applied in that many increments

    @property
    def tip_position(self) -> np.ndarray:
        return self.p[-1]

    @property
    def tip_frame(self) -> np.ndarray:
        return self.R[-1]


class NotConverged(RuntimeError):
    pass


# (w @ _HAT).reshape(..., 3, 3) is ŵ, the cross-product matrix of w: one matrix product for a batch
_HAT = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]], [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                 [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], dtype=float).reshape(3, 9)


def _hat(w: np.ndarray) -> np.ndarray:
    return (w @ _HAT).reshape(*w.shape[:-1], 3, 3)


_EYE = np.eye(3)
_WIDTH = 12  # the integrated state of an interval: R (9, row-major), m (3); n is known, p never feeds back
_PER = 7  # rows per interval: the state, its frame turned about 3 axes, its moment changed along 3


@functools.lru_cache(maxsize=32)
def _layout(params: RodParams, cuts: tuple, bend: float, bend_from: float, section_stiffness: float,
            precurvature: tuple) -> tuple:
    """What a solve's loads do not change (cached across a ramp): nodes, step lengths and, per interval, the
    compliance and offset rows (v, u); with each interval's row repeated for a batch of `per` rows; and the
    unloaded shape at the nodes (frames, centerline), where a cold solve starts."""
    L, N = params.length, params.steps
    s, h, driven = [0.0], [], []
    for a, z in zip(cuts[:-1], cuts[1:]):
        k = max(1, round(N * (z - a) / L))
        s += [a + (z - a) * (i + 1) / k for i in range(k - 1)] + [z]
        h += [(z - a) / k] * k
        driven += [a >= bend_from] * k
    drive = np.array([-bend / (L - bend_from), 0.0, 0.0])
    shaft = np.stack([1.0 / params.shear_stiffness, 1.0 / params.bending_stiffness])
    section = shaft * np.array([[1.0], [1.0 / section_stiffness]])
    v_star, kappa0 = np.array([0.0, 0.0, 1.0]), np.array(precurvature)
    driven = np.array(driven)[:, None, None]
    compliance = np.where(driven, section, shaft)  # (M, 2, 3)
    offset = np.where(driven, np.stack([v_star, kappa0 + drive]), np.stack([v_star, kappa0]))
    h = np.array(h)
    rows = {per: (np.repeat(h, per)[:, None], np.repeat(compliance, per, axis=0), np.repeat(offset, per, axis=0))
            for per in (1, _PER)}
    unloaded = _unloaded_shape(h, offset)
    shared = [np.array(s), h, compliance, offset, *(a for r in rows.values() for a in r), *unloaded]
    for a in shared:  # shared by every solve of this layout (and its RodState.s): read-only
        a.flags.writeable = False
    return shared[0], h, compliance, offset, rows, unloaded


class _Grid:
    """The nodes s_0 = 0 … s_M = L (one RK4 step per interval), what the loads make known on them, and the
    RK4 step of a batch of intervals: `per` rows each, row block k starting at node k."""

    def __init__(self, params: RodParams, loads: Loads):
        L = params.length
        self.forces = [(min(max(s_i, 0.0), L), np.asarray(F, dtype=float)) for s_i, F in loads.point_forces]
        cuts = tuple(sorted({0.0, L, loads.bend_from, *(s_i for s_i, _ in self.forces)}))
        self.s, self.h, self.compliance, self.offset, self._rows, self.unloaded = _layout(
            params, cuts, float(loads.bend), float(loads.bend_from), float(loads.section_stiffness),
            tuple(np.asarray(loads.precurvature, dtype=float)))
        self.L = L
        self.f = params.density * params.area * np.asarray(loads.gravity, dtype=float) * 1e-3  # kg·mm/s² → N
        self.tip_force = np.asarray(loads.tip_force, dtype=float)
        self.tip_moment = np.asarray(loads.tip_moment, dtype=float)
        # n(s⁺) = F_tip + f (L − s) + Σ F_i beyond s: statics alone fixes the internal force (a force at 0 is the clamp's)
        n_right = self.tip_force + np.outer(L - self.s, self.f)
        for s_i, F in self.forces:
            n_right[self.s < s_i] += F
        self.n_left = np.vstack([n_right[:1], n_right[:-1] - np.outer(self.h, self.f)])  # n(s⁻), n(0) at node 0
        # n at each interval's stage points 0, h/2, h: (3, M, 3)
        self.n_stages = n_right[None, :-1] - np.array([0.0, 0.5, 1.0])[:, None, None] * self.h[None, :, None] * self.f

    @functools.cached_property
    def _stages(self) -> dict:
        """The stage forces for `step`'s batches of `per` rows: in the first row of a [n, m] buffer, and n̂."""
        out = {}
        for per in (1, _PER):
            n = np.repeat(self.n_stages, per, axis=1)
            nm = np.zeros((*n.shape[:2], 2, 3))
            nm[:, :, 0] = n
            out[per] = (nm, _hat(n))
        return out

    def step(self, Z: np.ndarray, per: int):
        """One RK4 step over each row's interval: the end states (frames drawn toward SO(3)) and Δp."""
        h, compliance, offset = self._rows[per]
        nm, n_hat = self._stages[per]

        def derivative(Z, i):  # (R', m') packed like Z, and p'
            b = Z.shape[0]
            R = Z[:, :9].reshape(b, 3, 3)
            nm[i][:, 1] = Z[:, 9:]
            vu = nm[i] @ R  # rows (Rᵀn)ᵀ, (Rᵀm)ᵀ
            vu *= compliance
            vu += offset  # rows v, u in the body frame
            dp = R @ vu[:, 0, :, None]  # p' = R v
            out = np.empty((b, _WIDTH))
            out[:, :9] = (R @ _hat(vu[:, 1])).reshape(b, 9)  # R' = R û
            out[:, 9:] = (n_hat[i] @ dp)[:, :, 0]  # m' = -p' × n = n × p'
            return out, dp[:, :, 0]

        k1, q1 = derivative(Z, 0)
        k2, q2 = derivative(Z + (h / 2) * k1, 1)
        k3, q3 = derivative(Z + (h / 2) * k2, 1)
        k4, q4 = derivative(Z + h * k3, 2)
        end = Z + (h / 6) * (k1 + 2 * (k2 + k3) + k4)
        end[:, :9] = _toward_rotations(end[:, :9].reshape(-1, 3, 3), 1).reshape(-1, 9)
        return end, (h / 6) * (q1 + 2 * (q2 + q3) + q4)

    def moments(self, p: np.ndarray) -> np.ndarray:
        """m at the nodes that balances the loads beyond each on the centerline p (M+1, 3): exact for a rod
        in equilibrium with that shape (the gravity integral by the trapezoid rule)."""
        m = self.tip_moment + (p[-1] - p) @ _hat(self.tip_force)  # x × F = x F̂ for rows x
        for s_i, F in self.forces:
            k = int(np.searchsorted(self.s, s_i - 1e-12))
            m[: k] += (p[k] - p[:k]) @ _hat(F)
        if self.f.any():
            seg = 0.5 * (p[1:] + p[:-1]) * self.h[:, None]  # ∫ p over each interval
            beyond = np.concatenate([np.cumsum(seg[::-1], axis=0)[::-1], np.zeros((1, 3))])  # ∫_s^L p
            m += (beyond - (self.L - self.s)[:, None] * p) @ _hat(self.f)
        return m


def _toward_rotations(R: np.ndarray, sweeps: int) -> np.ndarray:
    """Newton–Schulz steps R ← R (3I − RᵀR)/2 toward the nearest rotations of a batch of frames: each squares
    the distance from SO(3); a smooth map, so the Jacobian and RK4's order stay. One sweep after each step
    (RK4 leaves a frame ~1e-5 off SO(3) at 160° of bend) keeps the drift ~1e-10; returned frames get two more."""
    for _ in range(sweeps):
        R = R @ (1.5 * _EYE - 0.5 * R.transpose(0, 2, 1) @ R)
    return R


def _rotations(w: np.ndarray) -> np.ndarray:
    """exp(ŵ) for a batch of rotation vectors (Rodrigues: I + sin θ/θ Ŵ + (1 − cos θ)/θ² Ŵ², θ = |w|)."""
    theta = np.sqrt((w * w).sum(axis=1))[:, None, None] / np.pi
    W = _hat(w)
    return _EYE + np.sinc(theta) * W + 0.5 * np.sinc(0.5 * theta) ** 2 * (W @ W)


def _unloaded_shape(h: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames and centerline of the unloaded rod at the nodes: circular arcs at each interval's curvature."""
    u, v = offset[:, 1], offset[:, 0]
    steps = _rotations(h[:, None] * u)
    # ∫₀ʰ exp(σû) dσ v = h (I + (1 − cos θ)/θ² Û + (θ − sin θ)/θ³ Û²) v, Û = h û, θ = |h u|
    U = _hat(h[:, None] * u)
    th = np.linalg.norm(h[:, None] * u, axis=1)[:, None, None]
    small = th < 1e-4
    ts = np.where(small, 1.0, th)
    c1 = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ts)) / ts**2)
    c2 = np.where(small, 1 / 6 - th**2 / 120, (ts - np.sin(ts)) / ts**3)
    chords = h[:, None] * ((_EYE + c1 * U + c2 * (U @ U)) @ v[:, :, None])[:, :, 0]
    R, p = [_EYE], [np.zeros(3)]
    for rot, chord in zip(steps, chords):
        p.append(p[-1] + R[-1] @ chord)
        R.append(R[-1] @ rot)
    return np.array(R), np.array(p)


def _vee_log(A: np.ndarray) -> np.ndarray:
    """The rotation vectors of a batch of rotations A (angles below 90°, as between neighbouring estimates)."""
    w = _vee_skew(A)
    sin = np.sqrt((w * w).sum(axis=-1, keepdims=True))
    return w * np.where(sin > 1e-12, np.arcsin(np.minimum(sin, 1.0)) / np.maximum(sin, 1e-300), 1.0)


def _right_jacobian_inv(w: np.ndarray) -> np.ndarray:
    """J_r(w)⁻¹ for a batch of rotation vectors: log(exp(ŵ) exp(δ̂)) ≈ w + J_r(w)⁻¹ δ."""
    theta = np.sqrt((w * w).sum(axis=1))[:, None, None]
    W = _hat(w)
    t = np.maximum(theta, 1e-8)
    c = np.where(theta < 1e-4, 1 / 12 + theta**2 / 720, 1 / t**2 - (1 + np.cos(t)) / (2 * t * np.sin(t)))
    return _EYE + 0.5 * W + c * (W @ W)


def _vee_skew(A: np.ndarray) -> np.ndarray:
    """The axial vectors of the skew parts of a batch of matrices: the rotation vector of a small rotation."""
    return 0.5 * (A[..., _SKEW_A[0], _SKEW_A[1]] - A[..., _SKEW_B[0], _SKEW_B[1]])


_SKEW_A, _SKEW_B = ([2, 0, 1], [1, 2, 0]), ([1, 2, 0], [2, 0, 1])
MAX_TURN = 0.5  # rad: the largest turn of a node in one Newton step
STALL_STEPS = 12  # shortened Newton steps in a row before the loads are applied in increments
FAR = 0.1  # a residual from which one Newton step does not reach the tolerance
_TWIST = 1e-7  # rad: the frames' finite-difference turn
_TWISTS = _rotations(_TWIST * np.eye(3))  # exp(ε ê_j), j = 1..3


def _scales(grid: _Grid, m: np.ndarray) -> tuple[float, float]:
    """A Newton iteration's moment scale (N·mm) and the loads' rotation scale (rad)."""
    ms = max(max(1e-9, float(np.abs(grid.n_left).max())) * grid.L, float(np.abs(m).max()))
    return ms, min(1.0, max(1e-6, ms * grid.L * float(grid.compliance[:, 1].max())))


def _equilibrium(grid: _Grid, R: np.ndarray, m: np.ndarray, tol: float, max_iter: int, kernel: str) -> RodState:
    """Newton from the node frames R and moments m to the equilibrium on `grid`, compiled or in numpy."""
    if kernel == "numpy":
        return _state(grid, *_newton_numpy(grid, R, m, tol, max_iter))
    N = len(grid.s)
    frames, p, m_nodes = np.empty((N, 3, 3)), np.empty((N, 3)), np.empty((N, 3))
    converged, it, err = _rodkernel.newton(grid.h, grid.compliance, grid.offset, grid.n_stages, grid.tip_moment,
                                           *_scales(grid, m), tol, max_iter, (_TWIST, MAX_TURN, FAR, STALL_STEPS),
                                           np.ascontiguousarray(R, dtype=float),
                                           np.ascontiguousarray(m, dtype=float), frames, p, m_nodes)
    if not converged:
        raise NotConverged(f"rod shooting did not converge in {max_iter} iterations")
    return RodState(grid.s, p, frames, grid.n_left.copy(), m_nodes, it, err)


def _newton_numpy(grid: _Grid, R: np.ndarray, m: np.ndarray, tol: float, max_iter: int):
    """Multiple shooting: the frames and moments at every node are the unknowns (R(0) = I), each interval's RK4
    step is one row block of a single batched integration with its finite-difference Jacobian (6 perturbed
    rows: the frame turned about its own axes, the moment), and the Newton step comes from condensing the
    interval Jacobians down to the 3×3 tip system. Frames are corrected by rotations, so they stay on SO(3).
    A trial step near the solution is shot without the Jacobian rows; they are added only if it has not converged.
    Returns R, m, the last shot, the Newton steps and the residual."""
    M = len(grid.h)
    ms, turn = _scales(grid, m)
    eps = np.array([_TWIST] * 3 + [1e-7 * ms] * 3)
    weights = np.array([1 / turn] * 3 + [1 / ms] * 3)

    def shoot(R, m, jacobian: bool):
        per = _PER if jacobian else 1
        starts = np.empty((M, per, _WIDTH))
        starts[:, 0, :9] = R[:-1].reshape(M, 9)
        starts[:, :, 9:] = m[:-1, None]
        if jacobian:
            starts[:, 1:4, :9] = (R[:-1, None] @ _TWISTS).reshape(M, 3, 9)
            starts[:, 4:, :9] = starts[:, :1, :9]
            starts[:, 4 + np.arange(3), 9 + np.arange(3)] += eps[3:]
        with np.errstate(over="ignore", invalid="ignore"):  # a wild trial may blow up; rejected below
            end, dp = grid.step(starts.reshape(-1, _WIDTH), per)
        end = end.reshape(M, per, _WIDTH)
        ahead = end[:, 0]
        frames = ahead[:, :9].reshape(M, 3, 3)
        G = None  # G[k] = ∂(node k+1)/∂(node k) in (rotation vector, moment) coordinates
        if jacobian:
            G = np.empty((M, 6, 6))
            turned = frames.transpose(0, 2, 1)[:, None] @ end[:, 1:, :9].reshape(M, 6, 3, 3)
            G[:, :3] = _vee_skew(turned).transpose(0, 2, 1) / eps
            G[:, 3:] = (end[:, 1:, 9:] - ahead[:, None, 9:]).transpose(0, 2, 1) / eps
        defect = np.concatenate([_vee_log(R[1:].transpose(0, 2, 1) @ frames), ahead[:, 9:] - m[1:]], axis=1)
        tip = ahead[-1, 9:] - grid.tip_moment
        scaled = np.concatenate([(defect * weights).ravel(), tip / ms])
        # the kinks add up along the rod: their sums bound what they move the tip
        err = max(float(np.abs(defect * weights).sum(axis=0).max()), float(np.abs(tip).max()) / ms)
        merit = float(scaled @ scaled)
        if not np.isfinite(merit):
            err = merit = np.inf
        return (ahead, dp.reshape(M, per, 3)[:, 0], G, defect), err, merit

    def newton_step(G, defect, m):
        CE = np.zeros((M + 1, 6, 4))  # node change = C δm(0) + e, stacked [C | e]
        CE[0, 3:, :3] = _EYE
        if float(np.abs(defect[:, :3]).max()) > 1e-3:  # exp(δ_{k+1}) = exp(d_k) exp(G_k δ_k): δ_{k+1} ≈ d_k + J_r(d_k)⁻¹ G_k δ_k
            G = G.copy()
            G[:, :3] = _right_jacobian_inv(defect[:, :3]) @ G[:, :3]
        for k in range(M):
            CE[k + 1] = G[k] @ CE[k]
            CE[k + 1, :, 3] += defect[k]
        dm0 = np.linalg.solve(CE[-1, 3:, :3], grid.tip_moment - m[-1] - CE[-1, 3:, 3])
        d = CE[:, :, :3] @ dm0 + CE[:, :, 3]
        return d[:, :3], d[:, 3:]

    shot, err, merit = shoot(R, m, jacobian=True)
    if err < tol:
        return R, m, shot, 1, err
    damped = 0  # Newton steps in a row that had to be shortened: far from the solution, continuation does better
    for it in range(2, max_iter + 2):
        if not math.isfinite(float(shot[2].sum())) or damped >= STALL_STEPS:
            break
        dtheta, dm = newton_step(shot[2], shot[3], m)
        far = err > FAR  # this step will not converge yet (Newton squares the residual): shoot its Jacobian too
        lam = min(1.0, MAX_TURN / max(1e-300, float(np.abs(dtheta).max())))  # no node turns by more in a step
        for _ in range(8):  # the full step, usually; else the largest half that lowers the squared residual
            R_try, m_try = R @ _rotations(lam * dtheta), m + lam * dm
            trial, trial_err, trial_merit = shoot(R_try, m_try, jacobian=far)
            if trial_merit < merit:
                break
            lam /= 2
        else:
            break
        damped = damped + 1 if lam < 1 else 0
        R, m, shot, err, merit = R_try, m_try, trial, trial_err, trial_merit
        if err < tol:
            return R, m, shot, it, err
        if not far:
            shot, err, merit = shoot(R, m, jacobian=True)
    raise NotConverged(f"rod shooting did not converge in {max_iter} iterations")


def _scaled(loads: Loads, lam: float) -> Loads:
    """The external loads times lam; the drive (bend) and pre-curvature unchanged."""
    return Loads(tip_force=lam * np.asarray(loads.tip_force, float), tip_moment=lam * np.asarray(loads.tip_moment, float),
                 point_forces=[(s, lam * np.asarray(F, float)) for s, F in loads.point_forces],
                 gravity=lam * np.asarray(loads.gravity, float), bend=loads.bend, precurvature=loads.precurvature,
                 bend_from=loads.bend_from, section_stiffness=loads.section_stiffness)


def _start(grid: _Grid, guess: RodState | None) -> tuple[np.ndarray, np.ndarray]:
    """Node frames and moments to start Newton from: the guess's shape (the unloaded arcs without one), at
    the nodes, with the moments that balance these loads on it."""
    if guess is None:
        R, p = grid.unloaded
    elif guess.s is grid.s or (guess.s.shape == grid.s.shape and float(np.abs(guess.s - grid.s).max()) < 1e-9):
        R, p = guess.R, guess.p
    else:
        at = lambda a: np.stack([np.interp(grid.s, guess.s, c) for c in a.reshape(len(guess.s), -1).T], axis=1)  # noqa: E731
        R, p = _toward_rotations(at(guess.R).reshape(-1, 3, 3), 3), at(guess.p)
    return R.copy(), grid.moments(p)


def solve(params: RodParams, loads: Loads, guess: RodState | None = None,
          tol: float = 1e-6, max_iter: int = 30, continuation: bool = True, kernel: str = KERNEL) -> RodState:
    """The static equilibrium of the clamped rod under `loads`.

    `tol` bounds the tip-moment residual relative to the loads and the sums of the kinks left between
    intervals (the tip then lies within ~tol of the loads' deflection from the converged one; Newton's next
    step would square it). `guess` is an earlier solution, e.g. the previous one of a ramp (a warm start);
    without one Newton starts from the unloaded arcs. If Newton fails there, the loads are applied in increments
    from the unloaded shape, unless `continuation` is False (then NotConverged: that way may end on another
    equilibrium than the one near the guess). `kernel` "numpy" runs the numpy iteration where the compiled
    one is built (they agree to rounding; a test holds them to it).
    """
    if kernel not in KERNELS:
        raise ValueError(f"kernel {kernel!r}: this install has {', '.join(KERNELS)}")
    grid = _Grid(params, loads)
    try:
        return _equilibrium(grid, *_start(grid, guess), tol, max_iter, kernel)
    except NotConverged:  # load continuation from the unloaded shape, its increments halved where Newton fails
        if not continuation:
            raise
        state, done, step, steps, load_steps = None, 0.0, 0.25, 0, 0
        while done < 1.0:
            lam = min(1.0, done + step)
            part = _Grid(params, _scaled(loads, lam))
            try:
                state = _equilibrium(part, *_start(part, state), tol, max_iter, kernel)
            except NotConverged:
                if step < 1 / 64:
                    raise
                step /= 2
                continue
            done, steps, load_steps = lam, steps + state.iterations, load_steps + 1
        return replace(state, load_steps=load_steps, iterations=steps)


def _state(grid: _Grid, R: np.ndarray, m: np.ndarray, shot, it: int, err: float) -> RodState:
    ahead, dp = shot[0], shot[1]
    frames = np.concatenate([R[:1], ahead[:, :9].reshape(-1, 3, 3)])
    frames = _toward_rotations(frames, 2)  # orthonormal to rounding (~3e-16)
    p = np.concatenate([np.zeros((1, 3)), np.cumsum(dp, axis=0)])
    return RodState(grid.s, p, frames, grid.n_left.copy(), np.concatenate([m[:1], ahead[:, 9:]]), it, err)
