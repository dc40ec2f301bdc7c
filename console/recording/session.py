"""The session's recording, as the console model runs it: one MCAP file at a time, started and stopped
by the operator (or --record), and the same channels live (--foxglove); every message in and out and
every operator event is handed to it where it passes, a queue append that never blocks. Stopping
returns at once: the recorder's writer finishes the file in the background ("saving"), and a new file
waits until it is complete."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import msgspec

from console import logs
from console.recording.recorder import OperatorEvent, Recorder
from console.wire import protocol as p

log = logging.getLogger(__name__)


class SessionRecording:
    def __init__(self, metadata: Callable[[], dict]):
        self._metadata = metadata  # the "session" metadata record, asked for when a recording starts
        self.recorder: Recorder | None = None  # the recording in progress, or the last one
        self.live = None  # a FoxgloveLive (--foxglove): the same channels, served as they pass
        self._state_seen = ""

    @property
    def recording(self) -> bool:
        return self.recorder is not None and self.recorder.state == "recording"

    @property
    def saving(self) -> bool:
        """The last recording was stopped and its writer is still finishing the file."""
        return self.recorder is not None and self.recorder.state == "saving"

    def start(self, path: str | Path | None, info: p.RobotInfo | None, **options) -> Recorder:
        """Record to `path` (default: a new file named by date and time in the per-user recordings
        folder); `options` go to the Recorder. A recording already running goes on; while the last one
        is still saving a new one is refused (RuntimeError)."""
        if self.recording:
            return self.recorder
        if self.saving:
            raise RuntimeError(self.busy_reason)
        path = Path(path) if path else logs.new_recording_path()
        self.recorder = Recorder(path, self._metadata(), **options)
        self._state_seen = ""
        if info is not None:
            self.robot_info(info)
        log.info("recording to %s", path)
        self.event("recording", "start", {"path": str(path)})
        return self.recorder

    @property
    def busy_reason(self) -> str:
        return f"saving {self.recorder.path.name}, wait until it is complete" if self.saving else ""

    def stop(self, wait_s: float = 0.0) -> None:
        """Stop recording. Returns at once; `wait_s` > 0 waits up to that long for the complete file:
        only off the GUI thread, which must not wait for the remaining queue and a long file's index
        (its heartbeats would stop)."""
        rec = self.recorder
        if rec is not None and rec.state == "recording":
            self.event("recording", "stop")
            rec.stop()
            log.info("recording %s stopped: %d messages so far, %d dropped; saving", rec.path, rec.written,
                     rec.dropped)
        if rec is not None and wait_s > 0:
            rec.wait(wait_s)

    def robot_info(self, info: p.RobotInfo) -> None:
        if self.live is not None:
            self.live.record("/info", info)
        if self.recording:
            self.recorder.add_metadata("robot", msgspec.to_builtins(info))
            self.recorder.record("/info", info)

    def record(self, topic: str, msg, size: int = 256) -> None:
        rec = self.recorder
        if rec is not None:
            rec.record(topic, msg, size)
        if self.live is not None:
            self.live.record(topic, msg)

    def event(self, kind: str, name: str, args: dict | None = None, text: str = "") -> None:
        self.record("/console/event", OperatorEvent(kind, name, args or {}, text))

    def state_change(self) -> tuple[bool, tuple[str, str] | None]:
        """(changed since the last call, a notice for the operator or None): an error, or the file complete."""
        rec = self.recorder
        if rec is None or rec.state == self._state_seen:
            return False, None
        self._state_seen = rec.state
        if rec.state == "error":
            return True, (f"Recording: {rec.message}", "error")
        if rec.state == "stopped":  # the file is complete: say where, and what it holds
            return True, (f"Recording saved: {rec.path} ({rec.written} messages)", "info")
        return True, None
