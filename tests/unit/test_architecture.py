"""The house rules (docs/architecture.md), checked on the source: who may import whom."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def imports(path: Path, top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else ast.walk(tree)
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            if node.module in ("console", "ui", "backend_sim"):  # `from console import protocol`
                found |= {f"{node.module}.{a.name}" for a in node.names}
            else:
                found.add(node.module)
    return found


def test_console_is_qt_free_and_knows_neither_ui_nor_simulator():
    for path in (ROOT / "console").glob("*.py"):
        # cli.py is the composition root: it may import the GUI and the simulator inside the
        # subcommand that runs them, never at module level.
        mods = imports(path, top_level_only=path.name == "cli.py")
        bad = {m for m in mods if m.split(".")[0] in ("PySide6", "pyqtgraph", "ui", "backend_sim")}
        assert not bad, f"{path.name} imports {bad}"


def test_simulator_uses_only_the_wire_contract_from_the_console():
    # plus the pure math both sides need (kinematics), and console.airway: the phantom's data model,
    # pure numpy, read by the simulator (collisions, camera, EM) and the console (navigation map) alike;
    # console.lens: the camera's projection, shared by the renderer and the console's overlays;
    # console.planning: where the forceps go from the tip's heading, shared by the lumen model and guidance;
    # console.report: the result format (tables, figure specs, summary) of the studies and the trials;
    # console.priority: raising the slave's process priority, as the console's heartbeat keeper does.
    allowed = {"console.protocol", "console.zenoh_config", "console.priority", "console.kinematics", "console.airway", "console.lens",
               "console.planning", "console.report"}
    for path in (ROOT / "backend_sim").rglob("*.py"):
        mods = imports(path, top_level_only=False)
        bad = {m for m in mods if m.split(".")[0] in ("console", "ui", "PySide6") and m not in allowed}
        assert not bad, f"{path.name} imports {bad}"


def test_views_do_not_reach_into_the_simulator():
    for path in (ROOT / "ui").glob("*.py"):
        mods = imports(path, top_level_only=False)
        assert not {m for m in mods if m.startswith("backend_sim")}, path.name
