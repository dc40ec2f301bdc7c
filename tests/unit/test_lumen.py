"""The scope in the airway lumen (backend_sim.lumen) on the default phantom."""

import math

import numpy as np
import pytest

from backend_sim.config import SimConfig
from backend_sim.lumen import LumenState, ScopeInLumen
from console.nav.airway import Airway
from console.nav.planning import plan

ENTRY = 100.0  # axial at the top of the trachea (the model's default)


@pytest.fixture(scope="module")
def airway():
    return Airway.load()


def scope(airway, **kw) -> ScopeInLumen:
    return ScopeInLumen.from_config(airway, SimConfig.load().rod, **kw)


def drive(sc, axial_from, axial_to, rotation, bend, step=2.0, forceps=0.0) -> LumenState:
    for axial in np.arange(axial_from, axial_to + 1e-9, step if axial_to >= axial_from else -step):
        state = sc.update(axial, rotation, bend, forceps)
        assert_finite(state)
    return state


def assert_finite(state: LumenState):
    for name, value in vars(state).items():
        if isinstance(value, (float, np.ndarray)) and name != "axial_limit_mm":
            assert np.all(np.isfinite(value)), f"{name} is not finite: {value}"


def drive_to(sc, airway, goal, axial_max=500.0, forceps=0.0) -> LumenState:
    """Advance 1 mm at a time, aiming the free tip at the next branch of the path to `goal`."""
    path = airway.path(0, goal)
    rotation = bend = 0.0
    for axial in np.arange(ENTRY, axial_max, 1.0):
        state = sc.update(axial, rotation, bend, forceps)
        assert_finite(state)
        ids = sc.track.ids
        assert ids == path[:len(ids)], f"left the path at {state.route}"
        if len(ids) < len(path):
            rotation, bend = sc.aim(path[len(ids)])
        if state.blocked:
            return state
    return state


def aim_the_tip(sc, axial, heading, tries: int = 8) -> tuple[float, float]:
    """(rotation, bend) that bring the tip's heading onto `heading`, closing the loop on the heading the
    tip shows as the guidance does: the wall takes part of any bend."""
    want = np.asarray(heading, dtype=float)
    for _ in range(tries):
        rotation, bend = sc.aim_along(want)
        want = want + heading - sc.update(axial, rotation, bend).tip_direction
        want /= np.linalg.norm(want)
    return sc.aim_along(want)


def test_straight_advance_down_the_trachea_stays_on_the_centerline(airway):
    sc = scope(airway)
    for axial in (ENTRY - 30.0, ENTRY + 20.0, ENTRY + 60.0, ENTRY + 110.0):
        state = sc.update(axial, 0.0, 0.0)
        assert state.route == ("trachea",) and not state.blocked
        assert state.tip_position == pytest.approx([0.0, 0.0, axial - ENTRY], abs=1e-6)
        assert state.tip_direction == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
        assert np.abs(state.section[:, :2]).max() < 1e-6
        assert state.force == 0.0 and state.level == "ok"


def test_rotation_zero_bends_anterior_and_minus_90_to_the_patients_right(airway):
    sc = scope(airway)
    assert sc.update(ENTRY + 80.0, 0.0, 10.0).tip_position[1] > 3.0  # +y anterior
    right = sc.update(ENTRY + 80.0, -90.0, 10.0).tip_position
    assert right[0] < -3.0 and abs(right[1]) < 1e-6  # −x: the patient's right


@pytest.mark.parametrize("rotation, main", [(-90.0, "RMB"), (90.0, "LMB")])
def test_the_bend_chooses_the_main_bronchus_and_retracting_lets_the_other_bend_choose_again(airway, rotation, main):
    other = {"RMB": "LMB", "LMB": "RMB"}[main]
    sc = scope(airway)
    carina = ENTRY + airway.branch("trachea").length
    state = drive(sc, ENTRY + 100.0, carina + 15.0, rotation, 20.0)
    assert state.route[:2] == ("trachea", main) and state.branch == main
    state = drive(sc, carina + 15.0, carina - 5.0, rotation, 20.0)
    assert state.route == ("trachea",)
    state = drive(sc, carina - 5.0, carina + 15.0, -rotation, 20.0)
    assert state.route[:2] == ("trachea", other) and state.branch == other


