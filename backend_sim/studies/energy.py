"""Energy balance (seed: bend to 130° by the drive, release, 10 s under gravity, with and without damping).

Setup: the 50 mm, Ø 5.2 mm bending section (RodParams), clamped with its axis horizontal (+z), the tendon
drive bending it upward (+y) against gravity (−y), so the motion stays in the plane of bend and gravity.
The initial state is the static equilibrium under drive (κ0 = 130°/L) and gravity; at t = 0 the drive is
released (κ0 → 0) and the rod moves freely (backend_sim.rod_dynamics: planar Cosserat rod with shear and
stretch, energy-conserving discrete-gradient steps, Kelvin–Voigt damping).

Energy datum: the gravitational energy is measured from the clamp height, and every ratio is taken against
the *releasable* energy E(0) − E_min, where E_min is the energy of the rod at rest under gravity alone (the
state the damped rod settles to). That ratio does not depend on the datum.

Two moduli. The seed's E = 19 GPa makes the first bending mode ring at 1.14 kHz, so 10 s is 11 400 periods
of a rod whose 33 J of elastic energy (1.3 g of rod) moves it at ~200 m/s; the release also rings the higher
and the shear modes, which the steps must follow: ~2 min of the compiled step for the undamped 10 s (20 min
of the numpy one). The 10 s runs use the effective modulus the force-map study identifies (E_eff ≈ 104 N/mm²,
first mode 85 Hz, 850 periods), and the seed's modulus is run over the first 50 ms (58 periods). Without gravity
the motion is the same at both moduli on a clock scaled by √E; gravity holds 1e-5 (19 GPa) or 2e-3
(E_eff) of the energy.

Damping: Kelvin–Voigt on all strains with a retardation time giving the first bending mode a damping
ratio ζ1 = 0.2 % (stiffness-proportional: the higher modes get more, ζk = ζ1 ωk/ω1).

Beside the seed's planar setup, one case runs the 3-D rod (backend_sim.rod_dynamics_3d) with the drive bending
it across gravity (SPATIAL_ROLL), damped, for the same 10 s.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np

from backend_sim.rod import Loads, RodParams, solve
from backend_sim.rod_dynamics import (KERNELS, STANDARD_GRAVITY, STEPS_PER_PERIOD, PlanarRod, euler_bernoulli_f1, simulate,
                                      tip_angle)
from backend_sim.rod_dynamics_3d import SpatialRod, bend_toward
from console.logs import stderr_only
from console.report import Figure, Result, Series, Table

log = logging.getLogger(__name__)

SEED_MODULUS = 19e3  # N/mm²
EFFECTIVE_MODULUS = 104.0  # N/mm², the force-map study's identification (`experiment force-map`)
BEND = math.radians(130.0)
DAMPING_RATIO = 0.002  # first bending mode
SPATIAL_SPAN_S = 0.02  # the numpy 3-D step's share of the benchmark: its first 20 ms (~90 steps)
SPATIAL_ROLL = math.pi / 2  # the 3-D case: the drive bends the section across gravity (a scope rolled by 90°)
SPATIAL_ELEMENTS = (20, 40)  # the 3-D meshes timed: first mode 0.41 % and 0.25 % from Timoshenko's with the step's shift
ELEMENTS = 40  # the first mode within 0.05 % of the converged rod's (Timoshenko's beam), 0.25 % with the step's shift
CONVERGED_ELEMENTS = 160  # the mesh the first mode is measured against
MAX_ROWS = 20000  # CSV and plot decimation


@dataclass(frozen=True)
class Case:
    key: str  # file stem part
    label: str
    modulus: float  # N/mm²
    damping_ratio: float
    duration: float  # s
    spatial: bool = False  # the 3-D rod, its drive bending it across gravity (SPATIAL_ROLL)


def run_case(case: Case, progress_every: float | None = None) -> dict:
    """Static bend, release, free motion; the trajectory and its figures of merit."""
    params = RodParams(youngs_modulus=case.modulus)
    if case.spatial:
        rod = SpatialRod(params, ELEMENTS)
        bent, rest = rod.equilibrium(bend_toward(BEND, SPATIAL_ROLL)), rod.equilibrium()
    else:
        rod = PlanarRod(params, ELEMENTS)
        bent, rest = rod.equilibrium(BEND), rod.equilibrium(0.0)
    f1 = rod.first_mode_hz()
    e_min = sum(rod.energy(rest).values())
    tr = simulate(rod, bent, case.duration, rod.retardation_for(case.damping_ratio), progress=f"energy {case.key}",
                  progress_every=progress_every)
    releasable = tr.total[0] - e_min
    out = {"case": case, "trajectory": tr, "e_min": e_min, "releasable": releasable, "f1_model": f1,
           "f1_euler_bernoulli": euler_bernoulli_f1(params), "bent": bent.p, "rest": rest.p}
    fraction = (tr.total - e_min) / releasable
    out["fraction"] = fraction
    out["drift"] = float(np.max(np.abs(tr.total - tr.total[0])) / releasable)
    out["max_rise"] = float(np.max(np.diff(tr.total)) / releasable)  # > 0 would mean the damped energy grew
    # Static check against the shooting solver (same parameters, drive + gravity)
    gravity = np.array([0.0, -STANDARD_GRAVITY, 0.0])
    if case.spatial:
        ref = solve(params, Loads(precurvature=bend_toward(BEND, SPATIAL_ROLL) / params.length, gravity=gravity))
        out["bent_tip_vs_rod_solve_mm"] = float(np.linalg.norm(bent.tip - ref.tip_position))
        swing = tr.tip[:, 0] - rest.tip[0]  # across: the tip's x
    else:
        ref = solve(params, Loads(bend=BEND, gravity=gravity))
        out["bent_tip_vs_rod_solve_mm"] = float(np.linalg.norm(bent.tip - ref.tip_position[1:]))
        swing = tr.tip_angle - tip_angle(rest)
    if case.damping_ratio > 0:
        out.update(_decay(tr, fraction, f1, case.damping_ratio, swing))
    return out


def _decay(tr, fraction: np.ndarray, f1: float, zeta: float, swing: np.ndarray) -> dict:
    """Fitted energy decay rate, and log decrement / frequency from the tip's late small oscillations (`swing`:
    the tip's signed excursion from rest)."""
    fit = (tr.t > 5 / f1) & (fraction > 1e-7)  # after five periods the more damped higher modes are gone
    slope, intercept = np.polyfit(tr.t[fit], np.log(fraction[fit]), 1)
    # Small-amplitude window: from where the releasable energy is below 1e-3 (amplitude ~3 %).
    start = int(np.argmax(fraction < 1e-3))
    late = slice(start, None) if start > 0 else slice(len(tr.t) // 2, None)
    t, angle = tr.t[late], swing[late]
    crossings = t[1:][(angle[:-1] < 0) & (angle[1:] >= 0)]
    f_measured = (len(crossings) - 1) / (crossings[-1] - crossings[0]) if len(crossings) > 2 else float("nan")
    peaks = [np.max(angle[(t >= a) & (t < b)]) for a, b in zip(crossings[:-1], crossings[1:])]
    peaks = np.array([p for p in peaks if p > 0])
    # δ = ln(A_k / A_{k+1}), fitted over all the cycles: single ratios are noisy, the peaks being
    # sampled at the steps (20 per period)
    decrement = float(-np.polyfit(np.arange(len(peaks)), np.log(peaks), 1)[0]) if len(peaks) > 2 else float("nan")
    return {"decay_rate": float(-slope), "decay_amplitude": float(np.exp(intercept)),
            "decay_rate_linear": 2 * zeta * 2 * math.pi * f1, "log_decrement": decrement,
            "zeta_from_decrement": decrement / math.hypot(2 * math.pi, decrement),
            "f1_measured": float(f_measured),
            "fraction_at": {s: float(np.interp(s, tr.t, fraction)) for s in (0.01, 0.1, 1.0, 5.0, 10.0)
                            if s <= tr.t[-1]}}


def cases(quick: bool) -> list[Case]:
    spatial = f"3-D, E_eff, damped ζ1 = {DAMPING_RATIO:g}, bent across gravity"
    if quick:
        return [Case("undamped", "E_eff, undamped", EFFECTIVE_MODULUS, 0.0, 0.03),
                Case("damped", f"E_eff, damped ζ1 = {DAMPING_RATIO:g}", EFFECTIVE_MODULUS, DAMPING_RATIO, 0.15),
                Case("3d-damped", spatial, EFFECTIVE_MODULUS, DAMPING_RATIO, 0.15, spatial=True)]
    return [Case("undamped", "E_eff, undamped", EFFECTIVE_MODULUS, 0.0, 10.0),
            Case("damped", f"E_eff, damped ζ1 = {DAMPING_RATIO:g}", EFFECTIVE_MODULUS, DAMPING_RATIO, 10.0),
            Case("3d-damped", spatial, EFFECTIVE_MODULUS, DAMPING_RATIO, 10.0, spatial=True),
            Case("19GPa-undamped", "19 GPa, undamped", SEED_MODULUS, 0.0, 0.05),
            Case("19GPa-damped", f"19 GPa, damped ζ1 = {DAMPING_RATIO:g}", SEED_MODULUS, DAMPING_RATIO, 0.05)]


def _thin(n: int, limit: int = MAX_ROWS) -> np.ndarray:
    return np.arange(0, n, max(1, math.ceil(n / limit)))


def run(quick: bool = False, progress_every: float | None = None) -> Result:
    """The study; the cases run in two worker processes (the undamped 10 s is the long pole, the other
    three share the second core), each logging its progress every `progress_every` s (default 5) to stderr."""
    wall = time.perf_counter()
    todo = cases(quick)
    log.info("energy: %d cases (%s)", len(todo), ", ".join(f"{c.key} {c.duration:g} s" for c in todo))
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("spawn"), initializer=stderr_only,
                             initargs=(logging.getLogger().level,)) as pool:
        running = [pool.submit(run_case, c, progress_every) for c in todo]
        for i, done in enumerate(as_completed(running)):
            _logged(done.result(), i, len(todo), wall)
        results = [r.result() for r in running]
    wall = time.perf_counter() - wall
    by_key = {r["case"].key: r for r in results}
    und, dam = by_key["undamped"], by_key["damped"]

    tables = []
    for r in results:
        tr, idx = r["trajectory"], _thin(len(r["trajectory"].t))
        tip = tr.tip if r["case"].spatial else np.column_stack([np.zeros(len(tr.t)), tr.tip])  # x, y, z
        rows = np.column_stack([tr.t, tr.elastic, tr.kinetic, tr.gravitational, tr.total, r["fraction"],
                                tip, np.degrees(tr.tip_angle)])[idx]
        tables.append(Table(f"energy-{r['case'].key}",
                            ["t_s", "elastic_mJ", "kinetic_mJ", "gravitational_mJ", "total_mJ",
                             "releasable_fraction", "tip_x_mm", "tip_y_mm", "tip_z_mm", "tip_angle_deg"], rows))
    tables.append(Table("energy-cases", ["case", "modulus_N_per_mm2", "damping_ratio", "duration_s", "steps",
                                         "dt_min_s", "dt_max_s", "newton_per_step", "wall_s", "releasable_mJ",
                                         "relative_energy_error", "f1_model_Hz", "f1_euler_bernoulli_Hz"],
                        [[r["case"].label, r["case"].modulus, r["case"].damping_ratio, r["case"].duration,
                          r["trajectory"].steps, float(np.min(np.diff(r["trajectory"].t))),
                          float(np.max(np.diff(r["trajectory"].t))),
                          float(r["trajectory"].newton_iterations.mean()), r["trajectory"].wall_time,
                          r["releasable"], r["drift"] if r["case"].damping_ratio == 0 else "",
                          r["f1_model"], r["f1_euler_bernoulli"]] for r in results]))

    figures = _figures(results, und, dam, by_key.get("3d-damped"))
    numbers = _numbers(results, und, dam, wall)
    return Result("energy", _summary(results, und, dam, numbers, quick), tables, figures, numbers)


