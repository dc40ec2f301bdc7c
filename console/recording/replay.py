"""Replay of a recording: the console on an MCAP file, with no robot.

`Recording.open()` reads the file once with the streaming reader (so a killed, recovered or cut-short
file opens too), decompresses each chunk once to index every message by log time, and keeps only
the index and where each chunk lies in the file; message data is read back chunk by chunk (a small
cache) while playing. `ReplayClock` is the recording's time: play, pause, seek, speed 0.25×–4×.
`ReplayLink` is a `Link` whose one thread delivers each recorded message, decoded from its JSON
back into the wire's Struct and encoded as on the wire, to the subscriptions whose key it was
recorded from, when the clock reaches it, so the model, views and plots are those of a live
session. Which Struct a topic holds is the recorder's channel table (`console.recording.recorder.CHANNELS`):
a channel added there plays here. The slave is reported alive while the recording is open, robot
info is answered from the recording, and nothing is ever sent: publishing and requests are refused
(`read_only` says why, the model's `permission()` repeats it).
"""

from __future__ import annotations

import io
import json
import logging
import struct
import threading
import time
import zlib
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import msgspec
import numpy as np
import zenoh
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

from console.history import WINDOW_S
from console.nav.em import TRAIL_S
from console.recording.recorder import CHANNELS, from_json, from_metadata, to_wire
from console.wire import protocol as p
from console.wire.link import AliveCallback, DataCallback, Link, ReplyCallback

log = logging.getLogger(__name__)

NO_ROBOT = "replay: no robot"
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0)  # the transport bar's buttons; any speed in between is allowed
MIN_SPEED, MAX_SPEED = SPEEDS[0], SPEEDS[-1]
# How much of a topic's past a seek delivers before the new position: the plots' window of joint
# telemetry, the map's EM trail; every other subscribed topic gets its newest message.
CONTEXT_S = {"/state/joints": WINDOW_S, "/state/em": TRAIL_S}
_CHUNK_CACHE = 24  # decompressed chunks kept (~128 KiB each; ~6 s of a full-rate recording)
_MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class RecordingError(ValueError):
    """A file that cannot be replayed; the text says why."""


