"""Path planning on the committed phantom (console.nav.planning), against the simulator's lumen model."""

import math

import numpy as np
import pytest

from console.nav.airway import Airway
from console.nav.planning import PROJECTIONS, STRAIGHT_TIP_DEG, entered_child, forceps_branches, plan, snap, way_in_across
from tests.unit.test_lumen import ENTRY, drive_to, scope

NODULE_ROUTE = ("trachea", "RMB", "RUL", "RB2", "RB2a", "RB2a.2", "RB2a.2.2", "RB2a.2.2.1")


@pytest.fixture(scope="module")
def airway():
    return Airway.load()


@pytest.fixture(scope="module")
def nodule_plan(airway):
    return plan(airway)


def test_the_plan_to_the_nodule_goes_down_the_right_bronchi(airway, nodule_plan):
    p = nodule_plan
    assert p.names == NODULE_ROUTE
    assert p.branch == airway.nodule.branch and p.path[0] == 0
    assert np.array_equal(p.target, airway.nodule.center) and p.target_radius == airway.nodule.radius
    assert p.stop_name == "RB2" and p.scope_stop_reason == "RB2a (4.4 mm) is narrower than the 5.2 mm scope"
    assert p.scope_stop_s == pytest.approx(sum(airway.branch(n).length for n in NODULE_ROUTE[:4]))
    assert p.reaches_target and p.forceps_stop_reason == "" and p.gap_mm == 0.0
    # the forceps go ~37 mm on from the stop, four generations deeper, into the nodule
    assert 30.0 < p.forceps_mm < 45.0
    assert np.linalg.norm(p.point_at(p.reach_s) - p.target) == pytest.approx(p.target_radius, abs=1e-6)
    assert np.linalg.norm(p.point_at(p.reach_s - 1.0) - p.target) > p.target_radius


def test_the_route_polyline_runs_from_the_trachea_to_the_airway_point_nearest_the_target(airway, nodule_plan):
    p = nodule_plan
    assert np.allclose(p.route_points[0], [0, 0, 0]) and np.allclose(p.route_points[-1], p.entry_point)
    assert np.all(np.diff(p.route_s) >= 0) and p.route_s[-1] == pytest.approx(p.entry_s)
    steps = np.linalg.norm(np.diff(p.route_points, axis=0), axis=1)
    assert np.allclose(np.cumsum(steps), p.route_s[1:] - p.route_s[0], atol=1e-6)  # arc = distance travelled
    assert airway.inside(p.route_points).all()
    assert [airway.branches[b].name for b in dict.fromkeys(p.route_branch)] == list(NODULE_ROUTE)


def test_the_scope_stops_where_the_lumen_model_stops_it(airway, nodule_plan):
    # The simulator's scope, aimed at each next branch of the same path, is stopped at the plan's stop.
    state = drive_to(scope(airway), airway, airway.nodule.branch)
    assert state.blocked and state.route == nodule_plan.names[:nodule_plan.stop_index + 1]
    assert state.reason == nodule_plan.scope_stop_reason
    assert state.axial_limit_mm - ENTRY == pytest.approx(nodule_plan.scope_stop_s, abs=1e-6)
    assert state.inserted_mm == pytest.approx(nodule_plan.scope_stop_s, abs=1e-6)


def test_the_plans_forceps_heading_sends_the_simulators_forceps_into_the_nodule(airway, nodule_plan):
    p = nodule_plan
    ids, why = forceps_branches(airway, p.path[:p.stop_index + 1], p.forceps_heading, p.forceps_diameter)
    assert [airway.branches[i].name for i in ids] == list(NODULE_ROUTE) and why == "RB2a.2.2.1 ends"
    straight, _ = forceps_branches(airway, p.path[:p.stop_index + 1], airway.branch("RB2").direction, 1.8)
    assert straight != ids  # straight out of RB2 they would miss: the heading matters
    # the lumen model follows the same rule: its forceps, with that heading as the tip's, reach the nodule
    sc = scope(airway)
    drive_to(sc, airway, p.branch)
    end, path, branch, stopped = sc._forceps(45.0, p.scope_stop_point, p.forceps_heading, p.scope_stop_s)
    assert branch == "RB2a.2.2.1" and np.linalg.norm(end - p.target) < p.target_radius


