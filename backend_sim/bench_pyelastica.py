"""PyElastica baseline for the rod benchmark: the time PyElastica (optional, `pip install '.[bench]'`)
needs to bring the simulator's rod under the same load to equilibrium, against our static solve; and
(`pyelastica_release`) a pre-bent rod released, its tip over the first period beside our rod dynamics'.

The rod and load are the live simulator's (resources/sim.toml [rod]) in SI units: 50 mm × Ø 5.2 mm
solid, E = 104.1 N/mm² (104.1 MPa), ν = 0.3 (G = E/2(1+ν)), 1200 kg/m³, clamped at one end, tip force
0.2 N (the force limit) along −y, gravity along −y; straight, and bent 60° by a uniform rest curvature
(our tendon drive). PyElastica's rod is dynamic, so it is released from the straight (or pre-bent)
shape with the load stepped on, damped, and integrated until its tip is within 1e-4·L of our 200-step
solution and the tip speed below 1e-4·L·ω1 (what is left of a first-mode oscillation is < 1e-4 L).

Setup, so that it is the same rod:
* PyElastica hard-codes the Timoshenko factor αc = 27/28; its shear matrix is rescaled to our 0.9.
* The clamp (OneEndFixedBC) holds node 0 and the director of element 0; curvature lives on the
  interior nodes with Voronoi domains between element centres, so the half element next to node 0
  carries no bending: clamped at node 0 the rod is effectively clamped dx/2 further out and deflects
  ~1.5/n less (3 % at 50 elements, 1.4e-3 L at the tip). We therefore clamp at the centre of element 0:
  node 0 at s = −dx/2, dx = L/(n − ½), so the bending domains cover [0, L − dx/2] and the last node is
  the tip at s = L. The remaining half element at the tip is straight, where the moment vanishes.
* n = 50 elements; dt = 0.75 of the axial wave CFL limit dx/√(E/ρ) (2.6 µs; 1.2× diverges);
  AnalyticalLinearDamper with a uniform constant γ = 2ω1 (the first bending mode critically damped,
  ω1 = 1.875²√(EI/ρAL⁴) ≈ 538 rad/s); PositionVerlet.

Agreement (settled tips): 1.7e-6 L straight; 4.5e-5 L bent 60°, where the straight half element at the
tip falls short of the pre-bend by κ·dx/2 in angle (~κ(dx/2)²/2 ≈ 3e-3 mm in position). The constitutive
conventions differ only at the order of the axial strain (~1e-4): PyElastica divides the stress by the
dilatation and the couple by its cube, ours is linear in the strains.

Numba compiles PyElastica's kernels on first use (cached on disk afterwards): a short warm-up run
is timed separately and excluded from the wall time to equilibrium.
"""

from __future__ import annotations

import math
import time
from importlib.metadata import version

import numpy as np

from backend_sim.config import RodConfig, SimConfig
from backend_sim.rod import Loads, RodParams, solve

SKIPPED = {"skipped": "pip install '.[bench]' for PyElastica"}

N_ELEMENTS = 50
CFL = 0.75  # of dx / sqrt(E/ρ)
DAMPING_OVER_OMEGA1 = 2.0  # γ / ω1: critical damping of the first bending mode
EQUILIBRIUM = 1e-4  # tip within this × L of our solution, speed below this × L·ω1
AGREEMENT = 1e-4  # settled PyElastica tip vs ours, × L
SETTLED = 1e-3  # "settled" speed: this × the equilibrium speed bound
MAX_SIM_TIME = 0.1  # s per run (equilibrium comes at ~16 ms)


def _our_case(rod: RodConfig, bend_deg: float, steps: int) -> tuple[RodParams, Loads]:
    params = RodParams(length=rod.length, diameter=rod.diameter, youngs_modulus=rod.youngs_modulus,
                       density=rod.density, shear_coefficient=rod.shear_coefficient, steps=steps)
    loads = Loads(tip_force=np.array([0.0, -rod.force_limit, 0.0]), gravity=np.array(rod.gravity, float),
                  bend=math.radians(bend_deg))
    return params, loads


