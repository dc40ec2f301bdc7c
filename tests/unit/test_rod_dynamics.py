"""Cosserat rod dynamics: exact discrete gradient, energy conservation and decay, first mode, statics."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from backend_sim.rod import Loads, RodParams, solve
from backend_sim.rod_dynamics import KERNELS, STANDARD_GRAVITY, NotConverged, PlanarRod, euler_bernoulli_f1, simulate, tip_angle

SOFT = RodParams(youngs_modulus=104.0)  # the force-map study's effective modulus: an 84 Hz first mode
BEND = math.radians(130.0)


def releasable(rod, start):
    return sum(rod.energy(start).values()) - sum(rod.energy(rod.equilibrium(0.0)).values())


def test_discrete_gradient_is_exact_and_its_jacobian_is_right():
    rod = PlanarRod(SOFT)
    st = rod.equilibrium(BEND)
    rng = np.random.default_rng(1)
    x0 = rod._pack(st.p, st.theta)
    x1 = x0 + rng.normal(size=x0.size) * np.r_[np.full(20, 0.5), np.full(10, 0.3)]  # a large, arbitrary step
    p1, th1 = rod._unpack(x1)
    q0 = rod._constants(x0, 0.0, 0.3)  # with damping: k_rate = τ_r/h = 0.3
    F, J = rod._force(q0, x1, True)
    undamped = rod._force(rod._constants(x0, 0.0, 0.0), x1, False)
    dV = (rod.elastic_energy(p1, th1) + rod.gravitational_energy(p1)
          - rod.elastic_energy(st.p, st.theta) - rod.gravitational_energy(st.p))
    assert undamped @ (x1 - x0) == pytest.approx(dV, rel=1e-12)
    assert F @ (x1 - x0) > dV, "the damping force dissipates"
    numeric = np.empty_like(J)
    for i in range(x1.size):
        e = np.zeros(x1.size)
        e[i] = 1e-6
        numeric[:, i] = (rod._force(q0, x1 + e, False) - rod._force(q0, x1 - e, False)) / 2e-6
    assert np.abs(J - numeric).max() < 1e-7 * np.abs(J).max()


@pytest.mark.parametrize("elements", [10, 20])
def test_the_compiled_step_takes_the_numpy_steps(elements):
    # the same Newton iterations from the same guess: the same state to rounding, over a release's
    # violent first part (large rotations per step, damped and not)
    c, py = PlanarRod(SOFT, elements, kernel="c"), PlanarRod(SOFT, elements, kernel="numpy")
    start = c.equilibrium(BEND)
    for tau in (0.0, c.retardation_for(0.01)):
        a, b = simulate(c, start, 0.01, tau), simulate(py, start, 0.01, tau)
        assert np.array_equal(a.newton_iterations, b.newton_iterations) and a.steps > 30
        assert np.abs(a.tip - b.tip).max() < 1e-9 * c.params.length
        assert np.abs(a.total - b.total).max() < 1e-9 * releasable(c, start)
        for one, other in ((a.final.v, b.final.v), (a.final.omega, b.final.omega)):
            assert np.abs(one - other).max() < 1e-7 * np.abs(other).max()
    # the drive and a tip load acting during the motion
    drive, load = (lambda t: BEND * min(1.0, t / 0.005)), (lambda t: (-0.02 * math.sin(500 * t), 0.01))
    a, b = (simulate(rod, rod.straight(), 0.01, bend=drive, tip_force=load) for rod in (c, py))
    assert np.array_equal(a.newton_iterations, b.newton_iterations) and np.abs(a.tip - b.tip).max() < 1e-9 * 50


def test_the_install_compiled_the_step_and_it_says_when_it_fails():
    assert KERNELS[0] == "c", "backend_sim._dynkernel was not built: is gcc there? then `make setup` again"
    with pytest.raises(ValueError, match="kernel 'fortran': this install has"):
        PlanarRod(SOFT, kernel="fortran")
    rod = PlanarRod(SOFT)
    start = rod.equilibrium(BEND)
    with pytest.raises(NotConverged, match="did not converge in 1 iterations"):
        rod.step(start, 5e-3, max_iter=1)  # a long step from the bend needs damped iterations
    from backend_sim import _dynkernel
    x = np.zeros(30)
    with pytest.raises(ValueError, match="v0: expected 30 values"):
        _dynkernel.step(x, np.zeros(29), 1e-3, 0.0, (10, 5.0, 1.0, 1.0, 1.0, 0.0), np.ones(10), np.zeros(20), np.ones(30),
                        np.ones(30), 1e-5, 40, np.zeros(30), np.zeros(30))
    with pytest.raises(ValueError, match="dt > 0"):
        _dynkernel.step(x, x, 0.0, 0.0, (10, 5.0, 1.0, 1.0, 1.0, 0.0), np.ones(10), np.zeros(20), np.ones(30), np.ones(30),
                        1e-5, 40, np.zeros(30), np.zeros(30))


def test_the_drive_bends_the_rod_during_the_motion_to_its_static_shape():
    rod = PlanarRod(SOFT, 20)
    f1 = rod.modes()[0][0]
    ramp = 2 / f1  # the tendons pull to 60° over two periods, then hold
    tr = simulate(rod, rod.straight(), 12 / f1, rod.retardation_for(0.2), bend=lambda t: math.radians(60) * min(1.0, t / ramp))
    mid = np.argmin(np.abs(tr.t - ramp / 2))
    assert 0.1 < math.degrees(tr.tip_angle[mid]) < 45, "half way up the ramp, the rod is half way bent"
    held = rod.equilibrium(math.radians(60))
    assert np.linalg.norm(tr.final.tip - held.tip) < 1e-3 * SOFT.length
    assert math.degrees(tip_angle(tr.final)) == pytest.approx(math.degrees(tip_angle(held)), abs=0.05)


def test_a_tip_load_during_the_motion_overshoots_then_settles_where_the_statics_say():
    rod = PlanarRod(SOFT, 20)
    f1 = rod.modes()[0][0]
    push = (-0.05, 0.0)  # N at the tip, downward, from t = 0 on
    rest = rod.equilibrium(0.0)
    tr = simulate(rod, rest, 15 / f1, rod.retardation_for(0.05), tip_force=push)  # ringing down to e^-4.7
    loaded = rod.equilibrium(0.0, tip_force=push)
    static = loaded.tip[0] - rest.tip[0]
    assert (tr.tip[:, 0] - rest.tip[0]).min() < 1.6 * static, "a suddenly applied load nearly doubles the deflection"
    assert abs(tr.final.tip[0] - loaded.tip[0]) < 0.02 * abs(static)
    ref = solve(SOFT, Loads(tip_force=np.array([0.0, *push]), gravity=np.array([0.0, -STANDARD_GRAVITY, 0.0])))
    assert np.linalg.norm(loaded.tip - ref.tip_position[1:]) < 1e-4 * SOFT.length  # the shooting solver agrees


def test_undamped_release_conserves_energy_to_1e3_of_the_releasable_energy():
    rod = PlanarRod(SOFT)
    start = rod.equilibrium(BEND)
    tr = simulate(rod, start, 0.03, 0.0)  # 2.5 first-mode periods, the violent part right after release
    assert tr.kinetic.max() > 0.9 * tr.elastic[0], "elastic energy really turned into kinetic"
    assert np.max(np.abs(tr.total - tr.total[0])) / releasable(rod, start) < 1e-3
    # and far below it: the scheme conserves to the Newton tolerance (~1e-8 here), not to O((ωh)²)
    assert np.max(np.abs(tr.total - tr.total[0])) / releasable(rod, start) < 1e-7


def test_damped_energy_never_rises_and_decays_at_the_first_mode_rate():
    rod = PlanarRod(SOFT)
    start = rod.equilibrium(BEND)
    zeta = 0.01
    tr = simulate(rod, start, 0.15, rod.retardation_for(zeta))
    rel = releasable(rod, start)
    assert np.max(np.diff(tr.total)) / rel < 1e-9, "energy rose during a step"
    e_min = tr.total[0] - rel
    fraction = (tr.total - e_min) / rel
    assert fraction[-1] < 0.3
    late = tr.t > 0.05  # the higher modes (more damped) are gone; mode 1 decays at ≈ 2ζω1
    rate = -np.polyfit(tr.t[late], np.log(fraction[late]), 1)[0]
    assert rate == pytest.approx(2 * zeta * 2 * math.pi * rod.modes()[0][0], rel=0.15)


def test_first_mode_frequency_matches_euler_bernoulli_within_the_shear_and_mesh_corrections():
    # Linearised model: −1.4 % from EB at 10 elements; converged (80 elements) −0.6 %, which is
    # Timoshenko's shear + rotary inertia for L/D = 9.6 (first order: −½ β1² (r/L)² (1 + E/αcG) ≈ −0.5 %).
    for params in (RodParams(), SOFT):
        eb = euler_bernoulli_f1(params)
        assert PlanarRod(params).modes()[0][0] / eb - 1 == pytest.approx(-0.014, abs=0.004)
        assert PlanarRod(params, elements=80).modes()[0][0] / eb - 1 == pytest.approx(-0.006, abs=0.002)
    # Time domain: a 1° release, the tip height after the (more damped) higher modes have died out;
    # ζ1 = 1 % shifts the frequency by 5e-5, the scheme's tan(ωh/2) = ωh/2 at T1/40 by −0.2 %.
    rod = PlanarRod(SOFT)
    f1 = rod.modes()[0][0]
    rest = rod.equilibrium(0.0).tip[0]
    tr = simulate(rod, rod.equilibrium(math.radians(1.0)), 10 / f1, rod.retardation_for(0.01), dt_max=1 / (40 * f1))
    late = tr.t > 3 / f1
    t, y = tr.t[late], tr.tip[late, 0] - rest
    up = t[1:][(y[:-1] < 0) & (y[1:] >= 0)]
    measured = (len(up) - 1) / (up[-1] - up[0])
    assert measured == pytest.approx(f1, rel=0.005)
    assert measured == pytest.approx(euler_bernoulli_f1(SOFT), rel=0.03)


def test_static_states_match_the_shooting_solver():
    rod = PlanarRod(SOFT)
    ref = solve(SOFT, Loads(bend=BEND, gravity=np.array([0.0, -STANDARD_GRAVITY, 0.0])))
    assert np.linalg.norm(rod.equilibrium(BEND).tip - ref.tip_position[1:]) < 0.005 * SOFT.length
    assert math.degrees(tip_angle(rod.equilibrium(BEND))) == pytest.approx(130.0, abs=0.5)


def test_released_damped_rod_settles_to_the_gravity_equilibrium_of_rod_solve():
    params = RodParams(youngs_modulus=20.0)  # softer still, so the sag (0.27 mm) is well above the ringing
    rod = PlanarRod(params)
    sag = -solve(params, Loads(gravity=np.array([0.0, -STANDARD_GRAVITY, 0.0]))).tip_position[1]
    f1 = rod.modes()[0][0]
    tr = simulate(rod, rod.equilibrium(math.radians(30.0)), 40 / f1, rod.retardation_for(0.1))
    late = tr.t > tr.t[-1] - 2 / f1
    assert np.ptp(tr.tip[late, 0]) < 0.01 * sag, "at rest"
    assert -tr.tip[late, 0].mean() == pytest.approx(sag, rel=0.02)  # 10-element mesh vs RK4 shooting


def test_a_long_simulation_logs_its_progress(monkeypatch, caplog):
    import backend_sim.rod_dynamics as dynamics

    monkeypatch.setattr(dynamics, "PROGRESS_EVERY_S", 0.0)  # every try of a step is due: a line each
    rod = PlanarRod(RodParams(youngs_modulus=104.0), 10)
    with caplog.at_level("INFO", logger="backend_sim.rod_dynamics"):
        tr = simulate(rod, rod.equilibrium(math.radians(30.0)), 0.01, progress="release")
        simulate(rod, rod.equilibrium(math.radians(30.0)), 0.01)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) >= tr.steps and all(m.startswith("release: ") and "of 0.01 s simulated" in m for m in lines)
    assert "(0 %)" in lines[0] and float(lines[-1].split()[1]) < 0.01


def test_the_energy_studys_worker_processes_log_their_progress_to_stderr(caplog, capfd):
    from backend_sim.studies import energy

    caplog.set_level("INFO")  # the workers take the parent's level
    energy.run(quick=True, progress_every=0.0)
    err = capfd.readouterr().err
    for key, duration in (("undamped", 0.03), ("damped", 0.15), ("3d-damped", 0.15)):  # by the workers, formatted
        lines = [line for line in err.splitlines() if f"energy {key}: " in line]
        assert lines and all(f" INFO backend_sim.rod_dynamics: energy {key}: " in line
                             and f"of {duration:g} s simulated" in line for line in lines), err[-2000:]
    assert "energy: undamped done" in caplog.text and "energy: damped done" in caplog.text  # the parent's lines


def test_experiment_energy_cli_writes_csv_summary_and_plots(tmp_path):
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    out = tmp_path / "energy"
    proc = subprocess.run([sys.executable, "-m", "console.cli", "experiment", "energy", "--quick", "--out", str(out)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    # it says what it is doing while it runs, one line per case as it ends
    assert "energy: 3 cases (undamped 0.03 s, damped 0.15 s, 3d-damped 0.15 s)" in proc.stderr
    assert "energy: undamped done (" in proc.stderr and "energy: 3d-damped done (" in proc.stderr
    assert "done (1/3)" in proc.stderr and "done (3/3)" in proc.stderr  # in the order they end
    rows = np.loadtxt(out / "energy-undamped.csv", delimiter=",", skiprows=1)
    assert rows.shape[1] == 10 and rows[-1, 0] > rows[0, 0]
    assert np.ptp(rows[:, 4]) < 1e-6 * rows[0, 1], "undamped total energy constant in the CSV"
    assert not rows[:, 6].any()  # planar: no x
    spatial = np.loadtxt(out / "energy-3d-damped.csv", delimiter=",", skiprows=1)
    assert spatial[0, 6] > 0.3 * 50 and np.abs(spatial[:, 7]).max() < 1.0  # bent toward +x, across gravity
    assert (np.diff(spatial[:, 4]) <= 1e-9 * spatial[0, 4]).all()  # damped: the total only falls
    summary = (out / "summary.md").read_text()
    assert "relative energy error" in summary and "Euler–Bernoulli" in summary
    from PySide6.QtGui import QImage

    for name in ("energy-undamped", "energy-damped", "energy-total", "energy-error", "energy-tip", "energy-3d-tip"):
        img = QImage(str(out / f"{name}.png"))
        assert img.width() > 500
        # non-blank: plenty of pixels differ from the white background
        dark = sum(img.pixelColor(x, y).lightness() < 200 for x in range(0, img.width(), 7)
                   for y in range(0, img.height(), 7))
        assert dark > 100, name
