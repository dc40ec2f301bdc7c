"""The console's heartbeat, kept by a small process of its own.

The slave stops the robot when it hears no heartbeat for its watchdog (100 ms). Sent from a thread
of the GUI process, the heartbeat shared one GIL with Qt painting, JPEG decoding and plotting, and
on a busy machine it fell silent past the watchdog while the console was working. So it has a
process of its own, with its own zenoh session, at raised priority where the OS allows it.

It beats only while the GUI thread is alive: every poll of the GUI thread writes the time into
shared memory (`gui_alive`), and once that is older than `stall_ms` the keeper falls silent, so a
frozen console still stops the robot. Where the OS says (Linux), time the GUI thread was runnable
but held back from a CPU does not count (a busy machine is not a frozen console), up to
`STALL_WALL_FACTOR` × `stall_ms` of silence. A console that exits or is killed closes the pipe to
the keeper, and the keeper ends.

Sequence numbers: the keeper's are odd, the GUI process's even, so both streams stay strictly
increasing and every echo in the slave's telemetry names one command of this console.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from dataclasses import dataclass

from console.wire.priority import raise_priority
from console.wire.zenoh_config import TlsSettings

log = logging.getLogger(__name__)

_INTERVALS = 4096  # heartbeat intervals kept (over a minute at 50 Hz)
_SENT = 256  # send times kept for matching echoes
# However busy the machine, a GUI thread silent this many times stall_ms stops the heartbeats.
STALL_WALL_FACTOR = 4.0
# Slots of the shared state array.
_GUI_ALIVE, _BEATS, _STALLED, _PRIORITY, _STARTED, _LAST_SEQ, _GUI_PID, _GUI_TID = range(8)


@dataclass(frozen=True)
class HeartbeatSpec:
    """What the keeper process needs (picklable: it crosses to the child)."""

    connect: tuple[str, ...]  # the zenoh endpoints of the console's link
    key: str  # the heartbeat's key, cmd/<master>/heartbeat
    master: str
    epoch: int
    hz: float
    validity_ms: float
    stall_ms: float  # the GUI thread silent this long: no more heartbeats
    tls: TlsSettings | None = None  # the link's own certificates: the keeper is the same console


class Heartbeats:
    """The GUI process's handle on its heartbeat keeper."""

    def __init__(self, spec: HeartbeatSpec):
        ctx = multiprocessing.get_context("spawn")  # the same on Linux, Windows and frozen
        self._state = ctx.RawArray("d", 8)
        self._intervals = ctx.RawArray("d", _INTERVALS)
        self._sent_seq = ctx.RawArray("q", _SENT)
        self._sent_t = ctx.RawArray("d", _SENT)  # time.monotonic() at the send, for echo round trips
        self._sent_wall = ctx.RawArray("d", _SENT)  # the header's `sent`
        self._state[_GUI_ALIVE] = time.monotonic()
        self._state[_LAST_SEQ] = -1
        self._state[_GUI_PID] = os.getpid()
        self._spec = spec
        self._read_seq = -1
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_keep, name="console-heartbeat", daemon=True,
                                 args=(spec, child, self._state, self._intervals, self._sent_seq, self._sent_t,
                                       self._sent_wall))
        self._proc.start()
        child.close()

    def gui_alive(self) -> None:
        """The GUI thread is alive now (call it from every poll)."""
        self._state[_GUI_TID] = threading.get_native_id()
        self._state[_GUI_ALIVE] = time.monotonic()

    @property
    def started(self) -> bool:
        """The keeper's session is open and it has sent its first heartbeat."""
        return self._state[_STARTED] > 0

    @property
    def stalled(self) -> bool:
        """The keeper fell silent because the GUI thread stopped polling."""
        return self._state[_STALLED] > 0

    @property
    def priority(self) -> str:
        return {1.0: "raised", 0.0: "normal"}.get(self._state[_PRIORITY], "unknown")

    @property
    def beats(self) -> int:
        """Heartbeat intervals measured so far."""
        return int(self._state[_BEATS])

    def intervals_ms(self, last: int = _INTERVALS) -> list[float]:
        """The most recent intervals between heartbeats sent (ms), oldest first."""
        n = self.beats
        k = min(n, last, _INTERVALS)
        return [self._intervals[i % _INTERVALS] for i in range(n - k, n)]

    def sent_at(self, seq: int) -> float | None:
        """When heartbeat `seq` was sent (time.monotonic), if it is among the last ones."""
        slot = (seq // 2) % _SENT
        t = self._sent_t[slot]
        return t if self._sent_seq[slot] == seq else None

    def sent_since_last_call(self):
        """The heartbeats sent since the last call (at most the last 256), as they went on the wire."""
        from console.wire import protocol as p

        last = int(self._state[_LAST_SEQ])
        out = []
        for seq in range(max(self._read_seq + 2, last - 2 * (_SENT - 1), 1), last + 1, 2):
            slot = (seq // 2) % _SENT
            if self._sent_seq[slot] == seq:
                out.append(p.Heartbeat(v=p.PROTOCOL_VERSION, header=p.Header(
                    master=self._spec.master, epoch=self._spec.epoch, seq=seq, sent=self._sent_wall[slot],
                    validity_ms=self._spec.validity_ms)))
        self._read_seq = max(self._read_seq, last)
        return out

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self) -> None:
        self._conn.close()  # the keeper sees EOF and ends
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=1.0)


