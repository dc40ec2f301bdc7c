"""The 3-D navigation map renders with OpenGL on a (virtual) display; offscreen the 2-D views stand in."""

import os
import shutil
import subprocess
import sys

from ui import nav_3d

RENDER = r"""
import sys
import numpy as np
from PySide6 import QtWidgets
app = QtWidgets.QApplication([])
from console.nav.airway import Airway
from console.nav.planning import plan
from ui import nav_3d
assert nav_3d.available(), "OpenGL should be available on this display"
airway = Airway.load()
view = nav_3d.NavMap3D(airway)
view.resize(500, 500)
view.show()
route = plan(airway)
view.set_plan(route.route_points, None, route.scope_stop_point)
view.set_target(route.target, 3.0)
view.set_tip(route.route_points[150], np.array([0.0, 0.0, 1.0]), route.route_points[:150])
for _ in range(20):
    app.processEvents()
image = view.view.grabFramebuffer().convertToFormat(view.view.grabFramebuffer().Format.Format_RGB888)
a = np.frombuffer(image.constBits(), np.uint8).reshape(image.height(), image.bytesPerLine())[:, : 3 * image.width()]
a = a.reshape(image.height(), image.width(), 3).astype(int)
background = np.array([0x16, 0x1B, 0x22])
drawn = np.abs(a - background).sum(axis=2) > 40
green = (a[..., 1] > 150) & (a[..., 0] < 120) & (a[..., 2] < 140)  # the planned path
print(int(drawn.sum()), int(green.sum()))
"""


def test_3d_map_renders_the_tree_and_the_path_on_an_x_display(tmp_path):
    assert shutil.which("xvfb-run"), "xvfb-run is installed by .ci/run (Debian's xvfb)"
    env = dict(os.environ, QT_QPA_PLATFORM="xcb", XDG_RUNTIME_DIR=str(tmp_path))
    run = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24", sys.executable, "-c", RENDER],
                         env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    drawn, green = map(int, run.stdout.split()[-2:])
    assert drawn > 5000, "the airway tree is drawn"
    assert green > 100, "the planned path is drawn in its colour"


def test_offscreen_has_no_3d_and_the_button_says_why(window):
    assert not nav_3d.available()
    button = window.nav_panel.view_3d_button
    assert not button.isEnabled() and "OpenGL" in button.toolTip()
    assert window.nav_panel.map_3d is None
