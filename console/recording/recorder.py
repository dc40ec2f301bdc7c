"""Session recording to MCAP, off the GUI thread, never in the way of control.

`Recorder.record()` is called wherever messages pass (link threads, the ticker, the GUI thread):
it only appends to a queue bounded by bytes and never blocks; when the queue is full the message
is dropped and counted. One writer thread encodes each message as JSON (its schema: JSON Schema
generated from the msgspec Struct, the one definition in console/wire/protocol.py), writes MCAP chunks
of ~128 KiB and flushes at least every 250 ms, so a killed console loses at most the last flush
interval; `recover()` turns such a file into a valid indexed one. `stop()` returns at once: the
writer finishes the file (what is still queued, the last chunk, the index and the summary) in the
background, so no caller (the GUI thread above all) waits for a long file's index; `wait()` is for
whoever must have the complete file (the console's exit). A write error (disk full, read-only, no
permission) stops the recording with a message for the operator; the robot is unaffected.

Channels open in Foxglove: JSON messages with JSON Schema; the camera as `foxglove.CompressedImage`.
"""

from __future__ import annotations

import errno
import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

import msgspec
import msgspec.inspect
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from console.recording import scene_schemas as scene
from console.recording.scene_schemas import Time
from console.wire import protocol as p

log = logging.getLogger(__name__)

CHUNK_SIZE = 128 * 1024  # bytes before a chunk is closed (docs/architecture.md §6: 64–256 KiB)
FLUSH_S = 0.25  # the open chunk is written out at least this often
QUEUE_BYTES = 16 * 1024 * 1024  # backlog the writer may fall behind by before messages drop (~10 s with camera)


class CompressedImage(msgspec.Struct):
    """Foxglove's `foxglove.CompressedImage` (bytes travel as base64 in JSON)."""

    timestamp: Time
    frame_id: str
    data: bytes
    format: str


class OperatorEvent(msgspec.Struct):
    """What the operator did or was told: a command (button, key, registration, e-stop), a notice
    (refusal, error), the link coming and going, recording started."""

    kind: str  # "command", "notice", "link", "recording"
    name: str  # the command's class, the notice's level, "up"/"down"...
    args: dict[str, Any] = {}
    text: str = ""


# Every channel of a recording: its topic and the Struct its messages are. A state topic is its wire
# key under tbr/<robot_id>; a command topic is /cmd/<name> (this console's own commands: the master id
# in their key is the recording's master id). New sensors slot into console.wire.protocol's tables.
CHANNELS: dict[str, type] = {
    **{f"/cmd/{name}": kind for name, kind in p.COMMANDS.items()},
    "/cmd/action/reply": p.ActionReply,
    **{f"/state/{name}": kind for name, kind in p.STATE.items()},  # status: controller state, faults, refusals
    "/state/camera": CompressedImage,  # from p.CameraFrame
    "/info": p.RobotInfo,
    "/console/event": OperatorEvent,
    "/tf": scene.FrameTransforms,  # Foxglove's 3D panel: the EM sensors and the registration (console/scene.py)
    "/scene": scene.SceneUpdate,  # and the airway, the plan, the target
}
SCHEMA_NAMES = {CompressedImage: "foxglove.CompressedImage", **scene.SCHEMA_NAMES}
CAMERA_FRAME_ID = "bronchoscope"


def topic_of(key: str, robot_id: str) -> str:
    """The recording topic of a wire key: the key under the robot's prefix."""
    return key.removeprefix(f"tbr/{robot_id}")


