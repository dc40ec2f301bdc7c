"""Cosserat rod dynamics of the bending section, planar, with an energy-conserving integrator.

Model. The rod of `backend_sim.rod.RodParams` (same material, geometry and stiffness formulas) is
cut into N equal elements of length h_s = L/N. Nodes carry positions p_i, elements carry
orientations θ_e (the angle of the body tangent d3 from the clamp axis), so the mass matrix is
constant and diagonal: lumped node masses ρA·h_s (half at the tip) and element rotary inertias
ρI·h_s. Per element the stretch/shear strain is σ = Q(θ)ᵀ (p_{e+1} − p_e)/h_s − e3 with
S = (αc GA, EA); at each joint the bending strain is κ = Δθ/D (D = h_s between elements,
h_s/2 from the clamp frame to the first element) with B = EI1. n = S σ, τ = B (κ − κ0), κ0 the
tendon drive's reference curvature (bend/L; held, it is a pre-curved rod's rest shape), which may
change during the motion, as may a force at the tip (`simulate(bend=, tip_force=)`).
Energy: V = Σ ½ h_s σᵀSσ + Σ ½ D B (κ − κ0)² − Σ m_i g·p_i − f_tip·p_tip, T = ½ vᵀMv.

Planar, and why. Motion stays in the plane that holds the bend and gravity (the seed's setup: the
scope axis horizontal along +z, the drive bending it upward toward +y, gravity −y), so a planar
rod is the exact restriction of the 3D Cosserat rod to this experiment, not an approximation.
With angles as coordinates the mass matrix is constant, which is what makes an exactly
energy-conserving implicit step simple. backend_sim/rod_dynamics_3d.py is the 3-D rod (frames as
constrained directors, for the same constant mass matrix).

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

Each step is a Newton solve with the exact Jacobian (3N unknowns), damped by a natural-monotonicity
test. In numpy the Jacobian is dense and numpy's call overhead, not arithmetic, is the cost; the
compiled step (backend_sim/_dynkernel.c, `KERNELS`) takes the same iterations with the unknowns taken
node by node, where the Jacobian is banded (5 on each side) and its LU costs O(N). Steps are adaptive
(`simulate`): releasing the drive is a step moment at the free end, which rings every mode down
to the shear–rotation mode (√(αcGA/ρI), 250× the first mode), and the elements whip around far
faster than the first mode swings. The step is kept to ~0.2 rad of element rotation: about 80
steps per first-mode period undamped, growing to the
cap (STEPS_PER_PERIOD, 40: the scheme's tan(ωh/2) = ωh/2 then lowers a mode's frequency by 0.2 %)
once damping has removed the higher modes. An explicit scheme would be held to
2/ω_max of the mesh for the whole run: ~1100 steps per period, 0.8 µs at the seed's E.

Units: mm, s, tonne (so forces are N and energies N·mm = mJ); RodParams.density is kg/mm³.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from threadpoolctl import ThreadpoolController

from backend_sim.rod import RodParams

try:
    from backend_sim import _dynkernel
except ImportError:  # built without a C compiler: the numpy step
    _dynkernel = None

log = logging.getLogger(__name__)
KERNELS = ("c", "numpy") if _dynkernel is not None else ("numpy",)  # the time steps built here
PROGRESS_EVERY_S = 5.0  # wall seconds between a long simulation's progress lines
STEPS_PER_PERIOD = 40  # the step cap, per first-mode period
SIMPLIFIED_TOL = 0.1  # a correction with an old Jacobian must be this much below the Newton tolerance (`damped_newton`)
KG_TO_TONNE = 1e-3  # mm·tonne/s² = N
STANDARD_GRAVITY = 9810.0  # mm/s²
_BLAS = ThreadpoolController()


def checked_kernel(kernel: str) -> str:
    """`kernel` if this install built it (KERNELS), else a ValueError naming what it has."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel {kernel!r}: this install has {', '.join(KERNELS)}")
    return kernel


