"""`bronchoconsole --self-test`: does this installation work, console, simulator and zenoh together?

Runs the headless touch tour of the controls (`demo --headless --scenario controls`) as a child
process of this same program (the frozen executable, or this Python), so the console, the simulator
it starts as `sim` and the zenoh session between them are all exercised for real. Prints one JSON summary; exit code 0 only if every
check passed; the summary is also written to selftest.json in the log folder. Qt-free itself: the
GUI runs in the child.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import resources
from console import __version__
from console.simproc import self_command

log = logging.getLogger(__name__)

RESOURCES = ("dark.qss", "console.toml", "sim.toml", "icons/app.png", "icons/app.ico")
TOUR_TIMEOUT_S = 180


def _check_resources() -> tuple[bool, str]:
    missing = [name for name in RESOURCES if not (resources.HERE / name).is_file()]
    return not missing, f"missing {missing}" if missing else f"{len(RESOURCES)} found in {resources.HERE}"


def _check_bill_of_materials() -> tuple[bool, str]:
    bundle = getattr(sys, "_MEIPASS", None)
    if bundle is None:
        return True, "not frozen: no bundle"
    bom = Path(bundle) / "bom.json"
    try:
        packages = json.loads(bom.read_text(encoding="utf-8"))["packages"]
    except (OSError, ValueError, KeyError) as exc:
        return False, f"{bom}: {exc}"
    return bool(packages), f"{len(packages)} packages listed in {bom}"


def _check_tour(tmp: Path) -> tuple[bool, str, dict]:
    out, logs = tmp / "tour", tmp / "logs"
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", BRONCHOCONSOLE_LOG_DIR=str(logs))
    cmd = [*self_command(), "demo", "--headless", "--scenario", "controls", "--out", str(out)]
    flags = subprocess.CREATE_NO_WINDOW if sys.platform == "win32" else 0
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              timeout=TOUR_TIMEOUT_S, creationflags=flags)
    except subprocess.TimeoutExpired:
        return False, f"headless tour did not finish in {TOUR_TIMEOUT_S} s", {}
    seconds = round(time.monotonic() - t0, 2)
    try:
        report = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        tail = (proc.stderr or "")[-1500:]
        return False, f"no tour report (exit {proc.returncode}: {exc}); stderr tail: {tail}", {}
    failed = [f"{s['name']} ({s['detail']})" for s in report["steps"] if not s["passed"]]
    ok = proc.returncode == 0 and report["passed"] and not failed
    # The simulator child logs to its own file: it must have been ready, then stopped with its parent.
    sim_log, marks = logs / "sim.log", ("' ready", "parent console is gone", "' stopped")
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not all(m in _read(sim_log) for m in marks):
        time.sleep(0.1)
    sim_ok = all(m in _read(sim_log) for m in marks)
    detail = (f"{len(report['steps']) - len(failed)}/{len(report['steps'])} tour steps passed in {seconds} s "
              f"against the simulator at {report['endpoint']} over zenoh"
              + (f"; failed: {'; '.join(failed)}" if failed else "")
              + ("" if sim_ok else f"; simulator log {sim_log} lacks one of {marks}"))
    return ok and sim_ok, detail, {"tour_seconds": seconds, "round_trip_ms_median": report["round_trip_ms_median"]}


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""


def run(log_file: Path | None) -> int:
    t0 = time.monotonic()
    checks: dict[str, dict] = {}
    figures: dict = {}

    def record(name: str, ok: bool, detail: str) -> None:
        checks[name] = {"passed": ok, "detail": detail}
        log.log(logging.INFO if ok else logging.ERROR, "self-test %s: %s: %s", name, "PASS" if ok else "FAIL", detail)

    record("resources", *_check_resources())
    record("bill_of_materials", *_check_bill_of_materials())
    with tempfile.TemporaryDirectory(prefix="bronchoconsole-selftest-") as tmp:
        ok, detail, figures = _check_tour(Path(tmp))
        record("console_simulator_zenoh", ok, detail)
    for h in logging.getLogger().handlers:
        h.flush()
    record("log_file", log_file is not None and log_file.stat().st_size > 0, f"{log_file}")
    passed = all(c["passed"] for c in checks.values())
    summary = {"self_test": "passed" if passed else "FAILED", "version": __version__,
               "frozen": bool(getattr(sys, "frozen", False)), "executable": sys.executable,
               "seconds": round(time.monotonic() - t0, 2), **figures, "checks": checks}
    text = json.dumps(summary, indent=2)
    print(text)  # nowhere in a windowed Windows executable: hence the copy beside the log
    if log_file is not None:
        (log_file.parent / "selftest.json").write_text(text, encoding="utf-8")
    return 0 if passed else 1
