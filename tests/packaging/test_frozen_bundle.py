"""The frozen app, built here with the project's spec and run as a user would run it.

Builds the one-folder bundle once (packaging/build.py into a temporary folder, ~30-50 s), then runs
its executables: the self-test (headless tour against the bundled simulator over zenoh), `sim` and
`connect` as separate frozen processes, and imports of every module of ours inside the bundle.
"""

from __future__ import annotations

import ast
import json
import os
import pkgutil
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest

from console import commands as c
from console.simproc import free_port
import console
from tests.helpers import FoxgloveClient, make_model, ready_model, run_for, wait_for

ROOT = Path(__file__).resolve().parents[2]
EXE = ".exe" if sys.platform == "win32" else ""
pytestmark = [pytest.mark.packaging, pytest.mark.timeout(420)]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("bundle")
    build = subprocess.run([sys.executable, str(ROOT / "packaging" / "build.py"), "--starts", "0", "--archive",
                            "--distpath", str(tmp / "dist"), "--workpath", str(tmp / "work")],
                           capture_output=True, text=True, timeout=400)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-5000:]
    figures = json.loads(build.stdout[build.stdout.index("{"):])
    print("bundle figures:", figures)
    (tmp / "figures.json").write_text(json.dumps(figures))
    return tmp / "dist" / "BronchoConsole"