def one_blas_thread():
    """A context in which numpy's BLAS runs on one thread: the numpy steps' dense solves (120–720 unknowns)
    are too small to share, and OpenBLAS's threads made a 180-unknown solve 25× slower on a busy machine."""
    return _BLAS.limit(limits=1, user_api="blas")


@dataclass
class State:
    p: np.ndarray  # (N+1, 2) node positions (y, z), mm; p[0] is clamped at the origin
    theta: np.ndarray  # (N,) element angles from the clamp axis, rad
    v: np.ndarray  # (N+1, 2) node velocities, mm/s
    omega: np.ndarray  # (N,) element angular velocities, rad/s

    @property
    def tip(self) -> np.ndarray:
        return self.p[-1]


@dataclass
class Trajectory:
    t: np.ndarray  # (K,) s
    elastic: np.ndarray  # (K,) N·mm
    kinetic: np.ndarray
    gravitational: np.ndarray  # datum: the clamp height (y = 0)
    tip: np.ndarray  # (K, 2) tip (y, z), mm; (K, 3) (x, y, z) in 3-D
    tip_angle: np.ndarray  # (K,) rad, the tip tangent's from the clamp axis (planar: signed, tip_angle())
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

    def __init__(self, params: RodParams = RodParams(), elements: int = 10, gravity: float = STANDARD_GRAVITY,
                 kernel: str = KERNELS[0]):
        self.kernel = checked_kernel(kernel)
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
        # Jacobian assembly: element e couples nodes e, e+1 and θ_e; joint j couples θ_{j−1}, θ_j.
        # Entries that fall on the clamped node go to a discarded slot (index n²).
        n = 3 * N
        e = np.arange(N)
        clamped = -1
        node_y, node_z = e - 1, N + e - 1  # node e's unknowns (node 0: clamped)
        node_y[0] = node_z[0] = clamped
        dofs = np.array([node_y, node_z, e, N + e, 2 * N + e])  # (y_e, z_e, y_{e+1}, z_{e+1}, θ_e) × N
        # value of block entry (row, col) = factor × base[source] with base = (Dr_yy, Dr_yz, Dr_zy,
        # Dr_zz, Dt_y, Dt_z, gr_y, gr_z, gt): ±Dr/h_s between nodes, ±Dt in the θ column, ±gr in the θ row
        source = np.zeros((5, 5), dtype=int)
        factor = np.zeros((5, 5))
        for ra in range(2):
            for rb in range(2):
                for ca in range(2):
                    for cb in range(2):
                        source[2 * ra + rb, 2 * ca + cb] = 2 * rb + cb
                        factor[2 * ra + rb, 2 * ca + cb] = (1 if ra == ca else -1) / self.ds
            for rb in range(2):
                source[2 * ra + rb, 4], factor[2 * ra + rb, 4] = 4 + rb, (1 if ra else -1)
                source[4, 2 * ra + rb], factor[4, 2 * ra + rb] = 6 + rb, (1 if ra else -1)
        source[4, 4], factor[4, 4] = 8, self.ds
        self._block_source, self._block_factor = source.ravel(), factor.ravel()[:, None]
        rows = np.repeat(dofs, 5, axis=0)  # (25, N)
        cols = np.tile(dofs, (5, 1))
        elem_flat = np.where((rows == clamped) | (cols == clamped), n * n, rows * n + cols)
        th = 2 * N + e
        th_prev = np.where(e == 0, clamped, th - 1)  # joint 0's other side is the clamp frame
        jr = np.array([th_prev, th_prev, th, th])
        jc = np.array([th_prev, th, th_prev, th])
        joint_flat = np.where((jr == clamped) | (jc == clamped), n * n, jr * n + jc)
        joint_signs = np.array([[1.0], [-1.0], [-1.0], [1.0]])
        self._joint_weights = (self.bend_stiffness / self.joint_length * joint_signs).ravel()
        self._assembly = np.concatenate([elem_flat.ravel(), joint_flat.ravel()])
        self._weight = self.node_mass[1:] * self.gravity[:, None]  # (2, N): node weights = −∇(gravitational energy)
        self._scale = np.concatenate([np.full(2 * N, params.length), np.ones(N)])  # Newton update norm
        self._mass_diag = np.concatenate([self.node_mass[1:], self.node_mass[1:], np.full(N, self.rotary_inertia)])

    # --- strains and energies -------------------------------------------------------------
    def strains(self, p: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = (p[1:] - p[:-1]) / self.ds
        c, s = np.cos(theta), np.sin(theta)
        sigma = np.array([c * r[:, 0] - s * r[:, 1], s * r[:, 0] + c * r[:, 1] - 1.0])  # (2, N): shear, axial
        return sigma, self._curvatures(theta)

    def elastic_energy(self, p: np.ndarray, theta: np.ndarray, kappa0: float = 0.0) -> float:
        sigma, kappa = self.strains(p, theta)
        return float(0.5 * self.ds * (sigma**2 * self.shear_axial[:, None]).sum()
                     + 0.5 * self.bend_stiffness * ((kappa - kappa0) ** 2 * self.joint_length).sum())

    def gravitational_energy(self, p: np.ndarray) -> float:
        return float(-(self.node_mass[1:, None] * p[1:] * self.gravity).sum())

    def kinetic_energy(self, v: np.ndarray, omega: np.ndarray) -> float:
        return float(0.5 * (self.node_mass[1:, None] * v[1:] ** 2).sum() + 0.5 * self.rotary_inertia * (omega**2).sum())

    def energy(self, st: State) -> dict:
        return {"elastic": self.elastic_energy(st.p, st.theta), "kinetic": self.kinetic_energy(st.v, st.omega),
                "gravitational": self.gravitational_energy(st.p)}

    # --- the discrete gradient and its Jacobian -------------------------------------------
    # Unknowns x = (y_1..y_N, z_1..z_N, θ_0..θ_{N−1}); the clamped node 0 is not among them.
    # Written for few numpy calls: the arrays are tiny and call overhead is the whole cost.
    def _pack(self, p: np.ndarray, theta: np.ndarray) -> np.ndarray:
        return np.concatenate([p[1:, 0], p[1:, 1], theta])

    def _unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = self.elements
        p = np.zeros((N + 1, 2))
        p[1:] = x[: 2 * N].reshape(2, N).T
        return p, x[2 * N:]

    def _chords(self, x: np.ndarray) -> np.ndarray:
        """r = (p_{e+1} − p_e)/h_s per element, (2, N)."""
        pos = x[: 2 * self.elements].reshape(2, self.elements)
        r = pos.copy()
        r[:, 1:] -= pos[:, :-1]
        return r / self.ds

    def _curvatures(self, theta: np.ndarray) -> np.ndarray:
        kappa = theta.copy()
        kappa[1:] -= theta[:-1]
        return kappa / self.joint_length

    def _loads(self, tip_force=(0.0, 0.0)) -> np.ndarray:
        """The external forces on the nodes (2, N): their weights, and a force (y, z) in N at the tip."""
        loads = self._weight.copy()
        loads[:, -1] += tip_force
        return loads

    def _constants(self, x0: np.ndarray, kappa0: float, k_rate: float, loads: np.ndarray | None = None) -> tuple:
        """What F(q0, ·) needs of q0. k_rate = τ_r/h: the internal force is S(σ̄ + k_rate Δσ); κ0 the
        drive's reference curvature and `loads` the external forces (`_loads`), both held over the step."""
        N = self.elements
        r0, th0 = self._chords(x0), x0[2 * N:]
        c0, s0 = np.cos(th0), np.sin(th0)
        sig0 = np.array([c0 * r0[0] - s0 * r0[1], s0 * r0[0] + c0 * r0[1] - 1.0])
        n0 = self.shear_axial[:, None] * (0.5 - k_rate) * sig0
        m0 = self.bend_stiffness * ((0.5 - k_rate) * self._curvatures(th0) - kappa0)
        return r0, th0, n0, m0, 0.5 + k_rate, self._weight if loads is None else loads

    def _force(self, q0: tuple, x: np.ndarray, jacobian: bool):
        """F(q0, q1) on the unknowns and, with `jacobian`, ∂F/∂q1 (dense)."""
        N, ds = self.elements, self.ds
        Sy, Sz = self.shear_axial
        r0, th0, n0, m0, a, loads = q0
        r1, th1 = self._chords(x), x[2 * N:]
        ang = np.concatenate([th1, 0.5 * (th1 + th0), 0.5 * (th1 - th0)])  # θ1, mid m, half-increment ψ
        cos, sin = np.cos(ang), np.sin(ang)
        c1, cm, cp = cos[:N], cos[N:2 * N], cos[2 * N:]
        s1, sm, sp = sin[:N], sin[N:2 * N], sin[2 * N:]
        psi = ang[2 * N:]
        sig1y = c1 * r1[0] - s1 * r1[1]  # shear
        sig1z = s1 * r1[0] + c1 * r1[1] - 1.0  # axial
        ny = n0[0] + a * Sy * sig1y  # body-frame internal force n̂ = S(σ̄ + k_rate Δσ)
        nz = n0[1] + a * Sz * sig1z
        # Q(m) n̂ with Q(m) = [d2 d3] = [[cm, sm], [−sm, cm]]; Q'(m) n̂ = (Qn_z, −Qn_y)
        Qn_y = cm * ny + sm * nz
        Qn_z = cm * nz - sm * ny
        rb_y, rb_z = 0.5 * (r0[0] + r1[0]), 0.5 * (r0[1] + r1[1])
        at_rest = psi == 0.0
        sc = sp / np.where(at_rest, 1.0, psi) + at_rest  # sin ψ / ψ (1 at ψ = 0)
        rQpn = rb_y * Qn_z - rb_z * Qn_y  # r̄ᵀ Q'(m) n̂
        # the discrete internal force cos ψ Q(m) n̂ pulls node e+1 and pushes node e; the external loads
        f = np.array([cp * Qn_y, cp * Qn_z])
        f[:, :-1] -= f[:, 1:].copy()
        f -= loads
        moment = m0 + a * self.bend_stiffness * self._curvatures(th1)
        f_th = ds * sc * rQpn + moment
        f_th[:-1] -= moment[1:]
        F = np.concatenate([f.ravel(), f_th])
        if not jacobian:
            return F
        # n̂ derivatives: ∂n̂/∂r1 = a S Q1ᵀ, ∂n̂/∂θ1 = a S Q1'ᵀ r1
        ny_ry, ny_rz, nz_ry, nz_rz = a * Sy * c1, -a * Sy * s1, a * Sz * s1, a * Sz * c1
        ny_t, nz_t = -a * Sy * (sig1z + 1.0), a * Sz * sig1y
        # ñ = cos ψ Q(m) n̂: ∂/∂r1 (Dr) and ∂/∂θ1 (Dt)
        Dr_yy, Dr_yz = cp * (cm * ny_ry + sm * nz_ry), cp * (cm * ny_rz + sm * nz_rz)
        Dr_zy, Dr_zz = cp * (cm * nz_ry - sm * ny_ry), cp * (cm * nz_rz - sm * ny_rz)
        Dt_y = 0.5 * (cp * Qn_z - sp * Qn_y) + cp * (cm * ny_t + sm * nz_t)
        Dt_z = -0.5 * (cp * Qn_y + sp * Qn_z) + cp * (cm * nz_t - sm * ny_t)
        # g = sinc ψ · r̄ᵀQ'(m) n̂ (θ-force per unit length): ∂/∂r1 (gr), ∂/∂θ1 (gt)
        rQp_y, rQp_z = -rb_y * sm - rb_z * cm, rb_y * cm - rb_z * sm  # r̄ᵀ Q'(m)
        gr_y = sc * (0.5 * Qn_z + rQp_y * ny_ry + rQp_z * nz_ry)
        gr_z = sc * (-0.5 * Qn_y + rQp_y * ny_rz + rQp_z * nz_rz)
        small = np.abs(psi) < 1e-3
        dsc = np.where(small, -psi / 3, (cp - sc) / np.where(small, 1.0, psi))  # d(sin ψ/ψ)/dψ
        gt = 0.5 * dsc * rQpn + sc * (-0.5 * (rb_y * Qn_y + rb_z * Qn_z) + rQp_y * ny_t + rQp_z * nz_t)
        base = np.array([Dr_yy, Dr_yz, Dr_zy, Dr_zz, Dt_y, Dt_z, gr_y, gr_z, gt])
        values = np.concatenate([(base[self._block_source] * self._block_factor).ravel(),
                                 a * self._joint_weights])
        n = 3 * N
        return F, np.bincount(self._assembly, values, n * n + 1)[:-1].reshape(n, n)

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

    def gradient(self, st: State, kappa0: float = 0.0, jacobian: bool = False, tip_force=(0.0, 0.0)):
        """∇V at `st` (and the Hessian): the discrete gradient at q0 = q1, where ∂F/∂q1 = ½ Hessian."""
        x = self._pack(st.p, st.theta)
        out = self._force(self._constants(x, kappa0, 0.0, self._loads(tip_force)), x, jacobian)
        return (out[0], 2 * out[1]) if jacobian else out

    def equilibrium(self, bend: float = 0.0, tol: float = 1e-12, max_iter: int = 50, tip_force=(0.0, 0.0)) -> State:
        """Static equilibrium under the tendon drive (reference curvature bend/L), gravity and a force
        (y, z) in N at the tip."""
        kappa0 = bend / self.params.length
        st = self.arc(bend)
        x = self._pack(st.p, st.theta)
        scale = np.concatenate([np.full(2 * self.elements, self.params.length), np.ones(self.elements)])
        for _ in range(max_iter):
            st.p, st.theta = self._unpack(x)
            F, K = self.gradient(st, kappa0, jacobian=True, tip_force=tip_force)
            with one_blas_thread():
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

    def first_mode_hz(self) -> float:
        return float(self.modes()[0][0])

    def retardation_for(self, damping_ratio: float) -> float:
        """Kelvin–Voigt retardation time τ_r giving the first bending mode this damping ratio (ζ = τ_r ω / 2)."""
        return 2 * damping_ratio / (2 * math.pi * self.first_mode_hz())

    @staticmethod
    def rotation_between(a: State, b: State) -> float:
        """The largest element rotation from a to b (rad): what `simulate` keeps small."""
        return float(np.max(np.abs(b.theta - a.theta)))

    @staticmethod
    def tip_angle(st: State) -> float:
        return tip_angle(st)

    def _predict(self, st: State, dt: float) -> np.ndarray:
        """Guess q1: angles advanced by ω dt, nodes re-chained from them with the strains kept.

        Advancing nodes along straight lines would stretch the stiff elements by ~(ω dt)²/2 and
        send Newton far off; rotating the elements keeps the guess near the constraint manifold.
        """
        sig0 = self.strains(st.p, st.theta)[0]
        th = st.theta + dt * st.omega
        c, s = np.cos(th), np.sin(th)
        r = np.array([c * sig0[0] + s * (1 + sig0[1]), -s * sig0[0] + c * (1 + sig0[1])])
        return np.concatenate([(r * self.ds).cumsum(axis=1).ravel(), th])

    def step(self, st: State, dt: float, retardation: float = 0.0, tol: float = 1e-5, max_iter: int = 40,
             bend: float = 0.0, tip_force=(0.0, 0.0)) -> tuple[State, int]:
        """One discrete-gradient step of length dt under the drive's `bend` (reference curvature bend/L;
        0: released, or a pre-curved rod's rest shape) and a force (y, z) in N at the tip, both held over
        the step.

        Newton with the exact Jacobian, damped by Deuflhard's natural monotonicity test (a trial
        update is kept only if the next Newton correction, with the same Jacobian, is smaller):
        large rotations per step otherwise send plain Newton astray. Converged when the update is
        below tol (positions relative to L, angles in rad). Raises NotConverged.
        """
        x0 = self._pack(st.p, st.theta)
        v0 = self._pack(st.v, st.omega)
        if self.kernel == "c":  # the same step in backend_sim/_dynkernel.c
            x, v1 = np.empty_like(x0), np.empty_like(x0)
            it = _dynkernel.step(x0, v0, dt, retardation, (self.elements, self.ds, *self.shear_axial, self.bend_stiffness,
                                                           bend / self.params.length),
                                 self.joint_length, self._loads(tip_force), self._mass_diag, self._scale, tol, max_iter,
                                 x, v1)
            if it < 0:
                raise NotConverged(f"time step did not converge in {max_iter} iterations")
            return State(*self._unpack(x), *self._unpack(v1)), it
        mass_term = 2.0 / dt**2 * self._mass_diag
        target = x0 + dt * v0
        q0 = self._constants(x0, bend / self.params.length, retardation / dt, self._loads(tip_force))
        diagonal = np.arange(x0.size) * (x0.size + 1)

        def equations(x, jacobian):
            if not jacobian:
                return mass_term * (x - target) + self._force(q0, x, False)
            F, J = self._force(q0, x, True)
            J.flat[diagonal] += mass_term
            return mass_term * (x - target) + F, J

        x, it = damped_newton(self._predict(st, dt), equations, self._scale, tol, max_iter)
        v1 = 2.0 / dt * (x - x0) - v0
        p1, th1 = self._unpack(x)
        v_nodes, omega = self._unpack(v1)
        return State(p1, th1, v_nodes, omega), it


def damped_newton(x: np.ndarray, equations, scale: np.ndarray, tol: float, max_iter: int,
                  reuse: bool = False) -> tuple[np.ndarray, int]:
    """Newton from x on equations(x, jacobian) (the residual, and with `jacobian` also its Jacobian), damped by
    Deuflhard's natural monotonicity test: a trial update is kept only if the next correction, with the same
    Jacobian, is smaller. Converged when the update, over `scale`, is below tol. With `reuse`, a full step in the
    quadratic regime is followed by one correction with the same Jacobian (a simplified Newton step): converged
    when it is below SIMPLIFIED_TOL · tol (it converges linearly, not quadratically), kept if it is smaller than
    the full step's: most steps of the 3-D rod then need one Jacobian, not two. Returns the solution and the
    Jacobians evaluated; raises NotConverged."""
    for it in range(1, max_iter + 1):
        R, J = equations(x, True)
        dx = np.linalg.solve(J, R)
        size = float((np.abs(dx) / scale).max())
        if size < tol:
            return x - dx, it
        if size < 1e-2:  # the quadratic regime: take the full step
            x = x - dx
            if reuse:
                dx = np.linalg.solve(J, equations(x, False))
                simplified = float((np.abs(dx) / scale).max())
                if simplified < SIMPLIFIED_TOL * tol:
                    return x - dx, it
                if simplified < size:  # it contracts: keep it
                    x = x - dx
            continue
        lam = 1.0
        while lam > 1e-3:
            trial = x - lam * dx
            if (np.abs(np.linalg.solve(J, equations(trial, False))) / scale).max() <= (1 - lam / 4) * size:
                break
            lam /= 2
        x = trial
    raise NotConverged(f"Newton did not converge in {max_iter} iterations (last update {size:.1e})")


def tip_angle(st: State) -> float:
    """Tip tangent angle, extrapolated half an element beyond the last element's centre."""
    return float(1.5 * st.theta[-1] - 0.5 * st.theta[-2])


def simulate(rod, start, duration: float, retardation: float = 0.0, dt_max: float | None = None,
             max_rotation: float = 0.2, progress: str = "", progress_every: float | None = None,
             bend=0.0, tip_force=None) -> Trajectory:
    """Motion of a PlanarRod (or a rod_dynamics_3d.SpatialRod) from `start` for `duration` s with adaptive
    steps, under the drive's `bend` (planar: rad, 0 released; 3-D: the body-frame rotation vector it asks
    of the whole rod) and a force at the tip (N: (y, z), or (x, y, z) in 3-D), each a constant or a
    function of the time t (s), taken at each step's middle: the drive and the load act during the motion.

    The step is the largest that keeps every element's rotation per step near `max_rotation`
    (rad; above twice that a step is redone at half the size, as is one whose Newton fails), capped
    at dt_max (default: 1/STEPS_PER_PERIOD of the first-mode period). The release sets off a whip of the higher
    modes that needs small steps; once damping has calmed it the steps grow to dt_max. Energy
    conservation does not depend on the step: every step conserves (or, damped, dissipates) exactly.
    With a `progress` label, logs how far it has come every `progress_every` s of wall time
    (default PROGRESS_EVERY_S).
    """
    if dt_max is None:
        dt_max = 1.0 / (STEPS_PER_PERIOD * rod.first_mode_hz())
    rows = []
    its = []
    st, t, dt = start, 0.0, dt_max / 16

    def record():
        e = rod.energy(st)
        rows.append((t, e["elastic"], e["kinetic"], e["gravitational"], rod.tip_angle(st), *st.tip))

    bend_at = bend if callable(bend) else lambda _t: bend
    force_at = tip_force if callable(tip_force) else lambda _t: tip_force
    loaded = tip_force is not None
    every = PROGRESS_EVERY_S if progress_every is None else progress_every
    wall = time.perf_counter()
    next_report = wall + every
    record()
    with one_blas_thread():
        while t < duration * (1 - 1e-12):
            if progress and time.perf_counter() >= next_report:
                next_report += every
                log.info("%s: %.3g of %g s simulated (%.0f %%) in %.0f s", progress, t, duration, 100 * t / duration,
                         time.perf_counter() - wall)
            h = min(dt, duration - t)
            try:
                load = {"tip_force": force_at(t + h / 2)} if loaded else {}  # none: each rod's own zero
                new, it = rod.step(st, h, retardation, bend=bend_at(t + h / 2), **load)
            except NotConverged:
                dt = h / 2
                if dt < dt_max * 1e-6:
                    raise
                continue
            rotation = rod.rotation_between(st, new)
            if rotation > 2 * max_rotation:
                dt = h / 2
                continue
            st, t = new, t + h
            its.append(it)
            record()
            dt = min(dt_max, h * min(1.5, max(0.5, max_rotation / max(rotation, 1e-12))))
    wall = time.perf_counter() - wall
    a = np.array(rows)
    return Trajectory(t=a[:, 0], elastic=a[:, 1], kinetic=a[:, 2], gravitational=a[:, 3], tip=a[:, 5:],
                      tip_angle=a[:, 4], newton_iterations=np.array(its), dt_max=dt_max,
                      retardation=retardation, wall_time=wall, final=st)


def euler_bernoulli_f1(params: RodParams) -> float:
    """First-mode frequency (Hz) of the clamped–free Euler–Bernoulli beam: 1.8751²/(2π)·√(EI/(ρA L⁴))."""
    rho_a = params.density * KG_TO_TONNE * params.area
    return 1.8751**2 / (2 * math.pi) * math.sqrt(params.bending_stiffness[0] / (rho_a * params.length**4))
