"""Foxglove live (console/recording/live.py): the real simulator over zenoh, the console model, the
foxglove-sdk server, and a WebSocket client speaking Foxglove's protocol."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np
import pytest

from console import commands as c
from console.recording.live import FoxgloveLive
from console.recording.recorder import CHANNELS, json_schema
from console.simproc import free_port
from tests.helpers import FoxgloveClient, ready_model, run_for, wait_for

pytestmark = pytest.mark.system

TOPICS = ("/state/joints", "/state/camera", "/state/status", "/cmd/jog", "/console/event")


def test_a_foxglove_client_watches_the_session_live_on_the_recordings_channels(sim):
    model = ready_model(sim)
    live = FoxgloveLive(free_port())
    model.rec.live = live
    client = None
    try:
        run_for(model, 0.5)
        assert live.sent == 0, "nothing is encoded while no one watches"
        client = FoxgloveClient(live.port, TOPICS)
        # Every recording channel is advertised, with the recording's own schema.
        assert set(client.channels) == set(CHANNELS)
        for topic, kind in CHANNELS.items():
            advertised = client.channels[topic]
            assert advertised["encoding"] == "json" and advertised["schemaEncoding"] == "jsonschema"
            assert json.loads(advertised["schema"]) == json_schema(kind)
        assert client.channels["/state/camera"]["schemaName"] == "foxglove.CompressedImage"

        start = model.axes["axial"].measured
        model.submit(c.JogPress("axial", 1))
        run_for(model, 1.5)
        model.submit(c.JogRelease("axial", 1))
        wait_for(model, lambda: model.state == "READY", 5, "the jog's end")
        run_for(model, 0.5)
    finally:
        if client is not None:
            client.close()
        live.close()
        model.close()

    joints = [m for _, m in client.messages["/state/joints"]]
    assert len(joints) >= 200, "telemetry at its rate"
    seqs = [m["seq"] for m in joints]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "in order, each once"
    last = {a["name"]: a["measured"] for a in joints[-1]["axes"]}
    assert last["axial"] > start + 2.0 and last["axial"] == pytest.approx(model.axes["axial"].measured, abs=0.5)
    jogs = [m for _, m in client.messages["/cmd/jog"]]
    assert jogs and any(m["velocity"].get("axial", 0) > 0 for m in jogs), "the console's own jogs"
    assert any(m["name"] == "JogPress" for _, m in client.messages["/console/event"])
    assert client.messages["/state/status"]

    frames = [m for _, m in client.messages["/state/camera"]]
    assert len(frames) >= 20
    import foxglove.messages as fm

    for frame in frames[-5:]:  # each is a foxglove.CompressedImage, its data the JPEG
        data = base64.b64decode(frame["data"])
        fm.CompressedImage(timestamp=fm.Timestamp(**frame["timestamp"]), frame_id=frame["frame_id"], data=data,
                           format=frame["format"])
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert frame["format"] == "jpeg" and image is not None and image.shape[2] == 3


def test_the_port_taken_is_a_one_line_error(tmp_path):
    import socket
    import subprocess
    import sys

    held = socket.create_server(("127.0.0.1", 0))
    port = held.getsockname()[1]
    try:
        done = subprocess.run([sys.executable, "-m", "console.cli", "demo", "--headless", "--foxglove", str(port)],
                              capture_output=True, text=True, timeout=60)
    finally:
        held.close()
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith(
        f"bronchoconsole: --foxglove {port}: cannot listen on 127.0.0.1:{port}"), done.stderr
