# PyInstaller spec for BronchoConsole.  Build with `make bundle` (or packaging/build.py), or by hand:
#     pyinstaller --noconfirm packaging/bronchoconsole.spec              one folder: dist/BronchoConsole/
#     pyinstaller --noconfirm packaging/bronchoconsole.spec -- --onefile one file:  dist/BronchoConsole[.exe]
# One folder holds two executables built from one analysis: BronchoConsole (windowed on Windows, no
# console window) and bronchoconsole-cli (console: sim, bench, experiment output). See packaging/README.md.
import argparse
import fnmatch
import importlib.metadata
import json
import platform
import shutil
import subprocess
import sys
from pathlib import Path

from PyInstaller import __version__ as pyinstaller_version
from PyInstaller.utils.hooks import collect_submodules

opts = argparse.ArgumentParser(prog="bronchoconsole.spec")
opts.add_argument("--onefile", action="store_true", help="one self-extracting executable instead of a folder")
opts = opts.parse_args()

ROOT = Path(SPECPATH).resolve().parent
sys.path.insert(0, str(ROOT))
from console import __version__  # noqa: E402  (Qt-free, nothing runs on import)

WORK = Path(workpath)
WINDOWS = sys.platform == "win32"

# Every file of the resources package but its code, by glob: new data (phantoms, scenarios, icons)
# comes along without touching this spec.
resources = [(str(f), str(f.parent.relative_to(ROOT)))
             for f in sorted((ROOT / "resources").rglob("*"))
             if f.is_file() and f.suffix not in (".py", ".pyc") and "__pycache__" not in f.parts]

# Subcommands import their modules lazily (and studies by name, through importlib): collect every
# module of our own packages so nothing is found missing only when a user first runs it.
hidden = [m for pkg in ("console", "ui", "backend_sim", "resources") for m in collect_submodules(pkg)]

a = Analysis(
    [str(ROOT / "packaging" / "entry.py")],
    pathex=[str(ROOT)],
    datas=resources,
    hiddenimports=hidden,
    # Never used by this app (keep the bundle lean): Qt's network module (and its TLS and
    # network-information plugins), pyqtgraph's 3D view (needs PyOpenGL), Tk, test-only packages,
    # and the bench's optional PyElastica baseline (numba + llvmlite; frozen `bench` reports it skipped)
    # with what it pulls in, which pyqtgraph's optional exporters and filters would otherwise take along
    # where it is installed (matplotlib, scipy: +~100 MB). (QtOpenGL stays: pyqtgraph's curve items import it.)
    excludes=["PySide6.QtNetwork", "pyqtgraph.opengl", "tkinter", "_tkinter", "pytest", "hypothesis",
              "pytestqt", "PyInstaller", "elastica", "numba", "llvmlite", "matplotlib", "scipy"],
    noarchive=False,
)

# Files the hooks collect that this app never uses: Qt translations (the UI is English only), the
# GTK platform theme (Fusion + our stylesheet instead), embedded-Linux input/platform plugins, and
# zstandard's cffi backend (its C backend is the one imported).
DROP = ["*/translations/*", "*/plugins/platformthemes/*gtk3*", "*/plugins/egldeviceintegrations/*",
        "*/lib/libQt6EglF[sS]*", "*/plugins/platforms/*eglfs*", "*/plugins/platforms/*linuxfb*",
        "*/plugins/platforms/*vnc*", "*/plugins/platforms/*vkkhrdisplay*", "*/plugins/generic/*",
        "zstandard/_cffi*"]


def kept(dest: str) -> bool:
    return not any(fnmatch.fnmatchcase(dest.replace("\\", "/"), pattern) for pattern in DROP)


