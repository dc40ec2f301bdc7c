"""The headless `navigate` scenario: register the EM tracker on the landmarks, follow the guidance by
touch from the trachea to the target, deliver the forceps into the nodule and take a biopsy (open and
close the jaws). Every action goes through the widgets; the report carries the distance to the target
and the wall's force on the scope over time, and the run fails if that force ever reached the slave's limit.

The scripted operator's eyes: while registering, it recognises where the tip is from the simulator's
tip readout (the camera shows the same); from then on it looks only at the console's guidance, which
comes from the registered EM sensor.
"""

from __future__ import annotations

import math
import time

import numpy as np
from PySide6.QtCore import QTimer

from console.nav import guidance as gd
from ui.tour import Tour, pump, wait_until

BRAKE_MM = {"normal": 0.6, "fine": 0.1}  # about how far a released axial jog runs on at that speed
STEP_TIMEOUT_S = 20.0
FORCE_SAMPLE_MS = 50  # the wall force is read from the slave's tip state this often for the report


class Navigate(Tour):
    scenario = "navigate"

    def __init__(self, window, model, out):
        super().__init__(window, model, out)
        self.distance: list[dict] = []  # over time: tip and forceps to the target
        self.protective_stops: list[str] = []  # the slave's reasons, each re-enabled by touch as an operator would
        self._t0 = time.monotonic()
        self.forces: list[dict] = []  # over time: the wall's force on the scope (the slave's rod model)
        self._sampler = QTimer()
        self._sampler.timeout.connect(self._sample_force)
        self._sampler.start(FORCE_SAMPLE_MS)

    def _sample_force(self) -> None:
        tip = self.model.tip
        if tip is not None:
            self.forces.append({"t": round(time.monotonic() - self._t0, 2), "force_n": round(tip.force, 4),
                                "branch": tip.branch})

    def force_below_limit(self) -> tuple[bool, str]:
        limit = self.model.robot.force_limit if self.model.robot else math.inf
        top = max(self.forces, key=lambda f: f["force_n"], default=None)
        if top is None:
            return False, "no tip state from the slave"
        return top["force_n"] < limit, (f"the wall's force on the scope at most {top['force_n']:.3f} N (at "
                                        f"{top['t']:.1f} s, in {top['branch']}), limit {limit} N, "
                                        f"{len(self.forces)} samples")

    def hold_until(self, axis, direction, done, timeout_s) -> bool:
        self.recover()
        return super().hold_until(axis, direction, done, timeout_s)

    def recover(self) -> None:
        """After a protective stop (e.g. a heartbeat gap on a loaded machine) tap Enable, as the operator
        would; each one is reported."""
        from console.wire.protocol import ActionName

        if self.model.state != "PROTECTIVE_STOP":
            return
        self.protective_stops.append(self.model.status.reason if self.model.status else "?")
        self.touch.tap(self.window.action_buttons[ActionName.ENABLE])
        wait_until(lambda: self.model.state == "READY", 3.0)

    # -- driving -----------------------------------------------------------------------------------
    def speed(self, name: str) -> None:
        if self.model.speed_preset != name:
            self.touch.tap(self.window.speed_buttons[name])

    def hold_axis_to(self, axis: str, target: float, tol: float, timeout_s: float = STEP_TIMEOUT_S) -> bool:
        """Hold the axis's jog button until it is within `tol` of `target` (normal speed, then fine)."""
        for preset, margin in (("normal", 6.0 * tol), ("fine", 0.5 * tol)):
            error = target - self.pos(axis)
            if abs(error) <= tol:
                return True
            direction = 1 if error > 0 else -1
            self.speed(preset)
            self.hold_until(axis, direction, lambda: (target - self.pos(axis)) * direction <= margin, timeout_s)
        return abs(target - self.pos(axis)) <= 2 * tol

    def tip_ahead_of(self, point: np.ndarray, axis: np.ndarray) -> float:
        """How far (mm) the tip still is before `point` along `axis`."""
        return float(np.dot(point - np.asarray(self.tip().position), axis))

    def advance_to(self, point: np.ndarray, axis: np.ndarray, timeout_s: float = STEP_TIMEOUT_S) -> bool:
        for preset in ("normal", "fine"):
            if self.tip_ahead_of(point, axis) <= BRAKE_MM["fine"]:
                break
            self.speed(preset)
            margin = BRAKE_MM[preset] + (3.0 if preset == "normal" else 0.0)
            self.hold_until("axial", 1, lambda: self.tip_ahead_of(point, axis) <= margin, timeout_s)
        return abs(self.tip_ahead_of(point, axis)) <= 2.0

    def into_main_bronchus(self, name: str) -> bool:
        """From the trachea: back to 30 mm above the carina, roll toward the bronchus, bend 10°, advance into it, straighten."""
        airway = self.model.airway
        trachea = airway.branch("trachea")
        self.speed("normal")
        self.hold_until("axial", -1, lambda: self.tip_ahead_of(trachea.points[-1], trachea.end_direction) >= 30.0,
                        STEP_TIMEOUT_S)
        ok, _ = self.aim_at(airway, name, 10.0)
        self.speed("normal")
        ok &= self.hold_until("axial", 1, lambda: self.tip().branch == name, STEP_TIMEOUT_S)
        ok &= self.hold_axis_to("bend", 0.0, 1.0)
        return ok

    # -- steps -------------------------------------------------------------------------------------
    def record_landmark(self, name: str) -> tuple[bool, str]:
        """Drive the tip onto a landmark, hold still, tap Record."""
        reg = self.model.registration
        lm = reg.landmarks[name]
        branch = self.model.airway.branch(lm.branch)
        tip = self.tip()
        if tip.branch != lm.branch and lm.branch in ("RMB", "LMB"):
            self.into_main_bronchus(lm.branch)
        reached = self.advance_to(lm.point, branch.end_direction)
        pump(900)  # held still for the half-second average
        button = self.window.navigation_controls.record_button
        if not wait_until(button.isEnabled, 3.0):
            return False, f"Record stayed disabled: {self.model.em.problem}"
        before = len(reg.recorded)
        self.touch.tap(button)
        pump(100)
        off = float(np.linalg.norm(np.asarray(self.tip().position) - lm.point))
        ok = reached and len(reg.recorded) == before + 1
        return ok, (f"{lm.title}: tip {off:.1f} mm from the division; {len(reg.recorded)} recorded, "
                    f"registration {reg.state}" + (f", FRE {reg.fre_mm:.2f} mm" if reg.fre_mm is not None else ""))

    def refine(self) -> tuple[bool, str]:
        reg = self.model.registration
        button = self.window.navigation_controls.refine_button
        if not button.isEnabled():
            return False, f"Refine disabled (registration {reg.state})"
        self.touch.tap(button)
        ok = wait_until(lambda: reg.state == "refined", 3.0)
        return ok, (f"refined on {reg.refinement.get('points', 0)} trail points: residual {reg.residual_mm:.2f} mm, "
                    f"FRE {reg.fre_mm:.2f} mm" if ok else f"registration {reg.state}")

    def back_to_trachea(self) -> tuple[bool, str]:
        """Out of the left bronchus, straight, to start the navigation from the trachea."""
        trachea = self.model.airway.branch("trachea")
        self.speed("normal")
        ok = self.hold_until("axial", -1, lambda: self.tip_ahead_of(trachea.points[-1], trachea.end_direction) >= 30.0,
                             STEP_TIMEOUT_S)
        ok &= self.hold_axis_to("rotation", 0.0, 2.0) and self.hold_axis_to("bend", 0.0, 1.0)
        g = self.guidance()
        return ok and g is not None, f"in {g.branch_name if g else '?'}: {g.instruction if g else 'no guidance'}"

    def guidance(self) -> gd.Guidance | None:
        return self.model.navigation.frame.guidance

    def note_distance(self) -> None:
        g = self.guidance()
        if g is not None:
            self.distance.append({"t": round(time.monotonic() - self._t0, 2), "branch": g.branch_name,
                                  "action": g.action, "tip_to_target_mm": round(g.tip_to_target_mm, 2),
                                  "forceps_to_target_mm": round(g.forceps_to_target_mm, 2)})

    def follow(self, until: tuple[str, ...], timeout_s: float) -> tuple[bool, str]:
        """Do what the guidance says, one control at a time, until its action is one of `until`."""
        end = time.monotonic() + timeout_s
        actions = []
        while time.monotonic() < end:
            g = self.guidance()
            if g is None:
                return False, f"no guidance: {self.model.navigation.frame.problem}"
            self.note_distance()
            if g.action in until:
                return True, f"{g.instruction} (in {g.branch_name}, after {len(actions)} actions)"
            if g.action == gd.AT_LIMIT:
                return False, g.instruction
            if not actions or actions[-1] != g.action:
                actions.append(g.action)
            self.act(g)
        g = self.guidance()
        return False, f"timed out at: {g.instruction if g else '?'}"

    def act(self, g: gd.Guidance) -> None:
        """One bounded move of the control the instruction names; the guidance is looked at again after it."""
        same = (lambda: self.guidance() is not None and self.guidance().action == g.action
                and self.guidance().next_name == g.next_name)
        if g.action == gd.STEER:
            if abs(g.rotate_deg) > gd.ROTATE_TOL_DEG / 2:
                self.hold_axis_to("rotation", self.pos("rotation") + g.rotate_deg, 1.5)
            elif g.bend_to_deg is not None:  # to within what the guidance counts as set, or it asks again
                self.hold_axis_to("bend", g.bend_to_deg, gd.ENTER_MARGIN_DEG)
            else:
                self.speed("fine")
                self.hold_until("bend", g.bend_dir or 1, lambda: not same(), 1.0)
        elif g.action in (gd.ADVANCE, gd.RETRACT):
            self.speed("normal")
            self.hold_until("axial", 1 if g.action == gd.ADVANCE else -1, lambda: not same(), 1.5)
        elif g.action == gd.DELIVER and self.pos("forceps") < self.channel_mm() - 5.0:
            # inside the scope nothing changes: fast and without stopping, to just short of the tip
            self.speed("fast")
            self.hold_until("forceps", 1, lambda: self.pos("forceps") >= self.channel_mm() - 5.0, 30.0)
        elif g.action in (gd.DELIVER, gd.WITHDRAW):
            self.speed("normal")
            self.hold_until("forceps", 1 if g.action == gd.DELIVER else -1, lambda: not same(), 3.0)
        pump(150)  # the next EM samples and guidance

    def channel_mm(self) -> float:
        """Forceps travel inside the scope's working channel (the robot info says)."""
        return self.model.robot.channel_length if self.model.robot else 0.0

    def biopsy(self) -> tuple[bool, str]:
        touched = wait_until(lambda: self.tip().touches_nodule, 2.0)
        self.speed("normal")
        opened = self.hold_axis_to("jaw", 6.0, 0.5)
        wide = self.pos("jaw")
        closed = self.hold_axis_to("jaw", 0.0, 0.3)
        g = self.guidance()
        return touched and opened and closed, (
            f"forceps in the nodule (simulator: touches_nodule={touched}); jaws opened to {wide:.1f} mm and closed "
            f"to {self.pos('jaw'):.1f} mm; forceps → target {g.forceps_to_target_mm:.1f} mm" if g else "no guidance")

    def run(self) -> bool:
        from console.wire.protocol import ActionName

        self.step("connect", lambda: (wait_until(lambda: self.model.has_control and self.model.em.tip_ok, 15.0),
                                      f"connected, EM {self.model.em.rate_hz:.0f} Hz"))
        self.step("enable", lambda: self.tap_action(ActionName.ENABLE, lambda: self.model.state == "READY", "READY"))
        self.step("home", lambda: self.tap_action(
            ActionName.HOME, lambda: self.model.status.homed and self.settled(), "homed, READY"))
        for name in self.model.registration.landmarks:
            self.step(f"landmark_{name}", lambda n=name: self.record_landmark(n), camera=True)
        self.step("refine", self.refine)
        self.step("back_to_trachea", self.back_to_trachea)
        self.step("to_scope_stop", lambda: self.follow((gd.DELIVER, gd.AT_TARGET), 150.0), camera=True)
        self.step("deliver_forceps", lambda: self.follow((gd.AT_TARGET,), 90.0), camera=True)
        self.step("biopsy", self.biopsy, camera=True)
        self._sampler.stop()
        self.step("force_below_limit", self.force_below_limit)
        return all(r.passed for r in self.results)

    def report(self) -> dict:
        first = self.distance[0] if self.distance else {}
        last = self.distance[-1] if self.distance else {}
        return {"protective_stops_recovered": self.protective_stops,
                "registration": self.model.registration.summary(), "plan": self.model.navigation.plan.summary(),
                "distance_to_target": self.distance,
                "tip_to_target_mm": {"start": first.get("tip_to_target_mm"), "end": last.get("tip_to_target_mm")},
                "forceps_to_target_mm_end": last.get("forceps_to_target_mm"),
                "force_over_time": self.forces,
                "force_max_n": max((f["force_n"] for f in self.forces), default=None),
                "nav_update_ms_median": (round(float(np.median(self.model.navigation.update_ms)), 3)
                                         if self.model.navigation.update_ms else math.nan)}