def run(exe: Path, *args: str, timeout: float = 200, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", **(env_extra or {}))
    return subprocess.run([str(exe), *args], env=env, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def test_frozen_self_test_runs_console_simulator_and_zenoh(bundle, tmp_path):
    # The windowed executable, as a user double-clicking it would start it (plus the flag). It has
    # no stdout on Windows, so the summary is read from the log folder.
    exe = bundle / f"BronchoConsole{EXE}"
    done = run(exe, "--self-test", env_extra={"BRONCHOCONSOLE_LOG_DIR": str(tmp_path)})
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    summary = json.loads((tmp_path / "selftest.json").read_text(encoding="utf-8"))
    assert (tmp_path / "selftest.log").stat().st_size > 0
    assert summary["self_test"] == "passed" and summary["frozen"] is True
    assert Path(summary["executable"]).resolve() == exe.resolve()
    assert all(c["passed"] for c in summary["checks"].values()), summary["checks"]
    assert re.search(r"\b(\d+)/\1 tour steps passed", summary["checks"]["console_simulator_zenoh"]["detail"])


def test_frozen_sim_serves_and_frozen_connect_takes_control(bundle, tmp_path):
    # `sim` and `connect` as separate frozen processes; this test's own console model (real zenoh)
    # watches the frozen console take control, then drives the frozen simulator itself.
    cli = bundle / f"bronchoconsole-cli{EXE}"
    sim = SimpleNamespace(endpoint=f"tcp/127.0.0.1:{free_port()}", robot_id=f"frozen{os.getpid()}")
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    sim_err = open(tmp_path / "sim.stderr", "w+")  # a file, not a pipe nobody reads while it runs
    server = subprocess.Popen([str(cli), "--log-level", "WARNING", "sim", "--listen", sim.endpoint,
                               "--robot-id", sim.robot_id], stdin=subprocess.DEVNULL, stderr=sim_err)
    igtl_port, fox_port = free_port(), free_port()
    gui = subprocess.Popen([str(cli), "connect", sim.endpoint, "--robot-id", sim.robot_id, "--igtl", str(igtl_port),
                            "--foxglove", str(fox_port)], env=env,
                           stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    watcher = model = fox = None
    try:
        watcher = make_model(sim, take_control_on_connect=False)
        wait_for(watcher, lambda: watcher.holder.startswith("console-"), 30, "the frozen console in control")
        assert watcher.holder != watcher.master_id
        # Its OpenIGTLink (fastcrc inside) and Foxglove (foxglove-sdk's native library) servers answer.
        import pyigtl

        igtl = pyigtl.OpenIGTLinkClient(port=igtl_port)
        plan = igtl.wait_for_message("Plan", timeout=20)
        igtl.stop()
        assert plan is not None and plan.names[-1] == "forceps end"
        fox = FoxgloveClient(fox_port, ("/state/joints",))
        wait_for(watcher, lambda: fox.ready, 30, "a Foxglove viewer subscribed")
        wait_for(watcher, lambda: len(fox.messages["/state/joints"]) > 10, 10, "joints on Foxglove")
        gui.terminate()
        gui.wait(10)
        wait_for(watcher, lambda: watcher.holder == "", 5, "control released when the frozen console died")
        model = ready_model(sim)
        start = model.axes["axial"].measured
        model.submit(c.JogPress("axial", 1))
        run_for(model, 0.5)
        model.submit(c.JogRelease("axial", 1))
        wait_for(model, lambda: abs(model.axes["axial"].velocity) < 1e-9, 3, "stopped")
        assert model.axes["axial"].measured - start > 1.0
        # The tip shape comes from the simulator's rod process (multiprocessing spawn of the frozen exe).
        wait_for(model, lambda: model.tip is not None and model.tip.solve_ms > 0, 10, "a tip state")
        assert server.poll() is None
    finally:
        if fox is not None:
            fox.close()
        for m in (watcher, model):
            if m is not None:
                m.close()
        if gui.poll() is None:
            gui.kill()
            gui.wait()
        server.terminate()  # SIGTERM on Linux: the simulator stops itself and closes its session
        try:
            server.wait(15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        sim_err.seek(0)
        err = sim_err.read()
        sim_err.close()
    if sys.platform != "win32":
        assert server.returncode == 0, f"simulator exit {server.returncode} after SIGTERM: {err[-3000:]}"


def test_every_module_of_ours_imports_inside_the_bundle(bundle):
    # Subcommands import lazily and studies by name: all of console/ ui/ backend_sim/ must be inside.
    modules = [m.name for pkg in ("console", "ui", "backend_sim", "resources")
               for m in pkgutil.walk_packages([str(ROOT / pkg)], prefix=f"{pkg}.")]
    assert "console.cli" in modules and "backend_sim.studies" in modules
    code = "import importlib, sys\nfor m in sys.argv[1:]: importlib.import_module(m)\nprint(len(sys.argv) - 1)"
    done = run(bundle / f"bronchoconsole-cli{EXE}", "-c", code, *modules, timeout=60)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == [str(len(modules))]
    # the compiled rod iteration, time step and camera renderer went in with the simulator wherever the install
    # built them
    from backend_sim import camera, rod, rod_dynamics

    code = ("from backend_sim import camera, rod, rod_dynamics; "
            "print(rod.KERNEL, rod_dynamics.KERNELS[0], camera.RENDERERS[0])")
    kernels = run(bundle / f"bronchoconsole-cli{EXE}", "-c", code, timeout=60)
    assert kernels.stdout.split() == [rod.KERNEL, rod_dynamics.KERNELS[0], camera.RENDERERS[0]], kernels.stderr[-3000:]
    version = run(bundle / f"bronchoconsole-cli{EXE}", "--version", timeout=60)
    assert version.stdout.split() == ["bronchoconsole", console.__version__]


def test_frozen_experiment_writes_tables_plots_and_summary(bundle, tmp_path):
    # A study imported by name, plots rendered by pyqtgraph offscreen, all inside the bundle.
    out = tmp_path / "force-map"
    done = run(bundle / f"bronchoconsole-cli{EXE}", "experiment", "force-map", "--quick", "--out", str(out))
    assert done.returncode == 0, done.stderr[-3000:]
    files = [Path(f) for f in json.loads(done.stdout)["files"]]
    assert {f.suffix for f in files} >= {".csv", ".md", ".png"}
    assert all(f.is_file() and f.stat().st_size > 0 and f.parent == out for f in files)


def test_bundle_holds_resources_bill_of_materials_and_version(bundle):
    internal = bundle / "_internal"
    # Every data file of the resources package, whatever its folder, byte for byte.
    for src in (ROOT / "resources").rglob("*"):
        if src.is_file() and src.suffix not in (".py", ".pyc") and "__pycache__" not in src.parts:
            copy = internal / src.relative_to(ROOT)
            assert copy.is_file(), f"{copy} missing"
            assert copy.read_bytes() == src.read_bytes()
    # The bill of materials names the versions that were really bundled, and every file's origin.
    import importlib.metadata as md

    bom = json.loads((internal / "bom.json").read_text())
    listed = {p["name"].lower().replace("_", "-"): p["version"] for p in bom["packages"]}
    for dist in ("pyside6-essentials", "shiboken6", "eclipse-zenoh", "numpy", "msgspec", "pyqtgraph"):
        assert listed[dist] == md.version(dist), dist
    assert listed["bronchoconsole"] == console.__version__
    assert bom["files_of_unknown_origin"] == []
    # The Windows version resource the spec wrote carries the package version.
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    text = (bundle.parents[1] / "work" / "bronchoconsole" / "version_info.txt").read_text(encoding="utf-8")
    strings = {n.args[0].value: n.args[1].value for n in ast.walk(ast.parse(text))
               if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "StringStruct"}
    assert strings["ProductVersion"] == strings["FileVersion"] == console.__version__ == pyproject
    # Unused parts were left out: no Qt translations, no Qt network module (nor its TLS plugins).
    assert not list(internal.rglob("translations/*.qm"))
    assert not list(internal.rglob("QtNetwork*")) and not list(internal.rglob("plugins/tls"))


# The download's target (packaging/build.py), and a ceiling for the folder a little above what it is
# today (434 MB on Linux, 2026-12-23): a dependency that grows or a package collected by mistake shows here.
DOWNLOAD_MB, FOLDER_MB = 250.0, 450.0


def test_the_download_and_the_folder_stay_within_their_sizes(bundle):
    figures = json.loads((bundle.parents[1] / "figures.json").read_text())
    assert figures["download_mb"] == round(Path(figures["download"]).stat().st_size / 2**20, 1)
    assert figures["download_mb"] <= DOWNLOAD_MB, figures
    assert figures["bundle_mb"] <= FOLDER_MB, figures["largest_mb"]


@pytest.mark.skipif(not sys.platform.startswith("linux") or not shutil.which("readelf"), reason="ELF bundles only")
def test_bundled_binaries_carry_no_symbol_tables_but_the_patched_ones(bundle):
    # The spec strips what has symbols, except the libraries auditwheel grafted into `*.libs` folders.
    internal = bundle / "_internal"
    elves = [f for f in internal.rglob("*.so*") if f.is_file() and not f.is_symlink() and ".libs" not in f.parent.name]
    listing = subprocess.run(["readelf", "-S", "-W", *map(str, elves)], capture_output=True, text=True).stdout
    with_symbols = [block.split("\n")[0] for block in listing.split("File: ")[1:] if " .symtab " in block]
    assert len(elves) > 100 and not with_symbols, with_symbols[:10]


@pytest.mark.skipif(not sys.platform.startswith("linux") or not shutil.which("ldd"), reason="ELF bundles only")
def test_no_library_a_bundled_binary_needs_was_pruned(bundle):
    # The spec drops system libraries only the dropped GTK theme needed; every library that a kept
    # binary links and PyInstaller would bundle must resolve inside the bundle.
    from PyInstaller.depend.dylib import include_library

    internal = (bundle / "_internal").resolve()
    env = dict(os.environ, LD_LIBRARY_PATH=str(internal))
    outside = set()
    for f in internal.rglob("*.so*"):
        if f.is_symlink() or not f.is_file():
            continue
        listing = subprocess.run(["ldd", str(f)], env=env, capture_output=True, text=True).stdout
        for line in listing.splitlines():
            name, arrow, rest = line.strip().partition(" => ")
            path = rest.split(" (")[0].strip()
            if arrow and path.startswith("/") and not Path(path).resolve().is_relative_to(internal) \
                    and include_library(name):
                outside.add(f"{f.relative_to(internal)} -> {name}")
    assert not outside, sorted(outside)[:20]
    dangling = [str(f.relative_to(internal)) for f in internal.rglob("*") if f.is_symlink() and not f.exists()]
    assert not dangling, dangling  # a link left behind by a library the spec dropped
