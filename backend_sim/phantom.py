"""Procedural airway phantom: a seeded, deterministic bronchial tree and its target nodule.

    python -m backend_sim.phantom --seed 1 --out resources/phantom/default.json [--png docs/phantom.png]
    python -m backend_sim.phantom --stats      # per-generation figures against Weibel
    python -m backend_sim.phantom --bench      # query speed, JSON

The tree down to the segmental bronchi is a fixed anatomical table (names, parents, directions,
the morphometry in docs/architecture.md §5) with seeded variation; each of the 18 segmental
bronchi then divides dichotomously down to `generations`. Below segmental:
  - diameters follow Weibel's per-generation ratio, split between the two daughters by Murray's law
    (d³ ∝ flow) with the major daughter taking a flow fraction in [0.5, 0.5 + flow_asymmetry];
  - lengths are Weibel's per generation with ±length_spread;
  - the daughters leave at Horsfield's angle for their generation, the minor one at a wider angle
    and the major one at a narrower one; the branching plane is turned about 90° from the parent's
    (Horsfield), and of twelve candidate turns the one that keeps both daughters clearest of the
    airways already placed and of the mediastinum wins (tie-broken toward 90°);
  - a daughter that still collides is shortened (3/4, 1/2); if it cannot fit, the airway ends there
    undivided. Generation by generation over the whole tree, so the lungs fill evenly and no two
    lumens cross except where airways merge near their common division.
Derived names: the segment's name + "a"/"b" for the subsegmental pair, then ".1"/".2" per further
division (a and 1 are the major daughter): RB1a, RB1a.2, RB1a.2.1...

The nodule sits beyond a generation-`nodule_generation` airway of `nodule_segment` (of those whose
nodule would clear every other airway, the one farthest from the carina: a peripheral lesion), its
centre on the airway's extended axis so the airway ends just inside it (a "bronchus sign"); that
airway's own children are removed (the lesion takes their place).

Deterministic for a seed on every machine: only numpy's PCG64 uniform doubles are drawn (their
stream is stable across numpy versions), in a fixed order, and the stored floats are rounded to 1 µm.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from console.nav.airway import LOBES, Airway, Branch, Nodule

DEFAULT_SEED = 1
SCOPE_DIAMETER_MM = 5.2  # the bronchoscope's body (the seed's 5.2 mm; docs/architecture.md §4)

# Weibel 1997 (docs/architecture.md §5), generations 0-6; 7-10 from the same model (Weibel 1963, model A).
WEIBEL_DIAMETER_MM = (18.0, 12.2, 8.3, 5.6, 4.5, 3.5, 2.8, 2.3, 1.86, 1.54, 1.30)
WEIBEL_LENGTH_MM = (120.0, 47.6, 19.0, 7.6, 12.7, 10.7, 9.0, 7.6, 6.4, 5.4, 4.6)
# Horsfield 1994, generations 1-6 (angle between a daughter and its parent's axis); deeper: the last.
HORSFIELD_ANGLE_DEG = (None, 36.0, 35.0, 28.0, 35.0, 39.0, 34.0)


def horsfield_angle(generation: int) -> float:
    return HORSFIELD_ANGLE_DEG[min(generation, len(HORSFIELD_ANGLE_DEG) - 1)]


@dataclass(frozen=True)
class PhantomParams:
    seed: int = DEFAULT_SEED
    generations: int = 8  # deepest Weibel generation grown (every segment is divided down to it)
    diameter_spread: float = 0.08  # ± relative, uniform
    length_spread: float = 0.2  # ± relative, uniform
    direction_jitter_deg: float = 4.0  # named branches: their table direction is tilted by up to this
    angle_jitter_deg: float = 4.0  # distal branches: ± on the Horsfield angle
    flow_asymmetry: float = 0.1  # major daughter's flow fraction in [0.5, 0.5 + this]
    taper: float = 0.06  # radius drop along a branch, relative to its mean
    nodule_segment: str = "RB2"
    nodule_generation: int = 7
    nodule_radius_mm: float = 5.0


# The main bronchi (docs/architecture.md §5): angle from the tracheal axis (range, drawn uniformly), the way
# they lean, their width relative to Weibel's mean (right wider than left) and their length.
MAIN_BRONCHI = {
    "RMB": dict(angle_deg=(22.0, 25.0), lean=(-1.0, -0.15, 0.0), width=1.1, length_mm=25.0),
    "LMB": dict(angle_deg=(35.0, 36.0), lean=(1.0, -0.2, 0.0), width=0.9, length_mm=50.0),
}

# Everything else down to the segmental bronchi. Direction in the airway frame (x patient left,
# y anterior, z caudal), unnormalized. Diameter and length None: Weibel's for the generation; trunks
# are not in Weibel's symmetric model and carry anatomical estimates.
#  name                  parent                kind         lobe   direction            d mm  L mm
ANATOMY = (
    ("trachea",            None,                 "trachea",   None,  (0.0, 0.0, 1.0),      None, None),
    ("RMB",                "trachea",            "main",      None,  None,                 None, None),
    ("LMB",                "trachea",            "main",      None,  None,                 None, None),
    ("RUL",                "RMB",                "lobar",     "RUL", (-1.0, 0.0, -0.5),    None, None),
    ("BI",                 "RMB",                "trunk",     None,  (-0.45, 0.0, 1.0),    10.5, 22.0),
    ("RB1",                "RUL",                "segmental", "RUL", (-0.15, -0.1, -1.0),  None, None),
    ("RB2",                "RUL",                "segmental", "RUL", (-0.5, -1.0, -0.4),   None, None),
    ("RB3",                "RUL",                "segmental", "RUL", (-0.5, 1.0, 0.0),     None, None),
    ("RML",                "BI",                 "lobar",     "RML", (-0.45, 1.0, 0.6),    None, None),
    ("RB4",                "RML",                "segmental", "RML", (-1.0, 0.5, 0.5),     None, None),
    ("RB5",                "RML",                "segmental", "RML", (0.2, 1.0, 0.6),      None, None),
    ("RLL",                "BI",                 "lobar",     "RLL", (-0.4, -0.25, 1.0),   None, None),
    ("RB6",                "RLL",                "segmental", "RLL", (-0.25, -1.0, -0.1),  None, None),
    ("right basal trunk",  "RLL",                "trunk",     "RLL", (-0.35, -0.05, 1.0),  7.0,  12.0),
    ("RB7",                "right basal trunk",  "segmental", "RLL", (0.25, 0.6, 1.0),     None, None),
    ("RB8-10 trunk",       "right basal trunk",  "trunk",     "RLL", (-0.25, -0.1, 1.0),   6.5,  10.0),
    ("RB8",                "RB8-10 trunk",       "segmental", "RLL", (-0.35, 0.9, 1.0),    None, None),
    ("RB9-10 trunk",       "RB8-10 trunk",       "trunk",     "RLL", (-0.25, -0.4, 1.0),   6.2,  9.0),
    ("RB9",                "RB9-10 trunk",       "segmental", "RLL", (-0.9, -0.1, 1.0),    None, None),
    ("RB10",               "RB9-10 trunk",       "segmental", "RLL", (-0.1, -0.9, 1.0),    None, None),
    ("LUL",                "LMB",                "lobar",     "LUL", (1.0, 0.5, -0.5),     None, None),
    ("upper division",     "LUL",                "trunk",     "LUL", (0.15, 0.1, -1.0),    7.0,  10.0),
    ("LB1+2",              "upper division",     "segmental", "LUL", (0.2, -0.4, -1.0),    None, None),
    ("LB3",                "upper division",     "segmental", "LUL", (0.35, 1.0, -0.1),    None, None),
    ("lingular bronchus",  "LUL",                "trunk",     "LUL", (0.6, 1.0, 0.7),      6.5,  14.0),
    ("LB4",                "lingular bronchus",  "segmental", "LUL", (1.0, 0.6, 0.2),      None, None),
    ("LB5",                "lingular bronchus",  "segmental", "LUL", (0.15, 0.8, 1.0),     None, None),
    ("LLL",                "LMB",                "lobar",     "LLL", (0.35, -0.25, 1.0),   None, None),
    ("LB6",                "LLL",                "segmental", "LLL", (0.25, -1.0, -0.1),   None, None),
    ("left basal trunk",   "LLL",                "trunk",     "LLL", (0.2, -0.05, 1.0),    7.0,  14.0),
    ("LB7+8",              "left basal trunk",   "segmental", "LLL", (-0.05, 0.85, 1.0),   None, None),
    ("LB9-10 trunk",       "left basal trunk",   "trunk",     "LLL", (0.3, -0.4, 1.0),     6.2,  9.0),
    ("LB9",                "LB9-10 trunk",       "segmental", "LLL", (0.9, -0.1, 1.0),     None, None),
    ("LB10",               "LB9-10 trunk",       "segmental", "LLL", (0.1, -0.9, 1.0),     None, None),
)

ROTATION_CANDIDATES = 12  # branching-plane turns tried per division, evenly around the parent axis
MEDIASTINUM_HALF_WIDTH_MM = 15.0  # distal airways end at least this far left or right of the midline
CLEARANCE_ENOUGH_MM = 1.0
SHORTENINGS = (1.0, 0.75, 0.5)  # a daughter that does not fit is tried at these fractions of its length  # beyond this a candidate is clear; then the one nearest 90° wins


@dataclass
class _Node:
    name: str
    kind: str
    generation: int
    lobe: str | None
    parent: int | None
    start: np.ndarray
    direction: np.ndarray
    length: float
    diameter: float  # mean
    plane_normal: np.ndarray | None = None  # normal of the division plane this branch left by
    children: list[int] = field(default_factory=list)

    @property
    def end(self) -> np.ndarray:
        return self.start + self.length * self.direction


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross costs ~20x more for one pair of 3-vectors
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: v turned by angle (rad) about the unit axis."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + _cross(axis, v) * s + axis * float(np.dot(axis, v)) * (1 - c)


def _perpendicular(v: np.ndarray) -> np.ndarray:
    helper = np.array([1.0, 0.0, 0.0]) if abs(v[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return _unit(_cross(v, helper))


def segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Shortest distance between segments p0-p1 and q0-q1 (arrays broadcast over leading axes;
    segments of non-zero length). Ericson, Real-Time Collision Detection, 5.1.9."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e = np.sum(d1 * d1, -1), np.sum(d2 * d2, -1)
    b, c, f = np.sum(d1 * d2, -1), np.sum(d1 * r, -1), np.sum(d2 * r, -1)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12 * a * e, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1, np.clip((b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p0 + d1 * s[..., None] - q0 - d2 * t[..., None], axis=-1)


def point_segment_distance(p, q0, q1) -> np.ndarray:
    d = q1 - q0
    t = np.clip(np.sum((p - q0) * d, -1) / np.sum(d * d, -1), 0.0, 1.0)
    return np.linalg.norm(p - q0 - t[..., None] * d, axis=-1)


class _Grower:
    def __init__(self, params: PhantomParams):
        if not 4 <= params.generations < len(WEIBEL_DIAMETER_MM):
            raise ValueError(f"generations must be 4..{len(WEIBEL_DIAMETER_MM) - 1}")
        if not 4 <= params.nodule_generation <= params.generations:
            raise ValueError("nodule_generation must be 4..generations")
        self.p = params
        self.rng = np.random.default_rng(params.seed)
        self.nodes: list[_Node] = []
        # The placed airways as capsules (start, end, widest radius), for the clearance searches.
        self.starts, self.ends, self.widest = np.empty((0, 3)), np.empty((0, 3)), np.empty(0)

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(self.rng.random())

    def spread(self, amount: float) -> float:
        return self.uniform(1.0 - amount, 1.0 + amount)

    def max_child_diameter(self, parent: _Node) -> float:
        """A child's widest point (its start) stays below its parent's narrowest (its end)."""
        t = self.p.taper
        return 0.97 * parent.diameter * (1 - t / 2) / (1 + t / 2)

    def widest_radius(self, diameter: float) -> float:
        return diameter * (1 + self.p.taper / 2) / 2

    def add(self, node: _Node) -> int:
        self.nodes.append(node)
        self.starts = np.vstack([self.starts, node.start])
        self.ends = np.vstack([self.ends, node.end])
        self.widest = np.append(self.widest, self.widest_radius(node.diameter))
        if node.parent is not None:
            self.nodes[node.parent].children.append(len(self.nodes) - 1)
        return len(self.nodes) - 1

    # -- the named tree ---------------------------------------------------------------------------

    def grow_named(self) -> list[int]:
        index: dict[str, int] = {}
        for name, parent_name, kind, lobe, direction, diameter, length in ANATOMY:
            parent = self.nodes[index[parent_name]] if parent_name else None
            generation = 0 if parent is None else parent.generation + (kind != "trunk")
            if parent is None:  # the trachea defines the frame's z axis
                direction = np.array(direction, dtype=float)
                diameter = WEIBEL_DIAMETER_MM[0] * self.spread(self.p.diameter_spread / 2)
                length = WEIBEL_LENGTH_MM[0] * self.spread(self.p.length_spread / 4)
            elif name in MAIN_BRONCHI:
                main = MAIN_BRONCHI[name]
                tilt = math.radians(self.uniform(*main["angle_deg"]))
                lean = _unit(np.array(main["lean"]) - np.dot(main["lean"], parent.direction) * parent.direction)
                direction = math.cos(tilt) * parent.direction + math.sin(tilt) * lean
                diameter = WEIBEL_DIAMETER_MM[1] * main["width"] * self.spread(self.p.diameter_spread / 2)
                length = main["length_mm"] * self.spread(self.p.length_spread / 4)
            else:
                direction = self.jittered(_unit(direction))
                diameter = (diameter or WEIBEL_DIAMETER_MM[generation]) * self.spread(self.p.diameter_spread)
                length = (length or WEIBEL_LENGTH_MM[generation]) * self.spread(self.p.length_spread)
            if parent is not None:
                diameter = min(diameter, self.max_child_diameter(parent))
            start = np.zeros(3) if parent is None else parent.end
            index[name] = self.add(_Node(name, kind, generation, lobe, index.get(parent_name), start,
                                         direction, length, diameter))
        return [index[a[0]] for a in ANATOMY if a[2] == "segmental"]

    def jittered(self, direction: np.ndarray) -> np.ndarray:
        axis = _rotate(_perpendicular(direction), direction, self.uniform(0, 2 * math.pi))
        return _rotate(direction, axis, math.radians(self.p.direction_jitter_deg * float(self.rng.random())))

    # -- dichotomous division below segmental --------------------------------------------------

    def grow_distal(self, segmental: list[int]) -> None:
        queue = list(segmental)
        while queue:
            i = queue.pop(0)
            if self.nodes[i].generation < self.p.generations:
                queue.extend(self.divide(i))

    def divide(self, i: int) -> list[int]:
        parent = self.nodes[i]
        g = parent.generation + 1
        major_flow = 0.5 + self.p.flow_asymmetry * float(self.rng.random())
        angle = horsfield_angle(g)
        skew = 2 * major_flow - 1  # 0 for an even split
        daughters = []  # (angle from the parent axis in rad, length, diameter): major, then minor
        for flow, side in ((major_flow, -1.0), (1 - major_flow, 1.0)):
            theta = angle * (1 + 1.5 * side * skew) + self.uniform(-1, 1) * self.p.angle_jitter_deg
            d = (parent.diameter * WEIBEL_DIAMETER_MM[g] / WEIBEL_DIAMETER_MM[g - 1] * (2 * flow) ** (1 / 3)
                 * self.spread(self.p.diameter_spread / 2))
            daughters.append((math.radians(theta), WEIBEL_LENGTH_MM[g] * self.spread(self.p.length_spread),
                              min(d, self.max_child_diameter(parent))))

        # Candidate plane normals: the parent's plane turned about the parent axis by 90° + k·30°
        # (all offset by one random turn of up to ±15°).
        ref = parent.plane_normal if parent.plane_normal is not None else _perpendicular(parent.direction)
        offset = self.uniform(-15, 15)
        turns = [90.0 + offset + k * 360.0 / ROTATION_CANDIDATES for k in range(ROTATION_CANDIDATES)]
        normals = [_rotate(ref, parent.direction, math.radians(t)) for t in turns]
        dirs = np.array([[_rotate(parent.direction, n, sign * th) for sign, (th, _, _) in zip((1, -1), daughters)]
                         for n in normals])  # (candidates, 2, 3)
        others = self.neighbours(parent, max(length for _, length, _ in daughters))
        gaps = np.stack([self.daughter_gap(parent, others, dirs[:, j], length, d)
                         for j, (_, length, d) in enumerate(daughters)], axis=1)  # (candidates, 2)
        # The plane turn matters modulo 180° (the mirror plane holds the same pair, sides swapped).
        off_90 = np.array([abs(((t % 180.0) - 90.0)) for t in turns]) if parent.plane_normal is not None else 0.0
        # rounded, so a last-bit difference between machines cannot flip a near tie
        score = np.minimum(np.round(gaps.min(axis=1), 6), CLEARANCE_ENOUGH_MM) - off_90 / 90.0 * CLEARANCE_ENOUGH_MM
        k = int(np.argmax(score))

        # A daughter that still hits another airway is shortened; one that cannot fit at all ends the
        # airway here (no division), as in space-filling models where a region is full.
        lengths = []
        for j, (_, length, d) in enumerate(daughters):
            fits = [f for f in SHORTENINGS if (gaps[k, j] if f == 1.0 else self.daughter_gap(
                parent, others, dirs[k: k + 1, j], f * length, d)[0]) >= 0]
            if not fits:
                return []
            lengths.append(fits[0] * length)

        suffixes = ("a", "b") if parent.kind == "segmental" else (".1", ".2")
        return [
            self.add(_Node(parent.name + suffix, "distal", g, parent.lobe, i, parent.end, dirs[k, j], length, d,
                           plane_normal=normals[k]))
            for j, (suffix, length, (_, _, d)) in enumerate(zip(suffixes, lengths, daughters))
        ]

    def neighbours(self, parent: _Node, reach: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Placed airways (start, end, widest radius) near the division at the parent's end, leaving
        out those that meet there (the parent and its existing children)."""
        at_division = (np.linalg.norm(self.starts - parent.end, axis=1) < 1e-9) | (
            np.linalg.norm(self.ends - parent.end, axis=1) < 1e-9)
        near = ~at_division & (segment_distance(parent.end, parent.end + reach * parent.direction,
                                                self.starts, self.ends) < 2 * reach + 20.0)
        return self.starts[near], self.ends[near], self.widest[near]

    def daughter_gap(self, parent: _Node, others, dirs: np.ndarray, length: float, diameter: float) -> np.ndarray:
        """Per candidate direction (n, 3): the smallest gap (mm) between the daughter's lumen and any
        other airway's, or the mediastinum (trachea, heart, great vessels: no place for a lung's airways)."""
        q0, q1, rq = others
        p0 = parent.end + parent.diameter / 2 * dirs  # the first stretch lies in the division's own lumen
        p1 = parent.end + length * dirs
        dist = segment_distance(p0[:, None], p1[:, None], q0[None], q1[None])  # (candidates, others)
        gap = np.min(dist - self.widest_radius(diameter) - rq[None], axis=1, initial=np.inf)
        side = 1.0 if parent.lobe.startswith("L") else -1.0
        return np.minimum(gap, side * p1[:, 0] - MEDIASTINUM_HALF_WIDTH_MM)

    # -- the nodule ---------------------------------------------------------------------------------

    def place_nodule(self) -> tuple[int, np.ndarray]:
        """The airway (index) the nodule sits beyond, and its centre: of the segment's airways of the
        nodule's generation, the one farthest from the carina whose nodule clears every other airway
        (the clearest one if none does)."""
        r = self.p.nodule_radius_mm
        seg = self.p.nodule_segment
        candidates = [i for i, n in enumerate(self.nodes) if n.generation == self.p.nodule_generation
                      and (n.name == seg or n.name.startswith(seg) and not n.name[len(seg)].isdigit())]
        if not candidates:
            raise ValueError(f"no generation-{self.p.nodule_generation} airway in segment {seg!r}")
        carina = self.nodes[0].end
        ranked = []  # (clears everything, distance from the carina or gap, index, centre)
        for i in candidates:
            n = self.nodes[i]
            center = n.end + 0.8 * r * n.direction  # the airway ends 1/5 of a radius inside the lesion
            keep = np.ones(len(self.nodes), dtype=bool)
            keep[[i] + self.descendants(i)] = False
            dist = point_segment_distance(center, self.starts[keep], self.ends[keep])
            gap = round(float(np.min(dist - self.widest[keep])) - r, 6)
            ranked.append((gap >= 0, round(float(np.linalg.norm(center - carina)), 6) if gap >= 0 else gap, -i, center))
        *_, minus_i, center = max(ranked, key=lambda x: x[:3])
        return -minus_i, center

    def descendants(self, i: int) -> list[int]:
        out, todo = [], list(self.nodes[i].children)
        while todo:
            c = todo.pop()
            out.append(c)
            todo.extend(self.nodes[c].children)
        return out


