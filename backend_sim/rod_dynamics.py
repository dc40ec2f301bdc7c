"""Cosserat rod dynamics of the bending section, planar, with an energy-conserving integrator.

Model. The rod of `backend_sim.rod.RodParams` (same material, geometry and stiffness formulas) is
cut into N equal elements of length h_s = L/N. Nodes carry positions p_i, elements carry
orientations θ_e (the angle of the body tangent d3 from the clamp axis), so the mass matrix is
constant and diagonal: lumped node masses ρA·h_s (half at the tip) and element rotary inertias
ρI·h_s. Per element the stretch/shear strain is σ = Q(θ)ᵀ (p_{e+1} − p_e)/h_s − e3 with
S = (αc GA, EA); at each joint the bending strain is κ = Δθ/D (D = h_s between elements,
h_s/2 from the clamp frame to the first element) with B = EI1. n = S σ, τ = B (κ − κ0).
Energy: V = Σ ½ h_s σᵀSσ + Σ ½ D B (κ − κ0)² − Σ m_i g·p_i, T = ½ vᵀMv.

Planar, and why. Motion stays in the plane that holds the bend and gravity (the seed's setup: the
scope axis horizontal along +z, the drive bending it upward toward +y, gravity −y), so a planar
rod is the exact restriction of the 3D Cosserat rod to this experiment, not an approximation.
With angles as coordinates the mass matrix is constant, which is what makes an exactly
energy-conserving implicit step simple; a 3D rotation-vector version would need a
configuration-dependent inertia and a discrete gradient on SO(3) for the same guarantee.

Integrator: a discrete-gradient (energy-momentum) scheme in the strain form of Simo & Tarnow /
Romero & Armero. Over a step q0 → q1:

    q1 − q0 = h (v0 + v1)/2,    M (v1 − v0) = −h F(q0, q1)

F uses the average strains σ̄ = (σ0+σ1)/2, κ̄ and the *discrete* strain derivative Ḡ with
Ḡ Δq = σ1 − σ0 exactly (product rule on Q(θ)ᵀ r, in closed form with sin, cos of Δθ/2), so
F·Δq = ΔV identically and T + V is conserved to the Newton tolerance for any step size,
however large the rotation per step. Midpoint or symplectic schemes only bound the error.
Kelvin–Voigt damping n_d = τ_r S σ̇, τ_d = τ_r B κ̇ enters as τ_r S Δσ / h in the same place,
so each step dissipates exactly τ_r/h (ΔσᵀSΔσ h_s + Δκ²B D) ≥ 0: the damped energy can only
fall, and rigid motions are not damped. With the same τ_r on all strains, linear modal damping
is ζ_k = τ_r ω_k / 2 (stiffness-proportional), so τ_r is set from a first-mode damping ratio.

Each step is a Newton solve with the exact Jacobian (3N unknowns, dense; at N = 10 numpy's call
overhead, not arithmetic, is the cost), damped by a natural-monotonicity test. Steps are adaptive
(`simulate`): releasing the drive is a step moment at the free end, which rings every mode down
to the shear–rotation mode (√(αcGA/ρI), 250× the first mode), and the elements whip around far
faster than the first mode swings. The step is kept to ~0.2 rad of element rotation: about 80
steps per first-mode period undamped, growing to the
cap (20 per period) once damping has removed the higher modes. An explicit scheme would be held to
2/ω_max of the mesh for the whole run: ~1100 steps per period, 0.8 µs at the seed's E.

Units: mm, s, tonne (so forces are N and energies N·mm = mJ); RodParams.density is kg/mm³.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from backend_sim.rod import RodParams

KG_TO_TONNE = 1e-3  # mm·tonne/s² = N
STANDARD_GRAVITY = 9810.0  # mm/s²


@dataclass
class State:
    p: np.ndarray  # (N+1, 2) node positions (y, z), mm; p[0] is clamped at the origin
    theta: np.ndarray  # (N,) element angles from the clamp axis, rad
    v: np.ndarray  # (N+1, 2) node velocities, mm/s
    omega: np.ndarray  # (N,) element angular velocities, rad/s

    @property
    def tip(self) -> np.ndarray:
        return self.p[-1]

    def copy(self) -> "State":
        return State(self.p.copy(), self.theta.copy(), self.v.copy(), self.omega.copy())


@dataclass
class Trajectory:
    t: np.ndarray  # (K,) s
    elastic: np.ndarray  # (K,) N·mm
    kinetic: np.ndarray
    gravitational: np.ndarray  # datum: the clamp height (y = 0)
    tip: np.ndarray  # (K, 2) tip (y, z), mm
    tip_angle: np.ndarray  # (K,) rad, last element
    newton_iterations: np.ndarray  # (steps,)
    dt_max: float  # s, the step cap
    retardation: float  # τ_r, s
    wall_time: float  # s
    final: State

    @property
    def steps(self) -> int:
        return len(self.newton_iterations)

    @property
    def total(self) -> np.ndarray:
        return self.elastic + self.kinetic + self.gravitational


class NotConverged(RuntimeError):
    pass


class PlanarRod:
    """The discretized rod: energies, forces, statics, linear modes and the time step."""

    def __init__(self, params: RodParams = RodParams(), elements: int = 10, gravity: float = STANDARD_GRAVITY):
        self.params = params
        N = self.elements = elements
        self.ds = params.length / N
        self.shear_axial = params.shear_stiffness[1:]  # (αc GA, EA), N
        self.bend_stiffness = float(params.bending_stiffness[0])  # EI1, N·mm²
        rho_a = params.density * KG_TO_TONNE * params.area  # tonne/mm
        self.node_mass = np.full(N + 1, rho_a * self.ds)
        self.node_mass[-1] /= 2  # the tip node carries half an element; the clamp node is fixed
        self.node_mass[0] = 0.0  # clamped: not an unknown
        self.rotary_inertia = params.density * KG_TO_TONNE * params.second_moment * self.ds  # tonne·mm²
        self.joint_length = np.full(N, self.ds)
        self.joint_length[0] = self.ds / 2  # clamp frame to the first element's centre
        self.gravity = np.array([-gravity, 0.0])  # in-plane, −y
        # Free unknowns: p[1:] (2N) then θ (N). Element e couples (p_e, p_{e+1}, θ_e).
        n_all = 2 * (N + 1) + N
        e = np.arange(N)
        elem_dofs = np.stack([2 * e, 2 * e + 1, 2 * e + 2, 2 * e + 3, 2 * (N + 1) + e], axis=1)  # (N, 5)
        elem_flat = (elem_dofs.T[:, None, :] * n_all + elem_dofs.T[None, :, :]).ravel()  # matches (5, 5, N)
        j = 2 * (N + 1) + e  # joint j couples θ_{j−1} (or the clamp) and θ_j
        jm = np.where(e == 0, j, j - 1)  # joint 0's other side is the clamp frame: its entries are zeroed
        joint_dofs = np.stack([jm, j], axis=1)
        joint_flat = (joint_dofs[:, :, None] * n_all + joint_dofs[:, None, :]).ravel()
        joint_k = (self.bend_stiffness / self.joint_length)[:, None, None] * np.array([[1.0, -1.0], [-1.0, 1.0]])
        joint_k[0] = [[0, 0], [0, joint_k[0, 1, 1]]]  # the clamp side is not an unknown
        self._joint_weights = joint_k.ravel()  # ∂(bending moments)/∂θ1 per unit rate factor a
        self._assembly = np.concatenate([elem_flat, joint_flat])
        self._weight = (self.node_mass[:, None] * self.gravity).T  # (2, N+1) node weights, −∇(gravitational energy)
        self._n_all = n_all
        self._scale = np.concatenate([np.full(2 * N, params.length), np.ones(N)])  # Newton update norm
        self._mass_diag = np.concatenate([np.repeat(self.node_mass[1:], 2), np.full(N, self.rotary_inertia)])

    # --- strains and energies -------------------------------------------------------------
    def strains(self, p: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = np.diff(p, axis=0) / self.ds
        c, s = np.cos(theta), np.sin(theta)
        sigma = np.stack([c * r[:, 0] - s * r[:, 1], s * r[:, 0] + c * r[:, 1] - 1.0])  # (2, N): shear, axial
        kappa = np.diff(theta, prepend=0.0) / self.joint_length
        return sigma, kappa

    def elastic_energy(self, p: np.ndarray, theta: np.ndarray, kappa0: float = 0.0) -> float:
        sigma, kappa = self.strains(p, theta)
        return float(0.5 * self.ds * np.sum(sigma**2 * self.shear_axial[:, None])
                     + 0.5 * self.bend_stiffness * np.sum((kappa - kappa0) ** 2 * self.joint_length))

    def gravitational_energy(self, p: np.ndarray) -> float:
        return float(-np.sum(self.node_mass[1:, None] * p[1:] * self.gravity))

    def kinetic_energy(self, v: np.ndarray, omega: np.ndarray) -> float:
        return float(0.5 * np.sum(self.node_mass[1:, None] * v[1:] ** 2) + 0.5 * self.rotary_inertia * np.sum(omega**2))

    def energy(self, st: State) -> dict:
        return {"elastic": self.elastic_energy(st.p, st.theta), "kinetic": self.kinetic_energy(st.v, st.omega),
                "gravitational": self.gravitational_energy(st.p)}

    # --- the discrete gradient and its Jacobian -------------------------------------------
    def _pack(self, p: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return np.concatenate([p[1:].ravel(), theta])

    def _unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = self.elements
        return np.vstack([np.zeros((1, 2)), x[: 2 * N].reshape(N, 2)]), x[2 * N:]

    def _force(self, p0, th0, sig0, kap0, p1, th1, kappa0, k_rate, jacobian: bool):
        """F(q0, q1) on the free unknowns and, with `jacobian`, ∂F/∂q1 (dense, free × free).

        k_rate = τ_r/h: the strain-rate part of the internal force is S·k_rate·Δσ. Written for
        few numpy calls (the arrays are tiny; call overhead is the cost).
        """
        ds, S = self.ds, self.shear_axial[:, None]
        r0 = (p0[1:] - p0[:-1]).T / ds  # (2, N): rows y, z
        r1 = (p1[1:] - p1[:-1]).T / ds
        ang = np.stack([th1, 0.5 * (th1 + th0), 0.5 * (th1 - th0)])  # θ1, mid m, half-increment ψ
        cos, sin = np.cos(ang), np.sin(ang)
        (c1, cm, cp), (s1, sm, sp) = cos, sin
        sig1 = np.stack([c1 * r1[0] - s1 * r1[1], s1 * r1[0] + c1 * r1[1] - 1.0])  # (shear, axial)
        n = S * (0.5 * (sig0 + sig1) + k_rate * (sig1 - sig0))  # body-frame internal force n̂
        # Q(m) = [[cm, sm], [−sm, cm]] (columns d2, d3); Q'(m) = [[−sm, cm], [−cm, −sm]]
        Qn = np.stack([cm * n[0] + sm * n[1], cm * n[1] - sm * n[0]])
        Qpn = np.stack([cm * n[1] - sm * n[0], -cm * n[0] - sm * n[1]])
        rb = 0.5 * (r0 + r1)
        psi = ang[2]
        sc = np.sinc(psi / np.pi)
        n_glob = cp * Qn  # the discrete internal force, global frame (2, N)
        rQpn = rb[0] * Qpn[0] + rb[1] * Qpn[1]
        kap1 = np.diff(th1, prepend=0.0) / self.joint_length
        moment = self.bend_stiffness * (0.5 * (kap0 + kap1) - kappa0 + k_rate * (kap1 - kap0))
        f_pos = np.zeros((2, self.elements + 1))
        f_pos[:, 1:] += n_glob
        f_pos[:, :-1] -= n_glob
        f_pos -= self._weight
        f_th = ds * sc * rQpn + moment
        f_th[:-1] -= moment[1:]
        F = np.concatenate([f_pos[:, 1:].T.ravel(), f_th])
        if not jacobian:
            return F, sig1, kap1
        a = 0.5 + k_rate  # ∂(σ̄ + k_rate Δσ)/∂σ1
        # ∂n̂/∂r1 = a S Q1ᵀ (rows: n̂ component, cols: r component); ∂n̂/∂θ1 = a S Q1'ᵀ r1
        dn_dr = a * S[:, :, None] * np.array([[c1, -s1], [s1, c1]])  # (2, 2, N)
        dn_dt = a * S * np.stack([-s1 * r1[0] - c1 * r1[1], c1 * r1[0] - s1 * r1[1]])  # (2, N)
        Qm = np.array([[cm, sm], [-sm, cm]])  # (2, 2, N)
        Qpm = np.array([[-sm, cm], [-cm, -sm]])
        Dr = cp * np.einsum("ikn,kjn->ijn", Qm, dn_dr)  # ∂ñ/∂r1
        Dt = 0.5 * (cp * Qpn - sp * Qn) + cp * np.einsum("ikn,kn->in", Qm, dn_dt)  # ∂ñ/∂θ1
        rQp = np.einsum("in,ikn->kn", rb, Qpm)  # r̄ᵀ Q'(m)
        gr = sc * (0.5 * Qpn + np.einsum("kn,kjn->jn", rQp, dn_dr))  # ∂g/∂r1, g = sinc ψ r̄ᵀQ'(m) n̂
        small = np.abs(psi) < 1e-4
        psi_safe = np.where(small, 1.0, psi)
        dsc = np.where(small, -psi / 3, (cp - sc) / psi_safe)  # d sinc/dψ
        gt = 0.5 * dsc * rQpn + sc * (-0.5 * (rb[0] * Qn[0] + rb[1] * Qn[1]) + np.sum(rQp * dn_dt, axis=0))
        blk = np.empty((5, 5, self.elements))  # rows/cols: p_e (2), p_{e+1} (2), θ_e
        Dr_s = Dr / ds
        blk[0:2, 0:2] = Dr_s
        blk[0:2, 2:4] = -Dr_s
        blk[2:4, 0:2] = -Dr_s
        blk[2:4, 2:4] = Dr_s
        blk[0:2, 4] = -Dt
        blk[2:4, 4] = Dt
        blk[4, 0:2] = -gr
        blk[4, 2:4] = gr
        blk[4, 4] = ds * gt
        n_all = self._n_all
        J = np.bincount(self._assembly, np.concatenate([blk.ravel(), a * self._joint_weights]),
                        n_all * n_all).reshape(n_all, n_all)
        return F, sig1, kap1, J[2:, 2:]

    # --- statics, linear modes, one time step --------------------------------------------
    def straight(self) -> State:
        N = self.elements
        p = np.zeros((N + 1, 2))
        p[:, 1] = np.arange(N + 1) * self.ds
        return State(p, np.zeros(N), np.zeros((N + 1, 2)), np.zeros(N))

    def arc(self, bend: float) -> State:
        """The drive's constant-curvature arc (no gravity): element angles at their centres."""
        st = self.straight()
        if bend == 0.0:
            return st
        k = bend / self.params.length
        s = np.arange(self.elements + 1) * self.ds
        st.p = np.stack([(1 - np.cos(k * s)) / k, np.sin(k * s) / k], axis=1)
        st.theta = k * (s[:-1] + self.ds / 2)
        return st

    def gradient(self, st: State, kappa0: float = 0.0, jacobian: bool = False):
        """∇V at `st` (and the Hessian): the discrete gradient at q0 = q1, where ∂F/∂q1 = ½ Hessian."""
        sig, kap = self.strains(st.p, st.theta)
        out = self._force(st.p, st.theta, sig, kap, st.p, st.theta, kappa0, 0.0, jacobian)
        return (out[0], 2 * out[3]) if jacobian else out[0]

    def equilibrium(self, bend: float = 0.0, tol: float = 1e-12, max_iter: int = 50) -> State:
        """Static equilibrium under the tendon drive (reference curvature bend/L) and gravity."""
        kappa0 = bend / self.params.length
        st = self.arc(bend)
        x = self._pack(st.p, st.theta)
        scale = np.concatenate([np.full(2 * self.elements, self.params.length), np.ones(self.elements)])
        for _ in range(max_iter):
            st.p, st.theta = self._unpack(x)
            F, K = self.gradient(st, kappa0, jacobian=True)
            dx = np.linalg.solve(K, F)
            x = x - dx
            if np.max(np.abs(dx) / scale) < tol:
                st.p, st.theta = self._unpack(x)
                return st
        raise NotConverged(f"static Newton did not converge (last update {np.max(np.abs(dx) / scale):.1e})")

    def modes(self, about: State | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Linear natural frequencies (Hz, ascending) and mass-normalised mode shapes about a state."""
        K = self.gradient(about or self.straight(), jacobian=True)[1]
        w = 1.0 / np.sqrt(self._mass_diag)
        lam, vec = np.linalg.eigh(0.5 * (K + K.T) * w[:, None] * w[None, :])
        return np.sqrt(np.maximum(lam, 0.0)) / (2 * math.pi), vec * w[:, None]

    def retardation_for(self, damping_ratio: float) -> float:
        """Kelvin–Voigt retardation time τ_r giving the first bending mode this damping ratio (ζ = τ_r ω / 2)."""
        return 2 * damping_ratio / (2 * math.pi * self.modes()[0][0])

    def _predict(self, st: State, sig0: np.ndarray, dt: float) -> np.ndarray:
        """Guess q1: angles advanced by ω dt, nodes re-chained from them with the strains kept.

        Advancing nodes along straight lines would stretch the stiff elements by ~(ω dt)²/2 and
        send Newton far off; rotating the elements keeps the guess near the constraint manifold.
        """
        th = st.theta + dt * st.omega
        c, s = np.cos(th), np.sin(th)
        r = np.stack([c * sig0[0] + s * (1 + sig0[1]), -s * sig0[0] + c * (1 + sig0[1])], axis=1)
        p = np.vstack([np.zeros((1, 2)), np.cumsum(r * self.ds, axis=0)])
        return self._pack(p, th)

    def step(self, st: State, dt: float, retardation: float = 0.0, tol: float = 1e-7,
             max_iter: int = 40) -> tuple[State, int]:
        """One discrete-gradient step of length dt (κ0 = 0: the drive is released).

        Newton with the exact Jacobian, damped by Deuflhard's natural monotonicity test (a trial
        update is kept only if the next Newton correction, with the same Jacobian, is smaller):
        large rotations per step otherwise send plain Newton astray. Converged when the update is
        below tol (positions relative to L, angles in rad). Raises NotConverged.
        """
        x0 = self._pack(st.p, st.theta)
        v0 = self._pack(st.v, st.omega)
        sig0, kap0 = self.strains(st.p, st.theta)
        mass_term = 2.0 / dt**2 * self._mass_diag
        k_rate = retardation / dt
        idx = np.arange(x0.size)
        scale = self._scale

        def residual(x, jacobian):
            p1, th1 = self._unpack(x)
            out = self._force(st.p, st.theta, sig0, kap0, p1, th1, 0.0, k_rate, jacobian)
            return (mass_term * (x - x0 - dt * v0) + out[0],) + ((out[3],) if jacobian else ())

        x = self._predict(st, sig0, dt)
        for it in range(1, max_iter + 1):
            R, J = residual(x, True)
            J[idx, idx] += mass_term
            dx = np.linalg.solve(J, R)
            size = np.max(np.abs(dx) / scale)
            if size < tol:
                x -= dx
                break
            if size < 1e-2:  # the quadratic regime: take the full step
                x -= dx
                continue
            lam = 1.0
            while lam > 1e-3:
                trial = x - lam * dx
                if np.max(np.abs(np.linalg.solve(J, residual(trial, False)[0])) / scale) <= (1 - lam / 4) * size:
                    break
                lam /= 2
            x = trial
        else:
            raise NotConverged(f"time step did not converge (last update {size:.1e})")
        v1 = 2.0 / dt * (x - x0) - v0
        p1, th1 = self._unpack(x)
        v_nodes, omega = self._unpack(v1)
        return State(p1, th1, v_nodes, omega), it


def tip_angle(st: State) -> float:
    """Tip tangent angle, extrapolated half an element beyond the last element's centre."""
    return float(1.5 * st.theta[-1] - 0.5 * st.theta[-2])


