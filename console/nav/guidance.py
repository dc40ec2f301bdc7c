"""Localisation and guidance: from the registered tip pose, where the scope is in the airway tree
and what the operator should do next to reach the planned target. Qt-free, numpy only; ~0.4 ms a
call, meant to run on every EM sample.

    g = Guide(airway)                                    # plans to the nodule (console.nav.planning)
    r = g.update(position, direction, up, forceps_protrusion_mm=0.0, bend_deg=measured_bend)
    r.instruction                                        # "Rotate CCW 91°, then bend up to 4° and advance into RUL"
    r.arrow_deg, r.target_xy                             # for the camera overlay
    g.retarget(point)                                    # a new target (e.g. snapped from the map)

Inputs are in the airway frame (mm; console.nav.airway): the tip `position`, its view `direction` and
`up` (the image's top: the bending section's +bend side), as the registered EM sensor gives them.
`bend_deg` is the bend axis's measured value; without it the bend is estimated from the pose (less
than the drive's when the section presses on the wall).

The operator's controls and how the advice uses them (console buttons):
- Advance / Retract: the scope along the airway. The insertion tube follows the lumen by itself; at
  a division the bend's direction picks the airway (predicted by console.nav.planning.entered_child):
  straight on with the tip straight, else the airway whose way in the bend points to.
- Rotate CW / CCW: the rotation axis + / −. The whole scope rolls, and with it the camera: a positive
  rotation turns the image content clockwise, and turns the bending plane with the scope.
- Bend up / down: the bend axis + / −, in one plane; "up" bends toward the image's top. So to aim at
  something on the image's right: rotate CCW 90° (it comes to the top), then bend up.
The advice at a division: rotate the bending plane onto the next airway's azimuth (`rotate_deg`,
+ = CW), bend gently (`bend_to_deg`, the bend axis value: ±ENTER_BEND_DEG, up or down by the shorter
move), advance, and straighten once inside; for the straightest airway, straighten. Where a tight
airway's wall holds the tip straighter than the bend, the tilt the pose shows decides: the bend goes
up a degree at a time until it points in (docs/navigation.md). Also the arrow
in the image toward where to go (`arrow_deg`, 0 = up, + clockwise).

The forceps leave the tip along its heading and at every division take the airway most in line with
it (predicted by console.nav.planning.forceps_branches): where the scope stops to aim them (the plan's
`aim_s`: short of a tight airway's end, where the bend has room) the advice aims the tip until the
forceps' predicted way is the planned one, then says how far to deliver them.

Image coordinates are console.nav.lens's: normalised, x right, y down, (0, 0) the centre, 1 the image
circle's rim. Distances are in mm to the target's surface (negative inside).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from console.nav.airway import Airway
from console.nav.lens import Lens, camera_frame, check_position
from console.nav.planning import (STRAIGHT_TIP_DEG, Plan, entered_child, forceps_branches, plan as make_plan,
                                  rotation_from_z, way_in_across)

# Actions
ADVANCE, STEER, RETRACT, WITHDRAW, DELIVER, AT_TARGET, AT_LIMIT = (
    "advance", "steer", "retract", "withdraw", "deliver", "at_target", "at_limit")

APPROACH_MM = 10.0  # steer for the next airway from this far before its division ...
HOLD_MM = 30.0  # ... and keep at it until this much further back (bending pulls the tip back)
STOP_TOL_MM = 3.0  # this close to where the scope stops to aim (aim_s), the forceps take over ...
FORCEPS_HOLD_MM = 25.0  # ... until the tip is this far back from it
RETRACT_CLEAR_MM = 5.0  # retract this far above the wrong airway's division
HYSTERESIS_MM = 1.0  # another airway must be this much nearer to take over from the current one
SETTLE_MM = 3.0  # in the first mm of an airway the bend that took the tip in is kept (not straightened)
AIM_MM = 10.0  # the next airway's opening: the point this deep into it (or its end)
ENTER_BEND_DEG = 4.0  # the bend set to enter a side airway: twice the straight-tip threshold, and gentle enough
#                       to stay below ~0.15 N on the wall of the narrowest airway the scope fits as it enters
ENTER_MARGIN_DEG = 1.0  # the bend's room to the straight-tip threshold, and how near bend_to counts as set
TILT_SMOOTHING = 0.1  # where the wall holds the tip, the tilt the pose shows is averaged over ~10 samples
#                       (0.3° of tracker noise → 0.07°); HELD_MARGIN_DEG over the straight-tip threshold it
#                       advances, and once advancing it may fall ENTER_MARGIN_DEG under it
HELD_MARGIN_DEG = 0.1
SAME_BEND_DEG = 0.25  # bends this close count as the same one for that average
HELD_BEND_MAX_DEG = 6.0  # the most bend asked for to tilt a held tip (8° presses the tightest airways the scope
#                          fits with up to 0.42 N, over the slave's limit; docs/lumen.md)
ENTER_AZIMUTH_MARGIN_DEG = 10.0  # the bend's room in azimuth to a sibling's sector
ROTATE_TOL_DEG = 10.0
STRAIGHT_TOL_DEG = STRAIGHT_TIP_DEG / 2  # a bend above this is straightened for advancing and retracting
FORCEPS_OUT_MM = 0.5  # protrusion above which the forceps count as out of the scope
AT_TARGET_MM = 1.0  # a point target (radius 0) counts as reached this close
FORCEPS_CONFIRM_DEG = 0.5  # the forceps are on the plan when the heading turned this far any way keeps them there
DELIVER_INTO_MM = 1.0  # deliver this far into a target (at most its radius) ...
DELIVERED_TOL_MM = FORCEPS_OUT_MM  # ... and at least that less before it says "At target" (twice that, once said)


@dataclass(frozen=True)
class Steering:
    """What aiming needs of the robot's rotation and bend axes (from its robot-info reply): their full
    speeds, the cost of the two ways to aim, and the bend's stroke. The defaults weigh both axes alike
    and limit nothing: a guide for a robot is given that robot's (console.nav.navigation)."""

    rotate_deg_s: float = 1.0
    bend_deg_s: float = 1.0
    bend_min: float = -180.0
    bend_max: float = 180.0

    @classmethod
    def of_axes(cls, axes: dict) -> "Steering":
        rot, bend = axes["rotation"], axes["bend"]
        return cls(rot.max_speed, bend.max_speed, bend.min, bend.max)

    def clamp(self, bend: float) -> float:
        return min(self.bend_max, max(self.bend_min, bend))


