"""The bronchoscope in the airway lumen: where the insertion tube goes, which branch it enters, where
it is stopped, the wall's contacts along its distal shaft and bending section, and the forceps beyond
its tip. Pure numpy (Qt-free, no zenoh); the simulator calls `ScopeInLumen.update` at ~50 Hz.

Model and choices (docs/lumen.md has the figures):
- Frame: the airway frame of console.nav.airway (mm; +x patient left, +y anterior, +z caudal). The robot's
  axial axis enters along the trachea (+z) at the origin: the scope's inserted length is
  axial − `entry_offset` (default 100 mm of mouth and tube before the top of the trachea).
- The route is a list of branches from the trachea. The insertion tube follows the lumen: the scope
  lies along the route's centerline, carrying a twist-free (parallel-transported) frame (e1, e2, t)
  that is (x, y, z) in the trachea. Above the trachea the route continues straight up.
- The rod (backend_sim.rod) is the distal shaft (`shaft_length`, passive and straight, `shaft_stiffness`
  times the section's EI) and then the bending section (50 mm), clamped along the route shaft_length
  behind the section's base, which is (inserted − 50) on the route. The drive bends the section toward
  rod +y, and rotation α turns that to (sin α, cos α) in (e1, e2), so rotation 0 bends toward e2,
  anterior (+y) in the trachea, −90° toward the patient's right. The rod is solved in a straightened
  lumen ("developed" along the route): a rod point at (x, y, z) lies at route arc (base + z), offset by
  x e1 + y e2. The lumen's own turns therefore cost no force; the wall acts against the commanded bend.
- Wall contact, unilateral, at every node of the rod: a node's gap is the lumen radius at its arc
  (junctions between branches spread over ±JUNCTION_MM) less the scope's radius, less its distance from
  the axis. The drive bends the rod in one plane and the lumen is round, so the wall's forces lie in that
  plane: inward, along the bend's direction or against it. Each pass solves the rod under the node forces
  and then the linear complementarity problem (forces ≥ 0, gaps ≥ 0, no force across a gap) of the gaps
  linearised in the forces (the rod's compliance about its present shape, `_compliance`), until every
  node is out of the wall and every loaded one on it within `wall_tol`. The forces are followed from the
  last update's, through changes of the bend in steps (a rod pressed into a narrow airway can rest in
  more than one shape); where the drive finds no room (the force cap `max_force`, or steps that do not
  settle) the section stays at the bend it reached. Neighbouring loaded nodes on one wall are one
  contact; `force` is the most loaded one's, and its level "ok" below `force_warning`, "warning",
  "limit" from `force_limit` (docs/architecture.md §3: 0.15 N / 0.2 N): the slave's rule.
- Branches: when the inserted length reaches the end of the route's last branch, the tip's tangent as
  the rod and the wall leave it picks the child (`_entered`): within 2° of the airway's axis, the
  straightest child; else the child whose way in lies closest in azimuth about the axis to the tip's
  tilt (the tip catches that orifice's rim and is guided in as the scope advances). The bend's size
  does not matter beyond that, so a gentle one (4°) does it at little force: the RUL leaves the RMB at
  94°, and a bend that points the free tip nearer to it than to the BI (~45°) presses the RMB's wall
  past the limit. Where the wall holds the tip, it is the held tangent that counts: in the 6.3 mm
  lingular bronchus a 2.5° bend toward LB4 leaves the tip under 2° and the scope goes on into LB5; 3°
  takes it into LB4. This is the simulator's own model: the console's guidance predicts the choice with
  a rule of its own (console/nav/planning.py) from the commanded bend; the tests hold the two side by
  side at the main bronchi, the RUL and LB4.
  Retracting above a branch's start leaves it (the next advance chooses again). A child narrower
  (mean diameter) than scope_diameter + fit_margin, or an airway with no children, stops the
  advance at the division: the state says blocked, why, and the largest axial reachable. While
  stopped, the choice is re-made every update, so steering toward a wider sibling frees the scope.
- Forceps: forceps travel beyond `channel_length` protrudes from the tip. Its path starts at the tip
  and continues along the route ahead of it, then, at each division, into the child most in line
  with the tip's heading (`_forceps_ids`); it does not enter airways narrower than
  `forceps_diameter`, and stops at an airway's end. `touches_nodule` when its tip is inside the nodule.

Limits: contact at the rod's nodes (every 5 mm), so between two nodes the rod may bulge past a tight
wall by up to the sagitta of its curve there; frictionless; the developed lumen ignores the carina
ridge, side openings and the lumen's curvature (a real section is also loaded where the airway turns);
the rod behind the shaft's clamp lies on the centerline; gravity on the rod is neglected (it moves the
tip ~0.05 mm with the effective stiffness); the frame jumps at the route's corners, so an off-axis point
there jumps by offset × the corner's angle.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from backend_sim.rod import Loads, NotConverged, RodParams, RodState, solve
from console.nav.airway import Airway

log = logging.getLogger(__name__)

ABOVE_TRACHEA_MM = 1000.0  # length of the straight, wall-free lead-in the route has above the origin
STRAIGHT_TIP_DEG = 2.0  # a tip tangent within this of the airway's axis at a division goes on straight
CONTACT_PASSES = 12  # rod solves at most per step while the wall's forces settle
MAX_CONTACT_MOVE = 3.0  # mm: a pass moves no node further than this (the linear model's reach)
JUNCTION_MM = 2.5  # the radius's step between two branches is spread over this on either side
CONTACT_STEP_DEG = 5.0  # the wall's forces are followed through changes of the bend in steps of at most this
MIN_CONTACT_STEP_DEG = 0.1  # ... halved where they do not settle, down to this
CONTACT_SOLVES = 60  # rod solves at most per update (~60 ms on this machine): past it the section holds


def _rz(alpha: float) -> np.ndarray:
    """Rod frame → section frame (e1, e2, t) for rotation α (rad): +y goes to (sin α, cos α, 0).
    The same map as backend_sim.tip's rod → robot frame."""
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def _turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)  # the generated trees never turn back by 180°
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _compliance(st: RodState, idx: np.ndarray, out: np.ndarray, rod: RodParams, softer_from: float,
                softer: float) -> np.ndarray:
    """C[a, b]: how far the gap at node idx[a] opens per newton pushed inward at node idx[b] (mm/N), the
    rod linearised about `st`: a force F at p_j bends the rod before it with the moment (p_j - p) × F, and a
    curvature change δu at s moves p_i by δu × (p_i - p) for s < s_i (bending and torsion; shear and the
    loads' own stiffening left out). `out`: the outward normals, rod frame; from `softer_from` on the rod's
    compliance is `softer` times its own. Symmetric (Maxwell-Betti), positive definite off the clamp."""
    p, t, s = st.p, st.R[:, :, 2], st.s
    A = np.cross(p[idx, None, :] - p[None, :, :], out[idx, None, :])  # (m, nodes, 3)
    At = np.einsum("akx,kx->ak", A, t)
    tt = At[:, None, :] * At[None, :, :]
    bend = np.einsum("akx,bkx->abk", A, A) - tt
    EI, _, GJ = rod.bending_stiffness
    scale = np.where(0.5 * (s[:-1] + s[1:]) >= softer_from, softer, 1.0) * 0.5 * np.diff(s)
    per_interval = scale * ((bend[..., :-1] + bend[..., 1:]) / EI + (tt[..., :-1] + tt[..., 1:]) / GJ)
    upto = np.concatenate([np.zeros((len(idx), len(idx), 1)), np.cumsum(per_interval, axis=2)], axis=2)
    m = np.minimum.outer(idx, idx)
    return np.take_along_axis(upto, m[..., None], axis=2)[..., 0]


