"""Force–position mapping: the seed's cantilever experiment through the Cosserat rod, and what it identifies.

The bench (seed, experimental validation): the catheter clamped as a cantilever with 60 mm free length, the
distal 50 mm being the tendon-driven bending section; a press pushes at 40 mm from the clamp, the force
raised 0 → 0.2 N. Pre-bends: vertical plane 0°, up 30°/60°, down 30°/60° (gravity in the bending plane, the
press pushing down); horizontal plane 0°, unilateral 30°/60° (gravity out of the plane, the press pushing the
bent tip back toward straight). Deformation: the press's travel, i.e. the load point's displacement along the
press direction from the unloaded (gravity-sagged, pre-bent) shape.

The seed's simulation setup is also run: a 50 mm rod, force at its tip, E = 19 GPa.

Identification. A solid Ø 5.2 mm rod of E = 19 GPa deflects ~0.006 mm here, 200× less than measured. The
model gets an effective modulus E_eff (the catheter is a braided polymer tube over a vertebra chain, not a
solid rod), and — because one modulus cannot make a pre-bent section softer than a straight one, which the
table shows — an articulation softening of the driven section, EI_section = EI / (1 + k·|β|), with k for the
three ways the press can load a pre-bent section: against the bend (vertical up), with it (vertical down),
and across the plane of gravity (horizontal unilateral). Fitted by Gauss–Newton on the table's midpoints.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from backend_sim.rod import Loads, RodParams, solve
from console.report import Figure, Result, Series, Table

FREE_LENGTH, SECTION_LENGTH, PRESS_AT, MAX_FORCE = 60.0, 50.0, 40.0, 0.2  # mm, mm, mm, N
GRAVITY = 9810.0  # mm/s²
SEED_MODULUS = 19e3  # N/mm² (19 GPa)
log = logging.getLogger("backend_sim.studies.force_map")


@dataclass(frozen=True)
class Condition:
    name: str
    plane: str  # "vertical" | "horizontal"
    bend_deg: float  # + up / unilateral, − down
    softening: str  # "none" | "against" | "with" | "side": which k applies
    experiment: tuple[float, float]  # the seed's measured deformation range at ≤ 0.2 N, mm
    seed_simulation: tuple[float, float]  # the seed's own simulated range, mm


CONDITIONS = [
    Condition("vertical 0°", "vertical", 0.0, "none", (1.1, 1.3), (1.0, 1.2)),
    Condition("vertical up 30°", "vertical", 30.0, "against", (1.4, 1.6), (1.3, 1.5)),
    Condition("vertical up 60°", "vertical", 60.0, "against", (1.7, 1.9), (1.6, 1.8)),
    Condition("vertical down 30°", "vertical", -30.0, "with", (2.3, 2.6), (2.2, 2.5)),
    Condition("vertical down 60°", "vertical", -60.0, "with", (2.8, 3.1), (2.7, 3.0)),
    Condition("horizontal 0°", "horizontal", 0.0, "none", (1.0, 1.2), (0.9, 1.1)),
    Condition("horizontal unilateral 30°", "horizontal", 30.0, "side", (1.2, 1.4), (1.1, 1.3)),
    Condition("horizontal unilateral 60°", "horizontal", 60.0, "side", (1.3, 1.5), (1.2, 1.4)),
]
SOFTENING = ("against", "with", "side")


@dataclass(frozen=True)
class Setup:
    length: float  # free length, mm
    load_at: float  # mm from the clamp
    section_from: float  # where the driven section starts, mm


BENCH = Setup(FREE_LENGTH, PRESS_AT, FREE_LENGTH - SECTION_LENGTH)
SEED_SIMULATION = Setup(SECTION_LENGTH, SECTION_LENGTH, 0.0)


def _loads(cond: Condition, setup: Setup, force: float, softening: dict[str, float]) -> Loads:
    # Rod frame: clamp at 0, axis +z, the bend toward +y. Vertical plane: y up. Horizontal plane: x up.
    gravity = np.array([0.0, -GRAVITY, 0.0]) if cond.plane == "vertical" else np.array([-GRAVITY, 0.0, 0.0])
    beta = math.radians(cond.bend_deg)
    k = softening.get(cond.softening, 0.0)
    return Loads(point_forces=[(setup.load_at, np.array([0.0, -force, 0.0]))], gravity=gravity, bend=beta,
                 bend_from=setup.section_from, section_stiffness=1.0 / (1.0 + k * abs(beta)))


def deformation_curve(cond: Condition, setup: Setup, modulus: float, softening: dict[str, float],
                      forces: np.ndarray, warm: dict | None = None) -> np.ndarray:
    """Press travel (mm) at each force (N), from the unloaded shape; each load step warm-starts from the
    previous one (and from `warm`, keyed by force, across calls, when given)."""
    rod = RodParams(length=setup.length, youngs_modulus=modulus)
    warm = {} if warm is None else warm
    guess, out, origin = None, [], None
    for F in np.concatenate([[0.0], forces]):
        # tight tolerance: the identification differentiates these numbers by finite differences
        st = solve(rod, _loads(cond, setup, float(F), softening), guess=warm.get(float(F), guess), tol=1e-11)
        warm[float(F)] = guess = st
        point = st.p[int(np.argmin(np.abs(st.s - setup.load_at)))]
        if origin is None:
            origin = point
        else:
            out.append(float(origin[1] - point[1]))  # along the press direction, −y
    return np.array(out)


# Which softening constant each loading uses, per model. "shared": the horizontal unilateral press pushes
# the bent tip back toward straight, as the vertical-up press does, so both load the section against its
# bend and share k_against; "per-direction" gives the horizontal rows a constant of their own (k_side).
MODELS = {
    "modulus only": {},
    "shared": {"against": "against", "with": "with", "side": "against"},
    "per-direction": {"against": "against", "with": "with", "side": "side"},
}
MODEL = "per-direction"  # the one the study reports: it predicts the rows it was not fitted to best (docs/experiments.md)


@dataclass
class Fit:
    model: str
    modulus: float  # E_eff, N/mm²
    softening: dict[str, float]  # the model's constants, k per radian of pre-bend
    residual: np.ndarray  # model − experiment midpoint at 0.2 N, every row (the rows left out: a prediction)

    def per_loading(self) -> dict[str, float]:
        """The k that each condition's loading ("against", "with", "side") gets."""
        return {loading: self.softening[k] for loading, k in MODELS[self.model].items()}


