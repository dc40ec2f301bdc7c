"""The airway phantom: a bronchial tree of named branches with centerlines and lumen radii, and a
target nodule. The data model, its JSON file format and the geometric queries that the simulator,
the camera renderer, the navigation map and the planner share. Qt-free, numpy only.

Frame (all lengths in mm): origin at the centre of the tracheal lumen at its upper end; +x toward
the patient's left, +y anterior, +z caudal (down the trachea). Right-handed. The tracheal axis is +z.

A branch is an airway between two divisions. Its centerline is a polyline from its proximal to its
distal end, with the lumen radius at each point (linear in between); a child starts where its parent
ends. `generation` is Weibel's order, the one his morphometry and clinicians count: 0 trachea,
1 main bronchi, 2 lobar, 3 segmental, one more per division below. A `trunk` (the bronchus
intermedius, the basal trunks, the left upper division and lingular bronchus, the RB8-10/RB9-10/
LB9-10 common trunks) continues its parent's airway toward segmental bronchi and keeps its
parent's generation; every other child has its parent's generation + 1.

The lumen is the union of the branches' tapered tubes with rounded joints: a point is inside when it
is closer to some centerline segment than the radius interpolated at its projection on that segment.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Iterable

import msgspec
import numpy as np

import resources
from resources import ConfigError

FORMAT = "bronchoconsole-airway"
VERSION = 1
FRAME = {
    "units": "mm",
    "origin": "centre of the tracheal lumen at its upper end",
    "x": "patient left",
    "y": "anterior",
    "z": "caudal (down the trachea)",
}
DEFAULT_RESOURCE = "phantom/default.json"
KINDS = ("trachea", "main", "lobar", "trunk", "segmental", "distal")
LOBES = ("RUL", "RML", "RLL", "LUL", "LLL")


class AirwayFileError(ConfigError):
    """A phantom file that cannot be used; the message names the file and the offending field."""


@dataclass(frozen=True, eq=False)
class Branch:
    id: int
    name: str
    kind: str  # one of KINDS
    generation: int  # Weibel order, see the module docstring
    lobe: str | None  # one of LOBES; None for the trachea, main bronchi and bronchus intermedius
    parent: int | None
    children: tuple[int, ...]
    points: np.ndarray  # (n >= 2, 3) mm, proximal to distal
    radii: np.ndarray  # (n,) mm, lumen radius at each point

    @cached_property
    def arc(self) -> np.ndarray:
        """Arc length (mm) at each point, from 0 at the proximal end."""
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    @property
    def diameter(self) -> float:
        """Mean lumen diameter along the branch (mm), arc-length weighted."""
        r = 0.5 * (self.radii[1:] + self.radii[:-1])
        return float(2.0 * np.sum(r * np.diff(self.arc)) / self.length)

    @property
    def direction(self) -> np.ndarray:
        """Unit tangent at the proximal end: the way into this branch from its parent."""
        d = self.points[1] - self.points[0]
        return d / np.linalg.norm(d)

    @property
    def end_direction(self) -> np.ndarray:
        """Unit tangent at the distal end, where the children start."""
        d = self.points[-1] - self.points[-2]
        return d / np.linalg.norm(d)

    def point_at(self, s) -> np.ndarray:
        """Centerline point(s) at arc length s (mm, clamped to the branch)."""
        s = np.asarray(s, dtype=float)
        return np.stack([np.interp(s, self.arc, self.points[:, k]) for k in range(3)], axis=-1)

    def radius_at(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=float), self.arc, self.radii)


@dataclass(frozen=True)
class Nodule:
    center: np.ndarray  # (3,) mm
    radius: float  # mm
    branch: int  # the airway it sits beyond (the last one leading to it)


@dataclass(frozen=True)
class Nearest:
    """The nearest centerline point to each query point; arrays shaped like the query's leading axes."""

    branch: np.ndarray  # branch id
    s: np.ndarray  # arc length along that branch, mm
    distance: np.ndarray  # mm
    radius: np.ndarray  # lumen radius there, mm
    point: np.ndarray  # (..., 3) the centerline point


