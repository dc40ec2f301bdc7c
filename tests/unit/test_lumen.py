"""The scope in the airway lumen (backend_sim.lumen) on the default phantom."""

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from backend_sim.config import SimConfig
from backend_sim.lumen import LumenState, ScopeInLumen, _compliance, _lcp
from backend_sim.rod import Loads, solve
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


# -- the wall along the whole rod -------------------------------------------------------------------


def narrowed(airway, name: str, diameter: float):
    """The phantom with one airway's lumen scaled to `diameter` (mean), the rest as it is."""
    b = airway.branch(name)
    k = diameter / b.diameter
    return Airway([replace(x, radii=x.radii * k) if x.id == b.id else x for x in airway.branches], airway.nodule)


def test_the_rods_compliance_is_what_the_solver_does_under_a_small_force(airway):
    # C[a, b]: how far node a's gap opens per newton pushed at node b, linearised; against the full solver
    # with 1 mN, in the bend's plane and across it, straight and bent
    sc = scope(airway)
    for beta in (0.0, math.radians(40.0), math.radians(90.0)):
        free = solve(sc.rod, Loads(bend=beta, **sc._drive))
        for normal in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
            out = np.tile(normal, (len(free.s), 1))
            idx = np.array([6, 12, len(free.s) - 1])  # on the shaft, the section's middle, its tip
            C = _compliance(free, idx, out, sc.rod, sc.shaft_length, sc.shaft_stiffness)
            assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
            fd = np.zeros_like(C)
            for b, j in enumerate(idx):
                pushed = solve(sc.rod, Loads(bend=beta, point_forces=[(free.s[j], -1e-3 * out[j])], **sc._drive),
                               guess=free, tol=1e-10)
                fd[:, b] = -np.einsum("ax,ax->a", pushed.p[idx] - free.p[idx], out[idx]) / 1e-3
            assert C == pytest.approx(fd, rel=3e-3)  # shear, left out of C, is the rest


@pytest.mark.parametrize("seed", range(20))
def test_the_contact_forces_solve_their_complementarity_problem(seed):
    # forces >= 0, gaps w = q + C f >= 0, no force across a gap: the one solution, found by trying every
    # set of loaded nodes
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    A = rng.normal(size=(n, n))
    C, q = A @ A.T + 0.1 * np.eye(n), rng.normal(size=n)
    f = _lcp(C, q)
    w = q + C @ f
    assert np.all(f >= 0) and np.all(w >= -1e-9) and abs(f @ w) < 1e-9
    for mask in itertools.product([False, True], repeat=n):
        on = np.array(mask)
        g = np.zeros(n)
        if on.any():
            g[on] = np.linalg.solve(C[np.ix_(on, on)], -q[on])
        if np.all(g >= -1e-12) and np.all(q + C @ g >= -1e-9):
            assert g == pytest.approx(f, abs=1e-9)


def test_a_hard_bend_in_the_trachea_meets_the_far_wall_with_the_sections_middle(airway):
    # 90° in the 18 mm trachea: the tip on the bend's side, the section's middle on the far wall; every
    # node inside the lumen, every loaded one on its wall
    sc = scope(airway)
    clearance = airway.branch("trachea").radii.min() - 2.6
    s = sc.update(ENTRY + 110.0, 0.0, 90.0)
    assert len(s.contacts) == 2 and s.level == "limit"
    middle, tip = s.contacts
    assert 5.0 < middle.at < 25.0 and tip.at > 40.0
    assert np.dot(middle.force, tip.force) < 0 and np.dot(tip.force, s.tip_up) < 0  # opposite walls
    for c in s.contacts:
        assert math.hypot(*c.position[:2]) == pytest.approx(clearance, abs=0.6)  # the wall there (it tapers)
    radius = sc.track.radius(sc.track.length - 50.0 + np.arange(0.0, 50.1, 5.0)) - 2.6
    assert np.all(np.hypot(s.section[::5, 0], s.section[::5, 1]) <= radius[: len(s.section[::5])] + sc.wall_tol)


def test_in_a_tube_barely_wider_than_the_scope_a_hard_bend_rests_on_both_walls_in_turn(airway):
    # a 5.6 mm trachea: bent 40°, the rod rests on one wall and the other by turns, four times, from the
    # distal shaft behind the section to its tip; the nodes stay inside
    narrow = narrowed(airway, "trachea", 5.6)
    sc = scope(narrow)
    s = sc.update(ENTRY + 110.0, 0.0, 40.0)
    assert len(s.contacts) == 4 and s.contacts[0].at < 0.0  # on the shaft
    sides = [int(np.sign(np.dot(c.force, s.tip_up))) for c in s.contacts]
    assert sides == [-1, 1, 1, -1], sides  # the shaft and the tip on the bend's side of the wall, the middle opposite
    clearance = 0.5 * (narrow.branch("trachea").radii.max() * 2) - 2.6
    assert np.all(np.hypot(s.shaft[:, 0], s.shaft[:, 1]) <= clearance + sc.wall_tol + 1e-9)
    assert np.all(np.hypot(s.section[:, 0], s.section[:, 1]) <= clearance + sc.wall_tol + 1e-9)  # at the nodes
    # wider, the same bend rests on the tip and the section's middle only
    assert all(c.at > 0 for c in scope(narrowed(airway, "trachea", 7.0)).update(ENTRY + 110.0, 0.0, 40.0).contacts)


def test_a_jump_of_the_command_lands_where_a_slow_sweep_does(airway):
    # the wall's forces are followed through the change: a jump in one update and 50 Hz at 40°/s agree
    for start, end in ((0.0, 90.0), (90.0, 20.0)):
        slow, fast = scope(airway), scope(airway)
        for sc in (slow, fast):
            sc.update(ENTRY + 110.0, 0.0, start)
        for b in np.linspace(start, end, int(abs(end - start) / 0.8) + 1)[1:]:
            a = slow.update(ENTRY + 110.0, 0.0, b)
        j = fast.update(ENTRY + 110.0, 0.0, end)
        assert j.tip_position == pytest.approx(a.tip_position, abs=0.05) and j.force == pytest.approx(a.force, abs=0.02)


def test_where_the_wall_leaves_the_drive_no_room_the_section_holds_at_the_limit_and_lets_go(airway):
    sc = scope(airway)
    axial = drive_to(sc, airway, airway.nodule.branch).axial_limit_mm - 1.0  # in RB2, 0.2 mm each side
    for bend in (20.0, 40.0, 90.0):
        s = sc.update(axial, 0.0, bend)
        assert_finite(s)
        assert s.level == "limit" and s.bend_deg <= bend
    assert s.bend_deg < 90.0 and s.force > sc.force_limit  # held short of the drive's 90°
    s = sc.update(axial, 0.0, 5.0)  # bent back, the wall lets go
    assert s.bend_deg == pytest.approx(5.0) and s.level == "ok" and len(s.contacts) == 1
