"""Cosserat rod dynamics of the bending section in 3-D, with an energy-conserving integrator.

The planar rod (backend_sim/rod_dynamics.py) is exact while the bend and every load stay in one
plane. This one is not held to a plane: the tendon drive may bend the section in any direction (a
rolled scope bends across gravity), and a tip force may push it anywhere, during the motion.

Model. The same rod (backend_sim.rod.RodParams) in N equal elements of length h_s = L/N. Nodes carry
positions p_i; each element carries its frame as three directors (d1, d2, d3: the columns of D_e,
d3 the tangent of the unloaded rod) kept orthonormal by six constraints DᵀD = I with Lagrange
multipliers (Betsch & Steinmann's rotationless form). The mass matrix is then constant: node masses
ρA·h_s (half at the tip) and ρI·h_s on d1 and d2 (rotating the element about any axis moves them
as its rotary inertia ρ diag(I, I, 2I) says; d3 carries none). Strains, in the element's frame:
stretch and shear σ = Dᵀ (p_{e+1} − p_e)/h_s − e3 with S = diag(αcGA, αcGA, EA); at each joint the
bending and twist κ = vee(skew(D_-ᵀ D_+))/D_j (D_j = h_s, h_s/2 from the clamp frame to the first
element), within (Δθ)²/6 of the joint's rotation angle per length, with B = diag(EI, EI, GJ) about
the reference κ0 (pre-curvature and the drive: a vector in the element frame, as rod.solve's
`precurvature`, changing in time if the drive moves). Gravity and a tip force are linear loads.

Integrator. Every strain and every constraint is a sum of dot products of vectors linear in the
unknowns, so quadratic: ε(q1) − ε(q0) = ∇ε(q_mid)·(q1 − q0) exactly. With the internal forces
∇ε(q_mid)ᵀ C ε̄ (ε̄ the mean of the strains at both ends of the step), the constraint forces
∇g(q_mid)ᵀ λ and q1 − q0 = h (v0 + v1)/2, M (v1 − v0) = −h (forces), a step conserves T + V to
the Newton tolerance for any step size (Gonzalez's discrete gradient, here in closed form), and the
constraints hold at every step. Kelvin–Voigt damping enters as in the planar rod: the stresses
carry τ_r C Δε / h, and each step dissipates τ_r/h ΔεᵀCΔε ≥ 0. Newton uses the exact Jacobian,
damped by the natural monotonicity test, and after a full step one correction with the same Jacobian
(`damped_newton`'s reuse); the first guess turns each frame at its mid-step rate and carries the last
step's multipliers. `simulate` (rod_dynamics.simulate) adapts the step.

Two kernels take the same iterations (`KERNELS`): numpy solves the whole system densely (12 unknowns and
6 multipliers an element: ~0.1 s a step at 40 elements), and the compiled step
(backend_sim/_dynkernel.c `step_spatial`) eliminates the constraints element by element, exactly, and
solves what is left (a node and a rotation an element) as a block-tridiagonal system: 0.1–0.2 ms a step at
40 elements, so 10 s of damped motion takes seconds (docs/experiments.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from backend_sim.rod import RodParams
from backend_sim.rod_dynamics import (KERNELS, KG_TO_TONNE, SIMPLIFIED_TOL, STANDARD_GRAVITY, NotConverged, PlanarRod,
                                      _dynkernel, checked_kernel, damped_newton, one_blas_thread)

_NO_FORCE = (0.0, 0.0, 0.0)  # a step's default tip force: the node weights alone, not rebuilt each step
# The six independent entries of an element's DᵀD − I: (a, b) for d_a·d_b.
_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


@dataclass
class State3D:
    p: np.ndarray  # (N+1, 3) node positions, mm; p[0] is clamped at the origin
    D: np.ndarray  # (N, 3, 3) element frames, directors as columns
    v: np.ndarray  # (N+1, 3) node velocities, mm/s
    Ddot: np.ndarray  # (N, 3, 3) director velocities, 1/s
    lam: np.ndarray | None = None  # (6N,) the frames' constraint forces of the last step: the next step's first guess
    Dddot: np.ndarray | None = None  # (N, 3, 3) director accelerations over the last step, 1/s²: for the next guess

    @property
    def tip(self) -> np.ndarray:
        return self.p[-1]


def bend_toward(beta: float, roll: float = 0.0) -> np.ndarray:
    """The drive's `bend` that curls the rod by `beta` (rad) toward the direction `roll` (rad) from +y
    toward +x: the tendons of a scope rolled by `roll`. roll 0 is the planar rod's bend (toward +y)."""
    return beta * np.array([-math.cos(roll), math.sin(roll), 0.0])