@dataclass(frozen=True, eq=False)
class Guidance:
    """One answer; all lengths mm, angles degrees, points in the airway frame."""

    branch: int  # the airway the tip is in
    branch_name: str
    s: float  # arc along it
    on_path: bool
    back_to: str | None  # off the path: the planned airway to retract into
    stage: str  # "scope" (driving the scope) or "forceps" (where the scope stops to aim them)
    action: str  # ADVANCE, STEER, RETRACT, WITHDRAW, DELIVER, AT_TARGET, AT_LIMIT
    instruction: str  # one line for the operator
    next_branch: int | None  # the airway to go into next (scope or forceps), None at the end
    next_name: str | None
    division_mm: float  # along the airway from the tip to the next division, or to where the scope stops
    rotate_deg: float  # rotation to apply, + = CW (0: none needed)
    bend_to_deg: float | None  # bend axis value to set; None when the advice is only a direction
    bend_dir: int  # +1 bend up, -1 bend down, 0 hold
    aim_off_axis_deg: float  # between the view axis and where to go
    arrow_deg: float | None  # image angle toward where to go: 0 up, + clockwise; None straight ahead
    aim_xy: tuple[float, float] | None  # normalised image position of where to go, when in view
    target_xy: tuple[float, float] | None  # normalised image position of the target's centre
    target_in_view: bool  # within the field of view (it may still be behind the wall)
    tip_to_target_mm: float  # straight
    route_to_target_mm: float  # along the airways (back to the path first when off it)
    forceps_tip: np.ndarray  # (3,) estimated along the forceps' predicted way
    forceps_to_target_mm: float  # straight
    deliver_mm: float  # forceps travel still to deliver (0 when none)
    forceps_on_plan: bool  # the tip's heading sends the forceps down the planned path
    steering_for: int | None  # hysteresis: the airway being aimed at (internal)
    held_tilt: tuple[float, float, int] | None = None  # entering a side airway: (bend, the tilt the pose shows
    #                                                    at it, smoothed, and over how many samples) (internal)


def guide(airway: Airway, plan: Plan, position, direction, up, *, forceps_protrusion_mm: float = 0.0,
          bend_deg: float | None = None, previous: Guidance | None = None, lens: Lens = Lens(),
          steering: Steering = Steering()) -> Guidance:
    """What to do from this tip pose (see the module docstring). `previous` is the last answer: the
    tip's airway and the steering in progress carry over so the answer does not flicker near
    divisions. Raises ValueError for a non-finite pose."""
    pos = check_position(position)
    R = camera_frame(direction, up)
    d, u = R[:, 2], -R[:, 1]
    protrusion = float(forceps_protrusion_mm)
    if not (math.isfinite(protrusion) and protrusion >= 0.0):
        raise ValueError(f"forceps_protrusion_mm must be a finite number >= 0, got {forceps_protrusion_mm!r}")
    if bend_deg is not None and not math.isfinite(bend_deg):
        raise ValueError(f"bend_deg must be finite or None, got {bend_deg!r}")

    bs = airway.branches
    tb, s = locate(airway, pos, previous.branch if previous else None, plan)
    here = bs[tb]
    axis = _tangent(here, s)
    plane, bend_obs = _bend_plane(axis, d, u)
    bend_now = float(bend_deg) if bend_deg is not None else bend_obs
    idx = plan.index(tb)
    ctx = _Ctx(airway, plan, pos, d, R, axis, plane, bend_now, protrusion, previous, lens, steering)

    if idx < 0:
        return ctx.off_path(tb, s)
    tip_s = plan.s_of(tb, s)
    to_stop = plan.aim_s - tip_s
    at_stop = idx > plan.stop_index or (idx == plan.stop_index and (
        to_stop <= STOP_TOL_MM or (previous is not None and previous.stage == "forceps"
                                   and to_stop <= STOP_TOL_MM + FORCEPS_HOLD_MM)))
    if at_stop:
        return ctx.forceps(tb, s, tip_s)
    return ctx.scope(tb, s, idx, tip_s)


