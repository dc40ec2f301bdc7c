"""Replay: the recording's index, the clock, the link delivering to a real ConsoleModel, refusals,
cut-short and corrupt files. Recordings here are synthetic (ui.bench.synthetic_recording) with
known log times; tests/system/test_replay.py replays a real session."""

import base64
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from console import commands as c
from console.cli import main
from console.config import ConsoleConfig
from console.model import ConsoleModel, Permission
from console.recording.recorder import CHANNELS, Recorder, recover
from console.recording.replay import NO_ROBOT, Recording, RecordingError, ReplayClock, open_replay
from console.wire import protocol as p
from tests.helpers import wait_for
from tests.unit.test_recorder import KILLED_WRITER, ROOT, keep_log_handlers  # noqa: F401 (fixture)
from ui.bench import synthetic_recording

START = 1.7e9


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """45 s of a synthetic full-rate session (more than the plots' 30 s)."""
    path = tmp_path_factory.mktemp("replay") / "synthetic.mcap"
    synthetic_recording(path, 45.0, start=START)
    return path


def recorded(path, topic):
    """(log time ns, decoded JSON) of every message on `topic`, read with mcap's own indexed reader."""
    with open(path, "rb") as f:
        return [(m.log_time, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages(topics=[topic])]


class FakeTime:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def replay_model(path, monotonic=time.monotonic):
    link, settings = open_replay(path, monotonic)
    model = ConsoleModel(ConsoleConfig.load(**settings), link, clock=link.clock.now, wall_clock=link.clock.now)
    model.start()
    return link, model


def last_at(messages, t_ns):
    return [d for lt, d in messages if lt <= t_ns][-1]


def test_the_index_holds_every_message_in_log_time_order(recording):
    rec = Recording.open(recording)
    try:
        with open(recording, "rb") as f:
            reader = make_reader(f)
            stats = reader.get_summary().statistics
            # file order: the synthetic log times never go back, so it is log-time order too
            expected = [(m.log_time, ch.topic, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
        assert len(rec) == stats.message_count == len(expected)
        assert rec.start_ns == int(START * 1e9) and rec.duration_s == pytest.approx(45.0, abs=0.01)
        assert list(rec.times) == [t for t, _, _ in expected]
        assert not rec.truncated and rec.bad_chunks == 0
        for i in (0, 1, 777, len(rec) // 2, len(rec) - 1):  # data read back chunk by chunk, any order
            assert (rec.topics[int(rec.channel[i])], rec.data(i)) == expected[i][1:]
        assert rec.count("/state/joints") == 9000 and rec.count("/state/camera") == 45 * 30
        assert rec.session()["master_id"] == "synthetic-console"
        assert rec.robot_info().robot_id == "synthetic"
    finally:
        rec.close()


def test_clock_plays_pauses_seeks_changes_speed_and_stops_at_the_end():
    mono = FakeTime()
    clock = ReplayClock(10_000_000_000, 20_000_000_000, mono)
    assert clock.elapsed_s == 0 and not clock.playing and clock.duration_s == 10
    clock.play()
    mono.t += 1.5
    assert clock.elapsed_s == pytest.approx(1.5)
    clock.set_speed(4)
    mono.t += 0.5
    assert clock.elapsed_s == pytest.approx(3.5)
    clock.pause()
    mono.t += 100
    assert clock.elapsed_s == pytest.approx(3.5) and not clock.playing
    clock.set_speed(0.25)
    clock.seek(clock.start_ns + 8_000_000_000)
    clock.play()
    mono.t += 4
    assert clock.elapsed_s == pytest.approx(9.0)
    mono.t += 10
    assert clock.elapsed_s == 10 and clock.at_end and not clock.playing, "it stops at the end"
    assert clock.seek(-5) == clock.start_ns and clock.seek(10**20) == clock.end_ns, "seeks are clamped"
    for bad in (0.1, 5, float("nan")):
        with pytest.raises(ValueError, match="0.25–4"):
            clock.set_speed(bad)


def test_seek_shows_the_recorded_state_at_that_moment(recording):
    joints, tips, frames = (recorded(recording, t) for t in ("/state/joints", "/state/tip", "/state/camera"))
    link, m = replay_model(recording)
    try:
        wait_for(m, lambda: m.info is not None and m.slave_alive, 5, "robot info from the recording")
        assert m.info.robot_id == "synthetic" and m.cfg.master_id == "synthetic-console"
        for seconds in (3.0, 31.7, 12.25, 44.9, 0.5):  # forwards and backwards
            link.seek(seconds)
            t = int(START * 1e9) + round(seconds * 1e9)
            want = last_at(joints, t)
            wait_for(m, lambda: m.joints is not None and m.joints.seq == want["seq"], 5, f"joints at {seconds} s")
            # the status comes in the same delivery, after the joints: a busy machine can poll between them
            wait_for(m, lambda: m.status is not None, 5, f"status at {seconds} s")
            assert m.connected and m.state == "MOVING"
            assert msgspec.to_builtins(m.joints) == want, "the joint state exactly as recorded"
            wait_for(m, lambda: m.tip.seq == last_at(tips, t)["seq"], 2, "tip")
            assert m.tip.position == last_at(tips, t)["position"]
            frame, seq = last_at(frames, t), sum(lt <= t for lt, _ in frames) - 1  # the frame's place
            wait_for(m, lambda: m.video.latest is not None and m.video.latest.seq == seq, 2, "camera frame")
            stamp = frame["timestamp"]["sec"] + frame["timestamp"]["nsec"] * 1e-9
            assert m.video.latest.stamp == pytest.approx(stamp, abs=1e-6)
            expected = cv2.imdecode(np.frombuffer(base64.b64decode(frame["data"]), np.uint8), cv2.IMREAD_COLOR)
            assert np.array_equal(m.video.latest.image, expected)
            w = m.history.window("axial", 30.0)
            in_window = [d for lt, d in joints if t - 30e9 <= lt <= t]
            assert len(w.stamp) == len(in_window), "the plots hold the 30 s before the new position"
            assert list(w.measured) == [d["axes"][0]["measured"] for d in in_window]
            assert not m.video.stale, "the frame is as old as it was when recorded"
    finally:
        m.close()
    assert link.refused == 0 and link.undecodable == 0


def test_play_follows_the_clock_at_any_speed(recording):
    mono = FakeTime()
    link, m = replay_model(recording, mono)
    try:
        link.seek(10.0)
        link.set_speed(2.0)
        link.play()
        mono.t += 1.0  # one second of the console's time is two of the recording's
        link.set_speed(2.0)  # (wakes the player at once)
        wait_for(m, lambda: m.joints is not None and m.joints.stamp >= START + 11.995, 5, "joints at 12 s")
        assert m.joints.stamp == pytest.approx(START + 12.0, abs=0.006)
        stamps = m.history.window("axial", 30.0).stamp
        assert len(stamps) == 2401 and np.allclose(np.diff(stamps), 0.005, atol=1e-6), "every sample, in order"
        link.pause()
        mono.t += 5.0
        link.set_speed(0.25)
        m.poll()
        held = m.joints.seq
        link.play()
        mono.t += 4.0  # 0.25×: one more second
        link.set_speed(0.25)
        wait_for(m, lambda: m.joints.stamp >= START + 12.995, 5, "joints at 13 s")
        assert m.joints.seq - held in (199, 200)
        mono.t += 1000
        link.set_speed(1.0)
        wait_for(m, lambda: link.clock.at_end and m.joints.seq == 8999, 5, "the end")
        assert not link.clock.playing
        link.play()  # at the end: from the start again
        assert link.clock.playing and link.clock.elapsed_s == pytest.approx(0.0)
    finally:
        m.close()


def test_nothing_is_sent_and_every_command_is_refused_with_the_reason(recording):
    link, m = replay_model(recording)
    notices = []
    m.notice.connect(lambda text, level: notices.append(text))
    try:
        link.seek(20.0)
        wait_for(m, lambda: m.connected, 5, "replayed telemetry")
        assert notices[0].startswith("robot synthetic omits"), notices  # its info gives none of the figures
        notices.clear()
        for what in ("jog", "move", "record", *(a.value for a in p.ActionName)):
            assert m.permission(what) == Permission(False, NO_ROBOT), what
        m.submit(c.JogPress("axial", 1))
        m.submit(c.SetStepMode(True))
        m.submit(c.JogPress("bend", -1))
        m.submit(c.SetSpeed("fast"))  # live, this re-sends the held jogs
        m.submit(c.RequestAction(p.ActionName.ESTOP))
        m.submit(c.RequestAction(p.ActionName.ENABLE))
        m.submit(c.SetRecording(True))
        m.poll()
        assert notices == [f"jog: {NO_ROBOT}", f"jog: {NO_ROBOT}", f"estop: {NO_ROBOT}", f"enable: {NO_ROBOT}",
                           f"record: {NO_ROBOT}"]
        assert m.held() == set() and not m.recording
        time.sleep(0.2)  # a live console would have sent ~10 heartbeats by now
        assert m._ticker is None, "no heartbeat ticker"
        assert link.refused == 0, "nothing even tried to go out"
        got = []
        link.request(m.keys.command("action", m.master_id), b"", 1.0, lambda payload, err: got.append((payload, err)))
        link.publish(m.keys.command("jog", m.master_id), b"x")
        wait_for(m, lambda: got, 2, "the refusal")
        assert got == [(None, NO_ROBOT)] and link.refused == 2
    finally:
        m.close()


def test_a_new_channel_in_the_recorders_table_plays(tmp_path, monkeypatch):
    class EmPose(msgspec.Struct):  # stands in for the EM tracker's message, not yet on the wire
        v: int
        stamp: float
        position: list[float]

    monkeypatch.setitem(CHANNELS, "/state/em", EmPose)
    rec = Recorder(tmp_path / "em.mcap", {"robot_id": "r1"}, clock=iter(range(10**9, 10**10, 10**8)).__next__)
    for i in range(5):
        rec.record("/state/em", EmPose(1, 100.0 + i, [i, 2.0 * i, 0.5]))
    rec.close()
    link, _ = open_replay(rec.path)
    got = []
    link.subscribe("tbr/r1/state/*", lambda key, payload: got.append((key, msgspec.msgpack.decode(payload, type=EmPose))))
    try:
        link.seek(0.0)
        link.play()
        wait_for(None, lambda: len(got) == 5, 5, "EM poses")
    finally:
        link.close()
    assert [k for k, _ in got] == ["tbr/r1/state/em"] * 5
    assert [e.position for _, e in got] == [[i, 2.0 * i, 0.5] for i in range(5)]


def test_a_killed_recording_replays_as_it_is_and_recovered(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True)
    for _ in range(10):
        proc.stdout.readline()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    count, _ = recover(path, tmp_path / "recovered.mcap")
    for f in (path, tmp_path / "recovered.mcap"):
        link, m = replay_model(f)
        try:
            assert len(link.recording) == count >= 500
            assert link.recording.truncated == (f == path)
            link.seek(link.clock.duration_s)
            wait_for(m, lambda: m.joints is not None and m.joints.seq == count - 1, 5, f"last joint state of {f.name}")
        finally:
            m.close()


def test_a_torn_chunk_is_skipped_and_the_rest_plays(recording, tmp_path):
    data = bytearray(recording.read_bytes())
    where = data.find(b"zstd", len(data) // 3)  # a chunk record's compression field
    data[where + 40:where + 48] = b"\x00" * 8  # its compressed bytes: the chunk's CRC no longer matches
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(bytes(data))
    with Recording.open(torn) as rec, Recording.open(recording) as whole:
        assert rec.bad_chunks == 1 and 0 < len(whole) - len(rec) < 1000 and rec.duration_s > 44


@pytest.mark.parametrize("content, words", [
    (b"", "is empty"),
    (b"this is not a recording\n", "is not an MCAP recording"),
    (b"\x89MCAP0\r\n" + b"\x06" + b"\xff" * 40, "holds no complete message (RecordLengthLimitExceeded"),
])
def test_a_file_that_is_no_recording_is_refused_clearly(tmp_path, capsys, content, words):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(RecordingError, match=words.replace("(", r"\(")):
        Recording.open(bad)
    assert main(["replay", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bronchoconsole: cannot replay: bad.mcap ") and words in err and "Traceback" not in err


def test_replay_command_errors_are_one_line_and_exit_2(tmp_path, recording):
    bad = tmp_path / "notes.txt"
    bad.write_text("hello")
    for argv, words in ((["replay", str(bad)], "is not an MCAP recording"),
                        (["replay", str(tmp_path / "missing.mcap")], "no such recording"),
                        (["replay", str(recording), "--speed", "8"], "speed '8' must be a number from 0.25 to 4"),
                        (["replay", str(recording), "--start", "50"], "--start 50 is outside the recording (0 to 45.0 s)"),
                        (["replay", str(recording), "--out", str(tmp_path)], "--out needs --headless")):
        out = subprocess.run([sys.executable, "-m", "console.cli", *argv], cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 2 and words in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_nan_poses_recorded_as_null_replay_as_nan(tmp_path):
    """JSON has no NaN: an EM sensor's missing pose is null in the file, NaN again on the wire."""
    nan = float("nan")
    rec = Recorder(tmp_path / "em.mcap", {"robot_id": "r1"}, clock=iter(range(10**9, 10**10, 10**8)).__next__)
    for i, state in enumerate(("ok", "missing", "ok")):
        pose = ([1.0 * i, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]) if state == "ok" else ([nan] * 3, [nan] * 4)
        rec.record("/state/em", p.EmSample(v=p.PROTOCOL_VERSION, seq=i, stamp=10.0 + i, sensors=[p.EmSensor("tip", state, *pose)]))
    rec.record("/state/status", p.Status(v=p.PROTOCOL_VERSION, seq=1, stamp=12.5, state="READY", homed=True, holder="", reason="",
                                         faults=[], last_refusal=None, rejected={}, loop_period_p99_us=nan))
    rec.close()
    link, _ = open_replay(rec.path)
    got = []
    link.subscribe("tbr/r1/**", lambda key, payload: got.append(payload))
    try:
        link.play()
        wait_for(None, lambda: len(got) == 4, 5, "four messages")
    finally:
        link.close()
    em = [p.decode(p.EmSample, payload) for payload in got[:3]]
    assert [s.sensors[0].position[0] for s in em[::2]] == [0.0, 2.0]
    assert all(np.isnan(em[1].sensors[0].position + em[1].sensors[0].orientation))
    status = p.decode(p.Status, got[3])
    assert status.last_refusal is None and np.isnan(status.loop_period_p99_us), "None stays None, null floats are NaN"
    assert link.undecodable == 0
