"""The navigation views: the map column (registration and tracker state, the map, where the tip is and
how far the target) and the NAVIGATION section beside the jog pad (the next landmark to record, the
registration buttons, the guidance instruction). Thin views over console.nav.navigation.
"""

from __future__ import annotations


from PySide6 import QtCore, QtGui, QtWidgets

from console import commands as c
from console.model import ConsoleModel
from ui import nav_3d
from ui.nav_map import NavMap
from ui.widgets import restyle, set_tooltip


def registration_text(model: ConsoleModel) -> tuple[str, str]:
    """(badge text, level) for the registration state."""
    reg = model.registration
    if reg.state == "none":
        return "NOT REGISTERED", "warn"
    text = f"LANDMARKS · FRE {reg.fre_mm:.1f} mm"
    if reg.state == "refined":
        text = f"REFINED · FRE {reg.fre_mm:.1f} · fit {reg.residual_mm:.1f} mm"
    return text, "ok"


def tracker_problem(model: ConsoleModel) -> str:
    """What is wrong with the EM tracker, in words ("" when nothing is)."""
    em = model.em
    return "no tracker data" if em.sample is None else em.problem


def tracker_text(model: ConsoleModel) -> tuple[str, str]:
    """The header's short form: the reason is too long for it and goes on the readout line below the map."""
    if tracker_problem(model):
        return "EM ✗", "danger"
    return f"EM {model.em.rate_hz:.0f} Hz ✓", "ok"


class NavPanel(QtWidgets.QFrame):
    """The map column: badges, the 2-D map (or 3-D when OpenGL renders), the readout line."""

    def __init__(self, model: ConsoleModel, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent, objectName="panel")
        self.model = model
        box = QtWidgets.QVBoxLayout(self)
        box.setContentsMargins(8, 6, 8, 8)
        box.setSpacing(4)
        top = QtWidgets.QHBoxLayout()
        # Texts change as the state does; the widths must not: a change of the map's size re-renders the tree.
        self.registration_badge = QtWidgets.QLabel("", objectName="navBadge", alignment=QtCore.Qt.AlignCenter)
        self.tracker_label = QtWidgets.QLabel("", objectName="axisDetail")
        for label in (self.registration_badge, self.tracker_label):
            label.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Fixed)
        top.addWidget(self.registration_badge, 5)
        top.addWidget(self.tracker_label, 2)
        self.view_3d_button = QtWidgets.QPushButton("3D", objectName="chip", checkable=True)
        self.view_3d_button.setFocusPolicy(QtCore.Qt.NoFocus)
        top.addWidget(self.view_3d_button)
        box.addLayout(top)

        self.map = NavMap(model.airway, vertical=True)
        self.map.picked.connect(self._on_pick)
        self.views = QtWidgets.QStackedWidget()
        self.views.addWidget(self.map)
        self.map_3d = None
        if nav_3d.available():
            self.map_3d = nav_3d.NavMap3D(model.airway)
            self.views.addWidget(self.map_3d)
            self.view_3d_button.toggled.connect(lambda on: self.views.setCurrentIndex(1 if on else 0))
        else:
            self.view_3d_button.setEnabled(False)
            self.view_3d_button.setToolTip("3-D needs OpenGL on a display; offscreen the 2-D views are shown")
        box.addWidget(self.views, 1)
        self.where = QtWidgets.QLabel("", objectName="axisDetail", wordWrap=True)
        self.where.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Fixed)
        self.where.setFixedHeight(3 * self.where.fontMetrics().lineSpacing() + 4)
        self.where.setAlignment(QtCore.Qt.AlignLeft | QtCore.Qt.AlignTop)
        box.addWidget(self.where)
        self._drawn_frame = None
        self._plan_version = -1

    def _maps(self):
        return (self.map,) + ((self.map_3d,) if self.map_3d is not None else ())

    def _on_pick(self, projection: str, a: float, b: float) -> None:
        self.model.submit(c.PickTarget(projection, a, b))

    def refresh(self) -> None:
        """At the window's view rate: redraw what changed."""
        m, nav = self.model, self.model.navigation
        text, level = registration_text(m)
        self.registration_badge.setText(text)
        restyle(self.registration_badge, level=level)
        text, level = tracker_text(m)
        self.tracker_label.setText(text)
        self.tracker_label.setToolTip(tracker_problem(m))
        restyle(self.tracker_label, level=level)
        if nav.plan_version != self._plan_version:
            self._plan_version = nav.plan_version
            plan = nav.plan
            scope = plan.route_points[plan.route_s <= plan.aim_s]
            forceps = plan.route_points[(plan.route_s >= plan.aim_s) & (plan.route_s <= plan.reach_s)]
            for view in self._maps():
                view.set_plan(scope, forceps if len(forceps) > 1 else None, plan.aim_point)
                view.set_target(plan.target, max(plan.target_radius, 1.5))
        frame = nav.frame
        self.where.setText(self._where(frame))  # (a tracker gone stale brings no new frame)
        if frame is self._drawn_frame:
            return
        self._drawn_frame = frame
        self.map.set_tip(frame.tip, frame.heading, frame.trail, frame.sample_stamp)
        if self.map_3d is not None:
            self.map_3d.set_tip(frame.tip, frame.heading, frame.trail)
        self.map.set_message("" if frame.registered else "NOT REGISTERED — the tip is not drawn")

    def _where(self, frame) -> str:
        tracker = tracker_problem(self.model)
        return f"EM: {tracker}\n{self._route(frame)}" if tracker else self._route(frame)

    def _route(self, frame) -> str:
        plan = self.model.navigation.plan
        g = frame.guidance
        target = f"target beyond {plan.names[-1]}"
        if g is None:
            return f"{target}    {frame.problem}" if frame.problem else target
        where = f"in {g.branch_name}" + ("" if g.on_path else f" (off the path: back to {g.back_to})")
        return (f"{where}    tip → target {g.tip_to_target_mm:.0f} mm (route {g.route_to_target_mm:.0f})    "
                f"forceps → target {g.forceps_to_target_mm:.0f} mm")