def test_a_gentle_bend_toward_the_upper_lobe_takes_the_scope_in_below_the_force_limit(airway):
    rmb_end = ENTRY + airway.branch("trachea").length + airway.branch("RMB").length
    sc = scope(airway)
    state = drive(sc, ENTRY, rmb_end - 10.0, 0.0, 0.0, step=5.0)  # straight: the trachea's straightest child
    assert state.route == ("trachea", "RMB")
    rotation, full = sc.aim("RUL")
    to_bi = sc.aim("BI")[0]
    assert full > 90.0  # pointing the tip along the RUL's way in would take 94°; its direction is enough
    forces = [sc.update(ax, rotation, 4.0).force for ax in np.arange(rmb_end - 10.0, rmb_end + 5.0, 0.5)]
    assert sc.track.ids[-1] == airway.branch("RUL").id and max(forces) < 0.05
    # the same bend rotated toward the BI, or a bend under the straight-tip threshold, goes on into the BI
    for rot, bend in ((to_bi, 4.0), (rotation, 1.5)):
        sc.update(rmb_end - 10.0, rot, 0.0)
        assert drive(sc, rmb_end - 10.0, rmb_end + 5.0, rot, bend, step=0.5).route[-1] == "BI"
    # a bend big enough to point the free tip nearer the RUL's way in than the BI's presses the RMB's wall
    # past the limit
    assert sc.update(rmb_end - 10.0, rotation, 45.0).force > sc.force_limit


def test_where_the_wall_holds_the_tip_the_held_tip_picks_the_airway(airway):
    # the 6.3 mm lingular bronchus leaves 0.5 mm around the scope: a 2.5° bend toward LB4 is held under
    # the 2° at which a tip counts as straight, and the scope goes on into the straightest child, LB5;
    # 3° tilts the held tip enough and takes it into LB4, both far under the force limit
    path = airway.path(0, airway.branch("lingular bronchus").id)
    end = ENTRY + sum(airway.branches[i].length for i in path)
    routes = {}
    for bend in (2.5, 3.0):
        sc = scope(airway)
        state = drive_to(sc, airway, path[-1], axial_max=end - 12.0)
        assert state.route[-1] == "lingular bronchus"
        rotation, _ = sc.aim("LB4")
        forces = [sc.update(ax, rotation, bend).force for ax in np.arange(end - 12.0, end + 3.0, 0.5)]
        state = sc.update(end + 3.0, rotation, bend)
        routes[bend] = state.route[-1]
        assert 0.0 < max(forces) < 0.2
        assert state.branch == state.route[-1]  # the tip is in it
    assert routes == {2.5: "LB5", 3.0: "LB4"}


def test_on_the_way_to_the_nodule_the_scope_stops_at_the_first_airway_narrower_than_itself(airway):
    sc = scope(airway)
    state = drive_to(sc, airway, airway.nodule.branch)
    path = [airway.branches[i] for i in airway.path(0, airway.nodule.branch)]
    first_narrow = next(b for b in path if b.diameter < 5.2)
    assert state.blocked
    assert first_narrow.name in state.reason and "narrower than the 5.2 mm scope" in state.reason
    assert 3 <= first_narrow.generation <= 4 and 3 <= state.generation <= 4
    assert state.route[-1] == airway.branches[first_narrow.parent].name
    # the stop holds: pushing further does not move the tip
    limit = state.axial_limit_mm
    assert state.inserted_mm == pytest.approx(limit - ENTRY)
    deeper = sc.update(limit + 30.0, *sc.aim(first_narrow.id))
    assert deeper.blocked and deeper.inserted_mm == pytest.approx(state.inserted_mm)
    assert np.linalg.norm(deeper.tip_position - airway.branches[first_narrow.parent].points[-1]) < 5.0


