"""Shared fixtures. Qt runs offscreen; caches and logs go to temporary folders."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # before any QApplication exists
_tmp = tempfile.mkdtemp(prefix="bronchoconsole-tests-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))
os.environ.setdefault("BRONCHOCONSOLE_LOG_DIR", os.path.join(_tmp, "logs"))
os.environ.setdefault("BRONCHOCONSOLE_DATA_DIR", os.path.join(_tmp, "data"))

import itertools  # noqa: E402

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

from tests.helpers import SimProcess  # noqa: E402

# CI runs the same examples every time (a failure there reproduces); local runs explore anew.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

_robot_ids = itertools.count()


@pytest.fixture
def robot_id(request) -> str:
    return f"t{os.getpid()}x{next(_robot_ids)}"


@pytest.fixture
def sim(robot_id):
    """A simulator process on a free loopback port, for one test."""
    proc = SimProcess(robot_id)
    proc.start()
    yield proc
    proc.stop()