def rotations(w: np.ndarray) -> np.ndarray:
    """exp([w]×) for each rotation vector w (..., 3): Rodrigues' formula."""
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K -= np.swapaxes(K, -1, -2)
    small = theta < 1e-4  # the series: sin θ/θ = 1 − θ²/6, (1 − cos θ)/θ² = 1/2 − θ²/24
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1 - theta**2 / 6, np.sin(t) / t)
    b = np.where(small, 0.5 - theta**2 / 24, (1 - np.cos(t)) / t**2)
    return np.eye(3) + a * K + b * (K @ K)


class SpatialRod:
    """The discretized 3-D rod: energies, statics and the time step. Coordinates: x lateral, y up,
    z along the clamp's axis (the planar rod's (y, z) plane is x = 0); the clamp frame is I."""

    def __init__(self, params: RodParams = RodParams(), elements: int = 10,
                 gravity=(0.0, -STANDARD_GRAVITY, 0.0), kernel: str = KERNELS[0]):
        self.kernel = checked_kernel(kernel)
        self.params = params
        N = self.elements = elements
        self.ds = params.length / N
        self.gravity = np.asarray(gravity, float)
        rho_a = params.density * KG_TO_TONNE * params.area
        self.node_mass = np.full(N, rho_a * self.ds)
        self.node_mass[-1] /= 2  # nodes 1..N; the clamp node is fixed
        self.director_inertia = params.density * KG_TO_TONNE * params.second_moment * self.ds
        self.joint_length = np.full(N, self.ds)
        self.joint_length[0] = self.ds / 2
        self.n_q = 12 * N  # node positions (3N), then directors (9N: element e, director k at 3N + 9e + 3k)
        self._mass = np.concatenate([np.repeat(self.node_mass, 3),
                                     np.tile(np.repeat([self.director_inertia] * 2 + [0.0], 3), N)])
        self._build_strains()
        self._constants = (N, self.ds, *params.shear_stiffness, *params.bending_stiffness)  # the compiled step's
        self._weights = np.zeros(self.n_q)
        self._weights[:3 * N] = (self.node_mass[:, None] * self.gravity).ravel()
        self._newton_scale = (params.length, self.multiplier_scale)
        self._no_bend = np.zeros(3)
        self._no_acceleration = np.zeros(9 * N)

    # --- the strains as sums of dot products of vectors linear in the unknowns ---------------
    # A "vector" is Σ weight · (unknown 3-block) + constant; blocks: node i (1..N) is block i − 1,
    # director k of element e is block N + 3e + k. Strain s = Σ_t coef_t (u_t · w_t) + offset_s.
    def _node(self, i: int):
        return [] if i == 0 else [(i - 1, 1.0)]

    def _director(self, e: int, k: int):
        return [(self.elements + 3 * e + k, 1.0)]

    def _build_strains(self) -> None:
        N, h = self.elements, self.ds
        vectors, constants = [], []  # each: list of (block, weight), and its constant 3-vector

        def vec(blocks, const=(0.0, 0.0, 0.0)):
            vectors.append(blocks)
            constants.append(np.asarray(const, float))
            return len(vectors) - 1

        chord = [vec([(b, w / h) for b, w in self._node(e + 1)] + [(b, -w / h) for b, w in self._node(e)])
                 for e in range(N)]  # (p_{e+1} − p_e)/h
        director = [[vec(self._director(e, k)) for k in range(3)] for e in range(N)]
        clamp = [vec([], np.eye(3)[k]) for k in range(3)]
        terms, offsets, stiffness = [], [], []  # terms: (strain, u, w, coef); a constraint's stiffness is 0

        def strain(parts, offset, stiff=0.0):
            s = len(offsets)
            terms.extend((s, u, w, c) for u, w, c in parts)
            offsets.append(offset)
            stiffness.append(stiff)

        S, B = self.params.shear_stiffness, self.params.bending_stiffness
        for e in range(N):  # σ_k = d_k · r − δ_k3, energy h_s ½ S_k σ_k²
            for k in range(3):
                strain([(director[e][k], chord[e], 1.0)], -1.0 if k == 2 else 0.0, h * S[k])
        for j in range(N):  # κ = vee(skew(D_-ᵀ D_+))/D_j, energy D_j ½ B_c κ_c²
            minus, plus, dj = clamp if j == 0 else director[j - 1], director[j], self.joint_length[j]
            for c, (a, b) in enumerate(((2, 1), (0, 2), (1, 0))):  # κ_c = (R_ab − R_ba)/(2 D_j), R_ab = d-_a·d+_b
                strain([(minus[a], plus[b], 0.5 / dj), (minus[b], plus[a], -0.5 / dj)], 0.0, dj * B[c])
        for e in range(N):  # d_a · d_b − δ_ab = 0
            for a, b in _PAIRS:
                strain([(director[e][a], director[e][b], 1.0)], -1.0 if a == b else 0.0)
        self._n_elastic = 6 * N  # the first strains are elastic (3N stretch/shear, then 3N bending), then 6N constraints
        nv = len(vectors)
        # vectors as a dense map: value(q) = E @ q + const, E (nv, 3, n_q)
        E = np.zeros((nv, 3, self.n_q))
        for v, blocks in enumerate(vectors):
            for b, w in blocks:
                E[v, :, 3 * b:3 * b + 3] += w * np.eye(3)
        self._E = E.reshape(nv * 3, self.n_q)
        self._const = np.array(constants)
        # the same map as a gather: each vector from at most two blocks (block 4N: a zero row)
        self._v_block = np.full((nv, 2), 4 * N)
        self._v_weight = np.zeros((nv, 2))
        for v, blocks in enumerate(vectors):
            for slot, (b, w) in enumerate(blocks):
                self._v_block[v, slot], self._v_weight[v, slot] = b, w
        self._t_strain = np.array([s for s, *_ in terms])
        self._t_u, self._t_w = np.array([u for _, u, _, _ in terms]), np.array([w for _, _, w, _ in terms])
        self._t_coef = np.array([c for *_, c in terms])
        self._t_first = np.searchsorted(self._t_strain, np.arange(len(offsets)))  # each strain's first term
        self._offsets = np.array(offsets)
        self._stiffness = np.array(stiffness)
        self._n_strains = len(offsets)
        # A term's Hessian, E_uᵀE_w + E_wᵀE_u, is a sum of weighted identity blocks: one entry per pair of blocks
        pairs = [(t, bu, bw, wu * ww) for t, (_, u, w, _) in enumerate(terms)
                 for bu, wu in vectors[u] for bw, ww in vectors[w]]
        self._h_term, h_u, h_w, self._h_weight = (np.array(x) for x in zip(*pairs))
        self._n_blocks = 4 * N
        self._h_index = h_u * self._n_blocks + h_w

    def _vectors(self, q: np.ndarray) -> np.ndarray:
        blocks = np.concatenate([q.reshape(-1, 3), np.zeros((1, 3))])
        return np.einsum("vsk,vs->vk", blocks[self._v_block], self._v_weight) + self._const

    def strains(self, q: np.ndarray) -> np.ndarray:
        V = self._vectors(q)
        dots = np.einsum("ta,ta->t", V[self._t_u], V[self._t_w]) * self._t_coef
        return np.bincount(self._t_strain, dots, self._n_strains) + self._offsets

    def _gradients(self, q: np.ndarray) -> np.ndarray:
        """∇ε_s(q) for every strain, (n_strains, n_q)."""
        V = self._vectors(q)
        E = self._E.reshape(-1, 3, self.n_q)
        rows = (np.einsum("ta,tai->ti", V[self._t_w], E[self._t_u])
                + np.einsum("ta,tai->ti", V[self._t_u], E[self._t_w])) * self._t_coef[:, None]
        return np.add.reduceat(rows, self._t_first)  # the terms come strain by strain

    def _hessian(self, weights: np.ndarray) -> np.ndarray:
        """Σ_s weights_s · Hessian(ε_s), (n_q, n_q)."""
        w = (weights[self._t_strain] * self._t_coef)[self._h_term] * self._h_weight
        nb = self._n_blocks
        H = np.bincount(self._h_index, w, nb * nb).reshape(nb, nb)
        return np.kron(H + H.T, np.eye(3))

    # --- states and energies -------------------------------------------------------------
    @staticmethod
    def _flat(p: np.ndarray, D: np.ndarray) -> np.ndarray:
        """Nodes 1..N, then each element's directors, as the unknowns are ordered."""
        return np.concatenate([p[1:].ravel(), D.transpose(0, 2, 1).ravel()])

    def pack(self, st: State3D) -> np.ndarray:
        return self._flat(st.p, st.D)

    def unpack(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = self.elements
        p = np.zeros((N + 1, 3))
        p[1:] = q[:3 * N].reshape(N, 3)
        return p, q[3 * N:].reshape(N, 3, 3).transpose(0, 2, 1)

    def straight(self) -> State3D:
        N = self.elements
        p = np.zeros((N + 1, 3))
        p[:, 2] = np.arange(N + 1) * self.ds
        return State3D(p, np.tile(np.eye(3), (N, 1, 1)), np.zeros((N + 1, 3)), np.zeros((N, 3, 3)))

    def _kappa0(self, bend) -> np.ndarray:
        """The drive's reference curvature κ0 = bend/L at every joint (bend: the body-frame rotation vector the
        drive asks of the whole rod, rad; 0 for none)."""
        if isinstance(bend, float) and bend == 0.0:  # released: the common case, kept cheap
            return self._no_bend
        b = np.asarray(bend, float)
        if b.shape == () and b == 0.0:
            return self._no_bend
        if b.shape != (3,) or not np.isfinite(b).all():
            raise ValueError(f"bend: a rotation vector of 3 finite values (rad), not {bend!r}")
        return b / self.params.length

    def _reference(self, bend) -> np.ndarray:
        """The strains' rest values: κ0 (`_kappa0`) at the joints, zero elsewhere."""
        ref = np.zeros(self._n_strains)
        ref[3 * self.elements:self._n_elastic] = np.tile(self._kappa0(bend), self.elements)
        return ref

    def _loads(self, tip_force) -> np.ndarray:
        """External forces on the unknowns: node weights and a tip force (N)."""
        if tip_force is _NO_FORCE:
            return self._weights
        force = np.asarray(tip_force, float)
        if force.shape != (3,) or not np.isfinite(force).all():
            raise ValueError(f"tip_force: 3 finite values (N), not {tip_force!r}")
        f = self._weights.copy()
        f[3 * self.elements - 3:3 * self.elements] += force
        return f

    def elastic_strains(self, st: State3D) -> np.ndarray:
        """Stretch and shear of each element (3N), then bending and twist at each joint (3N)."""
        if self.kernel == "c":
            eps = np.empty(self._n_elastic)
            _dynkernel.strains_spatial(self.pack(st), self._constants, self.joint_length, eps)
            return eps
        return self.strains(self.pack(st))[:self._n_elastic]

    def elastic_energy(self, st: State3D, bend=0.0) -> float:
        e = self.elastic_strains(st)
        e.reshape(2, self.elements, 3)[1] -= self._kappa0(bend)
        return float(0.5 * np.dot(self._stiffness[:self._n_elastic], e * e))

    def gravitational_energy(self, st: State3D) -> float:
        return float(-np.dot(self._weights[:3 * self.elements], st.p[1:].ravel()))

    def kinetic_energy(self, st: State3D) -> float:
        v = self._flat(st.v, st.Ddot)
        return float(0.5 * np.dot(self._mass, v * v))

    def energy(self, st: State3D) -> dict:
        return {"elastic": self.elastic_energy(st), "kinetic": self.kinetic_energy(st),
                "gravitational": self.gravitational_energy(st)}

    def constraint_error(self, st: State3D) -> float:
        """max |DᵀD − I| over the elements."""
        return float(np.abs(st.D.transpose(0, 2, 1) @ st.D - np.eye(3)).max())

    # --- the step ------------------------------------------------------------------------
    def _residual(self, q1, lam, eps0, G0, mass_term, target, ref, k_rate, loads, jacobian: bool):
        """The step's equations (forces, constraints) and, with `jacobian`, their Jacobian in (q1, λ)."""
        ne = self._n_elastic
        eps1, G1 = self.strains(q1), self._gradients(q1)
        Gm = 0.5 * (G0 + G1)  # ∇ε at the midpoint (ε quadratic)
        a = 0.5 + k_rate
        stress = self._stiffness[:ne] * ((0.5 - k_rate) * eps0[:ne] + a * eps1[:ne] - ref[:ne])
        F = mass_term * (q1 - target) + Gm[:ne].T @ stress + Gm[ne:].T @ lam - loads
        g = eps1[ne:]
        R = np.concatenate([F, g])
        if not jacobian:
            return R
        weights = np.concatenate([stress, lam])
        Jqq = np.diag(mass_term) + 0.5 * self._hessian(weights) + Gm[:ne].T @ (a * self._stiffness[:ne, None] * G1[:ne])
        J = np.block([[Jqq, Gm[ne:].T], [G1[ne:], np.zeros((len(lam), len(lam)))]])
        return R, J

    def _scale(self) -> np.ndarray:
        """The Newton update's units: positions over L, directors as they are, multipliers over the multiplier
        scale (a multiplier that far off moves a director about as far as its axial stiffness does)."""
        n = 3 * self.elements
        return np.concatenate([np.full(n, self.params.length), np.ones(self.n_q - n),
                               np.full(6 * self.elements, self.multiplier_scale)])

    @property
    def multiplier_scale(self) -> float:
        """EA h_s, N·mm: the constraint forces' scale."""
        return float(self.params.shear_stiffness[2] * self.ds)

    def step(self, st: State3D, dt: float, retardation: float = 0.0, tol: float = 1e-5, max_iter: int = 40,
             bend=0.0, tip_force=_NO_FORCE) -> tuple[State3D, int]:
        """One step of length dt under the drive's `bend` (`_reference`) and a tip force (N, global), both held
        over the step. Converged when the update is below tol (in the units of `_scale`). Raises NotConverged."""
        q0 = self.pack(st)
        v0 = self._flat(st.v, st.Ddot)
        if self.kernel == "c":  # the same step in backend_sim/_dynkernel.c
            q1, v1, lam = np.empty(self.n_q), np.empty(self.n_q), self._multipliers(st)
            acc = self._no_acceleration if st.Dddot is None else st.Dddot.transpose(0, 2, 1).ravel()
            it = _dynkernel.step_spatial(q0, v0, acc, lam, dt, retardation, self._constants, self.joint_length, self._mass,
                                         self._loads(tip_force), self._kappa0(bend),
                                         self._newton_scale, (tol, SIMPLIFIED_TOL), max_iter, q1, v1)
            if it < 0:
                raise NotConverged(f"time step did not converge in {max_iter} iterations")
            p1, D1 = self.unpack(q1)
            pv, Dv = self.unpack(v1)
            return State3D(p1, D1, pv, Dv, lam, (Dv - st.Ddot) / dt), it
        eps0, G0 = self.strains(q0), self._gradients(q0)
        mass_term = 2.0 / dt**2 * self._mass
        target = q0 + dt * v0
        ref, loads = self._reference(bend), self._loads(tip_force)
        k_rate = retardation / dt
        nq = self.n_q

        def equations(x, jacobian):
            return self._residual(x[:nq], x[nq:], eps0, G0, mass_term, target, ref, k_rate, loads, jacobian)

        x, it = damped_newton(np.concatenate([self._predict(st, dt), self._multipliers(st)]),
                              equations, self._scale(), tol, max_iter, reuse=True)
        q1 = x[:nq]
        v1 = 2.0 / dt * (q1 - q0) - v0
        v1[3 * self.elements:] = np.where(self._mass[3 * self.elements:] > 0, v1[3 * self.elements:],
                                          (q1 - q0)[3 * self.elements:] / dt)  # d3 has no inertia: its rate only
        p1, D1 = self.unpack(q1)
        pv, Dv = self.unpack(v1)
        return State3D(p1, D1, pv, Dv, x[nq:], (Dv - st.Ddot) / dt), it

    def _multipliers(self, st: State3D) -> np.ndarray:
        return np.zeros(6 * self.elements) if st.lam is None else np.array(st.lam, float)

    def _predict(self, st: State3D, dt: float) -> np.ndarray:
        """Guess q1: each frame turned by its angular velocity over dt (that at mid-step, from the last step's
        acceleration), the nodes re-chained from the frames with the strains kept (as the planar rod's guess), the
        frames made rotations again (the nearest)."""
        rate = st.Ddot if st.Dddot is None else st.Ddot + 0.5 * dt * st.Dddot  # the rate over the step, to 2nd order
        W = st.D.transpose(0, 2, 1) @ rate  # ≈ skew(ω), ω in the element frame
        w = 0.5 * dt * np.stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], axis=1)
        D = st.D @ rotations(w)
        chords = D @ np.einsum("eji,ej->ei", st.D, np.diff(st.p, axis=0))[:, :, None]  # D1 D0ᵀ (p_{e+1} − p_e)
        p = np.zeros_like(st.p)
        p[1:] = np.cumsum(chords[:, :, 0], axis=0)
        u, _, vt = np.linalg.svd(D)
        return self._flat(p, u @ vt)

    def equilibrium(self, bend=0.0, tip_force=_NO_FORCE, tol: float = 1e-12, max_iter: int = 60) -> State3D:
        """Static equilibrium under the drive's `bend` (`_reference`), gravity and a tip force (N)."""
        ref, loads = self._reference(bend), self._loads(tip_force)
        ne, nq = self._n_elastic, self.n_q

        def equations(x, jacobian):
            q, lam = x[:nq], x[nq:]
            eps, G = self.strains(q), self._gradients(q)
            stress = self._stiffness[:ne] * (eps[:ne] - ref[:ne])
            R = np.concatenate([G[:ne].T @ stress + G[ne:].T @ lam - loads, eps[ne:]])
            if not jacobian:
                return R
            K = self._hessian(np.concatenate([stress, lam])) + G[:ne].T @ (self._stiffness[:ne, None] * G[:ne])
            return R, np.block([[K, G[ne:].T], [G[ne:], np.zeros((6 * self.elements,) * 2)]])

        with one_blas_thread():
            x, _ = damped_newton(np.concatenate([self.pack(self.straight()), np.zeros(6 * self.elements)]), equations,
                                 self._scale(), tol, max_iter)
        p, D = self.unpack(x[:nq])
        return State3D(p, D, np.zeros_like(p), np.zeros_like(D), x[nq:])

    retardation_for = PlanarRod.retardation_for  # from the first mode alone

    def rotation_between(self, a: State3D, b: State3D) -> float:
        """The largest element rotation from a to b (rad): what the adaptive step keeps small."""
        trace = float(np.einsum("eij,eij->e", a.D, b.D).min())  # tr(a.Dᵀ b.D) of the most turned element
        return math.acos(min(1.0, max(-1.0, (trace - 1) / 2)))

    def tip_angle(self, st: State3D) -> float:
        """The tip tangent's angle from the clamp axis (rad)."""
        return math.acos(min(1.0, max(-1.0, float(st.D[-1, 2, 2]))))

    def first_mode_hz(self) -> float:
        """The first mode about the straight rod (Hz): the linearized equations on the constraints' tangent
        space (node moves and element rotations), where every direction has mass."""
        ne = self._n_elastic
        G = self._gradients(self.pack(self.straight()))
        K = G[:ne].T @ (self._stiffness[:ne, None] * G[:ne])  # stress-free: no geometric stiffness
        _, sv, vt = np.linalg.svd(G[ne:])
        T = vt[int(np.sum(sv > 1e-9 * sv.max())):].T  # the null space of the constraints' gradient
        L = np.linalg.cholesky(T.T @ (self._mass[:, None] * T))
        Li = np.linalg.inv(L)
        lam = np.linalg.eigvalsh(Li @ (T.T @ K @ T) @ Li.T)
        return float(math.sqrt(max(lam[0], 0.0)) / (2 * math.pi))