def _lcp(C: np.ndarray, q: np.ndarray) -> np.ndarray:
    """f >= 0 with w = q + C f >= 0 and f·w = 0, for C symmetric positive definite: the minimum of
    f·C f / 2 + q·f over f >= 0, by Lawson and Hanson's active-set method (finite; one pass per contact
    that comes on or off)."""
    n = len(q)
    f, free = np.zeros(n), np.zeros(n, dtype=bool)
    tol = 1e-12 * (1.0 + np.abs(q).max())
    for _ in range(3 * n + 3):
        w = q + C @ f
        if free.all() or w[~free].min() >= -tol:
            return f
        free[np.flatnonzero(~free)[np.argmin(w[~free])]] = True
        while True:
            z = np.zeros(n)
            z[free] = np.linalg.solve(C[np.ix_(free, free)], -q[free])
            if z[free].min() > 0:
                f = z
                break
            shrink = free & (z <= 0)
            alpha = np.min(f[shrink] / (f[shrink] - z[shrink]))
            f = f + alpha * (z - f)
            free &= f > tol
            f[~free] = 0.0
    raise RuntimeError("contact forces: the complementarity problem did not resolve")


class Track:
    """A path of branches as one centerline polyline with the lumen radius and a twist-free frame on
    each segment; arc length 0 at the path's first point, extended straight before it."""

    def __init__(self, airway: Airway, ids: list[int]):
        self.ids = list(ids)
        first = airway.branches[ids[0]]
        a, b, r0, r1, owner = [first.points[0] - ABOVE_TRACHEA_MM * first.direction], [first.points[0]], \
            [np.inf], [np.inf], [ids[0]]  # the lead-in: no wall outside the patient
        for bid in ids:
            br = airway.branches[bid]
            a += list(br.points[:-1])
            b += list(br.points[1:])
            r0 += list(br.radii[:-1])
            r1 += list(br.radii[1:])
            owner += [bid] * (len(br.points) - 1)
        self.a, b = np.array(a), np.array(b)
        self.seg_len = np.linalg.norm(b - self.a, axis=1)
        self.tangent = (b - self.a) / self.seg_len[:, None]
        self.s0 = np.concatenate([[-ABOVE_TRACHEA_MM, 0.0], np.cumsum(self.seg_len[1:-1])])
        self.r0, self.r1, self.owner = np.array(r0), np.array(r1), np.array(owner)
        frames = [_turn(np.array([0.0, 0.0, 1.0]), self.tangent[0])]  # columns e1, e2, t
        for t_prev, t in zip(self.tangent[:-1], self.tangent[1:]):
            frames.append(_turn(t_prev, t) @ frames[-1])
        self.frames = np.array(frames)
        self.length = float(self.s0[-1] + self.seg_len[-1])  # arc at the last branch's end
        self.last_start = self.length - airway.branches[ids[-1]].length
        # the radius along the route as knots of a piecewise-linear function, its steps at junctions spread
        knots_s, knots_r = [self.s0[1]], [self.r0[1]]
        for k in range(1, len(self.s0)):
            if k > 1 and self.owner[k] != self.owner[k - 1]:  # a junction at s0[k]: segment k-1's end knot moves back
                blend = min(JUNCTION_MM, 0.5 * self.seg_len[k - 1], 0.5 * self.seg_len[k])
                knots_s[-1] = self.s0[k] - blend
                knots_r[-1] = self.r1[k - 1] + (self.r0[k - 1] - self.r1[k - 1]) * blend / self.seg_len[k - 1]
                knots_s.append(self.s0[k] + blend)
                knots_r.append(self.r0[k] + (self.r1[k] - self.r0[k]) * blend / self.seg_len[k])
            knots_s.append(self.s0[k] + self.seg_len[k])
            knots_r.append(self.r1[k])
        self._knots_s, self._knots_r = np.array(knots_s), np.array(knots_r)

    def _seg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.s0) - 1)
        return k, s - self.s0[k]

    def point(self, s) -> np.ndarray:
        k, u = self._seg(np.asarray(s, dtype=float))
        return self.a[k] + u[..., None] * self.tangent[k]

    def radius(self, s) -> np.ndarray:
        """The lumen's radius at arc s (inf on the lead-in). Where one branch ends and the next begins the
        radius steps; the step is spread over JUNCTION_MM on either side, so the wall is a short cone there,
        not a ledge (which no real airway has, and on which the contact passes chatter)."""
        s = np.asarray(s, dtype=float)
        return np.where(s < 0.0, np.inf, np.interp(s, self._knots_s, self._knots_r))

    def frame(self, s) -> np.ndarray:
        return self.frames[self._seg(np.asarray(s, dtype=float))[0]]

    def branch(self, s: float) -> int:
        return int(self.owner[self._seg(np.asarray(s, dtype=float))[0]])

    def to_world(self, s_base: float, local: np.ndarray) -> np.ndarray:
        """Developed-lumen points (x, y, z) in the frame at s_base → airway frame."""
        s = s_base + local[:, 2]
        E = self.frame(s)
        return self.point(s) + E[:, :, 0] * local[:, :1] + E[:, :, 1] * local[:, 1:2]