gone = {b[0] for b in a.binaries if not kept(b[0])}
# (a SYMLINK entry's source is the destination it points to: drop it with its target; PyInstaller files
# some of them, such as the top-level links to Qt's libraries, under datas)
a.binaries = [b for b in a.binaries if kept(b[0]) and not (b[2] == "SYMLINK" and b[1] in gone)]
a.datas = [d for d in a.datas if kept(d[0]) and not (d[2] == "SYMLINK" and d[1] in gone)]
if sys.platform.startswith("linux"):
    # System libraries pulled in only by what was dropped (the GTK theme brings cairo, pango, atk...):
    # keep a library from outside Python only if ldd says a kept binary still needs it.
    from PyInstaller.depend.bindepend import get_imports

    def is_system(src: str) -> bool:
        return not src.startswith((sys.prefix, sys.base_prefix, str(ROOT)))

    files = [b for b in a.binaries if b[2] != "SYMLINK"]
    needed = {Path(full).resolve() for _, src, _ in files if not is_system(src) for _, full in get_imports(src) if full}
    gone = {b[0] for b in files if is_system(b[1]) and Path(b[1]).resolve() not in needed}
    a.binaries = [b for b in a.binaries if b[0] not in gone and not (b[2] == "SYMLINK" and b[1] in gone)]


system_files: set[str] = set()


def system_packages(paths: list[str]) -> dict:
    """Libraries from the operating system (Linux): the Debian package and version of each."""
    if not paths or not shutil.which("dpkg-query"):
        return {}
    # dpkg may know a file by its /lib name (Debian before the /usr merge) or by its /usr/lib name.
    alias = {q: p for p in paths for q in (p, p.removeprefix("/usr"))}
    found = subprocess.run(["dpkg-query", "-S", *alias], capture_output=True, text=True).stdout
    files: dict[str, int] = {}
    for line in found.splitlines():
        pkg, _, path = line.partition(": ")
        if path in alias and alias[path] not in system_files:
            system_files.add(alias[path])
            files[pkg] = files.get(pkg, 0) + 1
    if not files:
        return {}
    versions = subprocess.run(["dpkg-query", "-W", "-f", "${binary:Package} ${Version}\\n", *files],
                              capture_output=True, text=True).stdout.split("\n")
    version = dict(v.split(" ", 1) for v in versions if " " in v)
    return {f"deb:{pkg}": {"name": pkg.split(":")[0], "version": version.get(pkg, "?"), "license": "(Debian package)",
                           "files": n, "source": "debian"} for pkg, n in files.items()}


def bill_of_materials() -> dict:
    """Which installed distribution every bundled file came from, with its version and licence."""
    owner = {}
    for dist in importlib.metadata.distributions():
        for f in dist.files or ():
            owner[str(Path(dist.locate_file(f)).resolve())] = dist
    packages, unowned = {}, []
    own = {str(ROOT / p) for p in ("console", "ui", "backend_sim", "resources", "packaging")}
    stdlib = Path(sys.base_prefix).resolve()
    for _, src, kind in [*a.pure, *a.binaries, *a.datas]:
        if not src or kind == "SYMLINK" or src == "-":  # "-": no file (a namespace package, e.g. PyOpenGL's)
            continue
        path = str(Path(src).resolve())
        dist = owner.get(path)
        if dist is not None:
            name, version = dist.metadata["Name"], dist.version
            lic = dist.metadata.get("License-Expression") or (dist.metadata.get("License") or "").split("\n")[0]
        elif any(path.startswith(o) for o in own):
            name, version, lic = "bronchoconsole", __version__, "MIT"
        elif path.startswith((str(stdlib), str(WORK))):
            name, version, lic = "python", platform.python_version(), "PSF-2.0"
        else:
            unowned.append(path)
            continue
        entry = packages.setdefault(name.lower(), {"name": name, "version": version, "license": lic[:80], "files": 0})
        entry["files"] += 1
    packages.update(system_packages(unowned))
    unowned = [u for u in unowned if u not in system_files]
    return {"application": "BronchoConsole", "version": __version__, "pyinstaller": pyinstaller_version,
            "platform": f"{sys.platform}-{platform.machine()}",
            "packages": sorted(packages.values(), key=lambda p: p["name"].lower()),
            "files_of_unknown_origin": sorted(unowned)}