class _GuiSilence:
    """How long the GUI thread has been silent since its last poll, less the time it was runnable but
    held back from a CPU (a busy machine, not a frozen console). Looked at on each beat that finds no
    new poll, from Linux's /proc: between two looks that both find it runnable, only its CPU time
    counts; otherwise all of the time but its waits for a CPU that ended meanwhile (time asleep, on a
    lock or stopped counts). Where /proc does not say (Windows, macOS), every second counts."""

    def __init__(self, pid: int):
        self._dir = f"/proc/{pid}/task"
        self._polled_at = None
        self._at, self._tid = 0.0, 0  # the last beat: when, and the thread that polled
        self._seen: tuple[float, float, bool] | None = None  # that thread at the last look (None: no look yet)
        self.counted = 0.0

    def _look(self, tid: int) -> tuple[float, float, bool] | None:
        """The thread's CPU time and its ended waits for a CPU so far (s), and whether it is runnable now."""
        try:
            with open(f"{self._dir}/{tid}/schedstat", "rb") as f:
                cpu, wait = (int(x) * 1e-9 for x in f.read().split()[:2])
            with open(f"{self._dir}/{tid}/stat", "rb") as f:
                runnable = f.read().rpartition(b")")[2].split()[0] == b"R"
        except (OSError, ValueError, IndexError):
            return None
        return cpu, wait, runnable

    def update(self, now: float, polled_at: float, tid: int) -> float:
        if polled_at != self._polled_at:  # polled since the last beat (as nearly always): nothing to look at
            self._polled_at, self.counted, self._seen = polled_at, now - polled_at, None
        else:
            look, seen, dt = self._look(tid), self._seen, now - self._at
            if look is None or seen is None or tid != self._tid:
                self.counted += dt
            elif look[2] and seen[2]:  # runnable throughout: running, or waiting for a CPU
                self.counted += look[0] - seen[0]
            else:
                self.counted += min(dt, max(look[0] - seen[0], dt - (look[1] - seen[1])))
            self._seen = look
        self._at, self._tid = now, tid
        return self.counted


def _keep(spec: HeartbeatSpec, conn, state, intervals, sent_seq, sent_t, sent_wall) -> None:
    """The keeper process: heartbeats at spec.hz while the GUI thread is alive, until the pipe closes."""
    state[_PRIORITY] = 1.0 if raise_priority(realtime=True)[0] else 0.0
    import gc

    import zenoh

    from console.wire import protocol as p
    from console.wire.zenoh_config import session_config

    session = zenoh.open(session_config(connect=list(spec.connect), tls=spec.tls))
    pub = session.declare_publisher(spec.key, express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
    gc.collect()
    gc.freeze()  # what exists now is never collected: no collection pause in the loop
    period = 1.0 / spec.hz
    stall_s = spec.stall_ms * 1e-3
    silence = _GuiSilence(int(state[_GUI_PID]))
    seq, n, last = -1, 0, None
    next_t = time.monotonic()
    try:
        while True:
            if conn.poll(max(0.0, next_t - time.monotonic())):
                conn.recv()  # nothing is sent on this pipe: EOF, the console is gone
            now = time.monotonic()
            next_t += period
            if now - next_t > 1.0:  # the process was suspended: resynchronise
                next_t = now
            alive_at = state[_GUI_ALIVE]
            stalled = (silence.update(now, alive_at, int(state[_GUI_TID])) > stall_s
                       or now - alive_at > STALL_WALL_FACTOR * stall_s)
            state[_STALLED] = 1.0 if stalled else 0.0
            if stalled:
                last = None
                continue
            seq += 2
            msg = p.Heartbeat(v=p.PROTOCOL_VERSION, header=p.Header(
                master=spec.master, epoch=spec.epoch, seq=seq, sent=time.time(), validity_ms=spec.validity_ms))
            slot = (seq // 2) % _SENT
            sent_t[slot], sent_wall[slot], sent_seq[slot] = now, msg.header.sent, seq
            pub.put(p.encode(msg))
            state[_LAST_SEQ] = seq
            state[_STARTED] = 1.0
            if last is not None:
                intervals[n % _INTERVALS] = (now - last) * 1e3
                n += 1
                state[_BEATS] = n
            last = now
    except (EOFError, OSError, KeyboardInterrupt):
        pass
    finally:
        pub.undeclare()
        session.close()
