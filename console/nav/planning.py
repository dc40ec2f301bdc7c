"""Path planning on the airway tree: from the trachea to the airway nearest a target, where the
scope must stop and how the forceps go on from there. Qt-free, numpy only; console.nav.airway's frame
and units (mm; +x patient left, +y anterior, +z caudal).

    p = plan(airway)                         # to the phantom's nodule
    p = plan(airway, point)                  # to any point (e.g. picked on the map, see `snap`)
    p.names                                  # ('trachea', 'RMB', 'RUL', 'RB2', 'RB2a', ...)
    p.stop_name, p.scope_stop_s              # 'RB2', 178.3: the scope stops at RB2's end
    p.aim_s                                  # 173.8: and aims the forceps from 4.5 mm short of it (RB2 is tight)
    p.route_points                           # (n, 3) polyline trachea → target, for drawing

Rules: the console's predictions of what the simulator's scope in the lumen (backend_sim/lumen.py, its
own model of the mechanics) does; tests hold the two side by side (the main bronchi, the RUL, LB4,
the forceps at the nodule).
- At a division the bend's direction picks the airway the scope enters (`entered_child`): a straight
  tip (under 2°) the straightest child, a bent one the child whose way in lies closest in azimuth
  about the airway's axis to the bend (`way_in_across`). From the commanded bend: where a tight airway
  holds the tip straighter than that, the simulator's scope may go on straight (docs/lumen.md).
- The scope goes down the path while the next airway's mean diameter (`Branch.diameter`) is at least
  the scope's; it stops at the division before the first narrower one (or at the target, if that is
  nearer).
- Where the stop's airway leaves the scope under AIM_ROOM_MM across, the walls would hold a bent section
  straight at its end: the scope stops AIM_BACK_MM short to aim the forceps (`aim_s`).
- The forceps go on from there into airways at least as wide as themselves, to the target or to the
  division before the first narrower airway. At every division they take the child most in line
  with the tip's heading (`forceps_branches`): the plan gives a heading
  that sends them down the planned path with 1° of room, the least tilted from the stop's axis, so
  the least bend (`forceps_heading`), when one exists.

Arc lengths `*_s` are along the route from the top of the trachea (the simulator's inserted length
when the scope lies along it: axial = entry_offset + s, 100 mm by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from console.nav.airway import Airway
from console.wire.robot import DEFAULTS

PROJECTIONS = {"coronal": (0, 2), "sagittal": (1, 2), "axial": (0, 1)}  # the airway axes each map view shows
# An airway that leaves the scope less than this across holds a bent section straight (the two walls press the
# section's end from both sides): the forceps are aimed from AIM_BACK_MM short of its end (at most its middle),
# where the section has the wider airway before it to bend in.
AIM_ROOM_MM = 1.0
AIM_BACK_MM = 5.0


@dataclass(frozen=True, eq=False)
class Plan:
    """A planned route; every length in mm, every point in the airway frame."""

    target: np.ndarray  # (3,) the target's centre
    target_radius: float  # 0 for a point; the nodule's radius by default
    branch: int  # the airway nearest the target (where the route ends)
    path: tuple[int, ...]  # branch ids, trachea first, `branch` last
    names: tuple[str, ...]  # their names
    start_s: np.ndarray  # (len(path),) route arc at each path branch's proximal end
    entry_point: np.ndarray  # (3,) the centerline point nearest the target: the route's end
    entry_s: float
    reach_s: float  # route arc where the route first touches the target (entry_s if it never does)
    gap_mm: float  # from the route's end to the target's surface when the route does not touch it (else 0)
    stop_index: int  # index in `path` of the last airway the scope fits
    scope_stop_s: float  # where the scope tip stops: that airway's end, or the target if nearer
    scope_stop_point: np.ndarray  # (3,)
    scope_stop_reason: str  # "RB2a (4.4 mm) is narrower than the 5.2 mm scope", or "at the target"
    aim_s: float  # where the scope tip stops to aim and deliver the forceps: scope_stop_s, or AIM_BACK_MM short
    #               of it in an airway that leaves the scope under AIM_ROOM_MM across
    aim_point: np.ndarray  # (3,)
    forceps_end_s: float  # how far the forceps can go: the end of the last airway on the path they fit
    forceps_end_point: np.ndarray  # (3,)
    forceps_stop_reason: str  # "" when they reach the target
    forceps_heading: np.ndarray | None  # (3,) unit tip heading at the stop that sends the forceps down the path
    route_s: np.ndarray  # (n,) arc of each route point
    route_points: np.ndarray  # (n, 3) the route trachea top → entry_point, for drawing
    route_branch: np.ndarray  # (n,) branch id of each route point (a junction point repeats)
    scope_diameter: float
    forceps_diameter: float

    @property
    def stop_branch(self) -> int:
        return self.path[self.stop_index]

    @property
    def stop_name(self) -> str:
        return self.names[self.stop_index]

    @property
    def length_mm(self) -> float:
        """Along the route from the top of the trachea to the target's surface (gap included)."""
        return self.reach_s + self.gap_mm

    @property
    def forceps_mm(self) -> float:
        """Forceps travel beyond the scope's tip, stopped to aim them, needed to touch the target (if they get
        there)."""
        return self.reach_s - self.aim_s

    @property
    def reaches_target(self) -> bool:
        """Whether the forceps can touch the target along the airways."""
        return not self.forceps_stop_reason and self.gap_mm <= 0.0

    def index(self, branch: int) -> int:
        """Position of a branch id in `path`, −1 when it is not on it."""
        try:
            return self.path.index(int(branch))
        except ValueError:
            return -1

    def s_of(self, branch: int, s: float) -> float:
        """Route arc of the point at arc s along path branch `branch`."""
        i = self.index(branch)
        if i < 0:
            raise ValueError(f"branch {branch} is not on the planned path")
        return float(self.start_s[i] + s)

    def point_at(self, s) -> np.ndarray:
        """Route point(s) at route arc s (clamped to the route)."""
        s = np.asarray(s, dtype=float)
        return np.stack([np.interp(s, self.route_s, self.route_points[:, k]) for k in range(3)], axis=-1)

    def summary(self) -> dict:
        """The plan in a few JSON-able figures."""
        return {"target": np.round(self.target, 2).tolist(), "target_radius": self.target_radius,
                "path": list(self.names), "scope_stops_in": self.stop_name,
                "scope_stop_s": round(self.scope_stop_s, 1), "scope_stop_reason": self.scope_stop_reason,
                "aim_s": round(self.aim_s, 1),
                "forceps_mm": round(self.forceps_mm, 1), "forceps_stop_reason": self.forceps_stop_reason,
                "route_mm": round(self.length_mm, 1), "gap_mm": round(self.gap_mm, 1),
                "forceps_heading": None if self.forceps_heading is None else np.round(self.forceps_heading, 3).tolist()}


