"""Mechanics figures for `bronchoconsole bench` (run as `python -m backend_sim.bench`, prints JSON).

Each figure has a baseline from the same run: the rod solve against the same solve with 20× the
integration steps (the reference the accuracy is measured against) and against its numpy Newton iteration
(where the compiled one is built), and PyElastica, when installed
(optional), bringing the same rod under the same load to equilibrium.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from backend_sim.bench_pyelastica import pyelastica_equilibrium, pyelastica_release
from backend_sim.config import SimConfig
from backend_sim.rod import KERNEL, Loads, NotConverged, RodParams, solve
from backend_sim.tip import TipModel


def _ms(samples: list[float]) -> dict:
    a = np.asarray(samples) * 1e3
    return {"n": int(a.size), "median_ms": round(float(np.median(a)), 3), "p90_ms": round(float(np.percentile(a, 90)), 3),
            "max_ms": round(float(a.max()), 3)}


def _ramp(params: RodParams, reference: RodParams, loads, kernel: str) -> dict:
    """The 0 → 0.2 N ramp in 201 warm solves by `kernel`; every 20th also cold and by the 200-step reference."""
    warm, cold, ref, guess, worst, drift = [], [], [], None, 0.0, 0.0
    for F in np.linspace(0.0, 0.2, 201):
        t = time.perf_counter()
        st = solve(params, loads(F), guess=guess, kernel=kernel)
        warm.append(time.perf_counter() - t)
        guess = st
        drift = max(drift, float(np.abs(st.R.transpose(0, 2, 1) @ st.R - np.eye(3)).max()))
        if len(warm) % 20 == 1:
            t = time.perf_counter()
            solve(params, loads(F), kernel=kernel)
            cold.append(time.perf_counter() - t)
            t = time.perf_counter()
            exact = solve(reference, loads(F), kernel=kernel)
            ref.append(time.perf_counter() - t)
            worst = max(worst, float(np.linalg.norm(st.tip_position - exact.tip_position)) / params.length)
    return {"warm": _ms(warm), "cold": _ms(cold), "reference_200_steps_cold": _ms(ref),
            "tip_error_vs_reference_over_L": float(f"{worst:.2e}"), "frames_max_off_orthonormal": float(f"{drift:.1e}")}


def static_solve() -> dict:
    """The simulator's case: the 50 mm section bent 60° while a tip contact force ramps 0 → 0.2 N in
    0.001 N steps, each solve warm-started from the previous one; by the Newton iteration solve() runs
    (`kernel`) and, where that is the compiled one, by the numpy one in the same run (the baseline)."""
    rod = SimConfig.load().rod
    params = RodParams(length=rod.length, diameter=rod.diameter, youngs_modulus=rod.youngs_modulus,
                       density=rod.density, shear_coefficient=rod.shear_coefficient, steps=rod.steps)
    reference = RodParams(**{**params.__dict__, "steps": 20 * params.steps})
    bend, gravity = math.radians(60.0), np.array(rod.gravity)

    def loads(F: float) -> Loads:
        return Loads(tip_force=np.array([0.0, -F, 0.0]), gravity=gravity, bend=bend)

    out = {"case": "50 mm, bend 60°, gravity, tip force ramp 0→0.2 N (201 steps)", "steps": params.steps,
           "kernel": KERNEL, **_ramp(params, reference, loads, KERNEL), "target_tip_error_over_L": 1e-5,
           "target_warm_median_ms": 1.0, "target_cold_median_ms": 2.0}
    out["reference_over_cold"] = round(out["reference_200_steps_cold"]["median_ms"] / out["cold"]["median_ms"], 1)
    if KERNEL != "numpy":
        base = _ramp(params, reference, loads, "numpy")
        out["numpy_iteration"] = {k: base[k] for k in ("warm", "cold", "tip_error_vs_reference_over_L")}
        out["numpy_over_kernel_warm"] = round(base["warm"]["median_ms"] / out["warm"]["median_ms"], 1)
        out["numpy_over_kernel_cold"] = round(base["cold"]["median_ms"] / out["cold"]["median_ms"], 1)
    # The live model as the simulator runs it (free shape + loaded shape when in contact)
    tip = TipModel(rod)
    live = []
    for i, F in enumerate(np.linspace(0.0, 0.2, 101)):
        t = time.perf_counter()
        tip.sample(0.0, 30.0, 40.0 + 0.2 * i, (0.0, -F, 0.0))
        live.append(time.perf_counter() - t)
    out["simulator_tip_sample_in_contact"] = _ms(live)
    return out


def cold_sweep() -> dict:
    """Cold solves (no guess) over FL²/EI ≤ 10: the stiff and the simulator's effective modulus, straight and
    pre-bent up to 180°, a tip force, a force at 0.6 L with gravity, or a tip moment, in six directions
    across the rod. Counts the solves Newton finished from the unloaded shape, those that needed load
    increments, and failures."""
    rod = SimConfig.load().rod
    direct, stepped, failed = [], [], 0
    for modulus in (19e3, rod.youngs_modulus):
        params = RodParams(length=rod.length, diameter=rod.diameter, youngs_modulus=modulus)
        L, EI = params.length, params.bending_stiffness[0]
        for k in np.linspace(1.0, 10.0, 10):
            for bend in (0.0, 60.0, 120.0, 180.0):
                for angle in np.radians([0.0, 45.0, 90.0, 135.0, 180.0, 270.0]):
                    F = k * EI / L**2 * np.array([math.cos(angle), math.sin(angle), 0.0])
                    for loads in (Loads(tip_force=F, bend=math.radians(bend)),
                                  Loads(point_forces=[(0.6 * L, F)], gravity=np.array(rod.gravity), bend=math.radians(bend)),
                                  Loads(tip_moment=0.5 * L * np.cross([0.0, 0.0, 1.0], F), bend=math.radians(bend))):
                        t = time.perf_counter()
                        try:
                            st = solve(params, loads)
                        except NotConverged:
                            failed += 1
                            continue
                        (direct if st.load_steps == 1 else stepped).append(time.perf_counter() - t)
    return {"cases": len(direct) + len(stepped) + failed, "newton_from_unloaded": len(direct),
            "load_increments": len(stepped), "failed": failed, "newton_from_unloaded_ms": _ms(direct),
            "load_increments_ms": _ms(stepped) if stepped else None, "target_failed": 0}


def force_map_sweep() -> dict:
    from backend_sim.studies import force_map as fm

    modulus = SimConfig.load().rod.youngs_modulus
    forces = np.linspace(0.0, fm.MAX_FORCE, 50)
    t = time.perf_counter()
    for c in fm.CONDITIONS:
        fm.deformation_curve(c, fm.BENCH, modulus, {}, forces)
    return {"conditions": len(fm.CONDITIONS), "load_steps": len(forces), "seconds": round(time.perf_counter() - t, 3),
            "target_s": 10.0}


def cameras() -> dict:
    """The camera at 160 rays per side scaled up (the numpy renderer's live size) and native at 400 (the
    compiled one's), by the renderer the simulator runs and, where that is the compiled one, in the same run
    by the compiled one on one thread, in its SSE2 build where the AVX2 one runs, and by the numpy one (the baselines)."""
    from backend_sim import camera

    out = {"camera": camera.benchmark(), "camera_native_400": camera.benchmark(internal=400)}
    if camera.RENDERERS[0] != "numpy":
        out["camera_native_400_one_thread"] = camera.benchmark(internal=400, threads=1)
        if camera.WIDE:
            out["camera_native_400_sse2"] = camera.benchmark(internal=400, wide=False)
        out["camera_numpy"] = camera.benchmark(renderer="numpy")
        out["camera_native_400_numpy"] = camera.benchmark(internal=400, renderer="numpy")
    return out


def mechanics() -> dict:
    from backend_sim import em_tracker
    from backend_sim.studies import energy, workspace

    return {"rod_static_solve": static_solve(), "rod_cold_sweep": cold_sweep(), "force_map_sweep": force_map_sweep(),
            "workspace": workspace.benchmark(), "rod_dynamics": energy.benchmark(), **cameras(),
            "em_tracker": em_tracker.benchmark(),
            "pyelastica_baseline": pyelastica_equilibrium(), "pyelastica_release": pyelastica_release()}


if __name__ == "__main__":
    print(json.dumps(mechanics(), indent=2))
