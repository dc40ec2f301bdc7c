"""Cosserat rod statics against beam theory (Bisshopp–Drucker and Timoshenko; docs/architecture.md §5), and
the compiled Newton iteration against the numpy one (docs/rod.md)."""

import math
import numpy as np
import pytest

from backend_sim import rod as rod_module
from backend_sim.rod import Loads, RodParams, solve

# Bisshopp–Drucker large-deflection cantilever: FL²/EI -> (vertical/L, horizontal/L, tip angle °)
BISSHOPP_DRUCKER = [
    (0.25, 0.082746, 0.004118, 7.121), (1, 0.301721, 0.056433, 26.434), (2, 0.493457, 0.160642, 44.791),
    (5, 0.713792, 0.387628, 69.635), (10, 0.810609, 0.554996, 81.949),
]


@pytest.mark.parametrize("kernel", ["c", "numpy"])
@pytest.mark.parametrize("k, vertical, horizontal, angle", BISSHOPP_DRUCKER)
def test_large_deflection_cantilever_matches_bisshopp_drucker(k, vertical, horizontal, angle, kernel):
    rod = RodParams(shear_stiffness_scale=1e8)  # inextensible, unshearable: the elastica; default 10 RK4 steps
    L, EI = rod.length, rod.bending_stiffness[0]
    st = solve(rod, Loads(tip_force=np.array([0.0, -k * EI / L**2, 0.0])), kernel=kernel)
    tip, R = st.tip_position, st.tip_frame
    assert -tip[1] / L == pytest.approx(vertical, rel=1e-4)
    assert (L - tip[2]) / L == pytest.approx(horizontal, rel=1e-4)
    assert math.degrees(math.atan2(-R[1, 2], R[2, 2])) == pytest.approx(angle, rel=1e-4)


def test_small_deflection_matches_timoshenko_beam_with_shear():
    rod = RodParams()
    L, EI, kGA = rod.length, rod.bending_stiffness[0], rod.shear_stiffness[0]
    F = 1e-4 * EI / L**2
    st = solve(rod, Loads(tip_force=np.array([0.0, -F, 0.0])))
    timoshenko = F * L**3 / (3 * EI) + F * L / kGA
    assert -st.tip_position[1] == pytest.approx(timoshenko, rel=1e-5)
    assert F * L / kGA / timoshenko > 1e-3, "the shear term is large enough to matter in this check"


def test_tendon_bend_gives_the_seeds_constant_curvature_arc():
    rod = RodParams()
    for deg in (30.0, 90.0, 160.0):
        b = math.radians(deg)
        st = solve(rod, Loads(bend=b))
        L = rod.length
        assert st.tip_position == pytest.approx([0.0, L / b * (1 - math.cos(b)), L / b * math.sin(b)], abs=1e-4 * L)  # RK4, 10 steps: ≤ 2 µm at 160°
        assert math.degrees(math.atan2(st.tip_frame[1, 2], st.tip_frame[2, 2])) == pytest.approx(deg, rel=1e-4)  # RK4 phase error ~(hκ)⁵/120 a step


def test_point_force_midway_and_gravity_superpose_in_the_linear_range():
    rod = RodParams()
    L, EI = rod.length, rod.bending_stiffness[0]
    F = 1e-3
    mid = solve(rod, Loads(point_forces=[(L / 2, np.array([0.0, -F, 0.0]))]))
    a = L / 2  # Timoshenko tip deflection for a load at a: F a²(3L - a)/(6EI) + F a/kGA
    expected = F * a**2 * (3 * L - a) / (6 * EI) + F * a / rod.shear_stiffness[0]
    assert -mid.tip_position[1] == pytest.approx(expected, rel=1e-4)
    assert np.allclose(mid.n[mid.s > a + 1e-9], 0.0, atol=1e-12), "no internal force beyond the load"
    sag = solve(rod, Loads(gravity=np.array([0.0, -9810.0, 0.0])))
    w = rod.density * rod.area * 9.81  # N/mm
    assert -sag.tip_position[1] == pytest.approx(w * L**4 / (8 * EI), rel=2e-2)  # shear adds ~1 %


