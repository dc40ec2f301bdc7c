"""Recording to MCAP: round trip, schemas, a killed writer recovered, failing and slow disks, stopping
without waiting for the writer."""

import errno
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import msgspec
import pytest
from mcap.reader import make_reader

from console import logs
from console.cli import main
from console.wire import protocol as p
from console.recording import scene_schemas as sc
from console.recording.recorder import (CHANNELS, CompressedImage, OperatorEvent, Recorder, compressed_image,
                              export_csv, json_schema, stream)
from tests.recording_helpers import FailingFile, full_disk, slow_disk

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def keep_log_handlers():
    """main() points logging at the captured stderr; put the handlers back after each test."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def header(seq: int) -> p.Header:
    return p.Header(master="m1", epoch=7, seq=seq, sent=1.7e9 + seq * 0.01, validity_ms=150.0)


def sample(topic: str, i: int):
    """The i-th synthetic message of a channel."""
    axes = [p.AxisState(a, i * 0.5, i * 0.5 - 0.01, 1.5, False, i == 0) for a in p.AXES]
    info_axes = [p.AxisInfo(a, "mm", 0.0, 600.0, 50.0, 200.0, 0.001, 0.0) for a in p.AXES]
    return {
        "/cmd/jog": lambda: p.Jog(v=p.PROTOCOL_VERSION, header=header(i), velocity={"axial": 1.0 + i}),
        "/cmd/move": lambda: p.MoveTo(v=p.PROTOCOL_VERSION, header=header(i), target={"bend": 5.0 * i}, speed=0.5),
        "/cmd/heartbeat": lambda: p.Heartbeat(v=p.PROTOCOL_VERSION, header=header(i)),
        "/cmd/estop": lambda: p.EStop(v=p.PROTOCOL_VERSION, header=header(i)),
        "/cmd/action": lambda: p.Action(v=p.PROTOCOL_VERSION, header=header(i), action="enable"),
        "/cmd/action/reply": lambda: p.ActionReply(v=p.PROTOCOL_VERSION, action="enable", ok=i % 2 == 0, reason="", state="READY"),
        "/state/joints": lambda: p.JointState(v=p.PROTOCOL_VERSION, seq=i, stamp=1.7e9 + i * 0.005, axes=axes, echo_master="m1",
                                              echo_seq=i - 1, coil_turns=0.1 * i),
        "/state/status": lambda: p.Status(v=p.PROTOCOL_VERSION, seq=i, stamp=1.7e9 + i, state="FAULT", homed=True, holder="m1",
                                          reason="drive fault", faults=[p.Fault("E42", "overcurrent", "bend")],
                                          last_refusal=p.Refusal("m1", i, "not homed") if i % 2 else None,
                                          rejected={"cmd/jog": i}, loop_period_p99_us=1100.0),
        "/state/tip": lambda: p.TipState(v=p.PROTOCOL_VERSION, seq=i, stamp=1.7e9 + i * 0.02, position=[1.0, 2.0, 3.0 + i],
                                         direction=[0.0, 0.0, 1.0], bend=10.0, contact_force=[0.0, 0.01, 0.0],
                                         force=0.01, deflection=0.2, solve_ms=4.5, shape=[[0.0, 0.0, 0.0]] * 3),
        "/state/camera": lambda: p.CameraFrame(v=p.PROTOCOL_VERSION, seq=i, stamp=1.7e9 + i / 30 + 0.123456789, width=4, height=4,
                                               jpeg=bytes(range(256)) * (i + 1)),
        "/state/em": lambda: p.EmSample(v=p.PROTOCOL_VERSION, seq=i, stamp=1.7e9 + i * 0.025, sensors=[
            p.EmSensor("tip", "ok", [10.0, -20.0, 300.0 + i], [0.6, 0.0, 0.8, 0.0])]),
        "/info": lambda: p.RobotInfo(v=p.PROTOCOL_VERSION, robot_id="r1", software="sim 0.1", axes=info_axes, telemetry_hz=200.0,
                                     watchdog_ms=100.0, max_validity_ms=150.0, coil_turns_at_max=6.5,
                                     capabilities=["jog"]),
        "/console/event": lambda: OperatorEvent("command", "JogPress", {"axis": "axial", "direction": 1}),
        "/tf": lambda: sc.FrameTransforms([sc.FrameTransform(sc.Time(1700000000 + i, 25_000_000), "tracker", "em_tip",
                                                             sc.Vector3(0.01, -0.02, 0.3 + i / 1000),
                                                             sc.Quaternion(0.0, 0.8, 0.0, 0.6))]),
        "/scene": lambda: sc.SceneUpdate([], [sc.SceneEntity(
            sc.Time(1700000000 + i, 0), "airway", "target", sc.Duration(0, 0), True, spheres=[sc.SpherePrimitive(
                sc.ORIGIN, sc.Vector3(0.01, 0.01, 0.01), sc.Color(0.9, 0.1, 0.1, 0.8))])]),
    }[topic]()


def record_all(path: Path, per_channel: int = 20, **options) -> tuple[Recorder, list[tuple[str, object]]]:
    rec = Recorder(path, {"software": "test", "config": {"robot_id": "r1"}}, **options)
    sent = []
    for i in range(per_channel):
        for topic in CHANNELS:  # interleaved, so order across channels is tested too
            msg = sample(topic, i)
            assert rec.record(topic, msg)
            sent.append((topic, msg))
    rec.close()
    return rec, sent


def test_round_trip_every_channel_every_message_in_order_schema_valid(tmp_path):
    rec, sent = record_all(tmp_path / "r.mcap")
    assert (rec.state, rec.written, rec.dropped, rec.errors) == ("stopped", len(sent), 0, 0)
    with open(rec.path, "rb") as f:  # the indexed reader: a complete file with its summary
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(sent)
        got = list(reader.iter_messages(log_time_order=False))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert [ch.topic for _, ch, _ in got] == [topic for topic, _ in sent]
    for (topic, original), (schema, channel, message) in zip(sent, got):
        assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
        doc = json.loads(message.data)
        jsonschema.validate(doc, json.loads(schema.data))
        kind = CHANNELS[topic]
        expected = compressed_image(original) if kind is CompressedImage else original
        assert msgspec.json.decode(message.data, type=kind) == expected
    assert metadata["session"] == {"software": "test", "config": '{"robot_id": "r1"}'}


def test_camera_is_a_foxglove_compressed_image(tmp_path):
    schema = json_schema(CompressedImage)
    assert schema["title"] == "foxglove.CompressedImage"
    assert set(schema["properties"]) == {"timestamp", "frame_id", "data", "format"}
    assert schema["properties"]["data"] == {"type": "string", "contentEncoding": "base64"}
    assert set(schema["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}
    frame = sample("/state/camera", 2)
    image = compressed_image(frame)
    assert image.format == "jpeg" and image.data == frame.jpeg
    assert image.timestamp.sec + image.timestamp.nsec * 1e-9 == pytest.approx(frame.stamp, abs=1e-6)
    assert "$ref" not in json.dumps(json_schema(p.Status)), "references are inlined"


def test_an_em_sensor_without_pose_records_its_nan_as_schema_valid_null(tmp_path):
    nan = float("nan")
    msg = p.EmSample(v=p.PROTOCOL_VERSION, seq=3, stamp=1.7e9, sensors=[p.EmSensor("tip", "out_of_volume", [nan] * 3, [nan] * 4)])
    rec = Recorder(tmp_path / "em.mcap", {"software": "test"})
    rec.record("/state/em", msg)
    rec.close()
    with open(rec.path, "rb") as f:
        (schema, _, message), = make_reader(f).iter_messages()
    doc = json.loads(message.data)
    jsonschema.validate(doc, json.loads(schema.data))
    assert doc["sensors"][0] == {"name": "tip", "state": "out_of_volume", "position": [None] * 3,
                                 "orientation": [None] * 4}


# A writer that records 2000 messages/s until it is killed; it prints how many it has queued.
KILLED_WRITER = r"""
import sys, time
from console.recording.recorder import Recorder
from console.wire import protocol as p
rec = Recorder(sys.argv[1], {"software": "killed"})
i = 0
while True:
    rec.record("/state/joints", p.JointState(v=p.PROTOCOL_VERSION, seq=i, stamp=time.time(), axes=[], echo_master="",
                                            echo_seq=-1, coil_turns=0.0), 200)
    i += 1
    if i % 100 == 0:
        print(i, time.time(), flush=True)
    time.sleep(0.0005)