def tilted(axis, tilt_deg, azimuth_deg):
    """Unit directions tilted by tilt_deg from `axis` toward azimuths azimuth_deg (arrays broadcast)."""
    axis = np.asarray(axis, dtype=float)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t, a = np.radians(np.asarray(tilt_deg, dtype=float))[..., None], np.radians(np.asarray(azimuth_deg, dtype=float))[..., None]
    return np.cos(t) * axis + np.sin(t) * (np.cos(a) * e1 + np.sin(a) * e2)


def forceps_down_the_path(airway, p, heading) -> bool:
    ids, _ = forceps_branches(airway, p.path[:p.stop_index + 1], heading, p.forceps_diameter)
    return ids[:len(p.path)] == list(p.path)


def least_aim_tilt(airway, p) -> float:
    """The least tilt (degrees, 0.1° steps, azimuths every 2°) from the stop airway's axis of a tip
    heading that sends the forceps down the path (forceps_branches)."""
    axis = airway.branches[p.stop_branch].end_direction
    for t in np.arange(0.0, 30.0, 0.1):
        if any(forceps_down_the_path(airway, p, h) for h in tilted(axis, t, np.arange(0.0, 360.0, 2.0))):
            return float(t)
    raise AssertionError("no heading within 30° sends the forceps down the path")


def angle_deg(u, v) -> float:
    return math.degrees(math.acos(min(1.0, max(-1.0, float(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v))))))


def test_the_forceps_heading_is_the_least_tilted_with_a_degree_of_room(airway, nodule_plan):
    """At the stop the scope is wedged (RB2 5.6 mm, the scope 5.2 mm): the wall's force grows with the tip's
    tilt, so the plan asks for the least tilt that still sends the forceps down the path when the
    heading is off by FORCEPS_ROOM_DEG (1°) any way (before: 14°, the least tilted with half the best margin)."""
    p = nodule_plan
    axis = airway.branches[p.stop_branch].end_direction
    least = least_aim_tilt(airway, p)
    assert 4.0 < least < 4.5  # along RB2 the forceps take RB2a.1 (47° off its axis; RB2a.2 54°): lean toward RB2a.2
    tilt = angle_deg(p.forceps_heading, axis)
    assert least + 0.9 < tilt < least + 1.3
    # the room: every heading 0.95° off the planned one still sends the forceps down the path
    ring = tilted(p.forceps_heading, 0.95, np.arange(0.0, 360.0, 15.0))
    assert all(forceps_down_the_path(airway, p, h) for h in ring)


def bent(airway, parent, across, deg):
    """A tip at the end of `parent` bent by `deg` toward the unit direction `across` its axis."""
    a, r = airway.branches[parent].end_direction, math.radians(deg)
    return math.cos(r) * a + math.sin(r) * across


def test_at_a_division_the_bends_direction_picks_the_child_not_its_size(airway):
    for b in airway.branches:
        if not b.children:
            assert entered_child(airway, b.id, b.end_direction) is None
            continue
        straightest = max(b.children, key=lambda c: float(airway.branches[c].direction @ b.end_direction))
        assert entered_child(airway, b.id, b.end_direction) == straightest
        for c in b.children:
            across = way_in_across(airway, c)
            assert abs(across @ b.end_direction) < 1e-9 and across @ airway.branches[c].direction > 0
            for deg in (STRAIGHT_TIP_DEG + 0.1, 4.0, 30.0, 90.0):
                assert entered_child(airway, b.id, bent(airway, b.id, across, deg)) == c, (b.name, c, deg)
            # a bend under the threshold counts as a straight tip
            assert entered_child(airway, b.id, bent(airway, b.id, across, STRAIGHT_TIP_DEG - 0.1)) == straightest