class Guide:
    """Per-frame guidance toward one plan, keeping the previous answer; `retarget` plans anew."""

    def __init__(self, airway: Airway, plan: Plan | None = None, lens: Lens = Lens(), steering: Steering = Steering()):
        self.airway, self.lens, self.steering = airway, lens, steering
        self.plan = plan if plan is not None else make_plan(airway)
        self.last: Guidance | None = None

    def retarget(self, target_point=None, **plan_kw) -> Plan:
        """Plan to a new target (None: the nodule) with the same scope and forceps unless given."""
        plan_kw.setdefault("scope_diameter", self.plan.scope_diameter)
        plan_kw.setdefault("forceps_diameter", self.plan.forceps_diameter)
        self.plan = make_plan(self.airway, target_point, **plan_kw)
        return self.plan

    def update(self, position, direction, up, forceps_protrusion_mm: float = 0.0,
               bend_deg: float | None = None) -> Guidance:
        self.last = guide(self.airway, self.plan, position, direction, up, forceps_protrusion_mm=forceps_protrusion_mm,
                          bend_deg=bend_deg, previous=self.last, lens=self.lens, steering=self.steering)
        return self.last


# -- localisation ---------------------------------------------------------------------------------

def locate(airway: Airway, position, previous: int | None = None, plan: Plan | None = None) -> tuple[int, float]:
    """(branch id, arc along it) of the airway a tip at `position` is in. With the previous answer,
    only it, its parent and its children compete: it keeps the tip unless another is HYSTERESIS_MM
    nearer, a child takes over only once the tip is past the child's start, and on a tie the planned
    path wins. Without it, or when the tip is far from all of them, the whole tree is searched."""
    p = np.asarray(position, dtype=float)
    if previous is None:
        n = airway.nearest(p)
        return int(n.branch), float(n.s)
    bs = airway.branches
    prev = bs[previous]
    cands = [prev.id, *prev.children] + ([prev.parent] if prev.parent is not None else [])
    dist = _tree(airway).distances(p, cands)  # id -> (distance, s, arc past the start)
    best = min(dist, key=lambda c: dist[c][0])
    if dist[best][0] > bs[best].radius_at(dist[best][1]) + 3.0:  # lost track (a jump): search everything
        n = airway.nearest(p)
        return int(n.branch), float(n.s)
    near = [c for c in cands if dist[c][0] <= dist[best][0] + HYSTERESIS_MM
            and (c not in prev.children or dist[c][2] > 0.0)]
    if prev.id in near or not near:
        return prev.id, dist[prev.id][1]
    on_plan = [c for c in near if plan is not None and plan.index(c) >= 0]
    pick = min(on_plan or near, key=lambda c: dist[c][0])
    return pick, dist[pick][1]


class _Tree:
    """The tree's segments as arrays, built once per airway, for per-frame queries."""

    def __init__(self, airway: Airway):
        bs = airway.branches
        self.a = np.concatenate([b.points[:-1] for b in bs])
        self.d = np.concatenate([np.diff(b.points, axis=0) for b in bs])
        self.len2 = np.einsum("ij,ij->i", self.d, self.d)
        self.seg = np.sqrt(self.len2)
        self.s0 = np.concatenate([b.arc[:-1] for b in bs])
        counts = [len(b.points) - 1 for b in bs]
        self.start = np.concatenate([[0], np.cumsum(counts)])

    def distances(self, p: np.ndarray, ids) -> dict[int, tuple[float, float, float]]:
        """Per branch id: distance from p to its centerline, the arc of the nearest point, and how far
        p's projection on the first segment's line lies past the branch's start (negative before)."""
        idx = np.concatenate([np.arange(self.start[i], self.start[i + 1]) for i in ids])
        a, d = self.a[idx], self.d[idx]
        t_raw = ((p - a) * d).sum(axis=1) / self.len2[idx]
        t = np.clip(t_raw, 0.0, 1.0)
        off = a + t[:, None] * d - p
        dd = (off * off).sum(axis=1)
        out, k0 = {}, 0
        for i in ids:
            n = self.start[i + 1] - self.start[i]
            k = k0 + int(np.argmin(dd[k0:k0 + n]))
            out[i] = (math.sqrt(dd[k]), float(self.s0[idx[k]] + t[k] * self.seg[idx[k]]), float(t_raw[k0] * self.seg[idx[k0]]))
            k0 += n
        return out