def plan(airway: Airway, target_point=None, scope_diameter: float = DEFAULTS["scope_diameter"],
         forceps_diameter: float = DEFAULTS["forceps_diameter"], target_radius: float | None = None) -> Plan:
    """The route from the trachea to the airway nearest `target_point` (default: the phantom's nodule,
    with its radius; a point has radius 0 unless `target_radius` says otherwise). ~1-2 ms."""
    if target_point is None:
        target = np.array(airway.nodule.center, dtype=float)
        radius = airway.nodule.radius if target_radius is None else float(target_radius)
    else:
        target = np.asarray(target_point, dtype=float)
        radius = 0.0 if target_radius is None else float(target_radius)
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise ValueError(f"target_point must be 3 finite numbers (mm, airway frame), got {target_point!r}")
    if not (math.isfinite(radius) and radius >= 0):
        raise ValueError(f"target_radius must be a finite number >= 0, got {target_radius!r}")
    for name, v in (("scope_diameter", scope_diameter), ("forceps_diameter", forceps_diameter)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number of mm, got {v!r}")

    near = airway.nearest(target)
    goal, s_foot = int(near.branch), float(near.s)
    path = tuple(reversed(airway.lineage(goal)))
    bs = [airway.branches[i] for i in path]
    start_s = np.concatenate([[0.0], np.cumsum([b.length for b in bs[:-1]])])
    entry_s = float(start_s[-1] + s_foot)
    entry_point = np.asarray(near.point, dtype=float)

    # The route, cut at the entry point.
    full = airway.route(list(path))
    keep = full.s < entry_s
    route_s = np.concatenate([full.s[keep], [entry_s]])
    route_points = np.vstack([full.points[keep], entry_point])
    route_branch = np.concatenate([full.branch[keep], [goal]])

    reach_s, gap = _reach(route_s, route_points, target, radius)

    stop = 0
    while stop + 1 < len(bs) and bs[stop + 1].diameter >= scope_diameter:
        stop += 1
    end_of_stop = float(start_s[stop] + bs[stop].length)
    if end_of_stop < reach_s:
        stop_s = end_of_stop
        nxt = bs[stop + 1]
        stop_reason = f"{nxt.name} ({nxt.diameter:.1f} mm) is narrower than the {scope_diameter:.1f} mm scope"
    else:
        stop_s, stop_reason = reach_s, "at the target"
    aim_s = stop_s
    if stop_s < reach_s and bs[stop].diameter - scope_diameter < AIM_ROOM_MM:  # back, at most to the middle
        aim_s = max(stop_s - AIM_BACK_MM, 0.5 * (start_s[stop] + stop_s))

    last = stop
    while last + 1 < len(bs) and bs[last + 1].diameter >= forceps_diameter:
        last += 1
    # The forceps can go to the end of the last airway on the path they fit (past the target's surface).
    forceps_end_s = max(float(start_s[last] + bs[last].length), stop_s)
    if forceps_end_s < reach_s:
        nxt = bs[last + 1]
        forceps_reason = f"{nxt.name} ({nxt.diameter:.1f} mm) is narrower than the {forceps_diameter:.1f} mm forceps"
    else:
        forceps_reason = ""

    # The divisions the forceps pass between the scope's stop and their end.
    divisions = [(path[j], path[j + 1]) for j in range(stop, last) if start_s[j + 1] < reach_s]
    heading = forceps_heading(airway, divisions, bs[stop].end_direction) if divisions else None

    interp = lambda s: np.array([np.interp(s, full.s, full.points[:, k]) for k in range(3)])
    return Plan(
        target=target, target_radius=radius, branch=goal, path=path, names=tuple(b.name for b in bs),
        start_s=start_s, entry_point=entry_point, entry_s=entry_s, reach_s=reach_s, gap_mm=gap,
        stop_index=stop, scope_stop_s=stop_s, scope_stop_point=interp(stop_s), scope_stop_reason=stop_reason,
        aim_s=aim_s, aim_point=interp(aim_s),
        forceps_end_s=forceps_end_s, forceps_end_point=interp(forceps_end_s), forceps_stop_reason=forceps_reason,
        forceps_heading=heading, route_s=route_s, route_points=route_points, route_branch=route_branch,
        scope_diameter=float(scope_diameter), forceps_diameter=float(forceps_diameter))


def _reach(s: np.ndarray, p: np.ndarray, centre: np.ndarray, radius: float) -> tuple[float, float]:
    """Route arc where the polyline first enters the target sphere (exact on its segment), and the
    gap from the route's end to the target's surface when it never does."""
    inside = np.linalg.norm(p - centre, axis=1) <= radius
    if not inside.any():
        return float(s[-1]), float(np.linalg.norm(p[-1] - centre) - radius)
    i = int(np.argmax(inside))
    if i == 0:
        return float(s[0]), 0.0
    a, d = p[i - 1] - centre, p[i] - p[i - 1]
    # |a + t d| = radius, the smaller root in [0, 1]
    A, B, C = d @ d, 2 * a @ d, a @ a - radius * radius
    t = (-B - math.sqrt(max(B * B - 4 * A * C, 0.0))) / (2 * A) if A > 0 else 1.0
    return float(s[i - 1] + min(max(t, 0.0), 1.0) * (s[i] - s[i - 1])), 0.0


STRAIGHT_TIP_DEG = 2.0  # a tip deflected less than this from the parent's axis counts as straight at a division


@lru_cache(maxsize=4096)
def _ways_in(airway: Airway, parent: int) -> tuple[np.ndarray, int, np.ndarray]:
    """The parent's end direction a, the index of its straightest child (way in most along a), and
    its children's way-in directions' unit parts across a (k, 3): the azimuths about the parent's
    axis at which they leave it. Cached; read only."""
    a = airway.branches[parent].end_direction
    dirs = np.array([airway.branches[c].direction for c in airway.branches[parent].children])
    across = dirs - np.outer(dirs @ a, a)  # every child of the phantom leaves its parent at >= 7°: not 0
    return a, int(np.argmax(dirs @ a)), across / np.linalg.norm(across, axis=1, keepdims=True)


def entered_child(airway: Airway, parent: int, tip_direction):
    """The child the scope enters when its tip reaches the end of airway `parent` pointing along
    `tip_direction` (airway frame: the commanded, wall-free tip tangent, or the one a pose shows). The bend's direction picks
    it, not its size: a tip within STRAIGHT_TIP_DEG of the parent's end direction goes on into the
    straightest child; a deflected tip enters the child whose way in lies closest in azimuth about
    the parent's axis to the tip's deflection (the tip catches that orifice's rim and is guided in as
    the scope advances). None when `parent` has no children. For (m, 3) directions, an array of m
    ids. The console's guidance predicts the simulator's scope (backend_sim/lumen.py) with it."""
    children = airway.branches[parent].children
    if not children:
        return None
    a, straightest, across = _ways_in(airway, parent)
    t = np.asarray(tip_direction, dtype=float)
    along = t @ a
    deflection = t - along[..., None] * a
    off = np.sqrt(np.einsum("...i,...i", deflection, deflection))
    pick = np.where(off < math.tan(math.radians(STRAIGHT_TIP_DEG)) * along, straightest,
                    np.argmax(deflection @ across.T, axis=-1))
    ids = np.asarray(children)[pick]
    return int(ids) if ids.ndim == 0 else ids


def way_in_across(airway: Airway, child: int) -> np.ndarray:
    """The unit direction across its parent's end direction in which `child` leaves the parent: where
    to point the bend to enter it (`entered_child`)."""
    parent = airway.branches[child].parent
    if parent is None:
        raise ValueError(f"{airway.branches[child].name} has no parent")
    return _ways_in(airway, parent)[2][airway.branches[parent].children.index(child)]


def forceps_branches(airway: Airway, ids, heading, forceps_diameter: float) -> tuple[list[int], str]:
    """The branches the forceps run through, from a scope whose route is `ids` (trachea first, the tip
    in the last): on along that route, then at each division into the child most in line with
    `heading`; never into an airway narrower than the forceps, and to an airway's end. Returns (ids, why
    they stop there). The guidance's prediction of where the simulator's forceps go (backend_sim/lumen.py
    models them on its own)."""
    ids = list(ids)
    heading = np.asarray(heading, dtype=float)
    while True:
        b = airway.branches[ids[-1]]
        if not b.children:
            return ids, f"{b.name} ends"
        nxt = max(b.children, key=lambda c: float(np.dot(airway.branches[c].direction, heading)))
        if airway.branches[nxt].diameter < forceps_diameter:
            c = airway.branches[nxt]
            return ids, f"{c.name} ({c.diameter:.1f} mm) is narrower than the {forceps_diameter:.1f} mm forceps"
        ids.append(nxt)


@lru_cache(maxsize=1)
def _cap_directions(n: int = 6000, max_tilt_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """A fixed, even set of unit directions within max_tilt of +z (a Fibonacci spiral), and their tilts."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n * (1.0 - math.cos(math.radians(max_tilt_deg)))
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1), np.degrees(np.arccos(z))


FORCEPS_ROOM_DEG = 1.0  # the planned heading's room: turned this far any way it still sends the forceps down the
#                        path (3x the EM tracker's 0.3° RMS on the heading the guidance aims with)


def forceps_heading(airway: Airway, divisions, axis) -> np.ndarray | None:
    """A tip heading that makes the forceps take the planned child at every division (parent, child)
    of `divisions`: of the headings within 60° of `axis` (the airway's direction at the scope's stop)
    that still do it when turned FORCEPS_ROOM_DEG any way, the least tilted from the axis (when none
    has that room, the one with the most). The least tilt is the least bend, and so the least wall
    force: at its stop the scope is wedged in an airway barely wider than itself, and the wall's force
    on the section grows with the tip's tilt (docs/navigation.md, Limits). None when no heading does it."""
    rows = [airway.branches[c].direction - airway.branches[o].direction
            for p, c in divisions for o in airway.branches[p].children if o != c]
    if not rows:
        return None
    rows = np.array(rows)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)  # the siblings' directions differ: never 0
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    R = rotation_from_z(axis)
    cap, tilt = _cap_directions()
    h = cap @ R.T
    # (c − o)·h > 0 is "c rather than o"; over |c − o| it is the sine of the angle h can turn before the choice flips
    room = (h @ rows.T).min(axis=1)
    if float(room.max()) <= 0.0:
        return None
    need = math.sin(math.radians(FORCEPS_ROOM_DEG))
    good = np.flatnonzero(room >= need)
    if not good.size:
        return h[int(np.argmax(room))]
    # The cap's points lie ~1.3° apart: refine the least tilted one on a fine patch around it, ordered by
    # tilt (its azimuth is where the bend goes; a coarse one needs more tilt, so more force).
    k = good[np.argmin(tilt[good])]
    t, phi = np.meshgrid(np.radians(np.arange(max(tilt[k] - 1.5, 0.0), tilt[k] + 0.1, 0.1)),
                         math.atan2(cap[k, 1], cap[k, 0]) + np.radians(np.arange(-12.0, 12.1, 0.5)), indexing="ij")
    fine = np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)], axis=-1).reshape(-1, 3) @ R.T
    ok = np.flatnonzero((fine @ rows.T).min(axis=1) >= need)
    return fine[ok[0]] if ok.size else h[k]