class NavigationControls(QtWidgets.QWidget):
    """Beside the jog pad: registration step by step, then the guidance instruction."""

    def __init__(self, model: ConsoleModel, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.model = model
        box = QtWidgets.QVBoxLayout(self)
        box.setContentsMargins(0, 0, 0, 0)
        box.setSpacing(6)
        box.addWidget(QtWidgets.QLabel("NAVIGATION", objectName="panelTitle"))
        self.instruction = QtWidgets.QLabel("", objectName="guidance", wordWrap=True)
        # three lines at most, whatever the text: a long instruction must not grow the window
        self.instruction.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Ignored)
        self.instruction.setFixedHeight(2 * QtGui.QFontMetrics(QtGui.QFont("DejaVu Sans", 13)).lineSpacing() + 14)
        self.instruction.setAlignment(QtCore.Qt.AlignLeft | QtCore.Qt.AlignTop)
        box.addWidget(self.instruction)
        row = QtWidgets.QHBoxLayout()
        self.record_button = QtWidgets.QPushButton("Record landmark", objectName="chip")
        self.refine_button = QtWidgets.QPushButton("Refine", objectName="chip")
        self.reset_button = QtWidgets.QPushButton("Reset", objectName="chip")
        for b in (self.record_button, self.refine_button, self.reset_button):
            b.setFocusPolicy(QtCore.Qt.NoFocus)
            b.setSizePolicy(QtWidgets.QSizePolicy.Ignored, QtWidgets.QSizePolicy.Fixed)  # texts change, widths do not
        for b, stretch in ((self.record_button, 2), (self.refine_button, 1), (self.reset_button, 1)):
            row.addWidget(b, stretch)
        self.record_button.clicked.connect(self._record)
        self.refine_button.clicked.connect(lambda: self.model.submit(c.RefineRegistration()))
        self.reset_button.clicked.connect(lambda: self.model.submit(c.ResetRegistration()))
        box.addLayout(row)

    def _record(self) -> None:
        landmark = self.model.registration.next_landmark
        if landmark is not None:
            self.model.submit(c.RecordLandmark(landmark.name))

    def refresh(self) -> None:
        m = self.model
        reg, frame = m.registration, m.navigation.frame
        landmark = reg.next_landmark
        self.record_button.setEnabled(landmark is not None and m.em.tip_ok)
        self.record_button.setText(f"Record: {landmark.title}" if landmark else "Landmarks done")
        self.refine_button.setEnabled(reg.registered)
        self.reset_button.setEnabled(bool(reg.recorded))
        set_tooltip(self.instruction, landmark.instruction if landmark else "")
        if landmark is not None and (reg.state == "none" or len(reg.recorded) < len(reg.landmarks)):
            n = len(reg.recorded) + 1
            text = f"Landmark {n}/{len(reg.landmarks)}: {landmark.title}. Centre the tip on it, hold still, tap Record."
            level = "step"
        elif frame.guidance is not None:
            text, level = f"▶ {frame.guidance.instruction}", "guide"
        else:
            text, level = frame.problem or "", "step"
        if self.instruction.text() != text:
            self.instruction.setText(text)
        restyle(self.instruction, level=level)