@dataclass
class Recording:
    """A recording's index. Arrays are in log-time order; `chunk` is -1 for a message outside chunks
    (then `offset` is its place in the file)."""

    path: Path
    times: np.ndarray  # int64 log time, ns
    channel: np.ndarray  # channel id per message
    chunk: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    ordinal: np.ndarray  # the message's place in its channel
    topics: dict[int, str]  # channel id -> topic
    metadata: dict[str, dict[str, str]]
    truncated: bool  # the file had no footer (killed writer) or was torn
    error: str  # what the reader stopped at, if anything
    bad_chunks: int  # chunks skipped because their CRC did not match
    _chunks: list[tuple[int, int, str, int]] = field(repr=False)  # (file offset, size, compression, uncompressed)
    _by_channel: dict[int, np.ndarray] = field(repr=False, default_factory=dict)
    _file: io.BufferedReader | None = field(repr=False, default=None)
    _cache: OrderedDict = field(repr=False, default_factory=OrderedDict)
    _lock: threading.Lock = field(repr=False, default_factory=threading.Lock)

    @classmethod
    def open(cls, path: str | Path) -> "Recording":
        path = Path(path)
        try:
            f = open(path, "rb")
        except OSError as exc:
            raise RecordingError(f"cannot open {str(path)!r}: {exc.strerror or exc}") from None
        try:
            rec = cls._index(path, f)
        except BaseException:
            f.close()
            raise
        rec._file = f
        return rec

    @classmethod
    def _index(cls, path: Path, f: io.BufferedReader) -> "Recording":
        topics: dict[int, str] = {}
        metadata: dict[str, dict[str, str]] = {}
        chunks: list[tuple[int, int, str, int]] = []
        rows: list[tuple[int, int, int, int, int]] = []  # log time, channel, chunk, offset, length
        finished, error, bad = False, "", 0
        head = f.read(len(_MAGIC))
        if head != _MAGIC:
            what = "is empty" if not head else "is not an MCAP recording (it does not start with the MCAP magic)"
            raise RecordingError(f"{path.name} {what}")
        f.seek(0)
        try:
            for record in StreamReader(f, emit_chunks=True, record_size_limit=1 << 30).records:
                if isinstance(record, Chunk):
                    where = f.tell() - len(record.data)  # the reader reads exactly a record at a time
                    try:
                        data = _decompress(record.compression, record.data, record.uncompressed_size)
                    except RecordingError:
                        raise
                    except Exception:  # garbled compressed data
                        data = None
                    if data is None or (record.uncompressed_crc and zlib.crc32(data) != record.uncompressed_crc):
                        bad += 1
                        continue
                    _index_chunk(data, len(chunks), rows, topics)
                    chunks.append((where, len(record.data), record.compression, record.uncompressed_size))
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    rows.append((record.log_time, record.channel_id, -1, f.tell() - len(record.data),
                                 len(record.data)))
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    finished = True
        except RecordingError:
            raise
        except Exception as exc:  # a torn or garbled end: what came before it plays
            error = f"{type(exc).__name__}: {exc}" if str(exc) else f"torn {type(exc).__name__}"
        if not rows:
            raise RecordingError(f"{path.name} holds no complete message" + (f" ({error})" if error else ""))
        table = np.array(rows, dtype=np.int64)
        order = np.argsort(table[:, 0], kind="stable")  # writer order is log order up to thread races
        table = table[order]
        channel = table[:, 1]
        ordinal = np.zeros(len(table), dtype=np.int64)
        by_channel = {}
        for cid in np.unique(channel):
            where = np.flatnonzero(channel == cid)
            ordinal[where] = np.arange(len(where))
            by_channel[int(cid)] = where
        rec = cls(path, table[:, 0].copy(), channel.copy(), table[:, 2].copy(), table[:, 3].copy(),
                  table[:, 4].copy(), ordinal, topics, metadata, not finished, error, bad, chunks)
        rec._by_channel = by_channel
        if rec.truncated:
            log.warning("%s was cut short (%s): replaying the %d messages before", path, error or "no footer",
                        len(rows))
        return rec

    # -- what it holds -------------------------------------------------------------------------------
    @property
    def start_ns(self) -> int:
        return int(self.times[0])

    @property
    def end_ns(self) -> int:
        return int(self.times[-1])

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def __len__(self) -> int:
        return len(self.times)

    def count(self, topic: str) -> int:
        return sum(len(self._by_channel.get(cid, ())) for cid, t in self.topics.items() if t == topic)

    def channels_of(self, topic: str) -> list[int]:
        return [cid for cid, t in self.topics.items() if t == topic and cid in self._by_channel]

    def of_channel(self, cid: int) -> np.ndarray:
        """Indices (into the log-time order) of one channel's messages."""
        return self._by_channel.get(cid, np.empty(0, dtype=np.int64))

    def session(self) -> dict:
        """The "session" metadata record, values decoded where they are JSON."""
        out = {}
        for k, v in self.metadata.get("session", {}).items():
            try:
                out[k] = json.loads(v) if k == "config" else v
            except ValueError:
                out[k] = v
        return out

    def robot_info(self) -> p.RobotInfo | None:
        """The slave's robot info as recorded: the /info channel, else the "robot" metadata record."""
        for cid in self.channels_of("/info"):
            try:
                return msgspec.json.decode(self.data(int(self.of_channel(cid)[-1])), type=p.RobotInfo)
            except msgspec.MsgspecError as exc:
                log.warning("recorded robot info unreadable: %s", exc)
        if "robot" in self.metadata:
            try:
                return from_metadata(p.RobotInfo, self.metadata["robot"])
            except (ValueError, msgspec.MsgspecError) as exc:
                log.warning("recorded robot metadata unreadable: %s", exc)
        return None

    def data(self, i: int) -> bytes:
        """The recorded bytes (JSON) of message i."""
        off, n, k = self.offset.item(i), self.length.item(i), self.chunk.item(i)
        with self._lock:
            if k < 0:
                self._file.seek(off)
                return self._file.read(n)
            return self._chunk(k)[off:off + n]

    def _chunk(self, k: int) -> bytes:
        data = self._cache.get(k)
        if data is not None:
            self._cache.move_to_end(k)
            return data
        where, size, compression, uncompressed = self._chunks[k]
        self._file.seek(where)
        data = self._cache[k] = _decompress(compression, self._file.read(size), uncompressed)
        if len(self._cache) > _CHUNK_CACHE:
            self._cache.popitem(last=False)
        return data

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
            self._cache.clear()


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    if compression == "":
        return data
    raise RecordingError(f"chunk compression {compression!r} is not supported")