def _logged(result: dict, i: int, n: int, since: float) -> dict:
    tr = result["trajectory"]
    log.info("energy: %s done (%d/%d): %d steps in %.1f s, %.0f s since the start", result["case"].key, i + 1, n,
             tr.steps, tr.wall_time, time.perf_counter() - since)
    return result


def _window(r: dict, t_end: float, limit: int = MAX_ROWS) -> np.ndarray:
    tr = r["trajectory"]
    n = int(np.searchsorted(tr.t, t_end, side="right"))
    return _thin(n, limit)


def _figures(results, und, dam, spatial) -> list[Figure]:
    tu, td = und["trajectory"], dam["trajectory"]
    periods = 3.0 / und["f1_model"]  # the first three first-mode periods
    iu = _window(und, periods)
    id_ = _window(dam, min(td.t[-1], 2.0))
    figs = [
        Figure("energy-undamped", f"Undamped, E = {und['case'].modulus:g} N/mm²: release at 130°, first 3 periods "
               "(the jitter: higher modes rung by the release)", "time (ms)", "energy (mJ)",
               [Series("elastic", tu.t[iu] * 1e3, tu.elastic[iu]), Series("kinetic", tu.t[iu] * 1e3, tu.kinetic[iu]),
                Series("gravitational (datum: clamp height)", tu.t[iu] * 1e3, tu.gravitational[iu]),
                Series("total", tu.t[iu] * 1e3, tu.total[iu], color="k", width=3)], y_si_prefix=False),
        Figure("energy-damped", f"Damped (ζ1 = {DAMPING_RATIO:g}), E = {dam['case'].modulus:g} N/mm²: "
               "elastic ⇄ kinetic while the total decays (first 2 s)", "time (s)", "energy (mJ)",
               [Series("elastic", td.t[id_], td.elastic[id_], width=1),
                Series("kinetic", td.t[id_], td.kinetic[id_], width=1),
                Series("gravitational", td.t[id_], td.gravitational[id_]),
                Series("total", td.t[id_], td.total[id_], color="k", width=3)], y_si_prefix=False),
    ]
    ia, ib = _thin(len(tu.t)), _thin(len(td.t))
    fit_rate, fit_amp = dam["decay_rate"], dam["decay_amplitude"]
    total = [Series("undamped", tu.t[ia], und["fraction"][ia], width=3)]
    if spatial:  # under the planar damped curve, which it follows: drawn wider
        t3 = spatial["trajectory"]
        i3 = _thin(len(t3.t))
        total.append(Series("damped, 3-D, across gravity", t3.t[i3], spatial["fraction"][i3], width=6))
    total += [Series("damped", td.t[ib], dam["fraction"][ib], width=2),
              Series(f"{fit_amp:.2f}·exp(−{fit_rate:.2f} t), fitted after 5 periods", td.t[ib],
                     fit_amp * np.exp(-fit_rate * td.t[ib]), width=1)]
    figs.append(Figure("energy-total", "Releasable energy (E − E_min)/(E(0) − E_min): constant undamped, "
                       "decaying damped", "time (s)", "fraction of the releasable energy", total, y_si_prefix=False))
    err = []
    for r in results:
        if r["case"].damping_ratio == 0:
            tr, i = r["trajectory"], _thin(len(r["trajectory"].t))
            err.append(Series(r["case"].label, tr.t[i] * r["f1_model"],
                              (tr.total[i] - tr.total[0]) / r["releasable"], width=1))
    figs.append(Figure("energy-error", "Undamped: energy error (E(t) − E(0))/(E(0) − E_min)",
                       "time (first-mode periods)", "relative energy error", err))
    iu2, id2 = _window(und, 2 / und["f1_model"]), _window(dam, 2 / dam["f1_model"])
    il = slice(int(np.searchsorted(td.t, td.t[-1] - 2 / dam["f1_model"])), None)
    figs.append(Figure("energy-tip", "Tip path over the first 2 periods after release; rod bent at t = 0 and at rest",
                       "z (mm)", "y (mm)",
                       [Series("rod at t = 0 (drive + gravity)", und["bent"][:, 1], und["bent"][:, 0], color="k",
                               width=3),
                        Series("rod at rest (gravity)", und["rest"][:, 1], und["rest"][:, 0], color="#7f7f7f", width=3),
                        Series("tip, undamped", tu.tip[iu2, 1], tu.tip[iu2, 0], width=2),
                        Series("tip, damped", td.tip[id2, 1], td.tip[id2, 0], width=1),
                        Series("tip, damped, last 2 periods", td.tip[il, 1], td.tip[il, 0], kind="scatter", width=4)],
                       equal_aspect=True, y_si_prefix=False))
    if spatial:  # seen from above: the drive bent it toward +x, across gravity (−y)
        t3 = spatial["trajectory"]
        i_first = _window(spatial, 2 / spatial["f1_model"])
        i_last = slice(int(np.searchsorted(t3.t, t3.t[-1] - 2 / spatial["f1_model"])), None)
        figs.append(Figure("energy-3d-tip", "3-D: bent across gravity and released; the tip seen from above over "
                           "the first 2 periods (x: across, z: along the clamp)", "z (mm)", "x (mm)",
                           [Series("rod at t = 0 (drive + gravity)", spatial["bent"][:, 2], spatial["bent"][:, 0],
                                   color="k", width=3),
                            Series("rod at rest (gravity)", spatial["rest"][:, 2], spatial["rest"][:, 0],
                                   color="#7f7f7f", width=3),
                            Series("tip, damped", t3.tip[i_first, 2], t3.tip[i_first, 0], width=2),
                            Series("tip, last 2 periods", t3.tip[i_last, 2], t3.tip[i_last, 0], kind="scatter",
                                   width=4)],
                           equal_aspect=True, y_si_prefix=False))
    return figs