def test_driven_section_bends_only_beyond_its_start_and_softens_by_its_factor():
    rod = RodParams(length=60.0)
    b = math.radians(60.0)
    st = solve(rod, Loads(bend=b, bend_from=10.0))
    r = 50.0 / b  # a straight 10 mm shaft, then a 50 mm arc
    assert st.tip_position == pytest.approx([0.0, r * (1 - math.cos(b)), 10.0 + r * math.sin(b)], abs=1e-4 * 60)
    EI, F = rod.bending_stiffness[0], 1e-4
    soft = solve(rod, Loads(tip_force=np.array([0.0, -F, 0.0]), bend_from=10.0, section_stiffness=0.5))
    # Euler–Bernoulli with EI on [0, 10] and EI/2 on [10, 60]: δ = F/EI (∫₀¹⁰ (L−s)² ds + 2 ∫₁₀⁶⁰ (L−s)² ds)
    expected = F / EI * ((60**3 - 50**3) / 3 + 2 * 50**3 / 3) + F * 60 / rod.shear_stiffness[0]
    assert -soft.tip_position[1] == pytest.approx(expected, rel=1e-4)


def test_frames_stay_rotations_at_the_full_bend_under_load():
    # RK4 alone left the frames 6.8e-5 off orthonormal at 160° with a 0.2 N tip force; each step is now
    # drawn back toward SO(3), which also brings the tip a little nearer a 200-step solve (5.4e-5 L before)
    rod = RodParams(youngs_modulus=104.0)  # the simulator's effective modulus: the load bends it visibly
    loads = Loads(tip_force=np.array([0.0, -0.2, 0.0]), gravity=np.array([0.0, -9810.0, 0.0]), bend=math.radians(160))
    st, fine = solve(rod, loads), solve(RodParams(youngs_modulus=104.0, steps=200), loads)
    drift = max(float(np.abs(R.T @ R - np.eye(3)).max()) for R in st.R)
    assert drift < 1e-12 and np.linalg.det(st.tip_frame) == pytest.approx(1.0, abs=1e-12)
    assert np.linalg.norm(st.tip_position - fine.tip_position) < 5e-5 * rod.length


@pytest.mark.parametrize("bend_deg", [0.0, 90.0])
def test_cold_solves_up_to_fl2_ei_10_finish_by_newton_from_the_unloaded_shape(bend_deg):
    rod = RodParams()
    L, EI = rod.length, rod.bending_stiffness[0]
    for k in (2.0, 6.0, 10.0):
        for angle in np.radians([0.0, 90.0, 180.0]) if bend_deg else np.radians([0.0, 135.0, 270.0]):
            F = k * EI / L**2 * np.array([math.cos(angle), math.sin(angle), 0.0])
            for loads in (Loads(tip_force=F, bend=math.radians(bend_deg)),
                          Loads(tip_moment=0.5 * L * np.cross([0.0, 0.0, 1.0], F), bend=math.radians(bend_deg))):
                st = solve(rod, loads)
                assert st.load_steps == 1 and st.residual < 1e-6, (k, angle, loads)
                # in equilibrium: the tip carries the applied load, and a further Newton solve does not move it
                assert np.allclose(st.n[-1], loads.tip_force, atol=1e-12)
                again = solve(rod, loads, guess=st, tol=1e-10)
                assert np.linalg.norm(again.tip_position - st.tip_position) < 1e-6 * L


def test_a_bent_rod_pushed_back_hard_takes_load_increments_to_the_same_equilibrium_as_a_ramp():
    # 120° of bend toward +y with FL²/EI = 4 along -y: Newton from the unloaded arc stalls (the tip swings
    # through ~100°); the solve applies the load in increments instead, and lands where a fine warm ramp does
    rod = RodParams()
    L, EI = rod.length, rod.bending_stiffness[0]
    loads = lambda lam: Loads(tip_force=np.array([0.0, -4.0 * lam * EI / L**2, 0.0]), bend=math.radians(120))  # noqa: E731
    st = solve(rod, loads(1.0))
    assert st.load_steps > 1
    ramp = None
    for lam in np.linspace(0.05, 1.0, 20):
        ramp = solve(rod, loads(lam), guess=ramp)
        assert ramp.load_steps == 1
    assert np.linalg.norm(st.tip_position - ramp.tip_position) < 1e-6 * L
    assert math.degrees(math.atan2(st.tip_frame[1, 2], st.tip_frame[2, 2])) < 20.0, "the tip swung back over 100°"


def test_a_warm_start_from_another_grid_lands_on_the_cold_solution():
    rod = RodParams(youngs_modulus=104.0)
    free = solve(rod, Loads(bend=math.radians(60)))  # nodes every 5 mm
    loads = Loads(bend=math.radians(60), point_forces=[(37.3, np.array([0.0, -0.1, 0.02]))])  # nodes cut at 37.3 mm
    warm, cold = solve(rod, loads, guess=free), solve(rod, loads)
    assert not np.allclose(warm.s, free.s)
    assert np.linalg.norm(warm.tip_position - cold.tip_position) < 1e-7 * rod.length
    assert warm.iterations <= cold.iterations