def _mm(x) -> list | float:
    """Stored precision: 1 µm, without negative zeros."""
    return (np.round(np.asarray(x, dtype=float), 3) + 0.0).tolist()


def generate(params: PhantomParams = PhantomParams()) -> Airway:
    grower = _Grower(params)
    grower.grow_distal(grower.grow_named())
    nodule_node, center = grower.place_nodule()
    removed = set(grower.descendants(nodule_node))
    kept = [i for i in range(len(grower.nodes)) if i not in removed]
    new_id = {old: new for new, old in enumerate(kept)}
    t = params.taper
    branches = []
    for old in kept:
        n = grower.nodes[old]
        branches.append(Branch(
            id=new_id[old], name=n.name, kind=n.kind, generation=n.generation, lobe=n.lobe,
            parent=None if n.parent is None else new_id[n.parent],
            children=tuple(new_id[c] for c in n.children if c in new_id),
            points=np.array(_mm([n.start, n.end])),
            radii=np.array(_mm([n.diameter * (1 + t / 2) / 2, n.diameter * (1 - t / 2) / 2])),
        ))
    nodule = Nodule(np.array(_mm(center)), float(params.nodule_radius_mm), new_id[nodule_node])
    return Airway(branches, nodule, {"module": "backend_sim.phantom", "params": asdict(params)})