def _numbers(results, und, dam, wall) -> dict:
    n = {"wall_s": round(wall, 1)}
    for r in results:
        k, tr = r["case"].key, r["trajectory"]
        n[k] = {"modulus_N_per_mm2": r["case"].modulus, "duration_s": r["case"].duration,
                "releasable_mJ": round(r["releasable"], 4),
                "steps": tr.steps, "dt_max_s": float(f"{np.max(np.diff(tr.t)):.3g}"),
                "dt_min_s": float(f"{np.min(np.diff(tr.t)):.3g}"),
                "newton_per_step": round(float(tr.newton_iterations.mean()), 2), "wall_s": round(tr.wall_time, 1),
                "f1_model_Hz": round(r["f1_model"], 2), "f1_euler_bernoulli_Hz": round(r["f1_euler_bernoulli"], 2)}
        if r["case"].damping_ratio == 0:
            n[k]["relative_energy_error"] = float(f"{r['drift']:.3g}")
        else:
            n[k].update({"max_energy_rise": float(f"{r['max_rise']:.2g}"),
                         "decay_rate_per_s": round(r["decay_rate"], 3),
                         "decay_rate_linear_per_s": round(r["decay_rate_linear"], 3),
                         "log_decrement": round(r["log_decrement"], 5),
                         "f1_measured_Hz": round(r["f1_measured"], 2),
                         "releasable_fraction_at_s": {str(s): float(f"{v:.3g}") for s, v in r["fraction_at"].items()}})
    return n


