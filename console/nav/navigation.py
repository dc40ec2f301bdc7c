"""Navigation as the console shows it: the registered EM tip in the airway, the plan to the target and
the guidance toward it. Qt-free; the ConsoleModel updates it on the GUI thread when an EM sample
arrives (40 Hz), and the map and the camera's guidance overlay draw `frame`.

Nothing is placed in the airway before the registration exists: the map says "not registered" rather
than draw a tip in a wrong place. The EM sensor's frame (backend_sim/em_tracker.py, docs/navigation.md):
z along the tip's direction, y toward its up (the +bend side).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from console.nav.em import EmTrack
from console.nav.guidance import Guidance, Guide, Steering
from console.nav.lens import Lens
from console.nav.planning import Plan, snap
from console.nav.registration import Registration, RegistrationError
from console.wire.robot import Robot

log = logging.getLogger(__name__)

TRAIL_DRAWN_S = 20.0  # the map draws this much of the recent trail
LANDMARK_WINDOW_S = 0.5  # a landmark is the EM tip position averaged over this long
LANDMARK_MAX_SPREAD_MM = 1.5  # the tip moved more than this (RMS) meanwhile: not held still, refused


@dataclass(frozen=True, eq=False)
class NavFrame:
    """What the views draw now. Positions in the airway frame, mm; None where there is nothing to draw."""

    registered: bool
    tip: np.ndarray | None  # registered tip position
    heading: np.ndarray | None  # unit view direction
    trail: np.ndarray | None  # (n, 3) the recent registered trail
    guidance: Guidance | None
    sample_stamp: float  # the EM sample's stamp (slave clock, UNIX s); 0 without one
    problem: str  # why nothing is drawn or what is wrong with the tracker, "" when all is well


_EMPTY = NavFrame(False, None, None, None, None, 0.0, "no EM samples yet")


class Navigation:
    def __init__(self, em: EmTrack, registration: Registration):
        self.em, self.registration = em, registration
        self.airway = registration.airway
        self.guide = Guide(self.airway)
        self._target = None  # the target point picked, None: the nodule
        self.frame: NavFrame = _EMPTY
        self.plan_version = 0  # bumped when the plan changes: the map redraws the path then
        self.update_ms: deque[float] = deque(maxlen=2000)  # per update, for the benchmark

    @property
    def plan(self) -> Plan:
        return self.guide.plan

    def use_robot(self, robot: Robot) -> None:
        """Plan, register, aim and project with this robot's scope, forceps, axes and lens."""
        self.registration.use_scope(robot.scope_diameter)
        self.guide.lens = Lens(robot.lens.fov_deg, robot.lens.distortion)
        if {"rotation", "bend"} <= robot.axes.keys():
            self.guide.steering = Steering.of_axes(robot.axes)
        plan = self.guide.plan
        if (plan.scope_diameter, plan.forceps_diameter) != (robot.scope_diameter, robot.forceps_diameter):
            self.guide.retarget(self._target, scope_diameter=robot.scope_diameter,
                                forceps_diameter=robot.forceps_diameter)
            self.guide.last = None
            self.plan_version += 1

    def retarget(self, point=None) -> Plan:
        """Plan to a new target (None: the nodule)."""
        plan = self.guide.retarget(point)
        self._target = point
        self.guide.last = None
        self.plan_version += 1
        log.info("target %s: path %s", np.round(plan.target, 1).tolist(), " → ".join(plan.names))
        return plan

    def pick(self, projection: str, a: float, b: float) -> Plan:
        """A tap on a map projection (its two airway coordinates, mm): the target becomes the airway
        point under it."""
        s = snap(self.airway, projection, (a, b))
        return self.retarget(s.point)

    # -- registration: each returns (why it could not be done or "", what was done or None) --------
    def reset_registration(self) -> tuple[str, dict | None]:
        self.registration.reset()
        return "", {}

    def record_landmark(self, name: str) -> tuple[str, dict | None]:
        """The EM tip position, averaged over LANDMARK_WINDOW_S, recorded as landmark `name`; solved
        once three are recorded."""
        reg = self.registration
        if name not in reg.landmarks:
            return f"registration: no landmark {name!r} (landmarks: {', '.join(reg.landmarks)})", None
        title = reg.landmarks[name].title
        try:
            point, spread, n = self.em.average(LANDMARK_WINDOW_S)
        except ValueError as exc:
            return f"{title} not recorded: {exc}", None
        if spread > LANDMARK_MAX_SPREAD_MM:
            return f"{title} not recorded: hold the scope still (the tip moved {spread:.1f} mm RMS)", None
        reg.record(name, point)
        detail = {"landmark": name, "tracker_point": np.round(point, 3).tolist(), "spread_mm": round(spread, 3),
                  "samples": n}
        if len(reg.recorded) >= 3:
            try:
                reg.solve()
            except RegistrationError as exc:  # the landmark is recorded: say why there is no solution
                return f"registration: {exc}", detail
        return "", detail

    def refine_registration(self) -> tuple[str, dict | None]:
        _, trail = self.em.trail()
        detail = {"trail_samples": len(trail)}
        try:
            self.registration.refine(trail)
        except RegistrationError as exc:  # recorded as tried, with the registration as it stays
            return f"registration: {exc}", detail
        return "", detail

    def update(self, forceps_protrusion_mm: float = 0.0, bend_deg: float | None = None) -> NavFrame:
        t0 = time.perf_counter()
        self.frame = self._compute(forceps_protrusion_mm, bend_deg)
        self.update_ms.append((time.perf_counter() - t0) * 1e3)
        return self.frame

    def _compute(self, protrusion: float, bend_deg: float | None) -> NavFrame:
        em, reg = self.em, self.registration
        stamp = em.sample.stamp if em.sample is not None else 0.0
        if not reg.registered:
            return NavFrame(False, None, None, None, None, stamp,
                            "not registered: record the landmarks (the tip is not drawn until then)")
        _, trail = em.trail(TRAIL_DRAWN_S)
        trail = reg.to_airway(trail) if len(trail) else None
        pose = em.tip_pose()
        if pose is None:
            return NavFrame(True, None, None, trail, None, stamp, em.problem or "no EM pose")
        position, rotation = pose
        tip = reg.to_airway(position)
        heading, up = reg.direction_to_airway(rotation[:, 2]), reg.direction_to_airway(rotation[:, 1])
        try:
            guidance = self.guide.update(tip, heading, up, forceps_protrusion_mm=max(0.0, protrusion),
                                         bend_deg=bend_deg if bend_deg is None or math.isfinite(bend_deg) else None)
        except ValueError as exc:  # a degenerate pose: show the tip, give no advice
            log.warning("no guidance for this pose: %s", exc)
            guidance = None
        return NavFrame(True, tip, heading, trail, guidance, stamp, em.problem)