@dataclass(frozen=True)
class WallContact:
    """Where the wall holds the scope: neighbouring rod nodes on the wall, their forces summed."""

    at: float  # mm from the section's base, force-weighted (negative: on the distal shaft)
    position: np.ndarray  # (3,) the scope's centerline there, airway frame
    force: np.ndarray  # (3,) N, the wall's force on the scope, airway frame


@dataclass(frozen=True)
class LumenState:
    inserted_mm: float  # scope length past the top of the trachea, after any stop
    blocked: bool
    reason: str  # why the advance is stopped ("" when not)
    axial_limit_mm: float  # largest axial reachable on this route (inf when not stopped)
    route: tuple[str, ...]  # branch names, trachea first
    branch: str  # the airway the tip is in
    generation: int
    tip_position: np.ndarray  # (3,) mm, airway frame
    tip_direction: np.ndarray  # (3,) unit tangent
    tip_up: np.ndarray  # (3,) unit: the section's +bend side (rod d2), for the camera's roll
    section: np.ndarray  # (n, 3) the bending section's centerline, base → tip
    shaft: np.ndarray  # (k, 3) the distal shaft's centerline, its clamp → the section's base
    contacts: tuple["WallContact", ...]  # every wall contact on the shaft and the section, base → tip
    contact_force: np.ndarray  # (3,) N, the most loaded contact's force on the scope, airway frame
    force: float  # N, its size: what the 0.2 N rule looks at
    deflection: float  # mm, tip displacement by the contact vs the free shape
    bend_deg: float  # the bend the section's shape is at: the drive's, or less where the wall left it no room
    level: str  # "ok", "warning", "limit"
    forceps_protrusion_mm: float  # past the tip, along its path (0 inside the channel)
    forceps_tip: np.ndarray  # (3,) the tip position while inside the channel
    forceps_path: np.ndarray  # (m, 3) scope tip → forceps tip
    forceps_branch: str
    forceps_stopped: str  # why the forceps cannot go further ("" when free)
    touches_nodule: bool
    nodule_distance: float  # mm from the forceps tip to the nodule's surface (negative inside)
    solve_ms: float
    solves: int  # rod solves this update