def params_of(airway: Airway) -> PhantomParams:
    """The parameters a phantom file says it was generated with."""
    return PhantomParams(**airway.generator["params"])


# -- looking at it -----------------------------------------------------------------------------------

def generation_table(airway: Airway) -> list[dict]:
    """Per Weibel generation: count, mean diameter and length (trunks left out: Weibel's model has no
    place for them) next to Weibel's figures, and the mean branching angle next to Horsfield's."""
    rows = []
    for g in range(max(b.generation for b in airway.branches) + 1):
        bs = [b for b in airway.branches if b.generation == g and b.kind != "trunk"]
        angles = [airway.branching_angle(b.id) for b in bs if b.parent is not None]
        rows.append({
            "generation": g, "count": len(bs),
            "diameter_mm": round(float(np.mean([b.diameter for b in bs])), 2),
            "weibel_diameter_mm": WEIBEL_DIAMETER_MM[g],
            "length_mm": round(float(np.mean([b.length for b in bs])), 2),
            "weibel_length_mm": WEIBEL_LENGTH_MM[g],
            "angle_deg": round(float(np.mean(angles)), 1) if angles else None,
            "horsfield_angle_deg": horsfield_angle(g) if g else None,
        })
    return rows


def scope_reach(airway: Airway) -> dict:
    """Along the route from the trachea to the nodule: the last branch wide enough for the scope's
    body, how deep its tip gets, and how far the forceps must go on from there to the lesion."""
    route = airway.route(airway.path("trachea", airway.nodule.branch), step=0.5)
    narrow = np.nonzero(route.diameter < SCOPE_DIAMETER_MM)[0]
    stop = int(narrow[0]) if len(narrow) else len(route.s) - 1
    to_nodule = float(np.linalg.norm(airway.nodule.center - route.points[-1])) - airway.nodule.radius
    return {
        "scope_reaches": airway.branch(int(route.branch[max(stop - 1, 0)])).name,
        "scope_depth_mm": round(float(route.s[stop]), 1),
        "route_length_mm": round(float(route.s[-1]), 1),
        "forceps_beyond_scope_mm": round(float(route.s[-1] - route.s[stop]) + max(0.0, to_nodule), 1),
    }


