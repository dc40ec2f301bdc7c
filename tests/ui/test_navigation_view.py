"""The navigation map column and controls in the real window, on the real simulator's EM tracker."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PySide6 import QtCore

from tests.helpers import FAST_DRIVES
from ui.tour import Touch, pump, wait_until


def test_unregistered_map_draws_no_tip_and_says_so(window):
    m, panel = window.model, window.nav_panel
    assert wait_until(lambda: m.connected and m.em.tip_ok, 15), "EM samples arrive"
    pump(300)
    assert panel.registration_badge.text() == "NOT REGISTERED"
    assert "NOT REGISTERED" in panel.map.message.textItem.toPlainText()
    assert all(len(v.tip.data) == 0 for v in panel.map.views.values()), "no tip in a wrong place"
    repaints, samples = len(panel.map.paint_ms), m.em.received
    pump(500)
    assert m.em.received - samples >= 10 and len(panel.map.paint_ms) - repaints <= 1, \
        "EM samples that draw nothing repaint nothing"
    assert panel.tracker_label.text().startswith("EM ") and "Hz" in panel.tracker_label.text()
    controls = window.navigation_controls
    assert controls.record_button.isEnabled() and "Main carina" in controls.record_button.text()
    assert not controls.refine_button.isEnabled()
    assert all(b.width() > 40 for b in (controls.record_button, controls.refine_button, controls.reset_button))
    # the path to the nodule is drawn from the start
    path = panel.map.views["coronal"].path
    x, z = path.getData()
    assert len(x) > 50 and abs(z[-1] - m.navigation.plan.aim_point[2]) < 2.0


def test_a_tap_on_the_map_picks_the_target_and_the_plan_follows(window):
    m, panel = window.model, window.nav_panel
    assert wait_until(lambda: m.connected, 15)
    view = panel.map.views["coronal"]
    want = m.airway.branch("LB10").points[-1]
    scene = view.plot.getViewBox().mapViewToScene(QtCore.QPointF(view.sign * want[0], want[2]))
    Touch(window).tap_at(panel.map.viewport(), panel.map.mapFromScene(scene))
    assert wait_until(lambda: m.navigation.plan.names[-1].startswith("LB10"), 3), m.navigation.plan.names
    plan = m.navigation.plan
    assert plan.names[:2] == ("trachea", "LMB") and np.linalg.norm(plan.target - want) < 3.0
    pump(200)
    x, z = view.forceps_path.getData() if view.forceps_path.getData()[0] is not None else view.path.getData()
    assert abs(x[-1] - want[0]) < 5.0 and abs(z[-1] - want[2]) < 5.0, "the highlighted path ends at the new target"
    tx, tz = view.target.getData()
    assert abs(tx[0] - want[0]) < 3.0 and abs(tz[0] - want[2]) < 3.0


@pytest.mark.timeout(420)  # ~65 s, but 180 s when this shared machine ran 2.5x slower
def test_headless_navigate_registers_follows_the_guidance_and_takes_a_biopsy(tmp_path):
    """The issue's scenario end to end: the real window, the real simulator, by simulated touch."""
    sim_config = tmp_path / "fast.toml"
    sim_config.write_text(FAST_DRIVES)
    out = tmp_path / "navigate"
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen")
    try:  # ended before the test's own timeout, so that a hung run says where it was
        run = subprocess.run([sys.executable, "-m", "console.cli", "--log-level", "WARNING", "demo", "--headless",
                              "--scenario", "navigate", "--sim-config", str(sim_config), "--out", str(out)],
                             env=env, capture_output=True, text=True, timeout=400)
    except subprocess.TimeoutExpired as hung:
        said = [x.decode(errors="replace") if isinstance(x, bytes) else x or "" for x in (hung.stdout, hung.stderr)]
        raise AssertionError(f"the scenario ran past 400 s: {said[0][-2000:]}{said[1][-3000:]}") from None
    assert run.returncode == 0, run.stdout + run.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    steps = {s["name"]: s for s in report["steps"]}
    assert report["passed"] and all(s["passed"] for s in report["steps"])
    reg = report["registration"]
    assert reg["state"] == "refined" and len(reg["recorded"]) == 4 and reg["fre_mm"] < 1.5
    assert report["plan"]["path"][-1] == "RB2a.2.2.1" and report["plan"]["scope_stops_in"] == "RB2"
    assert "touches_nodule=True" in steps["biopsy"]["detail"]
    # the wall's force on the scope, from the slave's rod model, over the whole run: below the limit
    forces = report["force_over_time"]
    assert len(forces) > 100 and {"RMB", "RUL", "RB2"} <= {f["branch"] for f in forces}
    assert report["force_max_n"] == max(f["force_n"] for f in forces) < 0.2 and steps["force_below_limit"]["passed"]
    d = report["distance_to_target"]
    assert d[0]["tip_to_target_mm"] > 60 and d[-1]["forceps_to_target_mm"] <= 0.0, "from the trachea into the nodule"
    assert {"RMB", "RUL", "RB2"} <= {row["branch"] for row in d}, "along the planned airways"
    for name in ("to_scope_stop", "deliver_forceps", "biopsy"):
        assert (out / steps[name]["screenshot"]).stat().st_size > 10_000
        assert (out / steps[name]["screenshot"].replace(".png", "_camera.png")).is_file()