def test_the_upper_lobe_is_entered_by_a_small_bend_toward_it_with_room_in_azimuth(airway):
    rmb, rul, bi = (airway.branch(n) for n in ("RMB", "RUL", "BI"))
    assert airway.branching_angle("RUL") > 90 and airway.branching_angle("BI") < 10  # a most-in-line rule would need a ~45° bend
    a, to_rul, to_bi = rmb.end_direction, way_in_across(airway, rul.id), way_in_across(airway, bi.id)
    apart = math.degrees(math.acos(to_rul @ to_bi))
    assert 55 < apart < 65  # the two ways in, in azimuth about the RMB's axis

    def turned(deg):  # RUL's azimuth turned by deg toward BI's
        side = to_bi - (to_bi @ to_rul) * to_rul
        side /= np.linalg.norm(side)
        return math.cos(math.radians(deg)) * to_rul + math.sin(math.radians(deg)) * side

    assert entered_child(airway, rmb.id, bent(airway, rmb.id, turned(apart / 2 - 5), 4.0)) == rul.id
    assert entered_child(airway, rmb.id, bent(airway, rmb.id, turned(apart / 2 + 5), 4.0)) == bi.id
    assert entered_child(airway, rmb.id, bent(airway, rmb.id, turned(-100.0), 4.0)) == rul.id
    assert entered_child(airway, rmb.id, a) == bi.id
    with pytest.raises(ValueError, match="trachea has no parent"):
        way_in_across(airway, 0)


def test_replanning_to_another_target(airway):
    lb10 = airway.branch("LB10")
    point = lb10.point_at(0.6 * lb10.length)
    p = plan(airway, point)
    assert p.names == tuple(airway.branches[i].name for i in reversed(airway.lineage("LB10")))
    assert p.names[:2] == ("trachea", "LMB") and p.names[-1] == "LB10"
    assert p.target_radius == 0.0 and p.gap_mm == pytest.approx(0.0, abs=1e-9)
    assert p.scope_stop_reason == "at the target" and p.forceps_mm == pytest.approx(0.0)
    # deeper, in an airway the scope cannot enter: it stops at LB10's end, the forceps go on
    leaf = next(b for b in airway.branches if b.name.startswith("LB10a") and not b.children)
    deep = plan(airway, leaf.points[-1])
    assert deep.names[-1] == leaf.name and deep.stop_name == "LB10"
    assert deep.scope_stop_reason.startswith("LB10a (") and "narrower than the 5.2 mm scope" in deep.scope_stop_reason
    # a thinner scope gets further
    thin = plan(airway, leaf.points[-1], scope_diameter=3.0)
    assert thin.stop_index > deep.stop_index


def test_a_target_off_the_airways_is_reached_as_near_as_the_airways_go(airway):
    rb6 = airway.branch("RB6")
    side = np.cross(rb6.direction, [0.0, 0.0, 1.0])
    target = rb6.point_at(rb6.length / 2) + 15.0 * side / np.linalg.norm(side)
    p = plan(airway, target, target_radius=2.0)
    assert p.gap_mm == pytest.approx(float(np.linalg.norm(target - p.entry_point)) - 2.0)
    assert p.gap_mm > 5.0 and not p.reaches_target and p.reach_s == p.entry_s


def test_a_forceps_too_wide_for_the_last_airways_stops_short(airway, nodule_plan):
    p = plan(airway, forceps_diameter=3.0)
    assert p.forceps_stop_reason.endswith("is narrower than the 3.0 mm forceps")
    assert p.forceps_end_s < p.reach_s and not p.reaches_target


def test_snapping_a_map_pick_to_the_airway_under_it(airway):
    b = airway.branch("RB9")
    point = b.point_at(0.5 * b.length)
    for view, (i, j) in PROJECTIONS.items():
        s = snap(airway, view, point[[i, j]])
        assert s.distance_2d == pytest.approx(0.0, abs=1e-9)
        assert s.point[[i, j]] == pytest.approx(point[[i, j]])
    assert plan(airway, snap(airway, "sagittal", point[[1, 2]]).point).names[-1] == "RB9"
    s = snap(airway, "coronal", (3.0, 60.0))  # beside the mid-trachea: nothing else is drawn there
    assert s.name == "trachea" and s.distance_2d == pytest.approx(3.0, abs=0.01) and s.point[2] == pytest.approx(60.0)


def test_bad_input_is_refused_with_a_clear_error(airway):
    with pytest.raises(ValueError, match="target_point"):
        plan(airway, [1.0, np.nan, 2.0])
    with pytest.raises(ValueError, match="scope_diameter"):
        plan(airway, scope_diameter=0)
    with pytest.raises(ValueError, match="target_radius"):
        plan(airway, target_radius=-1)
    with pytest.raises(ValueError, match="projection"):
        snap(airway, "oblique", (0, 0))
    with pytest.raises(ValueError, match="xy"):
        snap(airway, "coronal", (0, 0, 0))