def test_the_install_compiled_the_newton_iteration():
    # the suite needs a C compiler (tests/system_packages.sh installs gcc before the venv is set up)
    assert rod_module.KERNEL == "c", "backend_sim._rodkernel was not built: is gcc there? then `make setup` again"
    with pytest.raises(ValueError, match="kernel 'fortran': this install has"):
        solve(RodParams(), Loads(), kernel="fortran")


def test_the_compiled_iteration_takes_the_numpy_ones_steps_to_the_same_equilibrium():
    # Random loads of every kind the solver takes: tip force and moment, point forces (cutting intervals),
    # gravity, a driven section after a softer shaft, pre-curvature; each solved cold and warm by both.
    rng = np.random.default_rng(7)
    params = RodParams(youngs_modulus=104.1)
    L, EI = params.length, params.bending_stiffness[0]
    for case in range(60):
        loads = Loads(tip_force=rng.normal(size=3) * rng.uniform(0, 6) * EI / L**2,
                      tip_moment=rng.normal(size=3) * rng.uniform(0, 1) * EI / L,
                      point_forces=[(rng.uniform(0, L), rng.normal(size=3) * EI / L**2)],
                      gravity=rng.normal(size=3) * 9810.0, bend=rng.uniform(0, math.pi),
                      bend_from=rng.choice([0.0, 20.0]), section_stiffness=rng.choice([1.0, 0.5]),
                      precurvature=rng.normal(size=3) * 0.005)
        c, py = solve(params, loads, kernel="c"), solve(params, loads, kernel="numpy")
        assert (c.iterations, c.load_steps) == (py.iterations, py.load_steps), case
        assert np.abs(c.p - py.p).max() < 1e-9 * L and np.abs(c.R - py.R).max() < 1e-9, case
        assert np.abs(c.m - py.m).max() < 1e-9 * EI / L, case
        assert np.abs(c.R.transpose(0, 2, 1) @ c.R - np.eye(3)).max() < 1e-12
        near = Loads(**{**loads.__dict__, "tip_force": loads.tip_force * 1.01})
        c2, py2 = solve(params, near, guess=c, kernel="c"), solve(params, near, guess=py, kernel="numpy")
        assert c2.iterations == py2.iterations and np.abs(c2.p - py2.p).max() < 1e-9 * L, case
    # a case Newton alone cannot finish: both apply the loads in the same increments
    hard = Loads(tip_force=np.array([0.0, -4.0 * EI / L**2, 0.0]), bend=math.radians(120))
    c, py = solve(params, hard, kernel="c"), solve(params, hard, kernel="numpy")
    assert c.load_steps == py.load_steps > 1 and np.abs(c.p - py.p).max() < 1e-9 * L


def test_the_compiled_iteration_rejects_arrays_of_the_wrong_size_or_type():
    from backend_sim import _rodkernel

    M = 10
    ok = dict(h=np.full(M, 5.0), comp=np.ones((M, 2, 3)), off=np.zeros((M, 2, 3)), nst=np.zeros((3, M, 3)),
              tip_moment=np.zeros(3))
    outs = dict(R=np.tile(np.eye(3), (M + 1, 1, 1)), m=np.zeros((M + 1, 3)), frames=np.empty((M + 1, 3, 3)),
                p=np.empty((M + 1, 3)), m_nodes=np.empty((M + 1, 3)))

    def call(**change):
        a = {**ok, **outs, **change}
        return _rodkernel.newton(a["h"], a["comp"], a["off"], a["nst"], a["tip_moment"], 1.0, 1.0, 1e-6, 30,
                                 (1e-7, 0.5, 0.1, 12), a["R"], a["m"], a["frames"], a["p"], a["m_nodes"])

    assert call()[0] is True  # unloaded, straight: converged at the first shot
    with pytest.raises(ValueError, match="comp: expected 60 values of format 'd'"):
        call(comp=np.ones((M, 3)))
    with pytest.raises(ValueError, match="nst: expected 90 values of format 'd'"):
        call(nst=np.zeros((3, M, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="read-only"):  # an output it cannot write
        frozen = np.zeros((M + 1, 3))
        frozen.flags.writeable = False
        call(m_nodes=frozen)