def _median_s(fn, n: int = 15) -> float:
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def _ours(rod: RodConfig, bend_deg: float) -> dict:
    """Our solve of the case: the 200-step reference tip, and the live (sim.toml steps) solve timed
    cold (no guess) and warm (from the solution 0.001 N lower, the simulator's ramp increment)."""
    ref_params, loads = _our_case(rod, bend_deg, 200)
    params, _ = _our_case(rod, bend_deg, rod.steps)
    t0 = time.perf_counter()
    reference = solve(ref_params, loads)
    ref_s = time.perf_counter() - t0
    below = Loads(tip_force=loads.tip_force + np.array([0.0, 1e-3, 0.0]), gravity=loads.gravity, bend=loads.bend)
    guess = solve(params, below)
    live = solve(params, loads)
    return {"reference_tip_mm": reference.tip_position, "reference_cold_s": ref_s,
            "cold_s": _median_s(lambda: solve(params, loads)),
            "warm_s": _median_s(lambda: solve(params, loads, guess=guess)),
            "live_tip_mm": live.tip_position}


class _Si:
    """The rod in PyElastica's SI units (m, kg, s, N, Pa)."""

    def __init__(self, rod: RodConfig):
        self.L = rod.length * 1e-3
        self.r = rod.diameter / 2 * 1e-3
        self.E = rod.youngs_modulus * 1e6
        self.G = self.E / (2 * (1 + RodParams.poisson))
        self.rho = rod.density * 1e9
        self.alpha_c = rod.shear_coefficient
        self.gravity = np.array(rod.gravity, float) * 1e-3
        self.tip_force = np.array([0.0, -rod.force_limit, 0.0])
        A, I = math.pi * self.r**2, math.pi * self.r**4 / 4
        self.omega1 = 1.875**2 * math.sqrt(self.E * I / (self.rho * A * self.L**4))


def _build(ea, si: _Si, n: int, bend: float, centre_clamp: bool, released: bool = False):
    """The rod, pre-bent `bend` and clamped; loaded and damped, or `released`: its rest shape straight, free."""
    class Simulator(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
        pass

    dx = si.L / (n - 0.5) if centre_clamp else si.L / n
    dt = CFL * dx / math.sqrt(si.E / si.rho)
    rest_kappa = np.zeros((3, n - 1))
    if not released:  # uniform curvature about d1 = x bending the tip toward +y: our u* = (-β/L, 0, 0)
        rest_kappa[0] = -bend / si.L
    start = np.array([0.0, 0.0, -dx / 2 if centre_clamp else 0.0])
    rod = ea.CosseratRod.straight_rod(n, start, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), n * dx, si.r,
                                      si.rho, youngs_modulus=si.E, shear_modulus=si.G, rest_kappa=rest_kappa)
    if bend:  # start from the rest shape: the kinematics of the pre-bent rod (element directors turned about x)
        _bend_in_place(rod, start, dx, bend / si.L)
    rod.shear_matrix[0, 0, :] *= si.alpha_c / (27.0 / 28.0)  # PyElastica's αc = 27/28 → ours
    rod.shear_matrix[1, 1, :] *= si.alpha_c / (27.0 / 28.0)
    sim = Simulator()
    sim.append(rod)
    sim.constrain(rod).using(ea.OneEndFixedBC, constrained_position_idx=(0,), constrained_director_idx=(0,))
    if not released:
        sim.add_forcing_to(rod).using(ea.EndpointForces, np.zeros(3), si.tip_force, ramp_up_time=dt)
        sim.add_forcing_to(rod).using(ea.GravityForces, acc_gravity=si.gravity)
        sim.dampen(rod).using(ea.AnalyticalLinearDamper, uniform_damping_constant=DAMPING_OVER_OMEGA1 * si.omega1,
                              time_step=dt)
    sim.finalize()
    return sim, rod, dt