WORK.mkdir(parents=True, exist_ok=True)
(WORK / "bom.json").write_text(json.dumps(bill_of_materials(), indent=2))
a.datas += [("bom.json", str(WORK / "bom.json"), "DATA")]

# Windows version resource, from console.__version__, in the text form PyInstaller reads
# (PyInstaller.utils.win32.versioninfo imports only on Windows; the file is written everywhere so
# it can be checked anywhere, and only a Windows build embeds it, with the icon).
numbers = tuple(int(x) for x in __version__.split(".")[:3]) + (0,)
strings = {
    "CompanyName": "BronchoConsole", "FileDescription": "BronchoConsole - touch console and simulated robot",
    "FileVersion": __version__, "InternalName": "BronchoConsole", "LegalCopyright": "MIT licence",
    "OriginalFilename": "BronchoConsole.exe", "ProductName": "BronchoConsole", "ProductVersion": __version__,
}
(WORK / "version_info.txt").write_text(f"""VSVersionInfo(
  ffi=FixedFileInfo(filevers={numbers!r}, prodvers={numbers!r}, mask=0x3f, flags=0x0, OS=0x40004,
                    fileType=0x1, subtype=0x0, date=(0, 0)),
  kids=[
    StringFileInfo([StringTable('040904B0', [
{chr(10).join(f"      StringStruct({k!r}, {v!r})," for k, v in strings.items())}
    ])]),
    VarFileInfo([VarStruct('Translation', [0x0409, 1200])]),
  ]
)
""", encoding="utf-8")
windows_only = {"icon": str(ROOT / "resources" / "icons" / "app.ico"),
                "version": str(WORK / "version_info.txt")} if WINDOWS else {}


def stripped(toc: list) -> list:
    """Linux: the binaries of `toc` that have symbol tables and debug info (~64 MB of them: libpython,
    foxglove, zstandard, zenoh...) as stripped copies. Not the libraries auditwheel grafted into a wheel's
    `*.libs` folder: strip breaks their patched layout (numpy then fails, "ELF load command
    address/offset not page-aligned"), which is why PyInstaller's own strip=True stays off."""
    elves = [(dest, src) for dest, src, kind in toc if kind in ("BINARY", "EXTENSION") and ".libs/" not in dest]
    if not sys.platform.startswith("linux") or not elves:
        return toc
    if not (shutil.which("strip") and shutil.which("readelf")):
        print("note: binutils' strip or readelf is missing: the bundle keeps its symbol tables (~64 MB)")
        return toc
    listing = subprocess.run(["readelf", "-S", "-W", *(src for _, src in elves)], capture_output=True, text=True).stdout
    with_symbols = {block.split("\n")[0].strip() for block in listing.split("File: ")[1:] if " .symtab " in block}
    copies = {}
    for dest, src in elves:
        if src in with_symbols:
            out = WORK / "stripped" / dest
            if not out.exists() or out.stat().st_mtime < Path(src).stat().st_mtime:
                out.parent.mkdir(parents=True, exist_ok=True)
                subprocess.run(["strip", "--strip-unneeded", "-o", str(out), src], check=True)
            copies[dest] = str(out)
    return [(dest, copies.get(dest, src), kind) for dest, src, kind in toc]


pyz = PYZ(a.pure)
pyz.dependencies = stripped(pyz.dependencies)  # (zlib, _struct: what the bootstrap loads)
a.binaries = stripped(a.binaries)
common = dict(debug=False, bootloader_ignore_signals=False, strip=False, upx=False, **windows_only)

if opts.onefile:
    # One windowed executable; each start (the simulator child too) unpacks itself to a temp folder.
    EXE(pyz, a.scripts, a.binaries, a.datas, [], name="BronchoConsole", console=False, **common)
else:
    gui = EXE(pyz, a.scripts, [], exclude_binaries=True, name="BronchoConsole", console=False, **common)
    cli = EXE(pyz, a.scripts, [], exclude_binaries=True, name="bronchoconsole-cli", console=True, **common)
    COLLECT(gui, cli, a.binaries, a.datas, strip=False, upx=False, name="BronchoConsole")
