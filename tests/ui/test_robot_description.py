"""Another robot (resources/robots/thin-scope.toml: a 3.0 mm scope bending ±90°, 1.0 mm forceps, a 110°
camera, gentler force limits) through the real simulator and the real window: the console draws,
plans, guides and limits with what the robot says of itself, and with nothing of its own."""

import pytest

import resources
from tests.helpers import SimProcess, make_model
from tests.ui.conftest import shown_window
from tests.ui.test_window import ready, wait
from ui.tour import pump


@pytest.fixture
def thin_window(robot_id, qapp):
    sim = SimProcess(robot_id, robot=resources.path("robots/thin-scope.toml"))
    sim.start()
    try:
        with shown_window(make_model(sim)) as win:
            yield win
    finally:
        sim.stop()


def test_the_console_draws_plans_and_limits_with_the_robots_own_figures(thin_window):
    win = thin_window
    m = win.model
    notices = []
    m.notice.connect(lambda text, level: notices.append(text))
    wait(lambda: m.connected and m.robot is not None, 30000)
    robot = m.robot
    assert (robot.scope_diameter, robot.forceps_diameter, robot.bending_length) == (3.0, 1.0, 35.0)
    assert (robot.lens.fov_deg, robot.force_warning, robot.force_limit) == (110.0, 0.1, 0.15)
    assert robot.omitted == () and robot.instruments == {"camera", "em", "tip"}
    # planning: the thin scope goes two airways deeper than the 5.2 mm one (which stops in RB2)
    plan = m.navigation.plan
    assert (plan.scope_diameter, plan.forceps_diameter) == (3.0, 1.0)
    assert plan.stop_name == "RB2a.2" and "narrower than the 3.0 mm scope" in plan.scope_stop_reason
    pump(200)
    stop = win.nav_panel.map.views["coronal"].stop
    assert stop.getData()[1][0] == pytest.approx(plan.aim_point[2]), "the map's stop is where the plan stops to aim"
    # guiding: the aim weighs this robot's speeds and keeps within its ±90° bend
    steering = m.navigation.guide.steering
    assert (steering.rotate_deg_s, steering.bend_deg_s, steering.bend_min, steering.bend_max) == (60, 30, -90, 90)
    assert m.navigation.guide.lens.fov_deg == 110.0
    # drawing: the force bar's thresholds and the bend's stroke are this robot's
    pump(200)
    assert (win.tip_row.bar._warning, win.tip_row.bar._limit) == (0.1, 0.15)
    assert win.axis_rows["bend"].bar._range == (-90.0, 90.0)
    # limiting: hold bend up; the slave stops the axis at its +90° end and the console shows MAX
    touch = ready(win)
    touch.press(win.jog_buttons[("bend", 1)])
    try:
        wait(lambda: m.axes["bend"].at_max, 15000)
    finally:
        touch.release(win.jog_buttons[("bend", 1)])
    pump(200)
    assert m.axes["bend"].measured == pytest.approx(90.0, abs=0.1)
    assert win.axis_rows["bend"].flag.text() == "MAX ▶"
    assert m.state == "READY" and not any("omits" in n for n in notices), notices