def test_wall_force_in_a_narrow_airway_rises_with_the_bend_and_reaches_the_limit(airway):
    sc = scope(airway)
    state = drive_to(sc, airway, airway.nodule.branch)  # stopped in RB2, a 5.6 mm airway
    axial = state.axial_limit_mm - 1.0
    forces, levels = [], []
    # the tip rests on the wall, gently, until the section's far side meets the opposite wall (~8°, 0.09 N);
    # from there the two hold the section straight and the force climbs ~0.3 N a degree
    for bend in np.arange(0.0, 12.0, 0.1):
        s = sc.update(axial, 0.0, bend)
        assert_finite(s)
        forces.append(s.force)
        levels.append(s.level)
        if s.force > 0:
            # at the tip the wall pushes the section back toward the axis: against the free bend's side
            assert s.contacts[-1].at > sc.section_params.length - 5.0
            assert np.dot(s.contacts[-1].force, s.tip_up) < 0
            assert s.deflection > 0
    assert forces[0] == 0.0 and levels[0] == "ok"
    assert all(b > a for a, b in zip(forces, forces[1:]) if a > 0) and forces[10] > 0, forces
    assert levels == ["ok" if f < 0.15 else "warning" if f < 0.2 else "limit" for f in forces]
    assert "warning" in levels and levels[-1] == "limit" and forces[-1] > 0.2


def test_the_forceps_go_beyond_the_scope_and_touch_the_nodule(airway):
    sc = scope(airway)
    state = drive_to(sc, airway, airway.nodule.branch)
    axial = state.axial_limit_mm
    # the console's plan says which heading takes the forceps down the path: the simulator's forceps,
    # modelled on their own, go where it said once the tip's heading (as the wall leaves it) is that one
    rotation, bend = aim_the_tip(sc, axial, plan(airway).forceps_heading)
    inside = sc.update(axial, rotation, bend, forceps_mm=sc.channel_length - 10.0)
    assert inside.forceps_protrusion_mm == 0.0 and not inside.touches_nodule
    assert inside.forceps_tip == pytest.approx(inside.tip_position)
    touched = None
    for forceps in np.arange(sc.channel_length, sc.channel_length + 80.0, 2.0):
        s = sc.update(axial, rotation, bend, forceps_mm=forceps)
        assert_finite(s)
        if s.touches_nodule:
            touched = s
            break
    assert touched is not None, "the forceps never reached the nodule"
    assert touched.forceps_protrusion_mm > 20.0  # beyond the scope's reach, through narrower airways
    assert airway.branch(touched.forceps_branch).generation > state.generation
    assert np.linalg.norm(touched.forceps_tip - airway.nodule.center) <= airway.nodule.radius
    assert np.linalg.norm(touched.forceps_path[0] - touched.tip_position) < 1e-9


def test_forceps_wider_than_the_airways_stop_with_a_reason(airway):
    sc = scope(airway, forceps_diameter=4.0)
    state = drive_to(sc, airway, airway.nodule.branch)
    s = sc.update(state.axial_limit_mm, 0.0, 0.0, forceps_mm=sc.channel_length + 100.0)
    assert s.forceps_stopped.endswith("is narrower than the 4.0 mm forceps")
    assert not s.touches_nodule and s.forceps_protrusion_mm < 100.0


def test_a_hard_bend_in_the_trachea_is_held_by_the_wall(airway):
    sc = scope(airway)
    clearance = airway.branch("trachea").radii.max() - 2.6
    for bend in (-60.0, 60.0):
        s = sc.update(ENTRY + 90.0, 30.0, bend)
        assert_finite(s)
        assert s.level == "limit" and s.contacts[-1].at > sc.section_params.length - 5.0  # the tip on the wall
        assert math.hypot(*s.tip_position[:2]) <= clearance + sc.wall_tol + 1e-9


@pytest.mark.parametrize("bend", [-130.0, 160.0])
def test_the_extreme_bends_report_the_limit_and_stay_finite(airway, bend):
    sc = scope(airway)
    s = sc.update(ENTRY + 90.0, 30.0, bend)
    assert_finite(s)
    assert s.level == "limit" and s.force > 0.2
