"""The 3-D dynamic rod: its statics against the static solver, its motion against the planar rod where the
motion stays in a plane, energy and frames kept exactly, and the drive and a load acting out of the plane."""

import math

import numpy as np
import pytest

from backend_sim import rod
from backend_sim.rod_dynamics import KERNELS, NotConverged, PlanarRod, simulate
from backend_sim.rod_dynamics_3d import SpatialRod, bend_toward

L = rod.RodParams().length
GRAVITY = np.array([0.0, -9810.0, 0.0])
ACROSS = math.pi / 2  # the drive bending toward +x, across gravity (−y): a scope rolled by 90°
SOFT = rod.RodParams(youngs_modulus=104.0)  # the energy study's modulus (docs/experiments.md): loads of 0.1 N bend it
DOWN_AND_BACK = np.array([0.0, -0.5, -0.3])  # N at the tip: down, out of the drive's plane, and along the axis


def test_the_statics_meet_the_static_solver_at_second_order_in_the_mesh():
    # Bent across gravity and pushed at the tip down and back: nothing lies in one plane.
    bend = bend_toward(math.radians(60), ACROSS)
    ref = rod.solve(rod.RodParams(youngs_modulus=SOFT.youngs_modulus, steps=200),
                    rod.Loads(gravity=GRAVITY, tip_force=DOWN_AND_BACK, precurvature=bend / L))
    errors = [np.abs(SpatialRod(SOFT, elements=n).equilibrium(bend, DOWN_AND_BACK).tip - ref.tip_position).max() / L
              for n in (8, 16)]
    assert ref.tip_position[0] > 0.4 * L and ref.tip_position[1] < -0.1 * L  # out of every plane
    assert errors[1] < 1e-3 and 3.0 < errors[0] / errors[1] < 5.0, errors  # O(h²)


def test_the_first_mode_is_the_planar_rods():
    for n in (10, 20):
        assert SpatialRod(elements=n).first_mode_hz() == pytest.approx(PlanarRod(elements=n).first_mode_hz(), rel=1e-9)


def test_in_the_bending_plane_it_moves_as_the_planar_rod():
    # The seed's experiment: the drive bends the section up (+y), against gravity, and lets go. The two
    # discretizations differ (their curvatures by (Δθ)²/6 a joint, frames against angles) and meet as the
    # mesh is refined.
    gaps = []
    for n in (10, 20):
        flat, spatial = PlanarRod(elements=n), SpatialRod(elements=n)
        period = 1 / flat.first_mode_hz()
        a = simulate(flat, flat.equilibrium(math.radians(60)), period)
        b = simulate(spatial, spatial.equilibrium(bend_toward(math.radians(60))), period)
        tip_b = np.column_stack([np.interp(a.t, b.t, b.tip[:, k]) for k in range(3)])
        assert np.abs(tip_b[:, 0]).max() < 1e-9 * L  # it stays in the plane
        assert np.ptp(a.tip[:, 0]) > 0.5 * L  # a full swing
        gaps.append(np.abs(tip_b[:, 1:] - a.tip).max() / L)
    assert gaps[1] < 0.005 and gaps[1] < gaps[0] / 2.5, gaps


def test_energy_is_kept_exactly_and_the_frames_stay_orthonormal():
    r = SpatialRod(SOFT, elements=8)
    start = r.equilibrium(bend_toward(math.radians(60), ACROSS), DOWN_AND_BACK)  # drive and load let go: a swing in 3-D
    free = simulate(r, start, 0.5 / r.first_mode_hz())
    assert (np.ptp(free.tip, axis=0) > 0.1 * L).all()
    assert np.abs(free.total - free.total[0]).max() < 1e-8 * np.abs(free.elastic).max()
    assert r.constraint_error(free.final) < 1e-10
    damped = simulate(r, start, 0.5 / r.first_mode_hz(), retardation=r.retardation_for(0.05))
    assert (np.diff(damped.total) <= 1e-9 * np.abs(damped.elastic).max()).all()  # damping only takes energy
    assert damped.total[-1] < free.total[-1] - 0.05 * (free.total[0] - free.total.min())


def test_a_drive_across_gravity_and_a_tip_load_during_the_motion_end_in_their_static_shape():
    r = SpatialRod(SOFT, elements=8)
    period = 1 / r.first_mode_hz()
    beta = math.radians(60)

    def drive(t):  # the tendons pulled over two periods toward +x, then held
        return bend_toward(beta * min(t / (2 * period), 1.0), ACROSS)

    def load(t):  # a push down and back from the third period on
        return DOWN_AND_BACK if t > 3 * period else np.zeros(3)

    tr = simulate(r, r.equilibrium(), 10 * period, retardation=r.retardation_for(0.3), bend=drive, tip_force=load)
    half_way = np.interp(period, tr.t, tr.tip[:, 0])
    assert 0.1 * L < half_way < 0.4 * L  # bending as the tendons are pulled
    before_load = np.interp(3 * period, tr.t, tr.tip[:, 1])
    settled = r.equilibrium(bend_toward(beta, ACROSS), DOWN_AND_BACK)
    assert np.abs(tr.final.tip - settled.tip).max() < 1e-3 * L, (tr.final.tip, settled.tip)
    assert settled.tip[0] > 0.4 * L and settled.tip[1] < before_load - 0.1 * L  # across gravity, then pushed down