@dataclass
class _Section:
    local: np.ndarray  # (n, 3) the rod's nodes, distal shaft then bending section, in the developed lumen at
    #                    the section's base (the shaft's nodes at z < 0)
    first: int  # the index of the section's base node in `local`
    tip_tangent: np.ndarray  # local
    tip_up: np.ndarray  # local
    forces: np.ndarray  # (n, 3) the wall's force on each node, local, N (zero off the wall)
    deflection: float
    solves: int
    bend_deg: float  # the bend the section is at: the drive's, or less where the wall left it no room

    def patches(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The wall contacts: runs of neighbouring nodes on the same side's wall, each as (its total force;
        its force-weighted node position), local."""
        on = np.linalg.norm(self.forces, axis=1) > 0
        out, k = [], 0
        while k < len(on):
            if not on[k]:
                k += 1
                continue
            j = k + 1
            while j < len(on) and on[j] and self.forces[j] @ self.forces[k] > 0:  # neighbours on the same wall
                j += 1
            F = self.forces[k:j]
            w = np.linalg.norm(F, axis=1)
            out.append((F.sum(axis=0), w @ self.local[k:j] / w.sum()))
            k = j
        return out


class _Wall:
    """The lumen's wall around the rod for one update: the rod's nodes in the developed lumen (the frame
    at the section's base, z along the route), their gaps to the wall and its outward normals there."""

    def __init__(self, track: Track, s_base: float, Rz: np.ndarray, shaft_length: float, scope_radius: float):
        self.track, self.s_base, self.Rz, self.shaft_length = track, s_base, Rz, shaft_length
        self.scope_radius = scope_radius

    def gaps(self, st: RodState, out: np.ndarray | None = None, held: np.ndarray | None = None):
        """(local positions, gaps in mm, outward normals). The drive bends the rod in one plane and the lumen
        is round, so the wall's forces lie in that plane and so does the rod: the normal at a node is the
        bend's direction or its opposite, whichever side of the axis the node is on. A `held` node (loaded)
        keeps the side in `out` it is pushed from: pushed past the axis it counts as further from that
        wall (its force must ease), not as touching the opposite one."""
        local = st.p @ self.Rz.T - (0.0, 0.0, self.shaft_length)
        clearance = np.maximum(self.track.radius(self.s_base + local[:, 2]) - self.scope_radius, 0.0)
        bend = self.Rz[:, 1]  # the rod's +y (its bend) in the local frame: (sin α, cos α, 0)
        along = local @ bend
        side = np.where(along < 0.0, -1.0, 1.0)
        if out is not None:
            side[held] = np.sign(out[held] @ bend)
        off = np.hypot(along, local @ self.Rz[:, 0])
        gap = clearance - np.where(side * along > 0, off, side * along)
        return local, gap, side[:, None] * bend


class ScopeInLumen:
    """The scope driven into an airway tree; see the module docstring for the model."""

    def __init__(self, airway: Airway, rod_params: RodParams, *, scope_diameter: float = 5.2,
                 forceps_diameter: float = 1.8, channel_length: float = 600.0, entry_offset: float = 100.0,
                 fit_margin: float = 0.0, force_warning: float = 0.15, force_limit: float = 0.2,
                 wall_tol: float = 0.02, max_force: float = 10.0, shaft_length: float = 40.0,
                 shaft_stiffness: float = 2.0):
        self.airway, self.section_params = airway, rod_params
        # The rod solved in the lumen: the distal shaft (passive, straight, `shaft_stiffness` times the
        # section's EI), then the driven bending section; clamped on the route shaft_length behind the section.
        L = rod_params.length
        self.shaft_length = shaft_length
        self.rod = replace(rod_params, length=shaft_length + L,
                           youngs_modulus=rod_params.youngs_modulus * shaft_stiffness,
                           steps=max(1, round(rod_params.steps * (shaft_length + L) / L)))
        self.shaft_stiffness = shaft_stiffness
        self._drive = dict(bend_from=shaft_length, section_stiffness=1.0 / shaft_stiffness)
        self.scope_diameter, self.forceps_diameter = scope_diameter, forceps_diameter
        self.channel_length, self.entry_offset, self.fit_margin = channel_length, entry_offset, fit_margin
        self.force_warning, self.force_limit, self.wall_tol = force_warning, force_limit, wall_tol
        self.max_force = max_force  # N: a numerical cap, 50x the limit; beyond it the section is left in the wall
        self.track = Track(airway, [0])
        self._free: dict[float, RodState] = {}
        self._warm: tuple | None = None  # the last update in contact: rotation, bend (rad), node forces, rod state
        self._cache: tuple | None = None

    @classmethod
    def from_config(cls, airway: Airway, rod_cfg, **kw) -> "ScopeInLumen":
        """From backend_sim.config.RodConfig (effective stiffness, force thresholds)."""
        params = RodParams(length=rod_cfg.length, diameter=rod_cfg.diameter, youngs_modulus=rod_cfg.youngs_modulus,
                           density=rod_cfg.density, shear_coefficient=rod_cfg.shear_coefficient, steps=rod_cfg.steps)
        return cls(airway, params, scope_diameter=rod_cfg.diameter, force_warning=rod_cfg.force_warning,
                   force_limit=rod_cfg.force_limit, **kw)

    # -- the route -----------------------------------------------------------------------------

    def fits(self, branch_id: int) -> bool:
        return self.airway.branches[branch_id].diameter >= self.scope_diameter + self.fit_margin

    def aim(self, branch: int | str) -> tuple[float, float]:
        """(rotation_deg, bend_deg) that point the free tip along `branch`'s way in, in the frame at
        its parent's end; the parent must be the route's last branch. The rotation with a bend that
        tilts the tip over STRAIGHT_TIP_DEG, walls included, enters it (`_entered`)."""
        b = self.airway.branch(branch)
        if b.parent != self.track.ids[-1]:
            last = self.airway.branches[self.track.ids[-1]].name
            raise ValueError(f"{b.name} does not start where the route ({last}) ends")
        return self.aim_along(b.direction)

    def aim_along(self, direction) -> tuple[float, float]:
        """(rotation_deg, bend_deg) that point the free tip along `direction` (airway frame) at the end of
        the route's last branch."""
        d = self.track.frame(self.track.length - 1e-9).T @ np.asarray(direction, dtype=float)
        d /= np.linalg.norm(d)
        return math.degrees(math.atan2(d[0], d[1])), math.degrees(math.acos(min(1.0, max(-1.0, d[2]))))

    def _entered(self, sec: "_Section", s_tip: float) -> int | None:
        """The child the tip goes into at the end of the route's last branch, from the tip's tangent as the
        rod and the wall leave it: within STRAIGHT_TIP_DEG of the airway's axis it goes on into the
        straightest child; tilted more, it catches the rim of the orifice it points toward and is guided in:
        the child whose way in lies closest in azimuth about the axis to the tangent's tilt. None when the
        branch has no children."""
        parent = self.airway.branches[self.track.ids[-1]]
        if not parent.children:
            return None
        a = parent.end_direction
        ways = np.array([self.airway.branches[c].direction for c in parent.children])
        across = ways - np.outer(ways @ a, a)
        tangent = self.track.frame(s_tip) @ sec.tip_tangent
        tilt = tangent - (tangent @ a) * a
        if np.linalg.norm(tilt) < math.tan(math.radians(STRAIGHT_TIP_DEG)) * (tangent @ a):
            return parent.children[int(np.argmax(ways @ a))]
        return parent.children[int(np.argmax(across @ tilt / np.linalg.norm(across, axis=1)))]

    def _set_route(self, ids: list[int]) -> None:
        if ids != self.track.ids:
            self.track = Track(self.airway, ids)

    # -- the bending section -------------------------------------------------------------------

    def _free_rod(self, beta: float) -> RodState:
        if beta not in self._free:
            if len(self._free) > 64:
                self._free.clear()
            self._free[beta] = solve(self.rod, Loads(bend=beta, **self._drive))
        return self._free[beta]

    def _section(self, s_base: float, alpha: float, beta: float) -> _Section:
        """The rod against the wall: unilateral contact at every node of the distal shaft and the section.
        The wall's forces depend on the way the rod got there (a rod pressed far into a narrow airway can
        rest in more than one shape), so they are followed from the last update's (or, without one, from
        the straight rod) in steps of at most CONTACT_STEP_DEG of bend or of the bend's plane turning,
        halved where the contact does not settle. Where even small steps do not (the drive against a
        wall that leaves it no room), the section stays at the bend it reached (`_Section.bend_deg`)."""
        Ls, radius = self.shaft_length, 0.5 * self.scope_diameter
        free = self._free_rod(beta)
        wall = _Wall(self.track, s_base, _rz(alpha), Ls, radius)
        local, g, out = wall.gaps(free)
        f, st, solves, at = np.zeros(len(g)), free, 1, (alpha, beta)
        if g.min() < -self.wall_tol:
            starts = [(alpha, 0.0, f, self._free_rod(0.0))]  # straight, the rod lies on the route's axis
            if self._warm is not None and len(self._warm[2]) == len(g):
                starts.insert(0, self._warm)
            for a0, b0, f, st in starts:
                turn = math.atan2(math.sin(alpha - a0), math.cos(alpha - a0))
                span = max(abs(beta - b0), max(abs(beta), abs(b0)) * abs(turn))  # rad the section sweeps
                done, du, at = 0.0, min(1.0, math.radians(CONTACT_STEP_DEG) / max(span, 1e-12)), (a0, b0)
                local, g, out = _Wall(self.track, s_base, _rz(a0), Ls, radius).gaps(st)  # as it starts
                while done < 1.0 and solves < CONTACT_SOLVES:
                    u = min(1.0, done + du)
                    a_u, b_u = a0 + turn * u, b0 + (beta - b0) * u
                    here = wall if u == 1.0 else _Wall(self.track, s_base, _rz(a_u), Ls, radius)
                    ok, f_u, st_u, gaps, passes = self._settle(here, f.copy(), st, b_u)
                    solves += passes
                    if ok:
                        done, f, st, at, (local, g, out) = u, f_u, st_u, (a_u, b_u), gaps
                        du *= 2.0
                    elif du * span < math.radians(MIN_CONTACT_STEP_DEG) or f_u.max() >= self.max_force:
                        break  # no room for the drive here, or the wall holds whatever it takes
                    else:
                        du *= 0.5
                if done > 0.0 or not f.any() or solves >= CONTACT_SOLVES:
                    break  # moved, or from straight, or out of time: the section stays where this start left it
            if at != (alpha, beta):
                log.debug("wall contact: the section holds at bend %.2f deg, rotation %.2f deg (asked %.2f, %.2f)",
                          *np.degrees([at[1], at[0], beta, alpha]))
        self._warm = (*at, f, st) if f.any() else None
        Rz = _rz(at[0])
        first = int(np.searchsorted(free.s, Ls - 1e-9))
        return _Section(local, first, Rz @ st.R[-1][:, 2], Rz @ st.R[-1][:, 1], -(f[:, None] * out),
                        float(np.linalg.norm(st.p[-1] - free.p[-1])), solves, math.degrees(at[1]))

    def _settle(self, wall: "_Wall", f: np.ndarray, st: RodState, beta: float):
        """Passes from node forces `f` (N, inward) on the shape `st`: each solves the rod under the forces,
        measures every node's gap, and solves the complementarity problem (forces >= 0, gaps >= 0, no force
        across a gap) of the gaps linearised about that shape (`_compliance`, rescaled by what the last pass
        saw of the loads' own stiffening) for the next forces; until every node is out of the wall and every
        loaded one on it within wall_tol. A pass that makes things much worse is halved back. (settled, f,
        state, gaps, solves), the best pass when it does not settle."""
        nodes = self._free_rod(0.0).s
        out = wall.gaps(st)[2]
        scale, last, solves, best, before = 1.0, None, 0, None, None
        for _ in range(CONTACT_PASSES):
            loaded = np.flatnonzero(f)
            if len(loaded):
                F = -(f[loaded, None] * out[loaded]) @ wall.Rz  # inward, rod frame
                try:
                    shape = solve(self.rod, Loads(bend=beta, point_forces=list(zip(nodes[loaded], F)),
                                                  **self._drive), guess=st, continuation=False)
                except NotConverged:
                    shape = None
                solves += 1
            else:
                shape = self._free_rod(beta)
            miss = math.inf  # how far the worst node is from where it should be: in the wall, or off it loaded
            if shape is not None:
                gaps = local, g, out_new = wall.gaps(shape, out, f > 0)
                idx = np.flatnonzero(np.isfinite(g[1:])) + 1  # where there is a wall (the clamp does not move)
                on = f > 0
                miss = max(-g[idx].min(), g[on].max() if on.any() else 0.0) if len(idx) else 0.0
            if shape is None or (before is not None and miss > 2.0 * before[0] + MAX_CONTACT_MOVE):
                if before is None:  # no solve from the start: nothing to step back to
                    break
                f = 0.5 * (before[1] + f)  # the step went too far (the rod snapped through, or buckled, or
                continue  # Newton failed on it): half of it, from where it was
            st, out = shape, out_new
            if best is None or miss < best[0]:
                best = (miss, f.copy(), st, gaps)
            if not len(idx) or miss <= self.wall_tol:
                return True, f, st, gaps, solves
            C = _compliance(st, idx, out @ wall.Rz, self.rod, wall.shaft_length, self.shaft_stiffness)
            if last is not None and np.array_equal(last[0], idx):
                df = f[idx] - last[1]
                predicted = df @ (last[3] @ df)
                if predicted > 1e-12:
                    scale = float(np.clip(df @ (g[idx] - last[2]) / predicted * scale, 0.3, 5.0))
            C *= scale
            last = (idx, f[idx].copy(), g[idx].copy(), C)
            before = (miss, f.copy())
            step = _lcp(C, g[idx] - C @ f[idx]) - f[idx]  # the gaps linear in the forces: g + C (f' - f)
            moved = np.abs(C @ step).max()  # the largest change of a gap the linear model expects
            f = f.copy()
            f[idx] = np.clip(f[idx] + step * min(1.0, MAX_CONTACT_MOVE / max(moved, 1e-12)), 0.0, self.max_force)
        if best is None:
            return False, f, st, wall.gaps(st), solves
        _, f, st, gaps = best
        return False, f, st, gaps, solves

    # -- forceps -------------------------------------------------------------------------------

    def _forceps_ids(self, heading: np.ndarray) -> tuple[list[int], str]:
        """The forceps run on along the route, then at each division into the child most in line with the
        tip's heading (the wire keeps the direction it is pushed in over the few centimetres beyond the
        tip), never into an airway narrower than they are, and to an airway's end: (ids, why they stop)."""
        ids = list(self.track.ids)
        while True:
            b = self.airway.branches[ids[-1]]
            if not b.children:
                return ids, f"{b.name} ends"
            c = max((self.airway.branches[i] for i in b.children), key=lambda c: float(c.direction @ heading))
            if c.diameter < self.forceps_diameter:
                return ids, f"{c.name} ({c.diameter:.1f} mm) is narrower than the {self.forceps_diameter:.1f} mm forceps"
            ids.append(c.id)

    def _forceps(self, protrusion: float, tip: np.ndarray, heading: np.ndarray, s_tip: float):
        if protrusion <= 0:
            return tip.copy(), tip[None].copy(), self.airway.branches[self.track.branch(s_tip)].name, ""
        ids, why = self._forceps_ids(heading)
        track = self.track if ids == self.track.ids else Track(self.airway, ids)
        ahead = np.arange(max(s_tip, 0.0) + 1.0, track.length, 1.0)
        path = np.vstack([tip, track.point(ahead), track.point(track.length)])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        reach = min(protrusion, float(arc[-1]))
        cut = int(np.searchsorted(arc, reach))
        end = np.array([np.interp(reach, arc, path[:, j]) for j in range(3)])
        path = np.vstack([path[:cut], end])
        stopped = why if protrusion > arc[-1] + 1e-9 else ""
        branch = int(self.airway.nearest(end, among=ids).branch)
        return end, path, self.airway.branches[branch].name, stopped

    # -- the update ----------------------------------------------------------------------------

    def update(self, axial_mm: float, rotation_deg: float, bend_deg: float, forceps_mm: float = 0.0) -> LumenState:
        t0 = time.perf_counter()
        alpha, beta = math.radians(rotation_deg), math.radians(bend_deg)
        L = self.section_params.length
        inserted = float(axial_mm) - self.entry_offset
        ids = list(self.track.ids)
        while len(ids) > 1 and inserted < self.track.last_start:  # retracted above the division
            ids.pop()
            self._set_route(ids)
        reason, solves = "", 0
        while True:
            reached = min(inserted, self.track.length)
            key = (round(reached, 6), alpha, beta, tuple(self.track.ids))
            if self._cache is None or self._cache[0] != key:
                self._cache = (key, self._section(reached - L, alpha, beta))
                solves += self._cache[1].solves
            sec = self._cache[1]
            if inserted <= self.track.length:
                break
            s_tip = reached - L + sec.local[-1, 2]
            child = self._entered(sec, s_tip)
            last = self.airway.branches[self.track.ids[-1]]
            if child is None:
                reason = f"{last.name} ends: no airway beyond it"
                break
            if not self.fits(child):
                c = self.airway.branches[child]
                reason = f"{c.name} ({c.diameter:.1f} mm) is narrower than the {self.scope_diameter:.1f} mm scope"
                break
            self._set_route(self.track.ids + [child])

        s_base = reached - L
        rod = self.track.to_world(s_base, sec.local)
        section, shaft = rod[sec.first:], rod[: sec.first + 1]
        s_tip = s_base + sec.local[-1, 2]
        E_tip = self.track.frame(s_tip)
        tip, direction, up = section[-1], E_tip @ sec.tip_tangent, E_tip @ sec.tip_up
        contacts = tuple(WallContact(float(at[2]), self.track.to_world(s_base, at[None])[0],
                                     self.track.frame(s_base + at[2]) @ F) for F, at in sec.patches())
        top = max(contacts, key=lambda c: float(np.linalg.norm(c.force)), default=None)
        force_vec = top.force if top is not None else np.zeros(3)
        force = float(np.linalg.norm(force_vec))
        level = "limit" if force >= self.force_limit else "warning" if force >= self.force_warning else "ok"

        protrusion = max(0.0, float(forceps_mm) - self.channel_length)
        f_tip, f_path, f_branch, f_stopped = self._forceps(protrusion, tip, direction, s_tip)
        nodule = self.airway.nodule
        to_nodule = float(np.linalg.norm(f_tip - nodule.center)) - nodule.radius
        tip_branch = self.airway.branches[self.track.branch(min(s_tip, self.track.length - 1e-9))]
        return LumenState(
            inserted_mm=reached, blocked=bool(reason), reason=reason,
            axial_limit_mm=self.entry_offset + self.track.length if reason else math.inf,
            route=tuple(self.airway.branches[i].name for i in self.track.ids),
            branch=tip_branch.name, generation=tip_branch.generation,
            tip_position=tip, tip_direction=direction / np.linalg.norm(direction), tip_up=up / np.linalg.norm(up),
            section=section, shaft=shaft, contacts=contacts, contact_force=force_vec, force=force,
            deflection=sec.deflection, bend_deg=sec.bend_deg, level=level,
            forceps_protrusion_mm=float(np.linalg.norm(np.diff(f_path, axis=0), axis=1).sum()),
            forceps_tip=f_tip, forceps_path=f_path, forceps_branch=f_branch, forceps_stopped=f_stopped,
            touches_nodule=protrusion > 0 and to_nodule <= 0.0, nodule_distance=to_nodule,
            solve_ms=(time.perf_counter() - t0) * 1e3, solves=solves,
        )


def bench() -> dict:
    """Update times (ms) at 50 Hz steps: advancing straight down the trachea (no contact) and
    advancing with a 20° bend held by the RB2 wall on the way to the nodule (contact every update)."""
    from backend_sim.config import SimConfig

    airway = Airway.load()
    cfg = SimConfig.load().rod

    def run(scope, axial, rotation, bend):
        times = [scope.update(a, rotation, b).solve_ms for a, b in np.broadcast(axial, bend)]
        return {"median": round(float(np.median(times)), 2), "p90": round(float(np.percentile(times, 90)), 2),
                "max": round(float(np.max(times)), 2), "updates": len(times)}

    straight = ScopeInLumen.from_config(airway, cfg)
    free = run(straight, np.arange(100.0, 220.0, 0.4), 0.0, 0.0)  # 20 mm/s at 50 Hz
    scope = ScopeInLumen.from_config(airway, cfg)
    path = airway.path(0, airway.nodule.branch)
    rotation = bend = 0.0
    for a in np.arange(100.0, 400.0, 1.0):  # drive to the stop, aiming at each next branch
        state = scope.update(a, rotation, bend)
        if len(scope.track.ids) < len(path):
            rotation, bend = scope.aim(path[len(scope.track.ids)])
        if state.blocked:
            break
    stop = state.axial_limit_mm
    scope.update(stop - 20.0, 0.0, 20.0)
    contact = run(scope, np.arange(stop - 20.0, stop, 0.4), 0.0, 20.0)
    bending = run(scope, stop - 1.0, 0.0, np.arange(0.0, 20.0, 0.8))  # 40°/s at 50 Hz
    return {"no_contact_ms": free, "contact_advancing_ms": contact, "contact_bending_ms": bending,
            "stopped_at": state.reason, "inserted_mm": round(state.inserted_mm, 1)}


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=2))
