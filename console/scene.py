"""What Foxglove's 3D panel draws, in Foxglove's own schemas, recorded and live beside our channels
(docs/recording.md): on `/tf` each EM sensor in the tracker frame (`em_tip`, `em_reference`) and, once
registered, the tracker in the airway frame, so the registered tip is `em_tip` seen from `airway`;
on `/scene` the airway tree, the plan and the target in the airway frame. Metres, as Foxglove's.

Made only while the session is recorded or watched live, on the GUI thread as the model takes each
EM sample; the scene again when the plan changes, when a recording starts or a live viewer subscribes
to it, and every `SCENE_EVERY_S`.
"""

from __future__ import annotations

import time

import numpy as np

from console.nav.kinematics import quaternion_from_matrix
from console.recording import scene_schemas as s

M = 1e-3  # our millimetres in Foxglove's metres
SCENE_EVERY_S = 10.0
AIRWAY_RGBA = (0.85, 0.55, 0.5, 0.6)
PLAN_RGBA = (0.15, 0.8, 0.35, 1.0)
TARGET_RGBA = (0.9, 0.15, 0.15, 0.8)


class SceneFeed:
    def __init__(self, model, clock=time.monotonic):
        self.model, self._clock = model, clock
        self._plan_version = None
        self._recorder = None  # the recording last sent the scene: a new one gets it at its start
        self._scene_at = -np.inf
        model.em_sample.connect(self.em_sample)
        model.changed.connect(self.update)

    @property
    def _wanted(self) -> bool:
        rec = self.model.rec
        return rec.recording or rec.live is not None

    def em_sample(self, sample) -> None:
        if not self._wanted:
            return
        stamp = s.Time.of(sample.stamp)
        transforms = [s.FrameTransform(stamp, "tracker", f"em_{x.name}", _vector(x.position),
                                       s.Quaternion(*x.orientation[1:], x.orientation[0]))
                      for x in sample.sensors if x.state == "ok"]
        reg = self.model.registration
        if reg.registered:
            transforms.append(s.FrameTransform(stamp, "airway", "tracker", _vector(reg.t), _quaternion(reg.R)))
        self.model.rec.record("/tf", s.FrameTransforms(transforms))

    def update(self) -> None:
        nav, rec = self.model.navigation, self.model.rec
        recorder = rec.recorder if rec.recording else None
        due = (nav.plan_version != self._plan_version or self._clock() - self._scene_at >= SCENE_EVERY_S
               or (rec.live is not None and rec.live.newly_subscribed("/scene"))
               or (recorder is not None and recorder is not self._recorder))
        if due and self._wanted:
            self._plan_version, self._recorder, self._scene_at = nav.plan_version, recorder, self._clock()
            self.model.rec.record("/scene", scene(self.model.airway, nav.plan, time.time()), 64 * 1024)


def scene(airway, plan, stamp: float) -> s.SceneUpdate:
    """The airway tree (its centrelines), the planned route and the target, in the airway frame."""
    t = s.Time.of(stamp)
    forever = s.Duration(0, 0)
    tree = [_vector(p) for b in airway.branches for p in (b.points[0], b.points[-1])]
    entities = [
        s.SceneEntity(t, "airway", "airway", forever, True, lines=[
            s.LinePrimitive(s.LINE_LIST, s.ORIGIN, 2.0, True, tree, s.Color(*AIRWAY_RGBA))]),
        s.SceneEntity(t, "airway", "plan", forever, True, lines=[
            s.LinePrimitive(s.LINE_STRIP, s.ORIGIN, 4.0, True, [_vector(p) for p in plan.route_points],
                            s.Color(*PLAN_RGBA))]),
    ]
    size = max(2.0 * plan.target_radius, 1.0) * M
    entities.append(s.SceneEntity(t, "airway", "target", forever, True, spheres=[
        s.SpherePrimitive(s.Pose(_vector(plan.target), s.IDENTITY), s.Vector3(size, size, size),
                          s.Color(*TARGET_RGBA))]))
    return s.SceneUpdate([], entities)


def _vector(mm) -> s.Vector3:
    x, y, z = (float(v) * M for v in mm)
    return s.Vector3(x, y, z)


def _quaternion(R) -> s.Quaternion:
    w, x, y, z = (float(v) for v in quaternion_from_matrix(R))
    return s.Quaternion(x, y, z, w)