def _at_max(modulus: float, per_loading: dict[str, float], warm: dict) -> np.ndarray:
    return np.array([deformation_curve(c, BENCH, modulus, per_loading, np.array([MAX_FORCE]), warm.setdefault(c.name, {}))[-1]
                     for c in CONDITIONS])


def identify(model: str = MODEL, rows: list[int] | None = None, iterations: int = 12, start: Fit | None = None) -> Fit:
    """Least squares (Levenberg–Marquardt) of E_eff and the model's softening constants on the experimental
    midpoints of `rows` (all by default), from `start`'s parameters if given; the residual is given for
    every row."""
    rows = list(range(len(CONDITIONS))) if rows is None else rows
    constants = sorted(set(MODELS[model].values()), key=SOFTENING.index)
    target = np.array([sum(c.experiment) / 2 for c in CONDITIONS])
    # log-parameters keep E > 0; k is searched as log(k + 0.01) so it may approach 0
    z = np.array([math.log(100.0)] + [math.log(1.0)] * len(constants)) if start is None else \
        np.array([math.log(start.modulus)] + [math.log(start.softening[k] + 0.01) for k in constants])

    def fit(z) -> Fit:
        soft = dict(zip(constants, np.exp(z[1:]) - 0.01))
        return Fit(model, math.exp(z[0]), soft, np.zeros(len(CONDITIONS)))

    def residual(z) -> np.ndarray:
        f = fit(z)
        return _at_max(f.modulus, f.per_loading(), warm) - target

    lam, warm = 1e-3, {}
    r = residual(z)
    for _ in range(iterations):
        J = np.empty((len(rows), len(z)))
        for j in range(len(z)):
            dz = np.zeros_like(z)
            dz[j] = 1e-5
            J[:, j] = (residual(z + dz)[rows] - r[rows]) / 1e-5
        step = None
        while True:
            step = np.linalg.solve(J.T @ J + lam * np.diag(np.diag(J.T @ J)), -J.T @ r[rows])
            if np.abs(step).max() < 1e-6:  # converged: a smaller step cannot lower the residual measurably
                break
            r_new = residual(z + step)
            if r_new[rows] @ r_new[rows] < r[rows] @ r[rows]:
                z, r, lam = z + step, r_new, lam / 3
                break
            lam *= 4
            if lam > 1e6:
                step = np.zeros_like(z)
                break
        if np.abs(step).max() < 1e-6:
            break
    out = fit(z)
    out.residual = r
    return out