def _bend_in_place(rod, start: np.ndarray, dx: float, kappa: float) -> None:
    """Nodes and element directors of a circular arc of curvature kappa in the y–z plane, element 0 along z."""
    n = rod.n_elems
    # element k is turned by θ_k = kappa·k·dx about x (element 0 straight: the clamp holds it)
    theta = kappa * dx * np.arange(n)
    pos = np.zeros((3, n + 1))
    pos[:, 0] = start
    for k in range(n):
        pos[:, k + 1] = pos[:, k] + dx * np.array([0.0, math.sin(theta[k]), math.cos(theta[k])])
    rod.position_collection[:] = pos
    for k in range(n):
        c, s = math.cos(theta[k]), math.sin(theta[k])
        d3 = np.array([0.0, s, c])
        d1 = np.array([1.0, 0.0, 0.0])
        rod.director_collection[:, :, k] = np.stack([d1, np.cross(d3, d1), d3])


def _run(ea, si: _Si, reference_mm: np.ndarray | None, bend: float, centre_clamp: bool = True) -> dict:
    """Integrate from release until equilibrium (if a reference is given) and then until settled."""
    t0 = time.perf_counter()
    sim, rod, dt = _build(ea, si, N_ELEMENTS, bend, centre_clamp)
    setup_s = time.perf_counter() - t0
    stepper = ea.PositionVerlet()
    L_mm = si.L * 1e3
    tol_mm, speed_tol = EQUILIBRIUM * L_mm, EQUILIBRIUM * L_mm * si.omega1  # mm, mm/s
    t, steps, reached = 0.0, 0, None
    while t < MAX_SIM_TIME:
        for _ in range(10):
            t = stepper.step(sim, t, dt)
        steps += 10
        tip = rod.position_collection[:, -1] * 1e3
        speed = float(np.linalg.norm(rod.velocity_collection[:, -1])) * 1e3
        if reached is None and reference_mm is not None:
            diff = float(np.linalg.norm(tip - reference_mm))
            if diff < tol_mm and speed < speed_tol:
                reached = {"wall_s": time.perf_counter() - t0, "simulated_s": float(t), "steps": steps,
                           "tip_difference_mm": diff}
        if speed < SETTLED * speed_tol and (reached is not None or reference_mm is None):
            break
    return {"dt_s": dt, "setup_s": setup_s, "reached": reached, "settled_tip_mm": tip.copy(),
            "settled_simulated_s": float(t), "settled_steps": steps, "settled_wall_s": time.perf_counter() - t0}


def _case(ea, si: _Si, rod: RodConfig, bend_deg: float) -> dict:
    ours = _ours(rod, bend_deg)
    run = _run(ea, si, ours["reference_tip_mm"], math.radians(bend_deg))
    L = rod.length
    settled_diff = float(np.linalg.norm(run["settled_tip_mm"] - ours["reference_tip_mm"]))
    reached = run["reached"]
    out = {
        "equilibrium": f"tip within {EQUILIBRIUM:g}·L of rod.solve (200 steps) and tip speed < {EQUILIBRIUM:g}·L·ω1",
        "reached": reached is not None,
        "setup_s": round(run["setup_s"], 3),  # building and finalizing the system, included in wall_s
    }
    if reached:
        out.update({"wall_s": round(reached["wall_s"], 3), "simulated_ms": round(reached["simulated_s"] * 1e3, 2),
                    "steps": reached["steps"], "tip_difference_mm": float(f"{reached['tip_difference_mm']:.3g}"),
                    "tip_difference_over_L": float(f"{reached['tip_difference_mm'] / L:.2e}")})
    out.update({
        "settled": {"simulated_ms": round(run["settled_simulated_s"] * 1e3, 2), "steps": run["settled_steps"],
                    "wall_s": round(run["settled_wall_s"], 3),
                    "tip_mm": [round(float(v), 5) for v in run["settled_tip_mm"]],
                    "tip_difference_mm": float(f"{settled_diff:.3g}"),
                    "tip_difference_over_L": float(f"{settled_diff / L:.2e}")},
        "ours": {"tip_mm": [round(float(v), 5) for v in ours["reference_tip_mm"]],
                 "steps": rod.steps, "cold_ms": round(ours["cold_s"] * 1e3, 3), "warm_ms": round(ours["warm_s"] * 1e3, 3),
                 "reference_200_steps_cold_ms": round(ours["reference_cold_s"] * 1e3, 3),
                 "live_vs_reference_tip_over_L": float(
                     f"{np.linalg.norm(ours['live_tip_mm'] - ours['reference_tip_mm']) / L:.2e}")},
        "agrees": bool(reached) and settled_diff <= AGREEMENT * L,
        "agreement_tolerance_over_L": AGREEMENT,
    })
    if reached:
        out["ratio_pyelastica_wall_over_our_cold_solve"] = round(reached["wall_s"] / ours["cold_s"], 1)
        out["ratio_pyelastica_wall_over_our_warm_solve"] = round(reached["wall_s"] / ours["warm_s"], 1)
    return out