def _summary(results, und, dam, numbers, quick) -> str:
    def row(r):
        tr = r["trajectory"]
        return (f"| {r['case'].label} | {r['case'].duration:g} s | {tr.steps} | "
                f"{np.min(np.diff(tr.t)) * 1e6:.1f}–{np.max(np.diff(tr.t)) * 1e6:.1f} µs | "
                f"{tr.newton_iterations.mean():.2f} | {tr.wall_time:.1f} s | "
                + (f"{r['drift']:.1e} |" if r["case"].damping_ratio == 0 else "— (decays) |"))

    tu = und["trajectory"]
    grav = tu.gravitational
    converged = PlanarRod(RodParams(youngs_modulus=EFFECTIVE_MODULUS), CONVERGED_ELEMENTS).modes()[0][0]
    lines = [
        "# Energy balance" + (" (quick run: short spans, not the published numbers)" if quick else ""),
        "",
        "The seed bends the 50 mm, Ø 5.2 mm section to 130° with the drive, releases it and watches the energy "
        "under gravity for 10 s: constant without damping, decaying with it. Here: a planar Cosserat rod "
        f"({ELEMENTS} elements, shear and stretch), energy-conserving discrete-gradient steps, Kelvin–Voigt damping; "
        "axis horizontal, bend upward, gravity in the bending plane; and the 3-D rod bent across gravity.",
        "",
        "Relative energy error = max |E(t) − E(0)| / (E(0) − E_min), E_min the energy at rest under gravity alone.",
        "",
        "| case | span | steps | step size | Newton / step | wall | relative energy error |",
        "|---|---|---|---|---|---|---|",
        *[row(r) for r in results],
        "",
        f"Releasable energy {und['releasable']:.2f} mJ at E_eff = {EFFECTIVE_MODULUS:g} N/mm² "
        f"({und['releasable'] * SEED_MODULUS / EFFECTIVE_MODULUS / 1e3:.1f} J at 19 GPa); the gravitational part "
        f"swings over {grav.max() - grav.min():.3f} mJ, {(grav.max() - grav.min()) / und['releasable']:.1e} of it.",
        "",
        f"Damped (ζ1 = {DAMPING_RATIO:g}): releasable energy left "
        + ", ".join(f"{v:.3g} at {s:g} s" for s, v in dam["fraction_at"].items())
        + f"; it never rises (largest step-to-step change {dam['max_rise']:.1e}). Fitted decay rate "
        f"{dam['decay_rate']:.3f} /s (linear first mode 2ζ1ω1 = {dam['decay_rate_linear']:.3f} /s); logarithmic "
        f"decrement of the late tip oscillation {dam['log_decrement']:.5f} (ζ = {dam['zeta_from_decrement']:.5f}).",
        "",
        f"First bending mode: model {und['f1_model']:.2f} Hz (linearised), late damped oscillation "
        f"{dam['f1_measured']:.2f} Hz, Euler–Bernoulli 1.8751²/(2π)·√(EI/(ρA L⁴)) = "
        f"{und['f1_euler_bernoulli']:.2f} Hz: model/EB − 1 = {und['f1_model'] / und['f1_euler_bernoulli'] - 1:+.2%}, "
        f"of which {converged / und['f1_euler_bernoulli'] - 1:+.2%} shear and rotary inertia (the rod converged, "
        f"{CONVERGED_ELEMENTS} elements: {converged:.2f} Hz, Timoshenko's beam) and {und['f1_model'] / converged - 1:+.2%} "
        f"the {ELEMENTS}-element mesh; the steps of T1/{STEPS_PER_PERIOD} lower the measured frequency by a further "
        f"{math.atan(math.pi / STEPS_PER_PERIOD) / (math.pi / STEPS_PER_PERIOD) - 1:+.2%} (tan(ωh/2) = ωh/2 of the scheme).",
        "",
        f"Initial static bend vs backend_sim.rod.solve (drive + gravity): tip {und['bent_tip_vs_rod_solve_mm']:.3f} mm "
        f"apart (the {ELEMENTS}-element mesh).",
    ]
    if "3d-damped" in numbers:
        r3 = next(r for r in results if r["case"].key == "3d-damped")
        lines += ["", f"In 3-D (backend_sim.rod_dynamics_3d, {ELEMENTS} elements): the drive bends the section by 130° "
                  "toward +x, across gravity (a scope rolled by 90°), and lets go. Releasable energy left "
                  + ", ".join(f"{v:.3g} at {t:g} s" for t, v in r3["fraction_at"].items())
                  + f"; fitted decay rate {r3['decay_rate']:.3f} /s (2ζ1ω1 = {r3['decay_rate_linear']:.3f} /s); the "
                  f"static bend's tip {r3['bent_tip_vs_rod_solve_mm']:.3f} mm from backend_sim.rod.solve's."]
    if "19GPa-undamped" in numbers:
        s = numbers["19GPa-undamped"]
        span = s["duration_s"]
        lines += ["", f"At the seed's 19 GPa the first mode is {s['f1_model_Hz']:.0f} Hz; over {span * 1e3:g} ms "
                  f"({span * s['f1_model_Hz']:.0f} periods) the undamped error is {s['relative_energy_error']:.1e}. "
                  f"10 s at 19 GPa is {10 * s['f1_model_Hz']:.0f} periods, ≈ {10 / span * s['wall_s'] / 60:.0f} min "
                  "of this integrator undamped at the rate measured here; the 10 s runs use E_eff."]
    return "\n".join(lines)


