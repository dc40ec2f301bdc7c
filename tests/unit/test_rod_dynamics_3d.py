"""The 3-D dynamic rod: its statics against the static solver, its motion against the planar rod where the
motion stays in a plane, energy and frames kept exactly, and the drive and a load acting out of the plane."""

import math

import numpy as np
import pytest

from backend_sim import rod
from backend_sim.rod_dynamics import PlanarRod, simulate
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