def leave_one_out(fit: Fit, iterations: int) -> np.ndarray:
    """Each row predicted by the model identified on the other seven (starting from `fit`, the one on all
    eight): prediction − experiment midpoint."""
    errors = np.empty(len(CONDITIONS))
    for i, c in enumerate(CONDITIONS):
        log.info("force-map: %s model, leaving out %s (%d/%d)", fit.model, c.name, i + 1, len(CONDITIONS))
        rows = [j for j in range(len(CONDITIONS)) if j != i]
        errors[i] = identify(fit.model, rows, iterations, start=fit).residual[i]
    return errors


def run(quick: bool = False) -> Result:
    t0 = time.perf_counter()
    steps = 11 if quick else 50
    forces = np.linspace(0.0, MAX_FORCE, steps)
    rod = RodParams()
    EI = rod.bending_stiffness[0]

    iterations = 3 if quick else 12
    fits = {m: identify(m, iterations=iterations) for m in MODELS}
    log.info("force-map: identified %s", ", ".join(f"{m} (max residual {np.abs(f.residual).max():.3f} mm)"
                                                   for m, f in fits.items()))
    predicted = {m: leave_one_out(f, 1 if quick else iterations) for m, f in fits.items()}  # quick: one step from the fit
    chosen = fits[MODEL]
    E_eff, soft = chosen.modulus, chosen.per_loading()
    base_res, residual = fits["modulus only"].residual, chosen.residual

    t_sweep = time.perf_counter()
    curves = {c.name: deformation_curve(c, BENCH, E_eff, soft, forces) for c in CONDITIONS}
    sweep_s = time.perf_counter() - t_sweep
    stiff = {c.name: deformation_curve(c, BENCH, SEED_MODULUS, {}, forces) for c in CONDITIONS}
    seed_sim = {c.name: deformation_curve(c, SEED_SIMULATION, SEED_MODULUS, {}, forces) for c in CONDITIONS}
    seed_sim_eff = {c.name: deformation_curve(c, SEED_SIMULATION, E_eff, soft, forces) for c in CONDITIONS}

    # Beam check of the 19 GPa figure: F a³ / (3 EI) at the press, solid Ø 5.2 mm
    beam_19gpa = MAX_FORCE * PRESS_AT**3 / (3 * EI)

    rows = []
    for i, F in enumerate(forces):
        rows.append([F] + [curves[c.name][i] for c in CONDITIONS])
    tables = [
        Table("force_map_curves", ["force_N"] + [f"{c.name} (mm)" for c in CONDITIONS], rows),
        Table("force_map_19gpa_curves", ["force_N"] + [f"{c.name} (mm)" for c in CONDITIONS],
              [[F] + [stiff[c.name][i] for c in CONDITIONS] for i, F in enumerate(forces)]),
        Table("force_map_seed_setup_curves", ["force_N"] + [f"{c.name} 19GPa (mm)" for c in CONDITIONS]
              + [f"{c.name} E_eff (mm)" for c in CONDITIONS],
              [[F] + [seed_sim[c.name][i] for c in CONDITIONS] + [seed_sim_eff[c.name][i] for c in CONDITIONS]
               for i, F in enumerate(forces)]),
        Table("force_map_prediction",
              ["condition", "experiment_mid_mm"] + [f"{m} {what}_mm" for m in MODELS for what in ("fit", "leave_one_out")],
              [[c.name, sum(c.experiment) / 2] + [v for m in MODELS for v in (fits[m].residual[i], predicted[m][i])]
               for i, c in enumerate(CONDITIONS)]),
        Table("force_map_summary",
              ["condition", "experiment_min_mm", "experiment_max_mm", "model_mm", "residual_mm",
               "modulus_only_model_mm", "19GPa_mm", "seed_setup_19GPa_mm", "seed_setup_E_eff_mm"],
              [[c.name, *c.experiment, curves[c.name][-1], residual[i], (base_res[i] + sum(c.experiment) / 2),
                stiff[c.name][-1], seed_sim[c.name][-1], seed_sim_eff[c.name][-1]]
               for i, c in enumerate(CONDITIONS)]),
    ]

    figures = [
        Figure("force_map", f"Force–deformation, 60 mm cantilever, press at 40 mm (E_eff = {E_eff:.0f} N/mm²); "
               "bars: measured ranges (the two 0° lines coincide)",
               "deformation (mm)", "force (N)",
               [Series(c.name, curves[c.name], forces, color=i) for i, c in enumerate(CONDITIONS)]
               # the measured range at ≤ 0.2 N, as a bar just above the curve's end, in its colour
               + [Series("", np.array(c.experiment), np.full(2, MAX_FORCE * (1.01 + 0.006 * i)), color=i, width=5)
                  for i, c in enumerate(CONDITIONS)], y_si_prefix=False),
        Figure("force_map_residuals", "Model − experiment midpoint at 0.2 N, per condition",
               "condition (index, order of the seed's table)", "residual (mm)",
               [Series("softening model, fitted to all eight", np.arange(1, 9), residual, kind="scatter", width=8),
                Series("the same, each row predicted from the other seven", np.arange(1, 9), predicted[MODEL],
                       kind="scatter", width=8),
                Series("modulus only", np.arange(1, 9), base_res, kind="scatter", width=8),
                Series("±0.1 mm", np.array([1, 8]), np.array([0.1, 0.1]), color="#7f7f7f"),
                Series("", np.array([1, 8]), np.array([-0.1, -0.1]), color="#7f7f7f")], y_si_prefix=False),
        Figure("force_map_seed_setup", "The seed's simulation setup: 50 mm rod, force at the tip",
               "deformation (mm)", "force (N)",
               [Series(f"{c.name}, E_eff", seed_sim_eff[c.name], forces) for c in CONDITIONS], y_si_prefix=False),
    ]

    lines = [
        "# Force–position mapping",
        "",
        "60 mm cantilever, the distal 50 mm the tendon-driven section (pre-bent by the drive), press at 40 mm,",
        f"force 0 → {MAX_FORCE} N in {steps} steps; deformation = press travel from the unloaded, sagged shape.",
        "",
        f"**The seed's E = 19 GPa on a solid Ø 5.2 mm rod cannot produce the measured deflections**: the model gives "
        f"{stiff['vertical 0°'][-1]:.4f} mm at 0.2 N for vertical 0° (beam formula F a³/3EI: {beam_19gpa:.4f} mm), "
        f"{1.2 / stiff['vertical 0°'][-1]:.0f}× less than the 1.1–1.3 mm measured.",
        "",
        f"Identified: effective modulus **E_eff = {E_eff:.1f} N/mm² ({E_eff / 1e3:.3f} GPa)**, i.e. an effective "
        f"bending stiffness EI = {E_eff * rod.second_moment:.0f} N·mm² ({SEED_MODULUS / E_eff:.0f}× softer than 19 GPa "
        "on the solid section); articulation softening of the driven section EI/(1 + k|β|) with "
        + ", ".join(f"k_{k} = {v:.3f}/rad" for k, v in soft.items()) + ".",
        f"A modulus alone (E = {fits['modulus only'].modulus:.1f} N/mm²) leaves residuals up to "
        f"{np.abs(base_res).max():.2f} mm: a uniform elastic rod is nearly insensitive to its pre-bend here, so the "
        "table's growth with bend angle needs the softening term.",
        "",
        "**Fitted, and predicted.** Each model identified on all eight rows (fit), and each row predicted by the model "
        "identified on the other seven (leave-one-out): model − experiment midpoint at 0.2 N, mm. *shared* gives the "
        "horizontal unilateral rows k_against (their press, too, pushes the bent tip back toward straight); "
        "*per-direction* gives them k_side.",
        "",
        "| condition | " + " | ".join(f"{m}: fit | {m}: predicted" for m in MODELS) + " |",
        "|---|" + "---|" * (2 * len(MODELS)),
        *(f"| {c.name} | " + " | ".join(f"{fits[m].residual[i]:+.3f} | {predicted[m][i]:+.3f}" for m in MODELS) + " |"
          for i, c in enumerate(CONDITIONS)),
        "| **max \\| rms** | " + " | ".join(
            f"{np.abs(fits[m].residual).max():.3f} \\| {np.sqrt(np.mean(fits[m].residual ** 2)):.3f} | "
            f"{np.abs(predicted[m]).max():.3f} \\| {np.sqrt(np.mean(predicted[m] ** 2)):.3f}" for m in MODELS) + " |",
        "",
        f"The study reports *{MODEL}*: "
        + ("k_side stays, because without it the horizontal rows are neither fitted nor predicted within the seed's "
           "0.1 mm. " if MODEL == "per-direction" else "")
        + "The two loadings differ only in where gravity acts (in the bending plane for vertical up, across it for "
        "horizontal unilateral); a mechanism that makes the section's own weight change its stiffness, such as friction "
        "in the vertebra chain, would explain it, and is not modelled: k_side describes the table, it is not derived.",
        "",
        "| condition | experiment (mm) | seed simulation (mm) | model (mm) | residual vs midpoint (mm) | modulus-only model (mm) | 19 GPa (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, c in enumerate(CONDITIONS):
        lines.append(f"| {c.name} | {c.experiment[0]}–{c.experiment[1]} | {c.seed_simulation[0]}–{c.seed_simulation[1]} "
                     f"| {curves[c.name][-1]:.3f} | {residual[i]:+.3f} | {base_res[i] + sum(c.experiment) / 2:.3f} "
                     f"| {stiff[c.name][-1]:.4f} |")
    lines += [
        "",
        f"Largest residual: {np.abs(residual).max():.3f} mm (the seed's own simulation: ≤ 0.1 mm).",
        "",
        "The seed's simulation setup (50 mm rod, force at the tip): at 0.2 N "
        + ", ".join(f"{c.name} {seed_sim_eff[c.name][-1]:.2f} mm" for c in CONDITIONS[:1])
        + f" with E_eff; {seed_sim['vertical 0°'][-1]:.4f} mm with 19 GPa.",
        "",
        "What the model does not reproduce: the curve shapes the seed describes (downward pre-bends stiff first, then "
        "soft; horizontal ones soft first) — here every curve is close to linear, because the softening is fixed by the "
        "pre-bend rather than growing with the load. A load-dependent mechanism (tendon slack or friction in the "
        "vertebra chain) would be the next parameter; the table has too few points to identify it.",
        "",
        f"Sweep: 8 conditions × {steps} load steps in {sweep_s:.2f} s; whole study {time.perf_counter() - t0:.1f} s.",
    ]
    numbers = {"effective_modulus_N_per_mm2": round(E_eff, 2), "softening_per_rad": {k: round(v, 4) for k, v in soft.items()},
               "max_residual_mm": round(float(np.abs(residual).max()), 4),
               "modulus_only_max_residual_mm": round(float(np.abs(base_res).max()), 4),
               "model": MODEL,
               "leave_one_out_mm": {m: {"max": round(float(np.abs(e).max()), 4), "rms": round(float(np.sqrt(np.mean(e ** 2))), 4)}
                                    for m, e in predicted.items()},
               "fit_max_residual_mm": {m: round(float(np.abs(f.residual).max()), 4) for m, f in fits.items()},
               "deflection_19GPa_vertical0_mm": round(float(stiff["vertical 0°"][-1]), 5),
               "sweep_s": round(sweep_s, 3), "load_steps": steps}
    return Result("force-map", "\n".join(lines), tables, figures, numbers)
