"""Logging to stderr and to a per-user log folder; the per-user folders for recordings and settings."""

from __future__ import annotations

import logging
import logging.handlers
import os
import sys
import time
from pathlib import Path

import platformdirs

APP = "BronchoConsole"
FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def _name() -> str:
    """The folders' name: BronchoConsole where folders are capitalised, bronchoconsole on Linux."""
    return APP if sys.platform in ("win32", "darwin") else APP.lower()


def user_log_dir() -> Path:
    """Per-user log folder: BRONCHOCONSOLE_LOG_DIR, else the platform's (%LOCALAPPDATA%\\BronchoConsole\\Logs,
    ~/Library/Logs/BronchoConsole, $XDG_STATE_HOME/bronchoconsole/log)."""
    override = os.environ.get("BRONCHOCONSOLE_LOG_DIR")
    return Path(override) if override else Path(platformdirs.user_log_dir(_name(), appauthor=False))


def user_recordings_dir() -> Path:
    """Per-user recordings folder: BRONCHOCONSOLE_DATA_DIR/recordings, else in the platform's data folder
    (%LOCALAPPDATA%\\BronchoConsole\\Recordings, ~/Library/Application Support/BronchoConsole/Recordings,
    $XDG_DATA_HOME/bronchoconsole/recordings)."""
    override = os.environ.get("BRONCHOCONSOLE_DATA_DIR")
    if override:
        return Path(override) / "recordings"
    folder = "recordings" if _name().islower() else "Recordings"
    return Path(platformdirs.user_data_dir(_name(), appauthor=False)) / folder


def user_config_dir() -> Path:
    """Per-user settings folder (pairing certificates and keys live here): BRONCHOCONSOLE_CONFIG_DIR, else
    the platform's (%APPDATA%\\BronchoConsole, ~/Library/Application Support/BronchoConsole,
    $XDG_CONFIG_HOME/bronchoconsole)."""
    override = os.environ.get("BRONCHOCONSOLE_CONFIG_DIR")
    if override:
        return Path(override)
    return Path(platformdirs.user_config_dir(_name(), appauthor=False, roaming=True))


def new_recording_path(now: float | None = None) -> Path:
    """<recordings dir>/YYYYMMDD-HHMMSS.mcap (local time), with -2, -3... if that name is taken."""
    folder = user_recordings_dir()
    stem = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    path, n = folder / f"{stem}.mcap", 1
    while path.exists():
        n += 1
        path = folder / f"{stem}-{n}.mcap"
    return path


def setup(role: str, level: str = "INFO") -> Path | None:
    """Log to stderr and to <log dir>/<role>.log (rotated). Returns the file, or None if unwritable."""
    root = logging.getLogger()
    root.setLevel(level)
    for h in list(root.handlers):
        root.removeHandler(h)
    _to_stderr(root)
    logfile = user_log_dir() / f"{role}.log"
    try:
        logfile.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.handlers.RotatingFileHandler(logfile, maxBytes=5_000_000, backupCount=3)
    except OSError as exc:
        logging.getLogger(__name__).warning("no log file (%s): logging to stderr only", exc)
        return None
    handler.setFormatter(logging.Formatter(FORMAT))
    root.addHandler(handler)
    return logfile


def stderr_only(level: int | str) -> None:
    """A worker process's logging (a study's pool): to stderr at `level`; its parent keeps the log file."""
    root = logging.getLogger()
    root.setLevel(level)
    _to_stderr(root)


def _to_stderr(root: logging.Logger) -> None:
    if sys.stderr is not None:  # None in a windowed Windows executable: the log file only
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(FORMAT))
        root.addHandler(handler)
