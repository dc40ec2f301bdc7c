"""Registration of the EM tracker's frame to the airway model: the rigid transform
p_airway = R p_tracker + t, found by the operator touching named landmarks with the scope's tip
(paired points, Kabsch/Horn), then refined by fitting the recorded EM trail to the airway
centerlines (robust point-to-centerline ICP). Qt-free, numpy only. Math and figures:
docs/navigation.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from console.nav.airway import Airway
from console.nav.kinematics import rotation_from_vector
from console.wire.robot import DEFAULTS

STATES = ("none", "landmark", "refined")
MIN_SPREAD_MM = 1.0  # paired points closer than this (RMS) to a line do not fix the rotation about it


class RegistrationError(ValueError):
    """A registration that cannot be solved; the message says why and what to do."""


@dataclass(frozen=True)
class Landmark:
    name: str  # identifier, e.g. "main_carina"
    title: str  # for the operator
    branch: str  # the airway whose distal end (a division) the landmark is
    point: np.ndarray  # (3,) airway frame, mm: the centerlines' junction there
    instruction: str  # what the operator does to record it


# The divisions a Ø 5.2 mm scope reaches with a straight tip on the centerline (docs/navigation.md has
# the axial, rotation and bend that get there in the default phantom), in the order of the procedure.
LANDMARKS: tuple[tuple[str, str, str, str], ...] = (
    ("main_carina", "Main carina", "trachea",
     "Advance straight down the trachea until the tip is centred on the main carina, the ridge between "
     "the two main bronchi. Hold still and tap Record."),
    ("right_upper_carina", "Right upper lobe carina (RC1)", "RMB",
     "Enter the right main bronchus, straighten the tip and advance until it is centred where the right "
     "upper lobe bronchus leaves. Hold still and tap Record."),
    ("right_middle_carina", "Right middle lobe carina (RC2)", "BI",
     "Go on, straight, down the bronchus intermedius until the tip is centred on the split into the middle "
     "and lower lobe bronchi. Hold still and tap Record."),
    ("left_secondary_carina", "Left secondary carina (LC2)", "LMB",
     "Retract into the trachea, enter the left main bronchus, straighten the tip and advance until it is "
     "centred on the split into the left upper and lower lobe bronchi. Hold still and tap Record."),
)


def landmarks(airway: Airway) -> tuple[Landmark, ...]:
    """The named landmarks of `airway`: the divisions at the distal ends of LANDMARKS' branches."""
    return tuple(Landmark(name, title, branch, airway.branch(branch).points[-1].copy(), text)
                 for name, title, branch, text in LANDMARKS)