@lru_cache(maxsize=4)
def _tree(airway: Airway) -> _Tree:
    return _Tree(airway)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _norm(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def _tangent(b, s: float) -> np.ndarray:
    k = int(np.clip(np.searchsorted(b.arc, s, side="right") - 1, 0, len(b.points) - 2))
    v = b.points[k + 1] - b.points[k]
    return v / _norm(v)


# -- steering -------------------------------------------------------------------------------------

def _bend_plane(axis: np.ndarray, d: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
    """The +bend direction ⟂ the airway's axis (where "bend up" takes the tip) and the bend the pose
    shows (degrees). The tip's up is the bent section's +bend side tilted back by the bend, so its
    part across the axis is the bend direction (reversed if the tip looks backwards)."""
    across = u - (u @ axis) * axis
    n = _norm(across)
    if n < 1e-6:  # up along the axis: the tip looks sideways; its direction gives the plane
        across = d - (d @ axis) * axis
        n = _norm(across)
    plane = across / n * (1.0 if d @ axis >= 0 else -1.0)
    return plane, math.degrees(math.atan2(float(d @ plane), float(d @ axis)))


def _aim(axis, plane, bend_now: float, want: np.ndarray, prev_sign: int, steering: Steering,
         tilt: float | None = None) -> tuple[float, float]:
    """(rotation, bend) that point the tip along `want`: the bend plane turned onto it with bend up,
    or opposite with bend down, whichever takes less time (a switch of side costs half a second more,
    and up is preferred on a tie) among those within the bend's stroke (the nearest to it when
    neither is). With `tilt`, the bend is that many degrees toward `want` instead."""
    across = want - (want @ axis) * axis
    n = _norm(across)
    if n < 1e-9:
        return 0.0, 0.0
    b = across / n
    if tilt is None:
        tilt = math.degrees(math.atan2(n, float(want @ axis)))
    # + rotation turns the bend plane from e2 toward e1, i.e. negatively about the axis
    up = -math.degrees(math.atan2(float(_cross(plane, b) @ axis), float(plane @ b)))
    options = [(up, tilt, 1), (_wrap(up + 180.0), -tilt, -1)]

    def cost(o):
        beyond = abs(o[1] - steering.clamp(o[1]))  # degrees the bend's stroke lacks: ruled out first
        switch = 0.5 if prev_sign and o[2] != prev_sign else 0.0
        seconds = abs(o[0]) / steering.rotate_deg_s + abs(o[1] - bend_now) / steering.bend_deg_s
        return beyond, seconds + switch + (0.0 if o[2] > 0 else 0.1)
    rot, bend, _ = min(options, key=cost)
    return rot, steering.clamp(bend)


def _turned(d: np.ndarray, deg: float, n: int = 6) -> np.ndarray:
    """n unit directions `deg` from the unit vector d, evenly around it."""
    phi, t = np.arange(n) * 2 * math.pi / n, math.radians(deg)
    cone = np.stack([math.sin(t) * np.cos(phi), math.sin(t) * np.sin(phi), np.full(n, math.cos(t))], axis=1)
    return cone @ rotation_from_z(d).T


def _wrap(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _rotation_words(rot: float) -> str:
    return f"Rotate {'CW' if rot > 0 else 'CCW'} {abs(rot):.0f}°"


def _bend_words(bend_to: float, bend_now: float) -> str:
    return f"bend {'up' if bend_to > bend_now else 'down'} to {bend_to:.0f}°"


class _Ctx:
    """One call's inputs and the pieces of the answer every branch of the logic shares."""

    def __init__(self, airway, plan, pos, d, R, axis, plane, bend_now, protrusion, previous, lens, steering):
        self.airway, self.plan, self.pos, self.d, self.R = airway, plan, pos, d, R
        self.axis, self.plane, self.bend_now, self.protrusion = axis, plane, bend_now, protrusion
        self.previous, self.lens, self.steering = previous, lens, steering

    # the three situations

    def off_path(self, tb: int, s: float) -> Guidance:
        bs, plan = self.airway.branches, self.plan
        lineage = self.airway.lineage(tb)
        back = next(i for i in lineage if plan.index(i) >= 0)
        # back along the tree to the division where the path was left, then on along the path
        to_junction = s + sum(bs[i].length for i in lineage[1:lineage.index(back)])
        junction_s = plan.s_of(back, bs[back].length)
        route = to_junction + max(0.0, plan.reach_s - junction_s) + plan.gap_mm
        name = bs[back].name
        if self.protrusion > FORCEPS_OUT_MM:
            return self._answer(tb, s, False, name, "scope", WITHDRAW, self._withdraw_all(), None, to_junction,
                                route=route)
        straighten = abs(self.bend_now) > STRAIGHT_TOL_DEG
        text = ("Straighten (" + _bend_words(0.0, self.bend_now) + ") and retract" if straighten else "Retract") + f" to {name}"
        return self._answer(tb, s, False, name, "scope", RETRACT, text, None, to_junction, route=route,
                            bend_to=0.0 if straighten else None)

    def scope(self, tb: int, s: float, idx: int, tip_s: float) -> Guidance:
        bs, plan, prev = self.airway.branches, self.plan, self.previous
        route = max(0.0, plan.reach_s - tip_s) + plan.gap_mm
        # Straighten to advance, but not just past a division: the scope may not be committed yet
        straighten = abs(self.bend_now) > STRAIGHT_TOL_DEG and (idx == 0 or s >= SETTLE_MM)
        if self.protrusion > FORCEPS_OUT_MM:
            nxt = plan.path[idx + 1] if idx < plan.stop_index else None
            return self._answer(tb, s, True, None, "scope", WITHDRAW, self._withdraw_all(), nxt,
                                plan.aim_s - tip_s, route=route)
        if idx == plan.stop_index:  # on the way to the stop
            to_stop = plan.aim_s - tip_s
            nxt = plan.path[idx + 1] if idx + 1 < len(plan.path) else None
            where = f"the end of {bs[tb].name}" if plan.scope_stop_reason != "at the target" else "the target"
            if plan.aim_s < plan.scope_stop_s:  # a tight airway: the bend needs the room before it
                back = plan.scope_stop_s - plan.aim_s
                where = f"{back:.0f} mm before {where}, where the bend has room to aim the forceps"
            text = f"Advance {to_stop:.0f} mm to {where} (the scope stops there)"
            if straighten:
                text = "Straighten (" + _bend_words(0.0, self.bend_now) + f") and advance {to_stop:.0f} mm to {where}"
            return self._answer(tb, s, True, None, "scope", ADVANCE, text, nxt, to_stop, route=route,
                                bend_to=0.0 if straighten else None)

        child = bs[plan.path[idx + 1]]
        to_div = plan.start_s[idx + 1] - tip_s
        bent = abs(self.bend_now) > STRAIGHT_TOL_DEG
        if prev is not None and prev.action == RETRACT and prev.back_to == bs[tb].name and (
                to_div < RETRACT_CLEAR_MM or bent):  # back from a wrong airway: clear its division, straight
            more = max(0.0, RETRACT_CLEAR_MM - to_div)
            text = (f"Retract {more:.0f} mm more, clear of the division" if more > 0.5 else "Retract") if not bent \
                else "Straighten (" + _bend_words(0.0, self.bend_now) + ")" + (f" and retract {more:.0f} mm more" if more > 0.5 else "")
            return self._answer(tb, s, True, bs[tb].name, "scope", RETRACT, text, child.id, to_div, route=route,
                                bend_to=0.0 if bent else None)
        steering = to_div <= APPROACH_MM or (prev is not None and prev.steering_for == child.id
                                             and to_div <= APPROACH_MM + HOLD_MM)
        if not steering:
            text = f"Advance toward {child.name} ({to_div:.0f} mm)"
            if straighten:
                text = "Straighten (" + _bend_words(0.0, self.bend_now) + f") and advance toward {child.name}"
            return self._answer(tb, s, True, None, "scope", ADVANCE, text, child.id, to_div, route=route,
                                bend_to=0.0 if straighten else None)

        # At the division the bend's direction picks the child (console.nav.planning.entered_child): a gentle
        # bend toward its azimuth, or a straight tip for the straightest child. The tip's heading as it
        # gets there: the present bend, about the parent's end direction.
        a = bs[tb].end_direction
        across = self.plane - (self.plane @ a) * a
        free = math.cos(math.radians(self.bend_now)) * a + math.sin(math.radians(self.bend_now)) * across / _norm(across)
        straight_on = entered_child(self.airway, tb, a) == child.id
        enters = _enters(self.airway, tb, child.id, free)
        if enters and straight_on:
            if abs(self.bend_now) <= ENTER_BEND_DEG + ENTER_MARGIN_DEG:
                return self._answer(tb, s, True, None, "scope", ADVANCE, f"Advance into {child.name}", child.id,
                                    to_div, route=route, steering_for=child.id)
        elif enters:
            # A tight airway's wall holds the tip straighter than the drive bends it, and the tip as it is
            # picks the airway: the bend goes up a degree at a time until the pose shows it pointing in.
            tilt = self.d - (self.d @ a) * a
            seen = math.degrees(math.atan2(_norm(tilt), float(self.d @ a)))
            held = prev.held_tilt if prev is not None and prev.steering_for == child.id else None
            samples = 1
            if held is not None and abs(held[0] - self.bend_now) < SAME_BEND_DEG:  # average out the tracker's noise
                seen, samples = held[1] + TILT_SMOOTHING * (seen - held[1]), held[2] + 1
            going = prev is not None and prev.action == ADVANCE and prev.steering_for == child.id
            need = STRAIGHT_TIP_DEG + (-ENTER_MARGIN_DEG if going else HELD_MARGIN_DEG)  # hysteresis once going
            sure = going or samples * TILT_SMOOTHING >= 1.0 or abs(seen - need) > ENTER_MARGIN_DEG
            towards = entered_child(self.airway, tb, a + tilt / max(_norm(tilt), 1e-12)) == child.id
            keep = dict(route=route, steering_for=child.id, held_tilt=(self.bend_now, seen, samples))
            if towards and not sure:
                return self._answer(tb, s, True, None, "scope", STEER, f"Hold the bend; then advance into {child.name}",
                                    child.id, to_div, **keep)
            if towards and seen >= need and min(abs(self.bend_now), seen) <= ENTER_BEND_DEG + ENTER_MARGIN_DEG:
                return self._answer(tb, s, True, None, "scope", ADVANCE, f"Advance into {child.name}", child.id,
                                    to_div, **keep)
            if towards and seen < need:
                bend_to = self.steering.clamp(self.bend_now + math.copysign(1.0, self.bend_now))
                if abs(bend_to) > HELD_BEND_MAX_DEG or bend_to == self.bend_now:
                    return self._answer(tb, s, True, None, "scope", AT_LIMIT,
                                        f"The wall holds the tip straight at {self.bend_now:.0f}° of bend: more would "
                                        f"press it over the force limit; {child.name} cannot be entered from here",
                                        child.id, to_div, **keep)
                return self._answer(tb, s, True, None, "scope", STEER,
                                    _bend_words(bend_to, self.bend_now).capitalize()
                                    + f" (the wall holds the tip straight) and advance into {child.name}", child.id,
                                    to_div, bend_to=bend_to, bend_dir=1 if bend_to > self.bend_now else -1, **keep)
        if straight_on:
            rot, bend_to = 0.0, 0.0  # straight on
        else:
            prev_sign = prev.bend_dir if prev is not None and prev.steering_for == child.id else 0
            rot, bend_to = _aim(self.axis, self.plane, self.bend_now, way_in_across(self.airway, child.id), prev_sign,
                                self.steering, tilt=ENTER_BEND_DEG)
        parts = []
        if abs(rot) > ROTATE_TOL_DEG:
            parts.append(_rotation_words(rot))
        else:
            rot = 0.0
        bend_dir = 0
        if abs(bend_to - self.bend_now) > ENTER_MARGIN_DEG:
            parts.append(("then " if parts else "") + _bend_words(bend_to, self.bend_now))
            bend_dir = 1 if bend_to > self.bend_now else -1
        text = ", ".join(parts) + f" and advance into {child.name}" if parts else f"Advance into {child.name}"
        text = text[0].upper() + text[1:]
        return self._answer(tb, s, True, None, "scope", STEER, text, child.id, to_div, route=route, rotate=rot,
                            bend_to=bend_to, bend_dir=bend_dir, steering_for=child.id)

    def forceps(self, tb: int, s: float, tip_s: float) -> Guidance:
        bs, plan = self.airway.branches, self.plan
        route = max(0.0, plan.reach_s - tip_s) + plan.gap_mm
        ids = list(reversed(self.airway.lineage(tb)))
        past = tip_s - plan.aim_s
        if past > STOP_TOL_MM and plan.aim_s < plan.scope_stop_s and self.protrusion <= FORCEPS_OUT_MM:
            # gone on into the tight end, where the walls would hold the bend: back to where it has room
            return self._answer(tb, s, True, None, "scope", RETRACT,
                                f"Retract {past:.0f} mm, where the bend has room to aim the forceps",
                                plan.path[plan.stop_index + 1] if plan.stop_index + 1 < len(plan.path) else None,
                                -past, route=route)

        def leaves(heading) -> tuple[list[int], int | None]:
            """The forceps' predicted way from this heading, and the first division past the tip where it
            leaves the plan (None: it does not)."""
            way, _ = forceps_branches(self.airway, ids, heading, plan.forceps_diameter)
            return way, next((j for j in range(len(ids), len(way) + 1) if j < len(plan.path)
                              and plan.start_s[j] < min(plan.reach_s, plan.forceps_end_s)
                              and (j >= len(way) or way[j] != plan.path[j])), None)

        f_s = tip_s + self.protrusion  # the forceps tip's arc along the way
        way, wrong = leaves(self.d)
        if wrong is None and plan.forceps_heading is not None and all(
                leaves(h)[1] is None for h in _turned(plan.forceps_heading, FORCEPS_CONFIRM_DEG)):
            # the plan's heading has the room: ask it of this one too, turned FORCEPS_CONFIRM_DEG any way (the
            # tracker's noise, the registration's error), at the divisions the forceps have still to pass
            wrong = next((w for w in (leaves(h)[1] for h in _turned(self.d, FORCEPS_CONFIRM_DEG))
                          if w is not None and plan.start_s[w] > f_s), None)
        on_plan = wrong is None
        prev = self.previous
        if (not on_plan and prev is not None and prev.stage == "forceps" and prev.forceps_on_plan
                and self.protrusion > FORCEPS_OUT_MM and f_s > plan.start_s[wrong] + FORCEPS_OUT_MM):
            # forceps already past that division on the plan stay in their airway: a wobble of the
            # tracked heading (0.3° of EM noise) must not turn the advice into "withdraw"
            way, on_plan = list(plan.path), True
        f_tip = _walk(self.airway, way, tb, s, self.protrusion)
        to_stop = plan.aim_s - tip_s
        if not on_plan:
            div_s = plan.start_s[wrong]
            nxt = plan.path[wrong]
            if f_s > div_s + FORCEPS_OUT_MM:  # already past it the wrong way
                back = f_s - div_s + 1.0
                return self._answer(tb, s, True, None, "forceps", WITHDRAW,
                                    f"Withdraw the forceps {back:.0f} mm, to before {bs[nxt].name}", nxt, to_stop,
                                    route=route, f_tip=f_tip, f_on_plan=False)
            return self._aim_forceps(tb, s, nxt, to_stop, route, f_tip)
        # as far as the airways take them toward the target: into it, or to the nearest point of a target off them
        limit = plan.forceps_end_s if plan.gap_mm <= 0.0 else min(plan.forceps_end_s, plan.reach_s)
        deliver_to = min(plan.reach_s + min(DELIVER_INTO_MM, plan.target_radius), limit)
        f_dist = _norm(f_tip - plan.target) - plan.target_radius
        j = next((k for k in range(len(plan.path)) if plan.start_s[k] > f_s), None)
        nxt = plan.path[j] if j is not None and plan.start_s[j] < min(plan.reach_s, plan.forceps_end_s) else None
        done = dict(route=route, f_tip=f_tip, f_on_plan=True)
        # at the target once delivered to where the advice sends them, not at its surface: the simulator's
        # forceps (its own model, and the tip as the tracker and the registration show it) may lag the estimate
        short = DELIVERED_TOL_MM if prev is None or prev.action != AT_TARGET else 2 * DELIVERED_TOL_MM  # hysteresis
        if f_dist <= max(0.0, AT_TARGET_MM - plan.target_radius) and f_s >= deliver_to - short:
            return self._answer(tb, s, True, None, "forceps", AT_TARGET, "At target", None, to_stop, **done)
        if f_s > deliver_to + FORCEPS_OUT_MM:  # through it and out the far side
            back = f_s - deliver_to
            return self._answer(tb, s, True, None, "forceps", WITHDRAW, f"Withdraw the forceps {back:.0f} mm",
                                None, to_stop, **done)
        if f_s >= limit - FORCEPS_OUT_MM:
            why = f" ({plan.forceps_stop_reason})" if plan.forceps_stop_reason else \
                " (it lies outside the airways)" if plan.gap_mm > 0 else ""
            return self._answer(tb, s, True, None, "forceps", AT_LIMIT,
                                f"The forceps can go no further: {f_dist:.1f} mm from the target{why}", None, to_stop,
                                **done)
        more = max(deliver_to - f_s, 1.0)
        return self._answer(tb, s, True, None, "forceps", DELIVER, f"Deliver the forceps {more:.0f} mm", nxt, to_stop,
                            deliver=more, **done)

    # pieces

    def _aim_forceps(self, tb, s, nxt, to_stop, route, f_tip) -> Guidance:
        """Turn the tip's heading toward the plan's forceps heading: rotation, then a bend direction
        (closed loop on the heading the pose shows; the wall takes part of any bend)."""
        plan, bs = self.plan, self.airway.branches
        want = plan.forceps_heading if plan.forceps_heading is not None else bs[nxt].direction
        prev = self.previous
        prev_sign = prev.bend_dir if prev is not None and prev.stage == "forceps" else 0
        # the bend the pose shows is what the forceps follow here: aim with it, not the drive's value
        _, seen = _bend_plane(self.axis, self.d, -self.R[:, 1])
        rot, bend_to = _aim(self.axis, self.plane, seen, want, prev_sign, self.steering)
        parts = []
        if abs(rot) > ROTATE_TOL_DEG:
            parts.append(_rotation_words(rot))
        else:
            rot = 0.0
        bend_dir = 1 if bend_to > seen else -1
        parts.append(("then " if parts else "") + f"bend {'up' if bend_dir > 0 else 'down'}")
        text = ", ".join(parts) + f" to aim the forceps into {bs[nxt].name}"
        text = text[0].upper() + text[1:]
        return self._answer(tb, s, True, None, "forceps", STEER, text, nxt, to_stop, route=route, rotate=rot,
                            bend_dir=bend_dir, f_tip=f_tip, f_on_plan=False, aim_dir=want)

    def _withdraw_all(self) -> str:
        return f"Withdraw the forceps into the scope ({self.protrusion:.0f} mm)"

    def _answer(self, tb, s, on_path, back_to, stage, action, text, nxt, division, *, route, rotate=0.0,
                bend_to=None, bend_dir=0, steering_for=None, f_tip=None, f_on_plan=None, deliver=0.0,
                aim_dir=None, held_tilt=None) -> Guidance:
        bs, plan, R, lens = self.airway.branches, self.plan, self.R, self.lens
        if bend_to is not None and bend_dir == 0 and abs(bend_to - self.bend_now) > STRAIGHT_TOL_DEG:
            bend_dir = 1 if bend_to > self.bend_now else -1
        # where to go, in the image: the next airway's opening, or the heading to aim the forceps along
        if action not in (ADVANCE, STEER):
            v = None
        elif aim_dir is not None:
            v = aim_dir @ R
        elif nxt is not None:
            v = (opening(self.airway, nxt) - self.pos) @ R
        else:
            v = None
        arrow, aim_xy, off = None, None, 0.0
        if v is not None:
            off = math.degrees(math.atan2(math.hypot(v[0], v[1]), v[2]))
            if off > 3.0:
                arrow = math.degrees(math.atan2(v[0], -v[1]))
            if lens.in_view(v):
                aim_xy = tuple(float(x) for x in lens.project(v))
        t = (plan.target - self.pos) @ R
        in_view = bool(lens.in_view(t))
        target_xy = tuple(float(x) for x in lens.project(t)) if in_view else None
        if f_tip is None:
            f_tip = self.pos.copy() if self.protrusion <= 0 else self.pos + self.protrusion * self.d
        if f_on_plan is None:
            f_on_plan = False
        return Guidance(
            branch=tb, branch_name=bs[tb].name, s=s, on_path=on_path, back_to=back_to, stage=stage, action=action,
            instruction=text, next_branch=nxt, next_name=bs[nxt].name if nxt is not None else None,
            division_mm=float(division), rotate_deg=float(rotate), bend_to_deg=bend_to, bend_dir=int(bend_dir),
            aim_off_axis_deg=off, arrow_deg=arrow, aim_xy=aim_xy, target_xy=target_xy, target_in_view=in_view,
            tip_to_target_mm=_norm(plan.target - self.pos) - plan.target_radius,
            route_to_target_mm=float(route), forceps_tip=f_tip,
            forceps_to_target_mm=_norm(plan.target - f_tip) - plan.target_radius,
            deliver_mm=float(max(deliver, 0.0)), forceps_on_plan=bool(f_on_plan), steering_for=steering_for,
            held_tilt=held_tilt)


def opening(airway: Airway, branch: int) -> np.ndarray:
    """Where a branch's opening is, seen from its parent: the centerline point AIM_MM past the
    division (or its end), inside the dark hole the camera shows; the guidance arrow points there."""
    b = airway.branches[branch]
    return b.point_at(min(b.length, AIM_MM))


def _enters(airway: Airway, parent: int, child: int, heading: np.ndarray) -> bool:
    """Whether a tip along `heading` at the end of `parent` enters `child` by the scope's rule
    (console.nav.planning.entered_child, its prediction of backend_sim/lumen.py) with room to spare: also with its
    deflection ENTER_MARGIN_DEG less or more, and its azimuth ENTER_AZIMUTH_MARGIN_DEG either way."""
    a = airway.branches[parent].end_direction
    across = heading - (heading @ a) * a
    n = _norm(across)
    e1 = across / n if n > 1e-9 else _cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 = e1 / _norm(e1)
    e2 = _cross(a, e1)
    deflection = math.atan2(n, float(heading @ a))
    m, az = math.radians(ENTER_MARGIN_DEG), math.radians(ENTER_AZIMUTH_MARGIN_DEG)
    d = np.maximum(deflection + np.array([0.0, -m, m, 0.0, 0.0]), 0.0)[:, None]
    phi = np.array([0.0, 0.0, 0.0, -az, az])[:, None]
    h = np.cos(d) * a + np.sin(d) * (np.cos(phi) * e1 + np.sin(phi) * e2)
    return bool(np.all(entered_child(airway, parent, h) == child))


def _walk(airway: Airway, way: list[int], tb: int, s: float, length: float) -> np.ndarray:
    """The point `length` further along the branches `way` (which contains tb) from arc s in tb,
    stopping at the way's end."""
    bs = airway.branches
    i = way.index(tb)
    left = length
    while True:
        b = bs[way[i]]
        if s + left <= b.length or i + 1 == len(way):
            return b.point_at(min(s + left, b.length))
        left -= b.length - s
        i, s = i + 1, 0.0


# -- benchmark ------------------------------------------------------------------------------------

def guidance_bench(samples: int = 2000, seed: int = 5) -> dict:
    """Milliseconds per call on the default phantom: `plan` to the nodule, `snap` of a map pick, and
    `Guide.update` per EM sample along the planned route (the pose on the centerline looking along it,
    with 0.5 mm / 0.3° of tracker-like noise), against the baseline of one `Airway.nearest` per sample.
    Prints nothing; returns the figures (python -m console.nav.guidance prints them as JSON)."""
    import time

    from console.nav.planning import snap

    airway = Airway.load()
    rng = np.random.default_rng(seed)

    def stats(t: list[float]) -> dict:
        a = np.asarray(t) * 1e3
        return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 4),
                "p99_ms": round(float(np.percentile(a, 99)), 4), "max_ms": round(float(a.max()), 4)}

    def timed(fn, n: int) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
        return out

    p = make_plan(airway)
    plan_t = timed(lambda: make_plan(airway), 100)
    picks = rng.uniform([-60, 0], [60, 240], size=(200, 2))
    it = iter(picks)
    snap_t = timed(lambda: snap(airway, "coronal", next(it)), len(picks))

    s = np.linspace(10.0, p.aim_s, samples)
    pos = p.point_at(s)
    ahead = p.point_at(s + 2.0) - pos
    ahead /= np.linalg.norm(ahead, axis=1, keepdims=True)
    pos = pos + rng.normal(0.0, 0.5 / math.sqrt(3), pos.shape)
    ahead = ahead + rng.normal(0.0, math.radians(0.3) / math.sqrt(2), ahead.shape)
    up = np.array([0.0, 1.0, 0.0])
    g = Guide(airway, p)
    guide_t, nearest_t = [], []
    for q, d in zip(pos, ahead):
        u = up if abs(d[1]) < 0.9 * np.linalg.norm(d) else np.array([0.0, 0.0, -1.0])
        t0 = time.perf_counter()
        g.update(q, d, u, 0.0, 0.0)
        t1 = time.perf_counter()
        airway.nearest(q)
        t2 = time.perf_counter()
        guide_t.append(t1 - t0)
        nearest_t.append(t2 - t1)
    per_frame = stats(guide_t)
    baseline = stats(nearest_t)
    return {"plan": p.summary(), "plan_ms": stats(plan_t), "snap_ms": stats(snap_t),
            "guide_update_ms": per_frame, "baseline_airway_nearest_ms": baseline,
            "guide_over_nearest_p50": round(per_frame["p50_ms"] / baseline["p50_ms"], 2)}


if __name__ == "__main__":
    import json

    print(json.dumps(guidance_bench(), indent=1))
