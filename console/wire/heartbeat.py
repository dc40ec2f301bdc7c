"""The console's heartbeat, kept by a small process of its own.

The slave stops the robot when it hears no heartbeat for its watchdog (100 ms). Sent from a thread
of the GUI process, the heartbeat shared one GIL with Qt painting, JPEG decoding and plotting, and
on a busy machine it fell silent past the watchdog while the console was working. So it has a
process of its own, with its own zenoh session, at raised priority where the OS allows it. Two of
them where there are two CPUs, each held to a CPU of its own, taking turns: a CPU can stop for a
while however high a process's priority (a hypervisor took a virtual CPU of this machine away for
100 ms at a time while it was busy, and a sleeping keeper's timer waits on its CPU), and then the
other keeper's beats, every `KEEPERS` periods, still come well within the watchdog.

They beat only while the GUI thread is alive: every poll of the GUI thread writes the time into
shared memory (`gui_alive`), and once that is older than `stall_ms` the keepers fall silent, so a
frozen console still stops the robot. Where the OS says (Linux), time the GUI thread was runnable
but held back from a CPU does not count (a busy machine is not a frozen console), up to
`STALL_WALL_FACTOR` × `stall_ms` of silence. A console that exits or is killed closes the pipe to
the keepers, and they end.

Sequence numbers: the keepers' are odd, the GUI process's even, so both streams stay strictly
increasing and every echo in the slave's telemetry names one command of this console. A heartbeat's
number is its time slot's (slot j, period 1/hz from the handle's creation, is heartbeat 2j + 1; keeper
k of n sends the slots j ≡ k mod n), so the keepers' numbers interleave in time without a lock
between them, and a slot no keeper sent leaves a gap.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import threading
import time
from dataclasses import dataclass

from console.wire.priority import raise_priority
from console.wire.zenoh_config import TlsSettings

log = logging.getLogger(__name__)

KEEPERS = 2  # keeper processes where there are as many CPUs
_SENT = 4096  # heartbeats kept (over a minute at 50 Hz): their send times, for echoes and intervals
# However busy the machine, a GUI thread silent this many times stall_ms stops the heartbeats.
STALL_WALL_FACTOR = 4.0
# Slots of the shared state array.
_GUI_ALIVE, _STALLED, _PRIORITY, _STARTED, _LAST_SEQ, _GUI_PID, _GUI_TID, _T0, _SILENT = range(9)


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
    """The GUI process's handle on its heartbeat keepers."""

    def __init__(self, spec: HeartbeatSpec):
        ctx = multiprocessing.get_context("spawn")  # the same on Linux, Windows and frozen
        self._state = ctx.RawArray("d", 9)
        cpus = keeper_cpus()
        self._beats = ctx.RawArray("d", len(cpus))  # heartbeats sent, by keeper (each writes its own)
        # Per slot j % _SENT (each written by the one keeper that sends slot j):
        self._sent_seq = ctx.RawArray("q", _SENT)
        self._sent_t = ctx.RawArray("d", _SENT)  # time.monotonic() at the send, for echo round trips
        self._sent_wall = ctx.RawArray("d", _SENT)  # the header's `sent`
        self._resumed = ctx.RawArray("b", _SENT)  # the first heartbeat after the GUI thread's stall
        self._state[_GUI_ALIVE] = self._state[_T0] = time.monotonic()
        self._state[_LAST_SEQ] = -1
        self._state[_GUI_PID] = os.getpid()
        self._spec = spec
        self._read_seq = -1
        self._conn, child = ctx.Pipe()
        shared = (self._state, self._beats, self._sent_seq, self._sent_t, self._sent_wall, self._resumed)
        self._procs = [ctx.Process(target=_keep, name=f"console-heartbeat-{k}", daemon=True,
                                   args=(spec, k, len(cpus), cpu, child, *shared)) for k, cpu in enumerate(cpus)]
        for proc in self._procs:
            proc.start()
        child.close()

    def gui_alive(self) -> None:
        """The GUI thread is alive now (call it from every poll)."""
        self._state[_GUI_TID] = threading.get_native_id()
        self._state[_GUI_ALIVE] = time.monotonic()

    @property
    def started(self) -> bool:
        """A keeper's session is open and it has sent its first heartbeat."""
        return self._state[_STARTED] > 0

    @property
    def stalled(self) -> bool:
        """The keepers fell silent because the GUI thread stopped polling."""
        return self._state[_STALLED] > 0

    @property
    def priority(self) -> str:
        return {1.0: "raised", 0.0: "normal"}.get(self._state[_PRIORITY], "unknown")

    @property
    def pids(self) -> list[int]:
        return [proc.pid for proc in self._procs]

    @property
    def beats(self) -> int:
        """Heartbeats sent so far."""
        return int(sum(self._beats))

    def intervals_ms(self, last: int = _SENT) -> list[float]:
        """The most recent intervals between heartbeats sent, by any keeper (ms), oldest first; not
        across a silence for a stalled GUI thread. From the last `_SENT` slots (over a minute)."""
        newest = int(self._state[_LAST_SEQ]) // 2
        sent = []
        for j in range(max(newest - _SENT + 1, 0), newest + 1):
            slot = j % _SENT
            if self._sent_seq[slot] == 2 * j + 1:
                sent.append((self._sent_t[slot], self._resumed[slot]))
        out = [(b - a) * 1e3 for (a, _), (b, resumed) in zip(sent, sent[1:]) if not resumed]
        return out[max(len(out) - last, 0):]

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
        return all(proc.is_alive() for proc in self._procs)

    def close(self) -> None:
        self._conn.close()  # the keepers see EOF and end
        for proc in self._procs:
            proc.join(timeout=2.0)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=1.0)