def kabsch(source, target, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """The proper rigid transform (R, t), det R = +1, minimising Σ w |R s + t − t'|² over paired
    points (Kabsch/Horn by SVD, with the sign fix that refuses a reflection). Raises
    RegistrationError for fewer than 3 points or points (nearly) on a line."""
    src, dst = np.asarray(source, dtype=float), np.asarray(target, dtype=float)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise RegistrationError(f"paired points must be two (n, 3) arrays of one shape, got {src.shape} and "
                                f"{dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float)
    used = w > 0
    if used.sum() < 3:
        raise RegistrationError(f"need at least 3 paired points, have {int(used.sum())}")
    if not (np.all(np.isfinite(src[used])) and np.all(np.isfinite(dst[used])) and np.all(np.isfinite(w))):
        raise RegistrationError("paired points must be finite numbers")
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    a, b = src - cs, dst - cd
    spread = np.linalg.svd(a[used] * np.sqrt(w[used, None]), compute_uv=False)  # RMS extents
    if spread[1] < MIN_SPREAD_MM:
        raise RegistrationError(f"the points lie on a line (within {spread[1]:.2f} mm RMS): add one off that line")
    U, _, Vt = np.linalg.svd((a * w[:, None]).T @ b)
    d = 1.0 if np.linalg.det(Vt.T @ U.T) > 0 else -1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cd - R @ cs


def _gauss_newton_step(q, A, e, w):
    """One weighted Gauss-Newton step for residuals A_i (e_i + ω × (q_i − c) + δ), c the weighted
    centre of q: returns (ω, δ, c) minimising Σ w_i |A_i (…)|² to first order (A_i symmetric
    projectors). A tiny damping keeps a direction the data do not fix where it is."""
    c = (w @ q) / w.sum()
    r = q - c
    J = np.zeros((len(q), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = r[:, 2], -r[:, 1]  # ω × r = −[r]× ω
    J[:, 1, 0], J[:, 1, 2] = -r[:, 2], r[:, 0]
    J[:, 2, 0], J[:, 2, 1] = r[:, 1], -r[:, 0]
    J[:, :, 3:] = np.eye(3)
    AJ = A @ J
    H = np.einsum("nij,nik,n->jk", AJ, AJ, w)
    g = np.einsum("nij,nik,nk,n->j", AJ, A, e, w)
    H += 1e-9 * np.trace(H) * np.eye(6)
    x = np.linalg.solve(H, -g)
    return x[:3], x[3:], c


def decimate(points, spacing_mm: float) -> np.ndarray:
    """One point per `spacing_mm` cube (the mean of its points): a scope resting at one place weighs
    no more than one passing through it, and the noise averages down."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        return pts
    _, cell, count = np.unique(np.floor(pts / spacing_mm).astype(np.int64), axis=0, return_inverse=True,
                               return_counts=True)
    sums = np.zeros((len(count), 3))
    np.add.at(sums, cell.ravel(), pts)
    return sums / count[:, None]


class Registration:
    """The tracker → airway transform the operator builds: landmarks, then optional refinement.

    state "none" (no transform: nothing may be drawn in the airway), "landmark" (paired points solved,
    `fre_mm` is their RMS error), "refined" (ICP on the trail from the landmark solution,
    `residual_mm` is the trail's RMS distance to the centerlines)."""

    def __init__(self, airway: Airway, scope_diameter: float = DEFAULTS["scope_diameter"]):
        self.airway = airway
        self.landmarks: dict[str, Landmark] = {lm.name: lm for lm in landmarks(airway)}
        self.use_scope(scope_diameter)
        self.reset()

    def use_scope(self, diameter: float) -> None:
        """The tip never enters an airway narrower than the scope: the trail is matched to the wider ones."""
        self._reachable = [b.id for b in self.airway.branches if b.diameter >= diameter]

    def reset(self) -> None:
        """Forget the landmarks and the solution."""
        self.recorded: dict[str, np.ndarray] = {}  # landmark name → tracker-frame point
        self._no_solution()

    def _no_solution(self) -> None:
        self.state = "none"
        self.R, self.t = np.eye(3), np.zeros(3)
        self.fre_mm: float | None = None
        self.errors_mm: dict[str, float] = {}  # per landmark, under the current transform
        self.residual_mm: float | None = None
        self.refinement: dict = {}  # points, inliers, cutoff, iterations, change of the last refine

    # -- landmarks ------------------------------------------------------------------------------
    @property
    def next_landmark(self) -> Landmark | None:
        """The first landmark not recorded yet, in the procedure's order."""
        return next((lm for name, lm in self.landmarks.items() if name not in self.recorded), None)

    def record(self, name: str, tracker_point) -> None:
        """The tip's tracker-frame position while it touches landmark `name` (recording one again
        replaces it). Solve with `solve()` once 3 are recorded."""
        if name not in self.landmarks:
            raise RegistrationError(f"no landmark {name!r} (landmarks: {', '.join(self.landmarks)})")
        point = np.asarray(tracker_point, dtype=float)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise RegistrationError(f"landmark {name}: the tracker point must be 3 finite numbers, "
                                    f"got {tracker_point!r}")
        self.recorded[name] = point

    def solve(self) -> float:
        """Paired-point registration on the recorded landmarks; returns the FRE (mm RMS). When it
        cannot be solved (too few, or on a line) the state is "none" again: a solution from other
        landmarks no longer holds."""
        self._no_solution()
        if len(self.recorded) < 3:
            missing = [lm.title for n, lm in self.landmarks.items() if n not in self.recorded]
            raise RegistrationError(f"need 3 landmarks, have {len(self.recorded)}: record "
                                    + ", ".join(missing[: 3 - len(self.recorded)]))
        names = list(self.recorded)
        src = np.array([self.recorded[n] for n in names])
        dst = np.array([self.landmarks[n].point for n in names])
        self.R, self.t = kabsch(src, dst)
        self.state = "landmark"
        self._landmark_errors()
        return self.fre_mm

    def _landmark_errors(self) -> None:
        self.errors_mm = {n: float(np.linalg.norm(self.to_airway(p) - self.landmarks[n].point))
                          for n, p in self.recorded.items()}
        self.fre_mm = math.sqrt(sum(e * e for e in self.errors_mm.values()) / len(self.errors_mm))

    # -- refinement -----------------------------------------------------------------------------
    def refine(self, trail_points, *, spacing_mm: float = 1.5, min_cutoff_mm: float = 2.0, reject_mm: float = 8.0,
               landmark_weight: float = 0.25, max_iterations: int = 100, min_points: int = 30) -> float:
        """ICP of the EM trail (tracker frame, (n, 3); NaN rows ignored) against the centerlines of
        the airways the scope fits in, from the landmark solution.

        Each iteration pairs every (decimated) trail point with its nearest centerline point and
        takes one Gauss-Newton step on the weighted squared distances to the centerline: across the
        centerline only where the foot lies inside a segment (point-to-line, so a straight tube does
        not hold the fit back from sliding along it), in full at a segment's end. The weights are
        Tukey's biweight with a cutoff: the smaller of 4.685 robust sigmas (1.4826 × the median
        distance) and `reject_mm` × 0.8 per iteration, never below `min_cutoff_mm` (where it ends
        after ~7 iterations): where the tip ran off the axis (bent against the wall) it stops pulling. The recorded landmarks join
        as full point pairs with `landmark_weight` each, a mild prior where the trail alone does not
        fix the transform. Returns the trail's residual (mm RMS, points within the final cutoff)."""
        if self.state == "none":
            raise RegistrationError("register on landmarks first: the refinement starts from that solution")
        t0 = time.perf_counter()
        pts = decimate(trail_points, spacing_mm)
        if len(pts) < min_points:
            raise RegistrationError(f"the trail has {len(pts)} places {spacing_mm} mm apart, need {min_points}: "
                                    "drive the scope through the registered airways first")
        names = list(self.recorded)
        lm_src = np.array([self.recorded[n] for n in names]).reshape(-1, 3)
        lm_dst = np.array([self.landmarks[n].point for n in names]).reshape(-1, 3)
        R, t = self.R, self.t
        start = (R, t)
        for iteration in range(1, max_iterations + 1):
            q = pts @ R.T + t
            near = self.airway.nearest(q, among=self._reachable)
            d = near.distance
            robust = 4.685 * 1.4826 * float(np.median(d))
            cutoff = max(min_cutoff_mm, min(robust, reject_mm * 0.8 ** (iteration - 1)))
            w = np.where(d < cutoff, (1.0 - (d / cutoff) ** 2) ** 2, 0.0)
            if np.count_nonzero(w) < min_points:
                raise RegistrationError(f"only {np.count_nonzero(w)} trail places lie within {cutoff:.1f} mm of an "
                                        "airway: the landmark registration is too far off to refine (record again)")
            A = np.broadcast_to(np.eye(3), (len(pts), 3, 3)).copy()
            inside, tangent = self._tangents(near)
            A[inside] -= tangent[inside, :, None] * tangent[inside, None, :]  # across the centerline only
            q_all = np.vstack([q, lm_src @ R.T + t])
            A_all = np.concatenate([A, np.broadcast_to(np.eye(3), (len(names), 3, 3))])
            e_all = q_all - np.vstack([near.point, lm_dst])
            w_all = np.concatenate([w, np.full(len(names), landmark_weight)])
            omega, delta, centre = _gauss_newton_step(q_all, A_all, e_all, w_all)
            E = rotation_from_vector(omega)
            R, t = E @ R, E @ t + centre - E @ centre + delta
            if np.linalg.norm(omega) < 1e-7 and np.linalg.norm(delta) < 1e-5:
                break
        near = self.airway.nearest(pts @ R.T + t, among=self._reachable)
        inlier = near.distance < cutoff
        self.R, self.t = R, t
        self.state = "refined"
        self.residual_mm = float(np.sqrt(np.mean(near.distance[inlier] ** 2)))
        centre = pts.mean(axis=0)
        self.refinement = {
            "points": int(len(pts)), "inliers": int(inlier.sum()), "cutoff_mm": round(cutoff, 3),
            "iterations": iteration,
            "moved_mm": round(float(np.linalg.norm((R - start[0]) @ centre + t - start[1])), 3),
            "turned_deg": round(math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(R @ start[0].T) - 1) / 2)))), 3),
            "solve_ms": round((time.perf_counter() - t0) * 1e3, 1),
        }
        self._landmark_errors()
        return self.residual_mm

    def _tangents(self, near) -> tuple[np.ndarray, np.ndarray]:
        """(foot inside its segment, unit centerline tangent there) for each nearest point."""
        inside = np.zeros(near.branch.shape, dtype=bool)
        tangent = np.zeros(near.branch.shape + (3,))
        for bid in np.unique(near.branch):
            b = self.airway.branches[int(bid)]
            k = near.branch == bid
            s = near.s[k]
            seg = np.clip(np.searchsorted(b.arc, s, side="right") - 1, 0, len(b.points) - 2)
            d = b.points[seg + 1] - b.points[seg]
            tangent[k] = d / np.linalg.norm(d, axis=1)[:, None]
            inside[k] = (s > b.arc[seg] + 1e-6) & (s < b.arc[seg + 1] - 1e-6)
        return inside, tangent

    # -- the transform --------------------------------------------------------------------------
    @property
    def registered(self) -> bool:
        return self.state != "none"

    @property
    def transform(self) -> np.ndarray:
        """4×4 homogeneous tracker → airway."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def to_airway(self, points) -> np.ndarray:
        """Tracker-frame points (..., 3) → airway frame. Raises RegistrationError when not registered."""
        if self.state == "none":
            raise RegistrationError("not registered")
        return np.asarray(points, dtype=float) @ self.R.T + self.t

    def direction_to_airway(self, vectors) -> np.ndarray:
        """Tracker-frame directions (..., 3) → airway frame."""
        if self.state == "none":
            raise RegistrationError("not registered")
        return np.asarray(vectors, dtype=float) @ self.R.T

    def to_tracker(self, points) -> np.ndarray:
        if self.state == "none":
            raise RegistrationError("not registered")
        return (np.asarray(points, dtype=float) - self.t) @ self.R

    def summary(self) -> dict:
        """The registration as JSON-able data (recorded as an operator event)."""
        return {
            "state": self.state,
            "fre_mm": None if self.fre_mm is None else round(self.fre_mm, 3),
            "errors_mm": {n: round(e, 3) for n, e in self.errors_mm.items()},
            "residual_mm": None if self.residual_mm is None else round(self.residual_mm, 3),
            "refinement": self.refinement,
            "recorded": {n: np.round(p, 3).tolist() for n, p in self.recorded.items()},
            "transform": np.round(self.transform, 6).tolist(),
        }


def registration_bench(repeats: int = 200) -> dict:
    """Solve times: Kabsch on the 4 landmarks and on 2000 pairs, and one refinement (ICP on a
    simulated trail along the landmark route), each beside its floor: numpy's SVD of the same 3×3
    problem, and one nearest-centerline query of the same points."""
    airway = Airway.load()

    def timed(fn, n: int) -> dict:
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        a = np.asarray(times) * 1e3
        return {"n": n, "median_ms": round(float(np.median(a)), 4), "p90_ms": round(float(np.percentile(a, 90)), 4)}

    rng = np.random.default_rng(0)
    R_true = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R_true *= np.linalg.det(R_true)
    t_true = np.array([40.0, -120.0, 300.0])

    def to_tracker(points):
        return (points - t_true) @ R_true

    reg = Registration(airway)
    lms = list(reg.landmarks.values())
    lm_src = to_tracker(np.array([lm.point for lm in lms])) + rng.normal(0, 0.1, (len(lms), 3))
    big_dst = rng.uniform(-100, 100, (2000, 3))
    big_src = to_tracker(big_dst) + rng.normal(0, 0.3, big_dst.shape)
    H = rng.normal(size=(3, 3))
    trail = np.vstack([airway.route(airway.path(0, name), step=0.5).points for name in ("BI", "LMB")])
    trail_tracker = to_tracker(trail) + rng.normal(0, 0.5 / math.sqrt(3), trail.shape)
    for lm, p in zip(lms, lm_src):
        reg.record(lm.name, p)
    reg.solve()
    start = (reg.R, reg.t)

    def refine():
        reg.R, reg.t, reg.state = start[0], start[1], "landmark"
        reg.refine(trail_tracker)

    out = {
        "kabsch_4_landmarks": timed(lambda: kabsch(lm_src, [lm.point for lm in lms]), repeats),
        "kabsch_2000_pairs": timed(lambda: kabsch(big_src, big_dst), repeats),
        "floor_numpy_svd_3x3": timed(lambda: np.linalg.svd(H), repeats),
        "icp_refine": timed(refine, max(3, repeats // 20)),
        "floor_one_nearest_query": timed(lambda: airway.nearest(trail, among=reg._reachable), max(3, repeats // 20)),
        "icp_trail_points": int(len(trail)), "icp_iterations": reg.refinement.get("iterations"),
    }
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(registration_bench(), indent=2))
