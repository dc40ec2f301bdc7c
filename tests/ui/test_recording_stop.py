"""Stopping a long recording from the Record button, with the real window on the real simulator: the
GUI thread does not wait for the writer, the button says it is saving, the file ends complete."""

import math
import time
from collections import Counter

import cv2
import msgspec
import numpy as np
from mcap.reader import make_reader

from console import commands as c
from console.wire import protocol as p
from tests.helpers import make_model
from tests.ui.conftest import shown_window
from ui.tour import Touch, pump, wait_until

SESSION_S = 120  # a synthetic full-rate session written before the stop (~61 000 messages, ~600 chunks)
BACKLOG_S = 30  # and its last seconds still queued when Record is pressed (~11 MB: the writer behind)
FEED = "synthetic-feed"  # the synthetic joint states' echo_master (the simulator's own are recorded too)
STAMP0 = 1.0e9  # synthetic stamps start here: long before the live ones
TOPICS = ("/state/joints", "/state/tip", "/state/em", "/state/camera", "/state/status", "/cmd/heartbeat", "/cmd/jog")


def jpegs(n: int = 8) -> list[bytes]:
    """Noisy 400 × 400 JPEGs, ~8 kB each like the simulator's (they do not compress much further)."""
    rng = np.random.default_rng(1)
    y, x = np.mgrid[0:400, 0:400]
    smooth = np.stack([x * 0.3 + 50, y * 0.3 + 40, (x + y) * 0.15 + 60], -1)
    return [cv2.imencode(".jpg", cv2.GaussianBlur((smooth + 10 * k + rng.normal(0, 5, smooth.shape))
                                                 .clip(0, 255).astype(np.uint8), (5, 5), 0),
                         [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes() for k in range(n)]


def session(k0: int, slots: int, frames: list[bytes]) -> list[tuple[str, object, int]]:
    """(topic, message, wire size) for `slots` 5 ms slots of a full-rate session from slot `k0`: joints
    at 200 Hz, heartbeats, jogs and tip 50 Hz, EM 40 Hz, camera 30 fps, status 10 Hz (~510 messages/s)."""
    out = []
    for k in range(k0, k0 + slots):
        t = STAMP0 + k / 200
        x = 300 + 200 * math.sin(k / 600)
        axes = [p.AxisState(a, x + i + 0.01, x + i, 1.0, False, False) for i, a in enumerate(p.AXES)]
        out.append(("/state/joints", p.JointState(v=p.PROTOCOL_VERSION, seq=k, stamp=t, axes=axes, echo_master=FEED,
                                                  echo_seq=-1, coil_turns=0.0)))
        if k % 2 == 0:  # heartbeats and jog refreshes, 50 Hz each (a jog held)
            header = p.Header(FEED, 1, k, t, 150.0)
            out.append(("/cmd/heartbeat", p.Heartbeat(v=p.PROTOCOL_VERSION, header=header)) if k % 4 == 0 else
                       ("/cmd/jog", p.Jog(v=p.PROTOCOL_VERSION, header=header, velocity={"axial": 10.0})))
        if k % 20 == 10:
            out.append(("/state/status", p.Status(v=p.PROTOCOL_VERSION, seq=k, stamp=t, state="MOVING", homed=True,
                                                  holder=FEED, reason="jogging", faults=[], last_refusal=None,
                                                  rejected={}, loop_period_p99_us=1000.0)))
        if k % 4 == 0:
            out.append(("/state/tip", p.TipState(v=p.PROTOCOL_VERSION, seq=k, stamp=t, position=[0.0, 0.0, x],
                                                 direction=[0.0, 0.0, 1.0], bend=0.0, contact_force=[0.0] * 3,
                                                 force=0.0, deflection=0.0, solve_ms=1.0)))
        if k % 5 == 0:
            out.append(("/state/em", p.EmSample(v=p.PROTOCOL_VERSION, seq=k, stamp=t, sensors=[
                p.EmSensor("tip", "ok", [0.0, 0.0, x], [1.0, 0.0, 0.0, 0.0])])))
        if k % 20 in (0, 7, 13):
            out.append(("/state/camera", p.CameraFrame(v=p.PROTOCOL_VERSION, seq=k, stamp=t, width=400, height=400,
                                                       jpeg=frames[k % len(frames)])))
    return [(topic, msg, len(p.encode(msg))) for topic, msg in out]


def feed_session(rec, seconds: int, frames) -> Counter:
    """Feed `seconds` of session as fast as the writer takes it, letting the GUI run between slices."""
    fed: Counter = Counter()
    for k0 in range(0, seconds * 200, 200):
        for topic, msg, size in session(k0, 200, frames):
            assert rec.record(topic, msg, size)
            fed[topic] += 1
        while rec.written < sum(fed.values()) - 3000 and rec.state == "recording":  # bound what waits
            pump(5)
    assert wait_until(lambda: rec.written >= sum(fed.values()), 30), "the writer did not catch up"
    pump(300)  # (`written` counts the live messages too)
    return fed


class Stamped(msgspec.Struct):
    """The fields the check reads from a recorded message (the rest are skipped)."""
    seq: int = -1
    stamp: float = 0.0
    echo_master: str = ""
    timestamp: dict = {}  # the camera's (foxglove.CompressedImage)
    header: dict = {}  # a command's


def synthetic_in(path):
    """A recording's statistics from its summary (the indexed reader: the file is complete), the
    synthetic messages per topic, and the synthetic joint states' seqs in file order."""
    decoder = msgspec.json.Decoder(Stamped)
    count: Counter = Counter()
    seqs = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        for _, channel, message in reader.iter_messages(topics=list(TOPICS), log_time_order=False):
            m = decoder.decode(message.data)
            stamp = (m.timestamp.get("sec", 0) if channel.topic == "/state/camera" else
                     m.header["sent"] if m.header else m.stamp)
            if stamp < STAMP0 + 1e6:
                count[channel.topic] += 1
                if channel.topic == "/state/joints" and m.echo_master == FEED:
                    seqs.append(m.seq)
    return stats, count, seqs


def test_stopping_a_long_recording_returns_at_once_and_the_file_completes(window):
    m, b = window.model, window.record_button
    touch = Touch(window)
    assert wait_until(lambda: m.connected, 10), "no robot"
    touch.tap(b)
    assert wait_until(lambda: m.recording and b.text().startswith("● REC"), 5)
    rec = m.recorder
    frames = jpegs()
    fed = feed_session(rec, SESSION_S, frames)
    backlog = session(SESSION_S * 200, BACKLOG_S * 200, frames)

    # The probes: every poll timer tick (right after model.poll) with what the button shows then, and
    # how long the button's click handler (the stop) ran.
    ticks: list[tuple[float, str, bool, str]] = []
    window.poll_timer.timeout.connect(lambda: ticks.append((time.monotonic(), b.text(), b.isEnabled(), rec.state)))
    click: dict[str, float] = {}
    b.released.connect(lambda: click.setdefault("released", time.monotonic()))
    b.clicked.connect(lambda: click.setdefault("clicked", time.monotonic()))  # after the model's own slot

    queued_bytes = sum(size for _, _, size in backlog)
    for topic, msg, size in backlog:  # the writer falls ~BACKLOG_S s behind
        assert rec.record(topic, msg, size)
        fed[topic] += 1
    del backlog
    pump(20)
    touch.press(b)
    pump(40)
    touch.release(b)
    assert wait_until(lambda: rec.state not in ("recording", "saving"), 60), "the file was not finished"
    t_done = time.monotonic()
    pump(100)

    handler_ms = (click["clicked"] - click["released"]) * 1e3
    first = max(i for i, t in enumerate(ticks) if t[0] < click["released"])  # the last tick before the stop
    during = [t for t in ticks[first:] if t[0] <= t_done]
    gaps_ms = [(later[0] - t[0]) * 1e3 for t, later in zip(during, during[1:])]
    save_s = t_done - click["released"]
    print(f"\n{rec.written} messages, {rec.path.stat().st_size / 1e6:.1f} MB, {queued_bytes / 1e6:.1f} MB of them "
          f"queued just before the stop; the click handler took {handler_ms:.0f} ms; saving took "
          f"{save_s * 1e3:.0f} ms; poll gaps meanwhile max {max(gaps_ms):.0f} ms over {len(gaps_ms)}")
    stall_ms = m.cfg.gui_stall_ms  # past this the console stops its heartbeats and the robot stops
    assert handler_ms < stall_ms, f"the stop held the GUI thread {handler_ms:.0f} ms"
    assert max(gaps_ms) < stall_ms, f"the GUI thread stopped polling for {max(gaps_ms):.0f} ms while saving"
    assert len(gaps_ms) >= 5, "the GUI polled while the file was being saved"
    saving = [t for t in ticks if t[3] == "saving"]
    shown = [i for i, t in enumerate(saving) if t[1] == "● SAVING…"]
    assert shown, "the button said it was saving"  # from the view timer's next tick after the stop
    assert all(text == "● SAVING…" and not enabled for _, text, enabled, _ in saving[shown[0]:]), \
        "the button says it is saving, and cannot be pressed, until the file is complete"
    assert rec.state == "stopped" and (rec.dropped, rec.errors) == (0, 0)
    assert b.text() == "● Record" and b.isEnabled() and not b.isChecked()
    assert wait_until(lambda: window.notice.text() == f"Recording saved: {rec.path} ({rec.written} messages)", 2)

    stats, count, seqs = synthetic_in(rec.path)
    print(f"{stats.chunk_count} chunks")
    assert stats.message_count == rec.written, "every message written is in the complete file"
    assert {t: count[t] for t in TOPICS} == {t: fed[t] for t in TOPICS}, "every synthetic message is in it"
    assert seqs == list(range((SESSION_S + BACKLOG_S) * 200)), "in order"

    # A new recording goes to a new file, and stops as the first did.
    touch.tap(b)
    assert wait_until(lambda: m.recording and m.recorder is not rec, 5)
    assert m.recorder.path != rec.path
    assert wait_until(lambda: m.recorder.bytes_written > 0, 5)
    touch.tap(b)
    assert wait_until(lambda: m.recorder.state == "stopped" and b.text() == "● Record", 10)
    with open(m.recorder.path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == m.recorder.written


def test_a_new_recording_is_refused_while_the_last_one_is_saving(window):
    m, b = window.model, window.record_button
    touch = Touch(window)
    notices = []
    m.notice.connect(lambda text, level: notices.append(text))
    assert wait_until(lambda: m.connected, 10), "no robot"
    touch.tap(b)
    assert wait_until(lambda: m.recording, 5)
    rec = m.recorder
    for topic, msg, size in session(0, BACKLOG_S * 200, jpegs()):  # the writer behind, so saving takes a while
        assert rec.record(topic, msg, size)
    touch.tap(b)
    assert rec.state == "saving" and m.saving
    m.submit(c.SetRecording(True))  # as a second tap that slipped in before the button was disabled
    assert m.recorder is rec and notices[-1] == f"record: saving {rec.path.name}, wait until it is complete"
    assert wait_until(lambda: b.text() == "● SAVING…" and not b.isEnabled(), 2)
    touch.tap(b)  # disabled: nothing happens
    assert m.recorder is rec
    assert wait_until(lambda: rec.state == "stopped" and b.isEnabled(), 60)


def test_closing_the_console_while_recording_waits_for_a_complete_file(sim, qapp):
    model = make_model(sim)
    with shown_window(model) as win:
        touch = Touch(win)
        assert wait_until(lambda: model.connected, 10), "no robot"
        touch.tap(win.record_button)
        assert wait_until(lambda: model.recording, 5)
        rec = model.recorder
        for topic, msg, size in session(0, BACKLOG_S * 200, jpegs()):
            assert rec.record(topic, msg, size)
        t0 = time.monotonic()
    # shown_window closed the window and the model, recording and ~BACKLOG_S s behind: model.close()
    # stopped the recording and waited (bounded) for the file
    print(f"\nclosing took {(time.monotonic() - t0) * 1e3:.0f} ms")
    assert rec.state == "stopped" and rec.dropped == 0
    stats, count, seqs = synthetic_in(rec.path)
    assert stats.message_count == rec.written and seqs == list(range(BACKLOG_S * 200))