def _index_chunk(data: bytes, k: int, rows: list, topics: dict[int, str]) -> None:
    """Messages (and channels) inside one decompressed chunk: opcode u8, length u64, body (MCAP spec)."""
    pos, end, message = 0, len(data), Opcode.MESSAGE
    while pos + 9 <= end:
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        body = pos + 9
        if op == message:
            cid, _seq, log_time, _pub = _MESSAGE_HEADER.unpack_from(data, body)
            head = _MESSAGE_HEADER.size
            rows.append((log_time, cid, k, body + head, length - head))
        elif op == Opcode.CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(data[body:body + length])))
            topics[ch.id] = ch.topic
        pos = body + length


class ReplayClock:
    """The recording's time (ns, the recorder's log clock: UNIX time where it ran), paused or running
    at `speed`; it stops at the end. Thread-safe; `monotonic` is injectable for tests."""

    def __init__(self, start_ns: int, end_ns: int, monotonic: Callable[[], float] = time.monotonic):
        self.start_ns, self.end_ns = start_ns, end_ns
        self._mono = monotonic
        self._lock = threading.Lock()
        self._pos = start_ns  # position at the anchor
        self._anchor = monotonic()
        self._speed = 1.0
        self._playing = False

    def _position(self, now: float) -> int:
        if not self._playing:
            return self._pos
        pos = self._pos + int((now - self._anchor) * self._speed * 1e9)
        if pos >= self.end_ns:  # the end: stop there
            self._pos, self._playing = self.end_ns, False
            return self.end_ns
        return pos

    def _rebase(self) -> None:
        now = self._mono()
        self._pos = self._position(now)
        self._anchor = now

    def position_ns(self) -> int:
        with self._lock:
            return self._position(self._mono())

    def now(self) -> float:
        """The position in seconds: the replaying console's clock."""
        return self.position_ns() / 1e9

    @property
    def elapsed_s(self) -> float:
        return (self.position_ns() - self.start_ns) / 1e9

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def playing(self) -> bool:
        with self._lock:
            self._position(self._mono())
            return self._playing

    @property
    def speed(self) -> float:
        return self._speed

    @property
    def at_end(self) -> bool:
        return self.position_ns() >= self.end_ns

    def play(self) -> None:
        with self._lock:
            self._rebase()
            self._playing = self._pos < self.end_ns

    def pause(self) -> None:
        with self._lock:
            self._rebase()
            self._playing = False

    def seek(self, t_ns: int) -> int:
        """Jump to `t_ns` (clamped to the recording); returns where it landed."""
        with self._lock:
            self._rebase()
            self._pos = max(self.start_ns, min(self.end_ns, int(t_ns)))
            if self._pos >= self.end_ns:
                self._playing = False
            return self._pos

    def set_speed(self, speed: float) -> None:
        if not MIN_SPEED <= speed <= MAX_SPEED:
            raise ValueError(f"replay speed {speed} must be within {MIN_SPEED}–{MAX_SPEED}×")
        with self._lock:
            self._rebase()
            self._speed = float(speed)


