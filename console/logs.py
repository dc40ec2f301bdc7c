"""Logging to stderr and to a per-user log folder; the per-user folders for recordings and settings."""

from __future__ import annotations

import logging
import logging.handlers
import os
import sys
import time
from pathlib import Path

APP = "BronchoConsole"


def user_log_dir() -> Path:
    """Per-user log folder: BRONCHOCONSOLE_LOG_DIR, else the platform's usual place."""
    override = os.environ.get("BRONCHOCONSOLE_LOG_DIR")
    if override:
        return Path(override)
    if sys.platform == "win32":
        return Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local")) / APP / "Logs"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Logs" / APP
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / APP.lower() / "log"


def user_recordings_dir() -> Path:
    """Per-user recordings folder: BRONCHOCONSOLE_DATA_DIR/recordings, else the platform's usual place."""
    override = os.environ.get("BRONCHOCONSOLE_DATA_DIR")
    if override:
        return Path(override) / "recordings"
    if sys.platform == "win32":
        return Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local")) / APP / "Recordings"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Application Support" / APP / "Recordings"
    data = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data) / APP.lower() / "recordings"


def user_config_dir() -> Path:
    """Per-user settings folder (pairing certificates and keys live here): BRONCHOCONSOLE_CONFIG_DIR,
    else the platform's usual place."""
    override = os.environ.get("BRONCHOCONSOLE_CONFIG_DIR")
    if override:
        return Path(override)
    if sys.platform == "win32":
        return Path(os.environ.get("APPDATA", Path.home() / "AppData" / "Roaming")) / APP
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Application Support" / APP
    config = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(config) / APP.lower()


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
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    if sys.stderr is not None:  # None in a windowed Windows executable: the log file only
        stderr = logging.StreamHandler(sys.stderr)
        stderr.setFormatter(fmt)
        root.addHandler(stderr)
    logfile = user_log_dir() / f"{role}.log"
    try:
        logfile.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.handlers.RotatingFileHandler(logfile, maxBytes=5_000_000, backupCount=3)
    except OSError as exc:
        logging.getLogger(__name__).warning("no log file (%s): logging to stderr only", exc)
        return None
    handler.setFormatter(fmt)
    root.addHandler(handler)
    return logfile
