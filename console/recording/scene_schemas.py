"""Foxglove's standard 3D messages, as msgspec Structs with Foxglove's field names, for the channels
its 3D panel draws (`/tf`, `/scene`; docs/recording.md). Only the fields Foxglove requires are sent,
and in its units: metres, quaternions (x, y, z, w), colours 0–1."""

from __future__ import annotations

import msgspec


class Time(msgspec.Struct):
    sec: int
    nsec: int

    @classmethod
    def of(cls, stamp: float) -> Time:
        """UNIX seconds as Foxglove's time."""
        sec = int(stamp)
        return cls(sec, min(999_999_999, int((stamp - sec) * 1e9)))


class Vector3(msgspec.Struct):
    x: float
    y: float
    z: float


class Quaternion(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class FrameTransform(msgspec.Struct):
    """Where `child_frame_id` is in `parent_frame_id`: a point p in the child is R p + t in the parent."""

    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class FrameTransforms(msgspec.Struct):
    transforms: list[FrameTransform]


class Pose(msgspec.Struct):
    position: Vector3
    orientation: Quaternion


class Color(msgspec.Struct):
    r: float
    g: float
    b: float
    a: float


class LinePrimitive(msgspec.Struct):
    type: int  # 0 strip, 1 loop, 2 list
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Vector3]
    color: Color
    colors: list[Color] = []
    indices: list[int] = []


class SpherePrimitive(msgspec.Struct):
    pose: Pose
    size: Vector3
    color: Color


class Duration(msgspec.Struct):
    sec: int
    nsec: int


class SceneEntity(msgspec.Struct):
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration  # 0: until replaced or deleted
    frame_locked: bool
    metadata: list[dict] = []
    arrows: list[dict] = []
    cubes: list[dict] = []
    spheres: list[SpherePrimitive] = []
    cylinders: list[dict] = []
    lines: list[LinePrimitive] = []
    triangles: list[dict] = []
    texts: list[dict] = []
    models: list[dict] = []


class SceneUpdate(msgspec.Struct):
    deletions: list[dict]
    entities: list[SceneEntity]


LINE_STRIP, LINE_LIST = 0, 2
IDENTITY = Quaternion(0.0, 0.0, 0.0, 1.0)
ORIGIN = Pose(Vector3(0.0, 0.0, 0.0), IDENTITY)
STRUCTS = (Time, Vector3, Quaternion, FrameTransform, FrameTransforms, Pose, Color, LinePrimitive, SpherePrimitive,
           Duration, SceneEntity, SceneUpdate)
SCHEMA_NAMES = {kind: f"foxglove.{kind.__name__}" for kind in STRUCTS}