def pyelastica_equilibrium() -> dict:
    try:
        import elastica as ea
    except ImportError:
        return dict(SKIPPED)
    rod = SimConfig.load().rod
    si = _Si(rod)
    t0 = time.perf_counter()
    sim, _, dt = _build(ea, si, N_ELEMENTS, math.radians(60.0), True)  # warm-up: numba compile / cache load
    stepper = ea.PositionVerlet()
    t = 0.0
    for _ in range(20):
        t = stepper.step(sim, t, dt)
    jit_s = time.perf_counter() - t0
    out = {
        "version": version("pyelastica"),
        "setup": {"n_elements": N_ELEMENTS, "dt_s": float(f"{dt:.4g}"), "dt_over_cfl": CFL,
                  "damper": "AnalyticalLinearDamper, uniform", "damping_constant_per_s": round(DAMPING_OVER_OMEGA1 * si.omega1, 1),
                  "omega1_rad_s": round(si.omega1, 1), "stepper": "PositionVerlet",
                  "clamp": "OneEndFixedBC at the centre of element 0 (node 0 at s = -dx/2)",
                  "shear_coefficient": rod.shear_coefficient,
                  "load": f"tip {rod.force_limit} N and gravity {rod.gravity[1] * 1e-3} m/s² along y, stepped on at t = 0"},
        "jit_warmup_s": round(jit_s, 3),
        "straight": _case(ea, si, rod, 0.0),
        "bend_60deg": _case(ea, si, rod, 60.0),
    }
    # The same straight run clamped at node 0 (PyElastica's usual setup), to show why the clamp moved
    naive = _run(ea, si, None, 0.0, centre_clamp=False)
    ref = np.array(out["straight"]["ours"]["tip_mm"])
    out["straight_clamped_at_node0_tip_difference_over_L"] = float(
        f"{np.linalg.norm(naive['settled_tip_mm'] - ref) / rod.length:.2e}")
    out["agrees"] = out["straight"]["agrees"] and out["bend_60deg"]["agrees"]
    out["agreement_tolerance_over_L"] = AGREEMENT
    out["ratio_pyelastica_wall_over_our_cold_solve"] = out["straight"].get("ratio_pyelastica_wall_over_our_cold_solve")
    return out


RELEASE_BEND_DEG = 30.0  # the dynamic cross-check's pre-bend
RELEASE_ELEMENTS = (10, 40)  # our planar rod: a coarse mesh, and the energy study's
RELEASE_STEPS_PER_PERIOD = 500  # our step cap; at 200 the higher modes the release rings add ~0.5 % of L
RELEASE_ELEMENTS_3D = (10, 40)  # our 3-D rod: a coarse mesh, and the energy study's