LOBE_COLOURS_BGR = {None: (200, 200, 200), "RUL": (80, 170, 250), "RML": (120, 220, 120), "RLL": (230, 160, 80),
                    "LUL": (210, 120, 220), "LLL": (90, 200, 230)}


def _subtree(airway: Airway, root: int) -> list[int]:
    ids, todo = [], [root]
    while todo:
        ids.append(todo.pop())
        todo.extend(airway.branches[ids[-1]].children)
    return ids


def render_png(airway: Airway, out: str | Path, scale: float = 3.0) -> None:
    """Coronal (from the front: patient's right on the image's left) and sagittal (from the patient's
    right: anterior on the left) projections; tubes drawn far to near, shaded by depth."""
    import cv2

    pts = np.concatenate([b.points for b in airway.branches])
    lo, hi = pts.min(axis=0) - 15, pts.max(axis=0) + 15
    # view: (horizontal axis, sign, depth axis, sign toward the viewer)
    views = [("coronal (front view)", 0, 1.0, 1, 1.0), ("sagittal (from the right)", 1, -1.0, 0, -1.0)]
    h = int((hi[2] - lo[2]) * scale) + 60
    panels = []
    for title, ax, sign, depth_ax, toward in views:
        span = hi[ax] - lo[ax]
        w = int(span * scale) + 40
        img = np.full((h, w, 3), 255, np.uint8)

        def px(p, ax=ax, sign=sign, span=span):
            u = (p[ax] - lo[ax]) if sign > 0 else (hi[ax] - p[ax])
            return int(round(20 + u * scale)), int(round(40 + (p[2] - lo[2]) * scale))

        order = sorted(airway.branches, key=lambda b: toward * b.points.mean(axis=0)[depth_ax])
        dmin, dmax = lo[depth_ax], hi[depth_ax]
        for b in order:
            near = (toward * (b.points.mean(axis=0)[depth_ax] - (dmin if toward > 0 else dmax))) / (dmax - dmin)
            shade = 0.55 + 0.45 * float(np.clip(near, 0, 1))
            colour = tuple(int(c * shade) for c in LOBE_COLOURS_BGR[b.lobe])
            for p, q, r in zip(b.points[:-1], b.points[1:], b.radii[:-1]):
                thick = max(1, int(round(2 * r * scale)))
                cv2.line(img, px(p), px(q), (60, 60, 60), thick + 2, cv2.LINE_AA)
                cv2.line(img, px(p), px(q), colour, thick, cv2.LINE_AA)
        n = airway.nodule
        cv2.circle(img, px(n.center), int(n.radius * scale), (40, 40, 220), -1, cv2.LINE_AA)
        for b in airway.branches:  # each segment's name at the centre of its territory
            if b.kind == "segmental":
                ends = [airway.branches[i].points[-1] for i in _subtree(airway, b.id)]
                u, v = px(np.mean(ends, axis=0))
                for colour, weight in (((255, 255, 255), 4), ((0, 0, 0), 1)):
                    cv2.putText(img, b.name, (u - 14, v + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, weight, cv2.LINE_AA)
        cv2.putText(img, title, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        left, right = ("R", "L") if ax == 0 else ("A", "P")
        cv2.putText(img, left, (8, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2, cv2.LINE_AA)
        cv2.putText(img, right, (w - 22, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 0), 2, cv2.LINE_AA)
        if ax == 0:  # legend
            keys = [(lobe, LOBE_COLOURS_BGR[lobe]) for lobe in LOBES] + [("nodule", (40, 40, 220))]
            for k, (label, colour) in enumerate(keys):
                u, v = w - 100, h - 20 - 22 * (len(keys) - 1 - k)
                cv2.rectangle(img, (u, v - 12), (u + 16, v + 2), colour, -1)
                cv2.putText(img, label, (u + 22, v), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.line(img, (20, h - 15), (20 + int(50 * scale), h - 15), (0, 0, 0), 2)
        cv2.putText(img, "50 mm", (25, h - 22), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(img)
    cv2.imwrite(str(out), np.hstack([panels[0], np.full((h, 6, 3), 160, np.uint8), panels[1]]))


def bench(airway: Airway, repeats: int = 200) -> dict:
    """Query speed (µs per call, median of `repeats`), with the floor of one numpy pass over all
    segment endpoints (the least a brute-force nearest-point query can cost)."""
    rng = np.random.default_rng(0)
    pts = np.concatenate([b.points for b in airway.branches])
    one = pts[rng.integers(len(pts))] + rng.normal(0, 2, 3)
    many = pts[rng.integers(len(pts), size=1000)] + rng.normal(0, 2, (1000, 3))
    ends = np.concatenate([b.points[1:] for b in airway.branches])
    here = airway.branch(airway.nodule.branch)
    local = [here.id, here.parent, *here.children]
    target = airway.nodule.branch

    def timed(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return round(float(np.median(times)) * 1e6, 1)

    return {
        "branches": len(airway.branches), "segments": int(len(ends)),
        "floor_numpy_pass_us": timed(lambda: np.argmin(np.einsum("ij,ij->i", ends - one, ends - one))),
        "nearest_1_point_us": timed(lambda: airway.nearest(one)),
        "nearest_1_point_among_3_branches_us": timed(lambda: airway.nearest(one, among=local)),
        "nearest_20_points_us": timed(lambda: airway.nearest(many[:20])),  # e.g. the rod's nodes
        "nearest_20_points_among_3_branches_us": timed(lambda: airway.nearest(many[:20], among=local)),
        "inside_1_point_us": timed(lambda: airway.inside(one)),
        "nearest_1000_points_us": timed(lambda: airway.nearest(many)),
        "inside_1000_points_us": timed(lambda: airway.inside(many)),
        "path_trachea_to_nodule_us": timed(lambda: airway.path("trachea", target)),
        "route_1mm_trachea_to_nodule_us": timed(lambda: airway.route(airway.path("trachea", target))),
        "load_default_file_ms": round(timed(Airway.load) / 1e3, 2),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m backend_sim.phantom", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--generations", type=int, default=PhantomParams.generations)
    ap.add_argument("--out", help="write the phantom JSON here (e.g. resources/phantom/default.json)")
    ap.add_argument("--png", help="write coronal and sagittal projections here")
    ap.add_argument("--stats", action="store_true", help="print per-generation figures and the nodule")
    ap.add_argument("--bench", action="store_true", help="print query speed figures (JSON)")
    args = ap.parse_args(argv)
    airway = generate(PhantomParams(seed=args.seed, generations=args.generations))
    if args.out:
        Path(args.out).write_text(airway.to_json(), encoding="utf-8")
    if args.png:
        render_png(airway, args.png)
    if args.stats:
        n = airway.nodule
        b = airway.branch(n.branch)
        print(json.dumps({
            "branches": len(airway.branches),
            "generations": generation_table(airway),
            "nodule": {"center_mm": n.center.tolist(), "radius_mm": n.radius, "beyond": b.name,
                       "lobe": b.lobe, "generation": b.generation, "airway_diameter_mm": round(b.diameter, 2),
                       **scope_reach(airway)},
        }, indent=1))
    if args.bench:
        print(json.dumps(bench(airway), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