def test_bad_loads_are_refused_naming_them():
    r = SpatialRod(elements=4)
    with pytest.raises(ValueError, match="bend: a rotation vector of 3 finite values"):
        r.equilibrium(bend=0.5)
    with pytest.raises(ValueError, match="tip_force: 3 finite values"):
        r.equilibrium(tip_force=(0.0, 1.0))
    with pytest.raises(ValueError, match="bend"):
        r.step(r.straight(), 1e-5, bend=(0.0, math.nan, 0.0))


@pytest.mark.parametrize("elements", [4, 10])
def test_the_compiled_step_takes_the_numpy_steps(elements):
    # The same Newton iterations from the same guess, the constraints eliminated in C where numpy solves the
    # whole system: the same motion to rounding, released out of every plane, damped and not, then driven
    # across gravity under a tip load that changes during the motion.
    assert KERNELS[0] == "c", "backend_sim._dynkernel was not built: is gcc there? then `make setup` again"
    c, py = SpatialRod(SOFT, elements, kernel="c"), SpatialRod(SOFT, elements, kernel="numpy")
    start = py.equilibrium(bend_toward(math.radians(60), ACROSS), DOWN_AND_BACK)
    span = 0.5 / c.first_mode_hz()
    for tau in (0.0, c.retardation_for(0.01)):
        a, b = simulate(c, start, span, tau), simulate(py, start, span, tau)
        assert np.array_equal(a.newton_iterations, b.newton_iterations) and a.steps > 20
        assert np.abs(a.tip - b.tip).max() < 1e-9 * L
        assert np.abs(a.total - b.total).max() < 1e-9 * np.abs(a.elastic).max()
        assert np.abs(a.final.Ddot - b.final.Ddot).max() < 1e-7 * np.abs(b.final.Ddot).max()
        assert np.abs(a.final.lam - b.final.lam).max() < 1e-7 * np.abs(b.final.lam).max()

    def drive(t):
        return bend_toward(math.radians(60) * min(1.0, t / span), ACROSS)

    def load(t):
        return np.array([0.05 * math.sin(2 * math.pi * t / span), -0.05, 0.0])

    a, b = (simulate(r, r.straight(), span, bend=drive, tip_force=load) for r in (c, py))
    assert np.array_equal(a.newton_iterations, b.newton_iterations) and np.abs(a.tip - b.tip).max() < 1e-9 * L
    assert np.ptp(a.tip[:, 0]) > 0.1 * L  # it was driven across


def test_the_compiled_step_refuses_bad_arrays_and_says_when_it_fails():
    r = SpatialRod(SOFT, elements=4)
    with pytest.raises(NotConverged, match="did not converge in 1 iterations"):
        r.step(r.equilibrium(bend_toward(math.radians(60))), 5e-3, max_iter=1)  # a long step from the bend
    from backend_sim import _dynkernel
    q = r.pack(r.straight())
    args = [q, np.zeros(r.n_q), np.zeros(36), np.zeros(24), 1e-4, 0.0, r._constants, r.joint_length, r._mass,
            r._loads((0, 0, 0)), np.zeros(3), (L, 1.0), (1e-5, 0.1), 40, np.empty(r.n_q), np.empty(r.n_q)]
    with pytest.raises(ValueError, match="lam: expected 24 values"):
        _dynkernel.step_spatial(*args[:3], np.zeros(23), *args[4:])
    with pytest.raises(ValueError, match="a0: expected 36 values"):
        _dynkernel.step_spatial(*args[:2], np.zeros(35), *args[3:])
    with pytest.raises(ValueError, match="dt > 0"):
        _dynkernel.step_spatial(*args[:4], 0.0, *args[5:])
    with pytest.raises(ValueError, match="eps: expected 24 values"):
        _dynkernel.strains_spatial(q, r._constants, r.joint_length, np.empty(23))
    eps = np.empty(24)
    _dynkernel.strains_spatial(q, r._constants, r.joint_length, eps)
    assert np.abs(eps).max() < 1e-15  # straight: unstrained
    bent = r.equilibrium(bend_toward(math.radians(60), ACROSS), DOWN_AND_BACK)
    _dynkernel.strains_spatial(r.pack(bent), r._constants, r.joint_length, eps)
    assert np.abs(eps - r.strains(r.pack(bent))[:24]).max() < 1e-14 and np.abs(eps).max() > 1e-3