"""


def test_killed_writer_is_recovered_up_to_its_last_flushed_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    lines = [proc.stdout.readline() for _ in range(20)]  # ~2000 messages, over several flushes
    killed_at = time.time()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    queued = int(lines[-1].split()[0])
    with open(path, "rb") as f, pytest.raises(Exception):
        list(make_reader(f).iter_messages())  # the indexed reader cannot read it
    out = tmp_path / "recovered.mcap"
    assert main(["recover", str(path), "-o", str(out)]) == 0
    with open(out, "rb") as f:
        reader = make_reader(f)
        seqs = [json.loads(m.data)["seq"] for _, _, m in reader.iter_messages(log_time_order=False)]
        assert [m.name for m in reader.iter_metadata()] == ["session"]
    assert seqs == list(range(len(seqs))), "a prefix, in order"
    last = json.loads(list(stream(out))[-1].data)["stamp"]
    lost_s = killed_at - last
    print(f"\nkill -9 after {queued} queued: {len(seqs)} recovered, last {lost_s * 1e3:.0f} ms before the kill")
    assert len(seqs) >= 1000 and lost_s < 0.5


def test_recover_says_how_many_and_never_overwrites(tmp_path, capsys):
    rec, sent = record_all(tmp_path / "whole.mcap", per_channel=3)
    assert main(["recover", str(rec.path)]) == 0
    assert f"{len(sent)} messages saved on {len(CHANNELS)} channels; it was complete" in capsys.readouterr().out
    assert main(["recover", str(rec.path)]) == 2
    assert "exists" in capsys.readouterr().err


@pytest.mark.parametrize("err, words", [(errno.ENOSPC, "disk full"), (errno.EROFS, "read-only disk"),
                                        (errno.EACCES, "no permission to write")])
def test_failing_disk_stops_recording_with_a_clear_message(tmp_path, err, words):
    rec = Recorder(tmp_path / "f.mcap", {"software": "test"}, opener=full_disk(20_000, err), flush_s=0.01)
    deadline = time.monotonic() + 10
    i = 0
    while rec.state == "recording" and time.monotonic() < deadline:
        rec.record("/state/camera", sample("/state/camera", i % 8), 2000)  # never raises
        i += 1
        time.sleep(0.001)
    assert rec.state == "error"
    assert rec.message == f"{words} — recording stopped, robot unaffected"
    assert not rec.record("/cmd/jog", sample("/cmd/jog", 0))
    rec.close()  # nothing to raise either


def test_unopenable_file_is_an_error_not_an_exception(tmp_path):
    def read_only(path):
        raise OSError(errno.EROFS, "Read-only file system")
    rec = Recorder(tmp_path / "ro.mcap", opener=read_only)
    rec.close()
    assert rec.state == "error" and rec.message.startswith("read-only disk")


def test_slow_disk_drops_with_a_count_instead_of_blocking(tmp_path):
    rec = Recorder(tmp_path / "slow.mcap", opener=slow_disk(0.2), queue_bytes=50_000)
    accepted = sum(rec.record("/state/camera", sample("/state/camera", 1), 10_000) for _ in range(100))
    assert accepted < 100 and rec.dropped == 100 - accepted
    rec.close(timeout=30)
    assert rec.state == "stopped" and rec.written == accepted


def test_export_csv_flattens_one_channel(tmp_path, capsys):
    rec, sent = record_all(tmp_path / "e.mcap", per_channel=5)
    out = tmp_path / "joints.csv"
    assert main(["export", str(rec.path), "--channel", "/state/joints", "--csv", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 6 and "axes.0.measured" in lines[0].split(",")
    with pytest.raises(ValueError, match="no messages on '/nope'"):
        export_csv(rec.path, "/nope", tmp_path / "x.csv")


def test_default_recording_path_is_per_user_and_named_by_date(tmp_path, monkeypatch):
    monkeypatch.setenv("BRONCHOCONSOLE_DATA_DIR", str(tmp_path))
    when = time.mktime((2025, 3, 4, 5, 6, 7, 0, 0, -1))
    first = logs.new_recording_path(when)
    assert first == tmp_path / "recordings" / "20250304-050607.mcap"
    Recorder(first).close()
    assert logs.new_recording_path(when).name == "20250304-050607-2.mcap"


def test_stop_returns_at_once_and_the_writer_finishes_the_file_in_the_background(tmp_path):
    # Each write to this disk takes 0.1 s, and finishing a file takes at least four (the data end, the
    # summary, the footer, the magic): whatever stop() does, the file cannot be complete when it returns.
    rec = Recorder(tmp_path / "bg.mcap", {"software": "test"}, opener=slow_disk(0.1))
    sent = [sample("/state/joints", i) for i in range(200)]
    assert all(rec.record("/state/joints", msg) for msg in sent)
    t0 = time.monotonic()
    rec.stop()
    returned_s = time.monotonic() - t0
    assert rec.state == "saving" and not rec.done
    assert returned_s < 0.3, f"stop() took {returned_s:.2f} s: it waited for the writer"
    assert not rec.record("/state/joints", sent[0]) and rec.dropped == 0, "nothing is taken after stop()"
    elapsed = rec.elapsed_s
    assert not rec.wait(0.01)
    assert rec.wait(60) and rec.done
    assert (rec.state, rec.written) == ("stopped", len(sent))
    assert rec.elapsed_s == elapsed, "the recording's length ends at stop()"
    with open(rec.path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(sent)
        seqs = [json.loads(m.data)["seq"] for _, _, m in reader.iter_messages(log_time_order=False)]
    assert seqs == list(range(len(sent)))


def test_a_disk_that_fills_while_saving_ends_in_an_error_not_stopped(tmp_path):
    def record(path, opener):  # the same bytes each time: a fixed clock, chunks closed by size only
        rec = Recorder(path, {"software": "test"}, opener=opener, clock=lambda: 1_700_000_000_000_000_000,
                       flush_s=1000.0)
        for i in range(100):
            assert rec.record("/state/camera", sample("/state/camera", i % 8), 2000)
        rec.stop()
        assert rec.wait(60)
        return rec

    whole = record(tmp_path / "whole.mcap", slow_disk(0.0)).path.stat().st_size
    # 100 bytes short of the whole file: the disk fills while the summary is written, after stop()
    rec = record(tmp_path / "late.mcap", lambda path: FailingFile(path, whole - 100, delay_s=0.05))
    assert rec.written == 100 and rec.state == "error" and rec.message == "disk full — recording stopped, robot unaffected"
