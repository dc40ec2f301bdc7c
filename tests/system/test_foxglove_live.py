"""Foxglove live (console/recording/live.py): the real simulator over zenoh, the console model, the
foxglove-sdk server, and a WebSocket client speaking Foxglove's protocol."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest

from console import commands as c
from console.recording.live import FoxgloveLive
from console.nav.kinematics import matrix_from_quaternion, rotation_from_vector
from console.recording.recorder import CHANNELS, Contents, json_schema, stream
from console.simproc import free_port
from tests.helpers import FoxgloveClient, ready_model, run_for, wait_for

pytestmark = pytest.mark.system

TOPICS = ("/state/joints", "/state/camera", "/state/status", "/cmd/jog", "/console/event", "/tf", "/scene")
FOXGLOVE_SCHEMAS = Path(__file__).parents[1] / "foxglove_schemas"  # Foxglove's published JSON Schemas


def validator(name: str) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(json.loads((FOXGLOVE_SCHEMAS / f"{name}.json").read_text()))


def check_3d(tf: list[dict], scenes: list[dict], model, R, t) -> None:
    """/tf and /scene in Foxglove's schemas, with the console's values (metres)."""
    frames, updates = validator("FrameTransforms"), validator("SceneUpdate")
    for m in tf[-20:]:
        frames.validate(m)
    for m in scenes:
        updates.validate(m)
    last = {(x["parent_frame_id"], x["child_frame_id"]): x for x in tf[-1]["transforms"]}
    assert set(last) == {("tracker", "em_tip"), ("airway", "tracker")}
    reg = last[("airway", "tracker")]
    assert np.allclose([reg["translation"][k] for k in "xyz"], t / 1000, atol=1e-9)
    q = reg["rotation"]
    assert np.allclose(matrix_from_quaternion([q["w"], q["x"], q["y"], q["z"]]), R, atol=1e-9)
    entities = {e["id"]: e for e in scenes[-1]["entities"]}
    assert set(entities) == {"airway", "plan", "target"} and all(e["frame_id"] == "airway" for e in entities.values())
    assert len(entities["airway"]["lines"][0]["points"]) == 2 * len(model.airway.branches)
    plan = model.navigation.plan
    centre = entities["target"]["spheres"][0]["pose"]["position"]
    assert np.allclose([centre[k] for k in "xyz"], plan.target / 1000, atol=1e-9)
    assert entities["target"]["spheres"][0]["size"]["x"] == pytest.approx(2 * plan.target_radius / 1000)


def test_a_foxglove_client_watches_the_session_live_on_the_recordings_channels(sim, tmp_path):
    model = ready_model(sim)
    # A registration the test chose (as in test_igtl.py): airway = R·tracker + t.
    R, t = rotation_from_vector([0.2, -0.4, 0.9]), np.array([120.0, -35.0, 60.0])
    for name, lm in model.registration.landmarks.items():
        model.registration.record(name, (lm.point - t) @ R)
    model.registration.solve()
    live = FoxgloveLive(free_port())
    model.rec.live = live
    client = None
    try:
        run_for(model, 0.5)
        assert live.sent == 0, "nothing is encoded while no one watches"
        client = FoxgloveClient(live.port, TOPICS)
        wait_for(model, lambda: client.ready, 30, "the Foxglove viewer subscribed")
        channels = client.channels
        rec = model.start_recording(tmp_path / "session.mcap")
        # Every recording channel is advertised, with the recording's own schema.
        assert set(channels) == set(CHANNELS)
        for topic, kind in CHANNELS.items():
            advertised = channels[topic]
            assert advertised["encoding"] == "json" and advertised["schemaEncoding"] == "jsonschema"
            assert json.loads(advertised["schema"]) == json_schema(kind)
        assert channels["/state/camera"]["schemaName"] == "foxglove.CompressedImage"

        start = model.axes["axial"].measured
        model.submit(c.JogPress("axial", 1))
        run_for(model, 1.5)
        model.submit(c.JogRelease("axial", 1))
        wait_for(model, lambda: model.state == "READY", 5, "the jog's end")
        run_for(model, 0.5)
        model.stop_recording()
        assert rec.wait(10)
    finally:
        if client is not None:
            client.close()
        live.close()
        model.close()

    msgs = client.messages
    joints = [m for _, m in msgs["/state/joints"]]
    assert len(joints) >= 200, "telemetry at its rate"
    seqs = [m["seq"] for m in joints]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "in order, each once"
    last = {a["name"]: a["measured"] for a in joints[-1]["axes"]}
    assert last["axial"] > start + 2.0 and last["axial"] == pytest.approx(model.axes["axial"].measured, abs=0.5)
    jogs = [m for _, m in msgs["/cmd/jog"]]
    assert jogs and any(m["velocity"].get("axial", 0) > 0 for m in jogs), "the console's own jogs"
    assert any(m["name"] == "JogPress" for _, m in msgs["/console/event"])
    assert msgs["/state/status"]

    frames = [m for _, m in msgs["/state/camera"]]
    assert len(frames) >= 20
    import foxglove.messages as fm

    for frame in frames[-5:]:  # each is a foxglove.CompressedImage, its data the JPEG
        data = base64.b64decode(frame["data"])
        fm.CompressedImage(timestamp=fm.Timestamp(**frame["timestamp"]), frame_id=frame["frame_id"], data=data,
                           format=frame["format"])
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert frame["format"] == "jpeg" and image is not None and image.shape[2] == 3
    images = validator("CompressedImage")
    for frame in frames[-5:]:
        images.validate(frame)

    # Foxglove's 3D channels, live and recorded alike.
    tf = [m for _, m in msgs["/tf"]]
    assert len(tf) >= 40, "one per EM sample"
    check_3d(tf, [m for _, m in msgs["/scene"]], model, R, t)
    recorded: dict[str, list] = {}
    contents = Contents()
    for msg in stream(tmp_path / "session.mcap", contents):
        recorded.setdefault(contents.channels[msg.channel_id].topic, []).append(msg.data)
    assert len(recorded.get("/tf", [])) >= 40 and recorded.get("/scene")
    check_3d([json.loads(d) for d in recorded["/tf"]], [json.loads(d) for d in recorded["/scene"]], model, R, t)