def keeper_cpus() -> list[int | None]:
    """The CPU each keeper is held to: on Linux the first and the last this process may use (on
    different cores where the numbering puts hyperthreads side by side), one keeper where there is one;
    elsewhere `KEEPERS` keepers where there are as many CPUs, left to the OS to place (None)."""
    if hasattr(os, "sched_getaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        return [allowed[0], allowed[-1]][:min(KEEPERS, len(allowed))]
    return [None] * min(KEEPERS, os.cpu_count() or 1)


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


def _keep(spec: HeartbeatSpec, keeper: int, keepers: int, cpu: int | None, conn, state, beats, sent_seq, sent_t,
          sent_wall, resumed) -> None:
    """Keeper `keeper` of `keepers`: the heartbeats of its slots while the GUI thread is alive, until the
    pipe closes."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})  # before zenoh starts its threads: they inherit it
    import gc

    import zenoh

    from console.wire import protocol as p
    from console.wire.zenoh_config import session_config

    session = zenoh.open(session_config(connect=list(spec.connect), tls=spec.tls))
    pub = session.declare_publisher(spec.key, express=True, priority=zenoh.Priority.INTERACTIVE_HIGH)
    gc.collect()
    gc.freeze()  # what exists now is never collected: no collection pause in the loop
    # Raised only now, for every thread there is (zenoh's too): at real-time priority the start-up above
    # (~100 ms of CPU: imports, the session, a TLS handshake) would hold off everything else on its CPU,
    # the other keepers included, for up to a round-robin time slice (100 ms on Linux).
    state[_PRIORITY] = 1.0 if raise_priority(realtime=True)[0] else 0.0
    period, t0 = 1.0 / spec.hz, state[_T0]
    stall_s = spec.stall_ms * 1e-3
    silence = _GuiSilence(int(state[_GUI_PID]))
    j = keeper + keepers * math.ceil(max(time.monotonic() - t0, 0.0) / (keepers * period))  # the next slot of ours
    try:
        while True:
            if conn.poll(max(0.0, t0 + j * period - time.monotonic())):
                conn.recv()  # nothing is sent on this pipe: EOF, the console is gone
            now = time.monotonic()
            due = int((now - t0) / period)  # woken late (a busy CPU, a suspended process): the slot due now
            j = max(j, due - (due - keeper) % keepers)
            alive_at = state[_GUI_ALIVE]
            stalled = (silence.update(now, alive_at, int(state[_GUI_TID])) > stall_s
                       or now - alive_at > STALL_WALL_FACTOR * stall_s)
            state[_STALLED] = 1.0 if stalled else 0.0
            seq = 2 * j + 1
            j += keepers
            if stalled:
                state[_SILENT] = 1.0
                continue
            if seq <= state[_LAST_SEQ]:  # a later slot has gone out already: this one would be stale
                continue
            msg = p.Heartbeat(v=p.PROTOCOL_VERSION, header=p.Header(
                master=spec.master, epoch=spec.epoch, seq=seq, sent=time.time(), validity_ms=spec.validity_ms))
            slot = (seq // 2) % _SENT
            sent_t[slot], sent_wall[slot], sent_seq[slot] = now, msg.header.sent, seq
            resumed[slot], state[_SILENT] = int(state[_SILENT]), 0.0
            pub.put(p.encode(msg))
            state[_LAST_SEQ] = max(state[_LAST_SEQ], seq)
            state[_STARTED] = 1.0
            beats[keeper] += 1
    except (EOFError, OSError, KeyboardInterrupt):
        pass
    finally:
        pub.undeclare()
        session.close()