def _released_tip(ea, si: _Si, bend: float) -> tuple[np.ndarray, np.ndarray, float]:
    """PyElastica's rod released from the pre-bent arc (rest shape straight), undamped, no loads: the
    tip (y, z) in mm over one first-mode period, at its sample times, and the wall time."""
    sim, rod, dt = _build(ea, si, N_ELEMENTS, bend, centre_clamp=True, released=True)  # clamped as for the statics
    stepper, period = ea.PositionVerlet(), 2 * math.pi / si.omega1
    t, times, tips = 0.0, [0.0], [rod.position_collection[1:, -1] * 1e3]
    t0 = time.perf_counter()
    while t < period:
        for _ in range(5):
            t = stepper.step(sim, t, dt)
        times.append(t)
        tips.append(rod.position_collection[1:, -1] * 1e3)
    return np.array(times), np.array(tips), time.perf_counter() - t0


def pyelastica_release() -> dict:
    """The dynamic cross-check: a pre-bent rod released (rest shape straight, no gravity, undamped), its tip
    over the first period in PyElastica (50 elements) and in our planar rod (backend_sim.rod_dynamics) at
    RELEASE_ELEMENTS and our 3-D rod (backend_sim.rod_dynamics_3d) at RELEASE_ELEMENTS_3D, steps capped at 1/RELEASE_STEPS_PER_PERIOD of our first period; the largest distance between the two tips
    at PyElastica's sample times, over L."""
    try:
        import elastica as ea
    except ImportError:
        return dict(SKIPPED)
    from backend_sim.rod_dynamics import PlanarRod, simulate
    from backend_sim.rod_dynamics_3d import SpatialRod, bend_toward

    rod = SimConfig.load().rod
    si, bend = _Si(rod), math.radians(RELEASE_BEND_DEG)
    _released_tip(ea, si, bend)  # warm-up: numba compile / cache load
    times, theirs, their_wall = _released_tip(ea, si, bend)
    params, _ = _our_case(rod, 0.0, rod.steps)
    out = {"bend_deg": RELEASE_BEND_DEG, "period_ms": round(times[-1] * 1e3, 2), "pyelastica_elements": N_ELEMENTS,
           "pyelastica_wall_s": round(their_wall, 3), "tip_swing_mm": round(float(np.ptp(theirs[:, 0])), 2)}
    for n in RELEASE_ELEMENTS:
        ours = PlanarRod(params, n, gravity=0.0)
        t0 = time.perf_counter()
        tr = simulate(ours, ours.equilibrium(bend), float(times[-1]), 0.0,
                      dt_max=1.0 / (RELEASE_STEPS_PER_PERIOD * ours.modes()[0][0]))
        wall = time.perf_counter() - t0
        gap = np.hypot(*(theirs - np.column_stack([np.interp(times, tr.t, tr.tip[:, k]) for k in (0, 1)])).T)
        out[f"ours_{n}_elements"] = {"max_tip_gap_over_L": float(f"{gap.max() / rod.length:.3g}"),
                                     "wall_s": round(wall, 3), "steps": tr.steps}
    for n in RELEASE_ELEMENTS_3D:  # the 3-D rod, bent in the same plane: it must stay there and move alike
        ours = SpatialRod(params, n, gravity=(0.0, 0.0, 0.0))
        t0 = time.perf_counter()
        tr = simulate(ours, ours.equilibrium(bend_toward(bend)), float(times[-1]), 0.0,
                      dt_max=1.0 / (RELEASE_STEPS_PER_PERIOD * ours.first_mode_hz()))
        wall = time.perf_counter() - t0
        gap = np.hypot(*(theirs - np.column_stack([np.interp(times, tr.t, tr.tip[:, k]) for k in (1, 2)])).T)
        out[f"ours_3d_{n}_elements"] = {"max_tip_gap_over_L": float(f"{gap.max() / rod.length:.3g}"),
                                        "out_of_plane_over_L": float(f"{np.abs(tr.tip[:, 0]).max() / rod.length:.2g}"),
                                        "wall_s": round(wall, 3), "steps": tr.steps}
    return out


if __name__ == "__main__":
    import json

    print(json.dumps({"equilibrium": pyelastica_equilibrium(), "release": pyelastica_release()}, indent=2))