@dataclass(frozen=True)
class Route:
    """A path's centerline sampled in the direction of travel. At a junction the point repeats (same s)
    with the radius of the branch left and then of the branch entered."""

    s: np.ndarray  # (n,) distance travelled, mm
    points: np.ndarray  # (n, 3)
    radius: np.ndarray  # (n,) lumen radius, mm
    branch: np.ndarray  # (n,) branch id

    @property
    def diameter(self) -> np.ndarray:
        return 2.0 * self.radius


class Airway:
    """A bronchial tree with its nodule. `load` and `from_dict` validate; the generator, whose output
    a test loads back, builds one directly."""

    def __init__(self, branches: Iterable[Branch], nodule: Nodule, generator: dict[str, Any] | None = None):
        self.branches: tuple[Branch, ...] = tuple(branches)
        self.nodule = nodule
        self.generator = dict(generator or {})
        self._by_name = {b.name: b for b in self.branches}
        # Every centerline segment of the tree, flattened, for vectorized queries. Coordinates are
        # taken relative to the tree's centroid so the expanded distance formula keeps its precision.
        a = np.concatenate([b.points[:-1] for b in self.branches])
        b_ = np.concatenate([b.points[1:] for b in self.branches])
        self._origin = a.mean(axis=0)
        self._a = a - self._origin
        self._d = b_ - a
        self._len2 = np.einsum("ij,ij->i", self._d, self._d)
        self._r0 = np.concatenate([b.radii[:-1] for b in self.branches])
        self._dr = np.concatenate([np.diff(b.radii) for b in self.branches])
        self._all = self._pack(np.arange(len(self._a)))
        self._seg_branch = np.concatenate([np.full(len(b.points) - 1, b.id) for b in self.branches])
        self._seg_s0 = np.concatenate([b.arc[:-1] for b in self.branches])
        counts = [len(b.points) - 1 for b in self.branches]
        starts = np.concatenate([[0], np.cumsum(counts)])
        self._seg_range = [np.arange(starts[i], starts[i + 1]) for i in range(len(self.branches))]

    # -- files ---------------------------------------------------------------------------------

    @classmethod
    def load(cls, file: str | Path | None = None) -> "Airway":
        """The phantom in `file`, or the default one shipped in resources/."""
        file = resources.path(DEFAULT_RESOURCE) if file is None else Path(file)
        try:
            text = Path(file).read_text(encoding="utf-8")
        except OSError as exc:
            raise AirwayFileError(f"cannot read airway file {file}: {exc.strerror}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise AirwayFileError(f"{file}: not JSON: {exc}") from None
        return cls.from_dict(data, source=str(file))

    @classmethod
    def from_dict(cls, data: Any, source: str = "airway") -> "Airway":
        return _parse(data, source)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "frame": FRAME,
            "generator": self.generator,
            "nodule": {"center": self.nodule.center.tolist(), "radius": self.nodule.radius,
                       "branch": self.nodule.branch},
            "branches": [
                {"id": b.id, "name": b.name, "kind": b.kind, "generation": b.generation, "lobe": b.lobe,
                 "parent": b.parent, "children": list(b.children), "points": b.points.tolist(),
                 "radii": b.radii.tolist()}
                for b in self.branches
            ],
        }

    def to_json(self) -> str:
        """The file text: one branch per line, so a regenerated phantom diffs line by line."""
        data = self.to_dict()
        branches = data.pop("branches")
        head = [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in data.items()]
        body = ",\n".join(f"    {json.dumps(b)}" for b in branches)
        return "{\n" + "\n".join(head) + '\n  "branches": [\n' + body + "\n  ]\n}\n"

    # -- the graph -----------------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.branches)

    def branch(self, key: int | str) -> Branch:
        """A branch by id or by name ("RB6", "LB1+2", "RB1a.2")."""
        if isinstance(key, str):
            if key not in self._by_name:
                raise KeyError(f"no airway branch named {key!r}")
            return self._by_name[key]
        if not 0 <= key < len(self.branches):
            raise KeyError(f"no airway branch with id {key}")
        return self.branches[key]

    def children(self, key: int | str) -> tuple[Branch, ...]:
        """The branches that start at this branch's distal end; each one's `direction` is its way in."""
        return tuple(self.branches[c] for c in self.branch(key).children)

    def branching_angle(self, key: int | str) -> float:
        """Degrees between the parent's distal tangent and this branch's proximal tangent."""
        b = self.branch(key)
        if b.parent is None:
            raise ValueError(f"{b.name} has no parent")
        cos = float(np.dot(self.branches[b.parent].end_direction, b.direction))
        return math.degrees(math.acos(min(1.0, max(-1.0, cos))))

    def lineage(self, key: int | str) -> list[int]:
        """Branch ids from this branch up to the trachea."""
        ids = [self.branch(key).id]
        while self.branches[ids[-1]].parent is not None:
            ids.append(self.branches[ids[-1]].parent)
        return ids

    def path(self, start: int | str, goal: int | str) -> list[int]:
        """Branch ids from start to goal through the tree (up to their common ancestor, then down)."""
        up, down = self.lineage(start), self.lineage(goal)
        on_down = set(down)
        common = next(i for i in up if i in on_down)
        return up[: up.index(common) + 1] + down[: down.index(common)][::-1]

    def route(self, path: list[int], step: float = 1.0) -> Route:
        """The centerline along a path of adjacent branches (as `path` returns it), sampled every
        <= step mm, with the lumen radius there. A branch where the path turns from going up to going
        down (the common ancestor) is not travelled: the path only passes its distal end."""
        path = [self.branch(k).id for k in path]
        for a, b in zip(path, path[1:]):
            if self.branches[b].parent != a and self.branches[a].parent != b:
                raise ValueError(f"{self.branches[a].name} and {self.branches[b].name} are not adjacent")
        s_all, p_all, r_all, id_all, travelled = [], [], [], [], 0.0
        for i, bid in enumerate(path):
            b = self.branches[bid]
            came_from_child = i > 0 and self.branches[path[i - 1]].parent == bid
            goes_to_child = i + 1 < len(path) and self.branches[path[i + 1]].parent == bid
            goes_up = i + 1 < len(path) and b.parent == path[i + 1]
            if came_from_child and goes_to_child:
                continue
            s_local = np.linspace(0.0, b.length, max(1, math.ceil(b.length / step)) + 1)
            along = s_local[::-1] if (goes_up or came_from_child) else s_local
            s_all.append(travelled + s_local)
            p_all.append(b.point_at(along))
            r_all.append(b.radius_at(along))
            id_all.append(np.full(len(s_local), bid))
            travelled += b.length
        return Route(np.concatenate(s_all), np.concatenate(p_all), np.concatenate(r_all), np.concatenate(id_all))

    # -- geometry ------------------------------------------------------------------------------

    def nearest(self, points, among: Iterable[int | str] | None = None) -> Nearest:
        """The nearest centerline point to each point (..., 3), optionally only among some branches
        (e.g. the current one and its neighbours, for tracking)."""
        p, lead = self._flat(points)
        if among is None:
            seg = self._search(p, self._all, deepest=False)
        else:  # a handful of segments: project on each directly
            segs = np.concatenate([self._seg_range[self.branch(k).id] for k in among])
            w = p[:, None, :] - self._a[segs]
            t = np.minimum(np.maximum(np.einsum("nkj,kj->nk", w, self._d[segs]) / self._len2[segs], 0.0), 1.0)
            off = w - t[..., None] * self._d[segs]
            seg = segs[np.argmin(np.einsum("nkj,nkj->nk", off, off), axis=1)]
        t, foot, dist = self._exact(p, seg)
        return Nearest(
            branch=self._seg_branch[seg].reshape(lead),
            s=(self._seg_s0[seg] + t * np.sqrt(self._len2[seg])).reshape(lead),
            distance=dist.reshape(lead),
            radius=(self._r0[seg] + t * self._dr[seg]).reshape(lead),
            point=(foot + self._origin).reshape(lead + (3,)),
        )

    def clearance(self, points) -> np.ndarray:
        """How deep each point is inside the lumen (mm): the largest (local radius − distance) over all
        centerline segments; negative outside, by about the distance to the nearest wall."""
        p, lead = self._flat(points)
        seg = self._search(p, self._all, deepest=True)
        t, _, dist = self._exact(p, seg)
        return (self._r0[seg] + t * self._dr[seg] - dist).reshape(lead)

    def inside(self, points) -> np.ndarray:
        """Whether each point is inside the airway lumen."""
        return self.clearance(points) > 0.0

    # -- internals -----------------------------------------------------------------------------

    def _flat(self, points) -> tuple[np.ndarray, tuple[int, ...]]:
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must have a last axis of 3, got shape {p.shape}")
        return p.reshape(-1, 3) - self._origin, p.shape[:-1]

    def _pack(self, segs: np.ndarray) -> tuple[np.ndarray, ...]:
        """Per-segment data for `_search`: a (4, 2m) matrix such that [q, 1] @ it gives (q − a)·d in
        the first m columns and |a|² − 2 q·a in the last m, then 1/|d|², |d|², r0, dr."""
        a, d = self._a[segs], self._d[segs]
        product = np.vstack([np.hstack([d.T, -2.0 * a.T]),
                             np.concatenate([-np.einsum("ij,ij->i", a, d), np.einsum("ij,ij->i", a, a)])])
        return product, 1.0 / self._len2[segs], self._len2[segs], self._r0[segs], self._dr[segs]

    @staticmethod
    def _search(p: np.ndarray, packed: tuple[np.ndarray, ...], deepest: bool, chunk_elems: int = 1 << 15) -> np.ndarray:
        """Per point, the index of the nearest segment (or, if deepest, of the one the point is deepest
        inside). |q − a − t d|² = |q|² + |a|² − 2 q·a − t (2 (q − a)·d − t |d|²) comes out of one matrix
        product, so no (points × segments × 3) array is built; `_exact` then recomputes the winner
        without the expansion's rounding."""
        product, inv_len2, len2, r0, dr = packed
        m = len(len2)
        out = np.empty(len(p), dtype=int)
        rows = max(1, chunk_elems // m)
        for lo in range(0, len(p), rows):
            q = p[lo: lo + rows]
            terms = np.hstack([q, np.ones((len(q), 1))]) @ product
            q_dot_d, base = terms[:, :m], terms[:, m:]
            t = np.minimum(np.maximum(q_dot_d * inv_len2, 0.0), 1.0)
            d2 = base - t * (2.0 * q_dot_d - t * len2)  # minus |q|², the same for every segment
            if deepest:
                d2 += np.einsum("ij,ij->i", q, q)[:, None]
                out[lo: lo + rows] = np.argmax(r0 + t * dr - np.sqrt(np.maximum(d2, 0.0)), axis=1)
            else:
                out[lo: lo + rows] = np.argmin(d2, axis=1)
        return out

    def _exact(self, p: np.ndarray, seg: np.ndarray):
        """For point i on segment seg[i]: projection parameter, foot point, distance."""
        a, d = self._a[seg], self._d[seg]
        t = np.minimum(np.maximum(np.einsum("ij,ij->i", p - a, d) / self._len2[seg], 0.0), 1.0)
        foot = a + t[:, None] * d
        return t, foot, np.sqrt(np.einsum("ij,ij->i", p - foot, p - foot))


# -- the file format: its types in msgspec Structs, its structure checked field by field ---------

class _BranchRecord(msgspec.Struct):
    id: int
    name: str
    kind: str
    generation: int
    lobe: str | None
    parent: int | None
    children: list[int]
    points: list[resources.Vector]
    radii: list[float]


class _NoduleRecord(msgspec.Struct):
    center: resources.Vector
    radius: float
    branch: int


class _AirwayRecord(msgspec.Struct):
    format: str
    version: int
    frame: dict
    generator: dict
    branches: list[_BranchRecord]
    nodule: _NoduleRecord


def _parse(data: Any, source: str) -> Airway:
    def fail(field: str, problem: str):
        raise AirwayFileError(f"{source}: {field}: {problem}")

    if not isinstance(data, dict):
        fail("(top level)", "expected an object")
    if data.get("format") != FORMAT:
        fail("format", f"expected {FORMAT!r}, got {data.get('format')!r:.60}")
    try:
        record = msgspec.convert(data, _AirwayRecord)
    except msgspec.ValidationError as exc:
        field, problem = resources.located(exc)
        fail(field or "(top level)", problem)
    if record.version != VERSION:
        fail("version", f"unsupported version {record.version} (this build reads {VERSION})")
    if record.frame != FRAME:
        fail("frame", f"expected {FRAME}, got {record.frame}")
    if not record.branches:
        fail("branches", "empty")

    def finite(values, field: str) -> np.ndarray:
        arr = np.array(values, dtype=float)
        if not np.all(np.isfinite(arr)):
            fail(field, "expected finite numbers")
        return arr

    raw = record.branches
    branches: list[Branch] = []
    names: set[str] = set()
    for i, rb in enumerate(raw):
        w = f"branches[{i}]"
        if rb.id != i:
            fail(f"{w}.id", f"expected {i} (ids are the list positions)")
        if not rb.name or rb.name in names:
            fail(f"{w}.name", f"{rb.name!r} is empty or not unique")
        names.add(rb.name)
        if rb.kind not in KINDS:
            fail(f"{w}.kind", f"{rb.kind!r} is not one of {', '.join(KINDS)}")
        if rb.lobe is not None and rb.lobe not in LOBES:
            fail(f"{w}.lobe", f"{rb.lobe!r} is not one of {', '.join(LOBES)} or null")
        parent = rb.parent
        if (parent is None) != (i == 0):
            fail(f"{w}.parent", "only the first branch (the trachea) has no parent")
        if parent is not None and not 0 <= parent < i:
            fail(f"{w}.parent", f"{parent} must be the id of an earlier branch")
        if not all(i < c < len(raw) for c in rb.children):
            fail(f"{w}.children", f"expected ids of later branches, got {rb.children!r:.60}")
        points = finite(rb.points, f"{w}.points").reshape(-1, 3)
        if len(points) < 2 or np.any(np.linalg.norm(np.diff(points, axis=0), axis=1) <= 0):
            fail(f"{w}.points", "needs at least 2 points, no two consecutive ones equal")
        radii = finite(rb.radii, f"{w}.radii")
        if len(radii) != len(points) or np.any(radii <= 0):
            fail(f"{w}.radii", f"expected {len(points)} positive numbers (one per point)")
        if parent is not None:
            up = branches[parent]
            if i not in raw[parent].children:
                fail(f"{w}.parent", f"branch {parent} does not list {i} among its children")
            if not up.generation <= rb.generation <= up.generation + 1:
                fail(f"{w}.generation", f"{rb.generation} must be the parent's ({up.generation}) or one more")
            if np.linalg.norm(points[0] - up.points[-1]) > 1e-6:
                fail(f"{w}.points", f"must start where branch {parent} ends, {up.points[-1].tolist()}")
        branches.append(Branch(i, rb.name, rb.kind, rb.generation, rb.lobe, parent, tuple(rb.children), points,
                               radii))
    for b in branches:
        for c in b.children:
            if branches[c].parent != b.id:
                fail(f"branches[{b.id}].children", f"{c} has parent {branches[c].parent}, not {b.id}")

    nodule = record.nodule
    center = finite(nodule.center, "nodule.center")
    if not nodule.radius > 0:
        fail("nodule.radius", f"must be positive, got {nodule.radius}")
    if not 0 <= nodule.branch < len(branches):
        fail("nodule.branch", f"{nodule.branch} is not a branch id")
    return Airway(branches, Nodule(center, float(nodule.radius), nodule.branch), record.generator)