class ReplayLink(Link):
    """A `Link` that plays a recording: subscriptions get the recorded messages when the clock reaches
    them, as zenoh would deliver them live. Transport: `play()`, `pause()`, `seek(seconds)`,
    `set_speed(x)`; `clock` for the position."""

    read_only = NO_ROBOT

    def __init__(self, recording: Recording, robot_id: str, monotonic: Callable[[], float] = time.monotonic):
        self.recording = recording
        self.keys = p.Keys(robot_id)
        self.clock = ReplayClock(recording.start_ns, recording.end_ns, monotonic)
        self.info = recording.robot_info()
        self.refused = 0  # publishes and requests that had nowhere to go
        self.delivered = 0  # messages handed to subscribers
        self.undecodable = 0  # recorded messages that did not decode as their channel's Struct
        self._subs: list[tuple[zenoh.KeyExpr, DataCallback]] = []
        self._routes: dict | None = None  # see _routes_now
        self._calls: deque[Callable[[], None]] = deque()
        self._seek_to: int | None = None
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
        self._thread.start()

    # -- Link ----------------------------------------------------------------------------------------
    def publish(self, key: str, payload: bytes) -> None:
        self.refused += 1
        if self.refused == 1:
            log.warning("%s: not sent to %s (nor anything after it)", NO_ROBOT, key)

    def subscribe(self, key: str, callback: DataCallback) -> None:
        with self._cond:
            self._subs.append((zenoh.KeyExpr(key), callback))
            self._routes = None

    def request(self, key: str, payload: bytes | None, timeout_s: float, callback: ReplyCallback) -> None:
        if key == self.keys.info and self.info is not None:
            answer = p.encode(self.info)
            self._call(lambda: callback(answer, ""))
            return
        self.refused += 1
        self._call(lambda: callback(None, NO_ROBOT))

    def urgent_publisher(self, key: str) -> Callable[[bytes], None]:
        return lambda payload: self.publish(key, payload)

    def start_heartbeats(self, *args) -> None:
        return None  # no robot to beat for

    def declare_token(self, key: str) -> None:
        """Nothing is announced: no robot will see this console."""

    def watch_liveliness(self, key: str, callback: AliveCallback) -> None:
        slave = self.keys.slave_alive
        if zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(slave)):
            self._call(lambda: callback(slave, True))  # the recorded robot, for as long as the replay is open

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=2.0)
        self.recording.close()

    # -- transport (any thread) --------------------------------------------------------------------------
    def play(self) -> None:
        if self.clock.at_end:
            self.seek(0.0)  # play at the end starts over
        self.clock.play()
        self._wake()

    def pause(self) -> None:
        self.clock.pause()
        self._wake()

    def seek(self, seconds: float) -> None:
        """Go to `seconds` from the recording's start: the state there (and the plots' 30 s before it)
        is delivered at once; playing goes on from there if it was playing."""
        t = self.clock.seek(self.recording.start_ns + round(seconds * 1e9))
        with self._cond:
            self._seek_to = t
            self._cond.notify()

    def set_speed(self, speed: float) -> None:
        self.clock.set_speed(speed)
        self._wake()

    # -- the player thread ----------------------------------------------------------------------------
    def _call(self, fn: Callable[[], None]) -> None:
        with self._cond:
            self._calls.append(fn)
            self._cond.notify()

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify()

    def _run(self) -> None:
        times = self.recording.times
        cursor = 0  # the next message to deliver
        timeout: float | None = None
        was_playing = False
        while True:
            with self._cond:
                if not (self._closed or self._calls or self._seek_to is not None):
                    self._cond.wait(timeout)
                if self._closed:
                    return
                calls, self._calls = list(self._calls), deque()
                seek, self._seek_to = self._seek_to, None
            for fn in calls:
                fn()
            if seek is not None:
                self._deliver_context(seek)
                cursor = int(np.searchsorted(times, seek, side="right"))
            playing = self.clock.playing
            if playing or was_playing:  # everything up to the clock (and up to where it paused or ended)
                upto = max(cursor, int(np.searchsorted(times, self.clock.position_ns(), side="right")))
                self._deliver(np.arange(cursor, upto))
                cursor = upto
            was_playing = playing
            timeout = None
            if playing and cursor < len(times):
                wait_ns = (int(times[cursor]) - self.clock.position_ns()) / self.clock.speed
                timeout = min(0.05, max(0.001, wait_ns / 1e9))

    def _routes_now(self) -> dict[int, tuple[str, msgspec.json.Decoder, list[DataCallback]]]:
        """Channel id -> (wire key, its Struct's decoder, the callbacks subscribed to that key)."""
        with self._cond:
            if self._routes is None:
                routes = {}
                for cid, topic in self.recording.topics.items():
                    key = self.keys.prefix + topic
                    found = [cb for sub, cb in self._subs if sub.intersects(zenoh.KeyExpr(key))]
                    if found and topic in CHANNELS:
                        routes[cid] = (key, msgspec.json.Decoder(CHANNELS[topic]), found)
                self._routes = routes
            return self._routes

    def _deliver_context(self, t: int) -> None:
        """What a console that had been running would hold at `t`: each subscribed channel's newest
        message at or before it (the last 30 s of joint telemetry), in log order. A newer seek cuts
        it short (a finger dragging the slider)."""
        rec = self.recording
        picked: list[np.ndarray] = []
        for cid in self._routes_now():
            where = rec.of_channel(cid)
            stamps = rec.times[where]
            k = int(np.searchsorted(stamps, t, side="right"))
            if k == 0:
                continue
            back = CONTEXT_S.get(rec.topics[cid])
            j = int(np.searchsorted(stamps, t - int(back * 1e9), side="left")) if back else k - 1
            picked.append(where[j:k])
        if picked:
            self._deliver(np.sort(np.concatenate(picked)), lambda: self._seek_to is not None)

    def _deliver(self, indices: np.ndarray, abort: Callable[[], bool] | None = None) -> None:
        """Messages `indices` (log order) to their subscribers: recorded JSON → Struct → wire bytes."""
        rec, routes = self.recording, self._routes_now()
        channels, ordinals = rec.channel[indices].tolist(), rec.ordinal[indices].tolist()
        for n, (i, cid, ordinal) in enumerate(zip(indices.tolist(), channels, ordinals)):
            if abort is not None and n % 256 == 255 and abort():
                return
            route = routes.get(cid)
            if route is None:
                continue
            key, decoder, callbacks = route
            try:
                payload = p.encode(to_wire(from_json(rec.data(i), decoder), ordinal))
            except (msgspec.MsgspecError, ValueError) as exc:
                self.undecodable += 1
                log.warning("recorded %s message %d not replayed: %s", rec.topics[cid], i, exc)
                continue
            for cb in callbacks:
                cb(key, payload)
            self.delivered += 1


def open_replay(path: str | Path, monotonic: Callable[[], float] = time.monotonic) -> tuple[ReplayLink, dict]:
    """The recording at `path` as a link, and the console settings it was recorded with (robot and
    master id, endpoint) for the replaying console. Raises RecordingError with the reason."""
    rec = Recording.open(path)
    session = rec.session()
    info = rec.robot_info()
    robot_id = session.get("robot_id") or (info.robot_id if info else "") or "replay"
    settings = {"robot_id": robot_id, "master_id": session.get("master_id") or None}
    try:
        link = ReplayLink(rec, robot_id, monotonic)
    except ValueError as exc:  # a robot id the keys refuse
        rec.close()
        raise RecordingError(f"{Path(path).name}: {exc}") from None
    return link, settings