def rotation_from_z(axis: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector `axis`."""
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, axis), float(z @ axis)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1.0 + c)


# -- picking a target on the map ------------------------------------------------------------------

@dataclass(frozen=True)
class Snap:
    """The airway centerline point under a point picked in a map projection."""

    point: np.ndarray  # (3,) mm, airway frame: pass it to `plan`
    branch: int
    name: str
    s: float  # arc along that branch, mm
    distance_2d: float  # mm in the projection between the picked point and this one


@lru_cache(maxsize=4)
def _segments(airway: Airway) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    a = np.concatenate([b.points[:-1] for b in airway.branches])
    d = np.concatenate([np.diff(b.points, axis=0) for b in airway.branches])
    owner = np.concatenate([np.full(len(b.points) - 1, b.id) for b in airway.branches])
    s0 = np.concatenate([b.arc[:-1] for b in airway.branches])
    return a, d, owner, s0


def snap(airway: Airway, projection: str, xy) -> Snap:
    """The centerline point whose projection is nearest to `xy`, a point picked in a map view:
    `projection` is "coronal" (xy = airway x, z), "sagittal" (y, z) or "axial" (x, y), in mm. Where
    branches overlap in the projection the nearest in the picture wins. ~0.1 ms."""
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {', '.join(PROJECTIONS)}, got {projection!r}")
    q = np.asarray(xy, dtype=float)
    if q.shape != (2,) or not np.all(np.isfinite(q)):
        raise ValueError(f"xy must be 2 finite numbers (mm in the {projection} projection), got {xy!r}")
    i, j = PROJECTIONS[projection]
    a, d, owner, s0 = _segments(airway)
    a2, d2 = a[:, [i, j]], d[:, [i, j]]
    len2 = np.einsum("ij,ij->i", d2, d2)
    t = np.clip(np.einsum("ij,ij->i", q - a2, d2) / np.maximum(len2, 1e-12), 0.0, 1.0)
    off = a2 + t[:, None] * d2 - q
    k = int(np.argmin(np.einsum("ij,ij->i", off, off)))
    b = airway.branches[int(owner[k])]
    return Snap(point=a[k] + t[k] * d[k], branch=b.id, name=b.name,
                s=float(s0[k] + t[k] * np.linalg.norm(d[k])), distance_2d=float(np.linalg.norm(off[k])))