def benchmark() -> dict:
    """10 s of damped dynamics (the study's damped case) against baselines measured in the same run, and the
    first mode's distance from the converged rod's (160 elements: Timoshenko's beam) and from Euler–Bernoulli's.

    In 3-D (`spatial_10s_damped`): the compiled 3-D step, bent across gravity and released, 10 s at each of
    SPATIAL_ELEMENTS, against the numpy 3-D step over its first SPATIAL_SPAN_S (extrapolated per step).

    Baselines: the numpy step on the same case over its first second (extrapolated per step), one static solve
    of backend_sim.rod.solve (drive + gravity), and explicit leapfrog on the same discrete rod at its stability
    limit h = 2/ω_max, timed over 2000 steps and extrapolated to 10 s.
    """
    case = Case("damped", "E_eff, damped", EFFECTIVE_MODULUS, DAMPING_RATIO, 10.0)
    r = run_case(case)
    tr = r["trajectory"]
    params = RodParams(youngs_modulus=EFFECTIVE_MODULUS)
    mode = {"f1_model_hz": round(r["f1_model"], 3), "f1_converged_hz": round(PlanarRod(params, CONVERGED_ELEMENTS).modes()[0][0], 3)}
    mode["mesh_error_percent"] = round(100 * (mode["f1_model_hz"] / mode["f1_converged_hz"] - 1), 2)
    half = math.pi / STEPS_PER_PERIOD  # ωh/2 at the step cap; the scheme's frequency is (2/h) atan(ωh/2)
    mode["step_shift_percent"] = round(100 * (math.atan(half) / half - 1), 2)
    mode["total_error_percent"] = round(mode["mesh_error_percent"] + mode["step_shift_percent"], 2)
    spatial = {}
    for n in SPATIAL_ELEMENTS:  # in 3-D, bent across gravity and released: 10 s with the compiled step
        r3 = SpatialRod(params, n)
        tr3 = simulate(r3, r3.equilibrium(bend_toward(BEND, SPATIAL_ROLL)), case.duration,
                       r3.retardation_for(DAMPING_RATIO), progress=f"energy benchmark 3-D {n}")
        spatial[f"{n}_elements"] = {
            "wall_s": round(tr3.wall_time, 2), "steps": tr3.steps,
            "jacobians_per_step": round(float(tr3.newton_iterations.mean()), 2),
            "ms_per_step": round(tr3.wall_time / tr3.steps * 1e3, 3),
            "first_mode_error_percent": round(100 * (r3.first_mode_hz() / mode["f1_converged_hz"] - 1)
                                              + mode["step_shift_percent"], 2)}
    numpy_3d = SpatialRod(params, ELEMENTS, kernel="numpy")  # the same case, numpy, over its first SPATIAL_SPAN_S
    numpy_3d_tr = simulate(numpy_3d, numpy_3d.equilibrium(bend_toward(BEND, SPATIAL_ROLL)), SPATIAL_SPAN_S,
                           numpy_3d.retardation_for(DAMPING_RATIO))
    spatial["baseline_numpy_ms_per_step"] = round(numpy_3d_tr.wall_time / numpy_3d_tr.steps * 1e3, 1)
    spatial["baseline_numpy_10s_extrapolated_s"] = round(
        numpy_3d_tr.wall_time / numpy_3d_tr.steps * spatial[f"{ELEMENTS}_elements"]["steps"], 0)
    numpy_rod = PlanarRod(params, ELEMENTS, kernel="numpy")
    numpy_tr = simulate(numpy_rod, numpy_rod.equilibrium(BEND), 1.0, numpy_rod.retardation_for(DAMPING_RATIO))
    t0 = time.perf_counter()
    solve(params, Loads(bend=BEND, gravity=np.array([0.0, -STANDARD_GRAVITY, 0.0])))
    static_s = time.perf_counter() - t0
    rod = PlanarRod(params, ELEMENTS)
    h = 2.0 / (2 * math.pi * rod.modes()[0][-1])
    st = rod.equilibrium(BEND)
    x, v = rod._pack(st.p, st.theta), np.zeros(3 * ELEMENTS)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):  # leapfrog (kick-drift), κ0 = 0 after release
        st.p, st.theta = rod._unpack(x)
        v -= h * rod.gradient(st) / rod._mass_diag
        x = x + h * v
    explicit_step_s = (time.perf_counter() - t0) / n
    return {
        "rod_dynamics_10s_damped_s": round(tr.wall_time, 2), "target_s": 10.0, "kernel": KERNELS[0],
        "elements": ELEMENTS, "steps_per_period_cap": STEPS_PER_PERIOD, "first_mode": mode,
        "modulus_N_per_mm2": EFFECTIVE_MODULUS, "damping_ratio": DAMPING_RATIO,
        "steps": tr.steps, "newton_per_step": round(float(tr.newton_iterations.mean()), 2),
        "dt_median_s": float(f"{np.median(np.diff(tr.t)):.3g}"),
        "ms_per_step": round(tr.wall_time / tr.steps * 1e3, 3),
        "relative_energy_left_at_10s": float(f"{r['fraction'][-1]:.3g}"),
        "baseline_numpy_ms_per_step": round(numpy_tr.wall_time / numpy_tr.steps * 1e3, 3),
        "baseline_numpy_10s_extrapolated_s": round(numpy_tr.wall_time / numpy_tr.steps * tr.steps, 1),
        "spatial_10s_damped": spatial,
        "floor_static_solve_ms": round(static_s * 1e3, 2),
        "floor_explicit_step_us": float(f"{h * 1e6:.3g}"),
        "floor_explicit_10s_extrapolated_s": round(explicit_step_s * 10.0 / h, 1),
    }
