"""Shared fixtures. Qt runs offscreen; caches and logs go to temporary folders."""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # before any QApplication exists
_tmp = tempfile.mkdtemp(prefix="bronchoconsole-tests-")
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_tmp, "cache"))
os.environ.setdefault("BRONCHOCONSOLE_LOG_DIR", os.path.join(_tmp, "logs"))
os.environ.setdefault("BRONCHOCONSOLE_DATA_DIR", os.path.join(_tmp, "data"))

import gc  # noqa: E402
import itertools  # noqa: E402
import logging  # noqa: E402

import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

from tests.helpers import SimProcess  # noqa: E402

# CI runs the same examples every time (a failure there reproduces); local runs explore anew.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

_robot_ids = itertools.count()


def pytest_collection_modifyitems(items):
    """Which tests share a worker (`--dist loadgroup`): each module's together (its fixtures build once),
    and every test that paints a console on one worker: one window at a time, as on a tablet. That is
    tests/ui, and tests/packaging, whose frozen self-test runs the headless tour. Two consoles painting
    at once, each beside its simulator at raised priority on two cores, is a load no tablet carries:
    once in CI the frozen tour beside the Plots page's first paint held that GUI thread past its stall limit."""
    for item in items:
        module = item.nodeid.split("::")[0]
        paints = module.startswith(("tests/ui/", "tests/packaging/"))
        item.add_marker(pytest.mark.xdist_group("window" if paints else module))


@pytest.fixture(autouse=True, scope="module")
def _frozen_heap():
    """This process stands in for the console's GUI thread (its polls keep the heartbeat going). As the
    console freezes its heap once its window is built, each test module starts with what exists frozen
    out of the collector's reach: a full collection of pytest's, hypothesis' and earlier tests' objects
    (unfrozen) held this process up past the heartbeat's stall limit on a busy machine."""
    gc.collect()
    gc.freeze()
    yield


@pytest.fixture(autouse=True, scope="module")
def _normal_priority():
    """A console model raises its process (here: this test worker) above normal, and its threads keep
    that. Each module ends back at normal priority, so the worker's next, CPU-bound tests do not compete
    at a raised priority with the other worker's console and simulator (a second robot stack on the
    same cores, which no real tablet has)."""
    yield
    if hasattr(os, "getpriority") and os.getpriority(os.PRIO_PROCESS, 0) < 0:
        from console.wire.priority import lower_priority

        try:
            lower_priority(-os.getpriority(os.PRIO_PROCESS, 0))  # to nice 0
        except OSError:  # a thread that ended meanwhile
            pass


@pytest.fixture(autouse=True)
def _root_logging():
    """A test that runs the command line in this process gets its logging set-up (a stderr handler on
    pytest's capture of that test): removed afterwards, so later tests' threads do not log into it."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if handler not in handlers:
            root.removeHandler(handler)
            handler.close()
    root.setLevel(level)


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