def json_schema(kind: type) -> dict:
    """JSON Schema of a Struct with its references inlined (our messages are not recursive). A number
    may be null: JSON has no NaN, and msgspec writes a non-finite float (an EM sensor's NaN pose) as null."""
    (root,), defs = msgspec.json.schema_components([kind], ref_template="#/$defs/{name}")

    def inline(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return inline(defs[node["$ref"].rsplit("/", 1)[1]])
            if node.get("type") == "number":
                return {**node, "type": ["number", "null"]}
            return {k: inline(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    schema = inline(root)
    schema["title"] = SCHEMA_NAMES.get(kind, f"bronchoconsole.{kind.__name__}")
    return schema


def compressed_image(frame: p.CameraFrame) -> CompressedImage:
    return CompressedImage(Time.of(frame.stamp), CAMERA_FRAME_ID, frame.jpeg, "jpeg")


def camera_frame(image: CompressedImage, seq: int) -> p.CameraFrame:
    """The wire's CameraFrame back from a recorded image (replay). The recording keeps no frame number:
    `seq` is the frame's place in the recording; the size is read from the JPEG itself."""
    width, height = jpeg_size(image.data)
    return p.CameraFrame(v=p.PROTOCOL_VERSION, seq=seq, stamp=image.timestamp.sec + image.timestamp.nsec * 1e-9,
                         width=width, height=height, jpeg=image.data)


def from_json(data: bytes, decoder: msgspec.json.Decoder) -> Any:
    """A recorded message back as its Struct (`decoder`: a json.Decoder of its channel's Struct).
    JSON has no NaN: the recorder wrote non-finite floats as null, so a null where the Struct wants a
    float reads back as NaN (a null where None is allowed stays None)."""
    try:
        return decoder.decode(data)
    except msgspec.ValidationError:
        kind = decoder.type
        return msgspec.convert(_null_to_nan(msgspec.json.decode(data), msgspec.inspect.type_info(kind)), kind)


def _null_to_nan(value: Any, info: msgspec.inspect.Type) -> Any:
    mi = msgspec.inspect
    if value is None:
        floats = info.types if isinstance(info, mi.UnionType) else (info,)
        if any(isinstance(t, mi.FloatType) for t in floats) and not any(isinstance(t, mi.NoneType) for t in floats):
            return float("nan")
        return None
    if isinstance(info, mi.UnionType):  # e.g. Refusal | None: the member that fits the value's kind
        for member in info.types:
            if isinstance(member, (mi.StructType, mi.DictType)) and isinstance(value, dict) or \
                    isinstance(member, (mi.ListType, mi.TupleType, mi.VarTupleType)) and isinstance(value, list):
                return _null_to_nan(value, member)
        return value
    if isinstance(info, mi.StructType) and isinstance(value, dict):
        for f in info.fields:
            if f.encode_name in value:
                value[f.encode_name] = _null_to_nan(value[f.encode_name], f.type)
    elif isinstance(info, (mi.ListType, mi.VarTupleType)) and isinstance(value, list):
        return [_null_to_nan(v, info.item_type) for v in value]
    elif isinstance(info, mi.TupleType) and isinstance(value, list):
        return [_null_to_nan(v, t) for v, t in zip(value, info.item_types)]
    elif isinstance(info, mi.DictType) and isinstance(value, dict):
        return {k: _null_to_nan(v, info.value_type) for k, v in value.items()}
    return value


def to_wire(msg: Any, seq: int) -> msgspec.Struct:
    """A recorded message as it travelled on the wire: the camera's image is the one channel whose
    recorded form differs (`seq`: the message's place in its channel)."""
    return camera_frame(msg, seq) if isinstance(msg, CompressedImage) else msg


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's start-of-frame marker; (0, 0) if there is none."""
    i = 2
    while i + 9 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn: precision, height, width
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + length
    return 0, 0


_WHY = {
    errno.ENOSPC: "disk full",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only disk",
    errno.EACCES: "no permission to write",
    errno.EPERM: "no permission to write",
}


def _explain(exc: OSError) -> str:
    why = _WHY.get(exc.errno) or exc.strerror or str(exc)
    return f"{why} — recording stopped, robot unaffected"


def _open_file(path: Path) -> BinaryIO:
    path.parent.mkdir(parents=True, exist_ok=True)
    return open(path, "xb")  # never overwrite a recording


@dataclass
class _Item:
    topic: str  # "" for a metadata record
    log_time: int
    msg: Any
    cost: int


class Recorder:
    """One recording: `record()` from any thread, `stop()` once (or `close()`: stop and wait). States:
    "recording"; "saving" after `stop()` while the writer finishes the file; "stopped" once the file is
    complete and closed; "error" (then `message` says why), from either of the first two."""

    def __init__(self, path: str | Path, metadata: dict[str, Any] | None = None, *,
                 queue_bytes: int = QUEUE_BYTES, chunk_size: int = CHUNK_SIZE, flush_s: float = FLUSH_S,
                 opener: Callable[[Path], BinaryIO] = _open_file, clock: Callable[[], int] = time.time_ns):
        self.path = Path(path)
        self.state = "recording"
        self.message = ""
        self.written = 0  # messages in the file (flushed or about to be)
        self.dropped = 0  # messages the queue had no room for
        self.errors = 0  # messages that could not be encoded
        self.bytes_written = 0  # bytes flushed to the file
        self.started = time.monotonic()
        self._stopped_at: float | None = None
        self._queue_limit = queue_bytes
        self._chunk_size = chunk_size
        self._flush_s = flush_s
        self._opener = opener
        self._clock = clock
        self._queue: deque[_Item] = deque()
        self._queued_bytes = 0
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._closing = False
        if metadata:
            self.add_metadata("session", metadata)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # -- any thread ------------------------------------------------------------------------------
    def record(self, topic: str, msg: msgspec.Struct, size: int = 256) -> bool:
        """Queue one message (`size`: roughly its bytes, to bound the queue). Never blocks."""
        if topic not in CHANNELS:
            raise ValueError(f"no recording channel {topic!r}")
        return self._put(_Item(topic, self._clock(), msg, size))

    def add_metadata(self, name: str, data: dict[str, Any]) -> bool:
        """A metadata record (values that are not text are written as JSON)."""
        text = {k: v if isinstance(v, str) else json.dumps(v, default=_jsonable) for k, v in data.items()}
        return self._put(_Item("", self._clock(), (name, text), 256))

    def _put(self, item: _Item) -> bool:
        with self._lock:
            if self.state != "recording" or self._closing:
                return False
            if self._queued_bytes + item.cost > self._queue_limit:
                self.dropped += 1
                return False
            self._queue.append(item)
            self._queued_bytes += item.cost
            self._wake.notify()
            return True

    @property
    def elapsed_s(self) -> float:
        end = self._stopped_at if self._stopped_at is not None else time.monotonic()
        return end - self.started

    @property
    def done(self) -> bool:
        """The writer has finished: the file is complete ("stopped") or the recording failed ("error")."""
        return self.state in ("stopped", "error")

    def stop(self) -> None:
        """Take no more messages; the writer thread writes what is queued, the index and the summary
        (state "saving" meanwhile, then "stopped"). Returns at once: it never waits for the writer."""
        with self._lock:
            if self.state == "recording" and not self._closing:
                self.state = "saving"
                self._stopped_at = time.monotonic()
            self._closing = True
            self._wake.notify()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait up to `timeout` s for the writer to finish; True if it has (see `state`). Not on a GUI
        thread: a long recording's remaining queue and index take a while."""
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def close(self, timeout: float = 5.0) -> None:
        """`stop()`, then wait up to `timeout` s for the file to be complete."""
        self.stop()
        self.wait(timeout)

    # -- writer thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        stream = None
        state, message = "stopped", ""
        try:
            stream = self._opener(self.path)
            self._write_file(stream)
        except OSError as exc:
            log.error("recording %s: %s", self.path, exc)
            state, message = "error", _explain(exc)
        except Exception as exc:  # a bug here must stop the recording, never the console
            log.exception("recording %s failed", self.path)
            state, message = "error", f"recording failed ({exc}) — recording stopped, robot unaffected"
        finally:
            if stream is not None:
                try:
                    stream.close()
                except OSError as exc:  # a buffered file's last write can fail here
                    if state == "stopped":
                        log.error("recording %s: %s", self.path, exc)
                        state, message = "error", _explain(exc)
            # "stopped" only once the file is closed: whoever sees it may open the file at once
            self._finish(state, message)
        if state == "stopped":
            log.info("recording saved: %s, %d messages (%d dropped), %.1f MB", self.path, self.written,
                     self.dropped, self.bytes_written / 1e6)

    def _write_file(self, stream: BinaryIO) -> None:
        channels: dict[str, int] = {}
        writer = Writer(stream, chunk_size=self._chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"bronchoconsole {_version()}")
        last_flush = time.monotonic()
        while True:
            with self._lock:
                while not self._queue and not self._closing:
                    left = self._flush_s - (time.monotonic() - last_flush)
                    if left <= 0:
                        break
                    self._wake.wait(left)
                batch = list(self._queue)
                self._queue.clear()
                self._queued_bytes = 0
                closing = self._closing
            for item in batch:
                self._write(writer, channels, item)
            if closing:
                writer.finish()
                stream.flush()
                break
            if time.monotonic() - last_flush >= self._flush_s:
                writer.flush()  # closes the open chunk: a kill now loses nothing before here
                last_flush = time.monotonic()
                self.bytes_written = stream.tell()
        self.bytes_written = stream.tell()

    def _write(self, writer: Writer, channels: dict[str, int], item: _Item) -> None:
        if not item.topic:
            name, data = item.msg
            writer.add_metadata(name, data)
            return
        msg = compressed_image(item.msg) if isinstance(item.msg, p.CameraFrame) else item.msg
        try:
            data = msgspec.json.encode(msg)
        except (TypeError, ValueError) as exc:
            self.errors += 1
            log.warning("not recorded on %s: %s", item.topic, exc)
            return
        channel = channels.get(item.topic)
        if channel is None:
            schema_doc = json_schema(CHANNELS[item.topic])
            schema = writer.register_schema(schema_doc["title"], "jsonschema", json.dumps(schema_doc).encode())
            channel = channels[item.topic] = writer.register_channel(item.topic, "json", schema)
        writer.add_message(channel, log_time=item.log_time, data=data,
                           publish_time=_publish_time(msg, item.log_time))
        self.written += 1

    def _finish(self, state: str, message: str) -> None:
        with self._lock:
            self.state, self.message = state, message
            if self._stopped_at is None:
                self._stopped_at = time.monotonic()
            self._queue.clear()
            self._queued_bytes = 0


def _publish_time(msg: Any, log_time: int) -> int:
    """The message's own time when it has one (the slave's stamp, the command's send time)."""
    if isinstance(msg, CompressedImage):
        return msg.timestamp.sec * 1_000_000_000 + msg.timestamp.nsec
    stamp = getattr(msg, "stamp", None)
    if stamp is None and hasattr(msg, "header"):
        stamp = msg.header.sent
    return int(stamp * 1e9) if isinstance(stamp, float) else log_time


def from_metadata(kind: type, record: dict[str, str]) -> Any:
    """A Struct back from a metadata record written by `add_metadata` (text stays text, the rest is JSON)."""
    fields = {f.encode_name: f.type for f in msgspec.structs.fields(kind)}
    values = {k: v if fields.get(k) is str else json.loads(v) for k, v in record.items()}
    return msgspec.convert(values, kind)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, msgspec.Struct):
        return msgspec.to_builtins(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON")


def _version() -> str:
    from console import __version__

    return __version__


# -- reading ---------------------------------------------------------------------------------------
@dataclass
class Contents:
    """What a streaming pass over a recording found. `truncated`: its end was missing or torn."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    truncated: bool = False
    error: str = ""


def stream(path: str | Path, contents: Contents | None = None) -> Iterator[Message]:
    """Every message of a recording in file order, tolerant of a torn end: a file whose writer was
    killed yields every message up to its last complete chunk. Schemas, channels, metadata and
    whether the end was torn are filled into `contents`."""
    contents = contents if contents is not None else Contents()
    finished = False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    contents.schemas[record.id] = record
                elif isinstance(record, Channel):
                    contents.channels[record.id] = record
                elif isinstance(record, Metadata):
                    contents.metadata.append(record)
                elif isinstance(record, Message):
                    yield record
                elif type(record).__name__ == "Footer":
                    finished = True
        except Exception as exc:  # a torn record or chunk: whatever the reader makes of it, the end
            contents.error = f"{type(exc).__name__}: {exc}" if str(exc) else f"torn {type(exc).__name__}"
    contents.truncated = not finished


def recover(src: str | Path, dst: str | Path) -> tuple[int, Contents]:
    """Rewrite a recording, killed or whole, as a complete indexed MCAP; return messages saved."""
    contents = Contents()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    count = 0
    with open(dst, "xb") as out:
        writer = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"bronchoconsole {_version()} recover")
        written_metadata = 0
        for msg in stream(src, contents):
            for m in contents.metadata[written_metadata:]:
                writer.add_metadata(m.name, m.metadata)
            written_metadata = len(contents.metadata)
            if msg.channel_id not in channel_ids:
                ch = contents.channels[msg.channel_id]
                if ch.schema_id not in schema_ids:
                    s = contents.schemas[ch.schema_id]
                    schema_ids[ch.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                channel_ids[msg.channel_id] = writer.register_channel(
                    ch.topic, ch.message_encoding, schema_ids[ch.schema_id], ch.metadata)
            writer.add_message(channel_ids[msg.channel_id], log_time=msg.log_time, data=msg.data,
                               publish_time=msg.publish_time, sequence=msg.sequence)
            count += 1
        for m in contents.metadata[written_metadata:]:
            writer.add_metadata(m.name, m.metadata)
        writer.finish()
    return count, contents


def _flatten(value: Any, prefix: str, row: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), row)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _flatten(v, f"{prefix}.{i}" if prefix else str(i), row)
    else:
        row[prefix] = value


def export_csv(src: str | Path, topic: str, dst: str | Path) -> int:
    """Write one channel as CSV: log time in seconds, then every field flattened ("axes.0.measured");
    return the rows written. Columns are those of the first message (later new fields are left out)."""
    import csv

    contents = Contents()
    rows = 0
    with open(dst, "w", newline="", encoding="utf-8") as out:
        table = None
        for msg in stream(src, contents):
            if contents.channels[msg.channel_id].topic != topic:
                continue
            row: dict[str, Any] = {"log_time_s": msg.log_time / 1e9}
            _flatten(json.loads(msg.data), "", row)
            if table is None:
                table = csv.DictWriter(out, fieldnames=list(row), extrasaction="ignore")
                table.writeheader()
            table.writerow(row)
            rows += 1
    if rows == 0:
        topics = sorted({c.topic for c in contents.channels.values()})
        raise ValueError(f"no messages on {topic!r} in {src} (channels: {', '.join(topics)})")
    return rows