def simulate(rod: PlanarRod, start: State, duration: float, retardation: float = 0.0, dt_max: float | None = None,
             max_rotation: float = 0.2) -> Trajectory:
    """Free motion from `start` (κ0 = 0) for `duration` s with adaptive steps.

    The step is the largest that keeps every element's rotation per step near `max_rotation`
    (rad; above twice that a step is redone at half the size, as is one whose Newton fails), capped
    at dt_max (default: 1/20 of the first-mode period). The release sets off a whip of the higher
    modes that needs small steps; once damping has calmed it the steps grow to dt_max. Energy
    conservation does not depend on the step: every step conserves (or, damped, dissipates) exactly.
    """
    if dt_max is None:
        dt_max = 1.0 / (20 * rod.modes()[0][0])
    rows = []
    its = []
    st, t, dt = start, 0.0, dt_max / 16

    def record():
        e = rod.energy(st)
        rows.append((t, e["elastic"], e["kinetic"], e["gravitational"], st.tip[0], st.tip[1], tip_angle(st)))

    wall = time.perf_counter()
    record()
    while t < duration * (1 - 1e-12):
        h = min(dt, duration - t)
        try:
            new, it = rod.step(st, h, retardation)
        except NotConverged:
            dt = h / 2
            if dt < dt_max * 1e-6:
                raise
            continue
        rotation = float(np.max(np.abs(new.theta - st.theta)))
        if rotation > 2 * max_rotation:
            dt = h / 2
            continue
        st, t = new, t + h
        its.append(it)
        record()
        dt = min(dt_max, h * min(1.5, max(0.5, max_rotation / max(rotation, 1e-12))))
    wall = time.perf_counter() - wall
    a = np.array(rows)
    return Trajectory(t=a[:, 0], elastic=a[:, 1], kinetic=a[:, 2], gravitational=a[:, 3], tip=a[:, 4:6],
                      tip_angle=a[:, 6], newton_iterations=np.array(its), dt_max=dt_max,
                      retardation=retardation, wall_time=wall, final=st)


def euler_bernoulli_f1(params: RodParams) -> float:
    """First-mode frequency (Hz) of the clamped–free Euler–Bernoulli beam: 1.8751²/(2π)·√(EI/(ρA L⁴))."""
    rho_a = params.density * KG_TO_TONNE * params.area
    return 1.8751**2 / (2 * math.pi) * math.sqrt(params.bending_stiffness[0] / (rho_a * params.length**4))
