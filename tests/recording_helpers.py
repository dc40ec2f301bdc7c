"""Disks that fail or lag, for recording tests. A wrapper, not a read-only folder: CI runs as root,
where chmod does not stop writes."""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path


class FailingFile:
    """A binary file that raises OSError(`err`) once `limit` bytes were written."""

    def __init__(self, path: Path, limit: int, err: int = errno.ENOSPC, delay_s: float = 0.0):
        self._f = open(path, "xb")
        self._limit = limit
        self._err = err
        self._delay_s = delay_s

    def write(self, data) -> int:
        if self._delay_s:
            time.sleep(self._delay_s)
        if self._f.tell() + len(data) > self._limit:
            raise OSError(self._err, os.strerror(self._err))
        return self._f.write(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def full_disk(limit: int = 20_000, err: int = errno.ENOSPC):
    return lambda path: FailingFile(path, limit, err)


def slow_disk(delay_s: float):
    return lambda path: FailingFile(path, 1 << 40, delay_s=delay_s)
