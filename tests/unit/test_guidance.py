"""Localisation and guidance (console.nav.guidance) on the committed phantom, with real tip poses from the
simulator's scope in the lumen (backend_sim.lumen) and real frames from its camera (backend_sim.camera)."""

import math

import cv2
import numpy as np
import pytest

from backend_sim.camera import Camera
from backend_sim.config import SimConfig
from console.nav.airway import Airway, Nodule
from console.nav.guidance import (ADVANCE, AT_LIMIT, AT_TARGET, DELIVER, ENTER_BEND_DEG, RETRACT, STEER, STOP_TOL_MM, WITHDRAW,
                              Guide, Steering, guide, locate, opening)
from console.nav.lens import Lens, image_angle
from console.nav.planning import plan
from tests.unit.test_lumen import ENTRY, scope
from tests.unit.test_planning import airway, angle_deg, least_aim_tilt, nodule_plan  # noqa: F401 (fixtures)

CHANNEL = 600.0  # forceps travel inside the scope (the lumen model's default)
# the simulated robot's rotation and bend axes, as its robot-info reply gives them to the console
ROBOT = Steering.of_axes({name: axis.info() for name, axis in SimConfig.load().axes.items()})


@pytest.fixture(scope="module")
def cam(airway):
    return Camera(airway)


def straight_pose(airway, p, axial, forceps=0.0, rotation_at_end=None):
    """The simulator's scope driven down the plan to `axial` with a straight tip, bent gently toward
    the next airway only in the last 1.5 mm before each division (so it enters it): a real pose,
    looking ahead. Returns the scope, its state and the rotation (rotation_at_end, if given, rolls it there)."""
    sc, rotation = scope(airway), 0.0
    for ax in np.arange(ENTRY, axial, 1.0):
        bend = 0.0
        if len(sc.track.ids) < len(p.path) and ax - ENTRY >= sc.track.length - 1.5:
            rotation, bend = sc.aim(p.path[len(sc.track.ids)])[0], ENTER_BEND_DEG
        sc.update(ax, rotation, bend)
    rotation = rotation if rotation_at_end is None else rotation_at_end
    return sc, sc.update(axial, rotation, 0.0, forceps), rotation


def gray(img):
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)


def window(img, xy, half=5):
    x, y = (int(round(v)) for v in Lens().to_pixels(np.asarray(xy), img.shape[1], img.shape[0]))
    return gray(img)[y - half: y + half + 1, x - half: x + half + 1].mean()


def circle_median(img):
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    return float(np.median(gray(img)[np.hypot(xx - 199.5, yy - 199.5) < 190]))


def answer(airway, p, state, bend=0.0, forceps=0.0, previous=None):
    return guide(airway, p, state.tip_position, state.tip_direction, state.tip_up,
                 forceps_protrusion_mm=max(0.0, forceps - CHANNEL), bend_deg=bend, previous=previous,
                 steering=ROBOT)


# -- at known poses ---------------------------------------------------------------------------------

def test_in_the_trachea_it_says_advance_toward_the_right_main_bronchus(airway, nodule_plan):
    _, st, _ = straight_pose(airway, nodule_plan, ENTRY + 95.0)
    r = answer(airway, nodule_plan, st)
    assert (r.branch_name, r.on_path, r.stage, r.action) == ("trachea", True, "scope", ADVANCE)
    assert r.next_name == "RMB" and r.instruction == "Advance toward RMB (30 mm)"
    assert r.division_mm == pytest.approx(30.4, abs=0.1)
    assert r.route_to_target_mm == pytest.approx(nodule_plan.reach_s - 95.0, abs=0.1)
    assert r.tip_to_target_mm == pytest.approx(np.linalg.norm(st.tip_position - airway.nodule.center) - 5.0)
    # anterior up, looking down the trachea: the patient's right (RMB) is on the image's right
    assert 45.0 < r.arrow_deg < 135.0


def test_at_the_upper_lobe_division_following_the_advice_takes_the_scope_into_it(airway, nodule_plan):
    sc, st, rotation = straight_pose(airway, nodule_plan, ENTRY + 142.0, rotation_at_end=0.0)  # 8 mm before the RUL
    r = answer(airway, nodule_plan, st)
    assert r.branch_name == "RMB" and r.action == STEER and r.next_name == "RUL"
    assert r.instruction.startswith(("Rotate CW", "Rotate CCW")) and r.instruction.endswith("advance into RUL")
    # the RUL leaves at 94°, but its direction picks it: rotate its azimuth onto the bend plane, bend gently
    assert abs(r.rotate_deg) > 45 and abs(r.bend_to_deg) == ENTER_BEND_DEG
    words = "up" if r.bend_to_deg > 0 else "down"
    assert f"bend {words} to {r.bend_to_deg:.0f}°" in r.instruction
    # the operator does it: rotate, bend, advance past the division, with the tip off the wall
    rotation, bend = rotation + r.rotate_deg, r.bend_to_deg
    forces = []
    for ax in np.arange(ENTRY + 142.0, ENTRY + 156.0, 0.5):
        st = sc.update(ax, rotation, bend)
        forces.append(st.force)
    assert st.route[-1] == "RUL" and st.branch == "RUL"
    assert max(forces) < 0.05
    assert answer(airway, nodule_plan, st, bend=bend).instruction.startswith("Straighten")  # once inside
    # the same bend with the rotation the other way goes elsewhere: the sign is right
    other, _, _ = straight_pose(airway, nodule_plan, ENTRY + 142.0, rotation_at_end=0.0)
    for ax in np.arange(ENTRY + 142.0, ENTRY + 156.0, 0.5):
        wrong = other.update(ax, -r.rotate_deg, bend)
    assert wrong.route[-1] != "RUL"


def test_the_advised_bend_stays_within_the_robots_stroke(airway, nodule_plan):
    _, st, _ = straight_pose(airway, nodule_plan, ENTRY + 142.0, rotation_at_end=0.0)  # 8 mm before the RUL
    free = answer(airway, nodule_plan, st)
    assert free.action == STEER and free.bend_to_deg != 0.0

    def told(bend_min, bend_max):
        steering = Steering(ROBOT.rotate_deg_s, ROBOT.bend_deg_s, bend_min, bend_max)
        return guide(airway, nodule_plan, st.tip_position, st.tip_direction, st.tip_up, bend_deg=0.0,
                     steering=steering)

    # a robot that bends only the other way: turn half a revolution more, bend to the other side
    other = told(*((-90.0, 0.0) if free.bend_to_deg > 0 else (0.0, 90.0)))
    assert other.bend_to_deg == -free.bend_to_deg
    assert abs((other.rotate_deg - free.rotate_deg) % 360.0 - 180.0) < 1e-6
    # a stroke narrower than the bend wanted: the advice stops at its end
    assert abs(told(-2.0, 2.0).bend_to_deg) == 2.0


def test_the_rotation_advice_brings_the_opening_to_the_bend_side_of_the_image(airway, nodule_plan):
    # the tip straight in the RUL: the rotation it advises puts RB2's opening at the image's top (bend up)
    # or bottom (bend down), where the bend will take the tip; positive rotation turns the image clockwise
    sc, st, rotation = straight_pose(airway, nodule_plan, ENTRY + 162.0, rotation_at_end=0.0)
    r = answer(airway, nodule_plan, st)
    assert r.branch_name == "RUL" and r.next_name == "RB2" and r.action == STEER
    before = image_angle(np.array(r.aim_xy))
    turned = sc.update(ENTRY + 162.0, rotation + r.rotate_deg, 0.0)
    r2 = answer(airway, nodule_plan, turned)
    after = image_angle(np.array(r2.aim_xy))
    assert ((after - before - r.rotate_deg + 180) % 360 - 180) == pytest.approx(0.0, abs=3.0)
    assert (after if r.bend_to_deg > 0 else (after % 360 - 180)) == pytest.approx(0.0, abs=ROT_TOL)
    assert r2.rotate_deg == 0.0


ROT_TOL = 10.0


@pytest.mark.parametrize("axial", [ENTRY + 95.0, ENTRY + 115.0, ENTRY + 138.0, ENTRY + 162.0, ENTRY + 166.0])
def test_the_arrow_points_at_the_next_airways_dark_opening_in_the_rendered_frame(airway, nodule_plan, cam, axial):
    _, st, _ = straight_pose(airway, nodule_plan, axial)
    r = answer(airway, nodule_plan, st)
    assert r.aim_xy is not None and r.stage == "scope"
    img = cam.render(st.tip_position, st.tip_direction, st.tip_up)
    assert window(img, r.aim_xy) < 0.75 * circle_median(img), r.next_name
    assert r.arrow_deg == pytest.approx(float(image_angle(np.array(r.aim_xy))))
    # and it is where the renderer draws that airway's opening point
    px = cam.project(st.tip_position, st.tip_direction, st.tip_up, opening(airway, r.next_branch))
    assert Lens().to_pixels(np.array(r.aim_xy), 400, 400) == pytest.approx(px)


def test_the_target_marker_sits_where_the_renderer_draws_the_nodule(airway, nodule_plan, cam):
    b = airway.branch(airway.nodule.branch)
    pose = (b.point_at(b.length - 6.0), b.direction, np.array([0.0, 1.0, 0.0]))
    r = guide(airway, nodule_plan, *pose)
    assert r.target_in_view and r.target_xy is not None
    img = cam.render(*pose)
    elsewhere = Nodule(airway.nodule.center + np.array([0.0, 0.0, 200.0]), airway.nodule.radius, b.id)
    without = Camera(Airway(airway.branches, elsewhere)).render(*pose)
    assert window(img, r.target_xy, 4) > window(without, r.target_xy, 4) + 60
    x, y = (int(round(v)) for v in Lens().to_pixels(np.array(r.target_xy), 400, 400))
    blue, green, red = img[y, x].astype(int)
    assert blue > 0.8 * red  # the pale nodule, not the mucosa
    # looking back up the airway, the target is behind: not in view, no marker
    back = guide(airway, nodule_plan, pose[0], -pose[1], pose[2])
    assert not back.target_in_view and back.target_xy is None


def test_at_the_scope_stop_the_forceps_take_over(airway, nodule_plan):
    _, st, _ = straight_pose(airway, nodule_plan, ENTRY + nodule_plan.aim_s)
    assert st.branch == "RB2"
    r = answer(airway, nodule_plan, st)
    assert r.stage == "forceps" and r.branch_name == "RB2"
    # straight out of RB2 the forceps would miss the nodule's airways: aim the tip first
    assert r.action == STEER and not r.forceps_on_plan and r.rotate_deg != 0.0 and r.bend_dir != 0
    assert r.instruction.endswith("aim the forceps into RB2a.2")  # RB2a they would enter; RB2a.1 next
    assert r.arrow_deg is not None and r.aim_xy is not None  # toward the heading that does it
    # with the forceps out of the channel while on the way, the advice is to withdraw them first
    _, mid, _ = straight_pose(airway, nodule_plan, ENTRY + 95.0, forceps=CHANNEL + 8.0)
    w = answer(airway, nodule_plan, mid, forceps=CHANNEL + 8.0)
    assert w.action == WITHDRAW and w.instruction == "Withdraw the forceps into the scope (8 mm)"


def test_in_a_tight_stop_airway_the_advice_stops_the_scope_where_the_bend_has_room(airway, nodule_plan):
    p = nodule_plan
    assert p.stop_name == "RB2" and p.aim_s == pytest.approx(p.scope_stop_s - 4.53, abs=0.01)
    _, st, _ = straight_pose(airway, p, ENTRY + p.aim_s - 3.5)
    assert st.branch == "RB2" and not st.blocked
    r = answer(airway, p, st)
    assert r.stage == "scope" and r.action == ADVANCE
    assert r.instruction == ("Advance 4 mm to 5 mm before the end of RB2, where the bend has room to aim the "
                             "forceps (the scope stops there)"), r.instruction
    _, st, _ = straight_pose(airway, p, ENTRY + p.aim_s)
    assert answer(airway, p, st).stage == "forceps"
    # gone on to the end, the forceps still in the channel: back first
    _, st, _ = straight_pose(airway, p, ENTRY + p.scope_stop_s + 5.0)
    r = answer(airway, p, st)
    assert st.blocked and r.action == RETRACT and r.instruction == \
        "Retract 5 mm, where the bend has room to aim the forceps", r.instruction


def test_at_the_stop_the_advised_rotation_lets_the_least_bend_aim_the_forceps(airway, nodule_plan):
    """RB2 (5.6 mm) leaves the 5.2 mm scope 0.4 mm: at its end the walls hold a bent section from both
    sides (10° of bend press 0.74 N). So the plan aims from 4.5 mm short of the end, the section's base in the
    wider RUL: there the tip tilts ~0.55° a degree of bend at ~0.01 N a degree, the same at every
    rotation, and the rotation is what the aim can choose. After the advised one, the least bend that
    sends the simulator's forceps down the path (7.6°, 0.08 N) tilts the tip no more than the least
    tilt any heading needs; a degree more gives the heading its room."""
    p = nodule_plan
    axial = ENTRY + p.aim_s
    sc, st, rotation = straight_pose(airway, p, axial)
    r = answer(airway, p, st)
    assert r.action == STEER and r.rotate_deg != 0.0 and r.bend_dir != 0
    rotation += r.rotate_deg
    st = sc.update(axial, rotation, 0.0)
    assert answer(airway, p, st).rotate_deg == 0.0  # rotated: only the bend is asked for now

    def aimed(bend):
        state = sc.update(axial, rotation, r.bend_dir * bend)
        return sc._forceps_ids(state.tip_direction)[0][:len(p.path)] == list(p.path), state

    lo, hi = 0.0, 40.0
    assert aimed(hi)[0] and not aimed(lo)[0]
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if aimed(mid)[0] else (mid, hi)
    ok, st = aimed(hi)
    assert ok and angle_deg(st.tip_direction, airway.branch("RB2").end_direction) < least_aim_tilt(airway, p) + 0.15
    # the guidance asks for the forceps only once the heading keeps them on the path with room (turned
    # FORCEPS_CONFIRM_DEG any way, for the tracker's and the registration's error): a little more bend
    edge = answer(airway, p, st, bend=r.bend_dir * hi)
    assert not edge.forceps_on_plan and edge.action == STEER and edge.bend_dir == r.bend_dir
    for more in np.arange(0.25, 8.0, 0.25):
        ok, st = aimed(hi + more)
        done = answer(airway, p, st, bend=r.bend_dir * (hi + more))
        if done.forceps_on_plan:
            break
    assert ok and done.action == DELIVER and more <= 2.0 and st.force < FORCE_LIMIT, (more, st.force)


# -- closed loop: a new operator doing what the screen says -----------------------------------------

FORCE_LIMIT = 0.2  # N: the slave refuses to advance at or above it (backend_sim/controller.py)


def _rotvec(v):
    """The rotation matrix of rotation vector v (rad)."""
    angle = np.linalg.norm(v)
    if angle < 1e-15:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


class Operator:
    """Does what the guidance says, one control at a time, in small steps: the in-process stand-in for
    the touch scenario (no controller). An advance is refused while the wall force is at the slave's
    limit, as the slave does; the force at every update in which the scope advances is recorded. With
    `rng`, the guidance sees the pose with tracker-like noise (0.5 mm RMS, 0.3° RMS, as guidance_bench); with
    `seen_turn` (a rotation matrix), turned by it too, as a registration's rotation error would."""

    def __init__(self, airway, p, axial=ENTRY, rotation=0.0, bend=0.0, sc=None, rng=None, seen_turn=None):
        self.sc, self.guide, self.rng = sc or scope(airway), Guide(airway, p, steering=ROBOT), rng
        self.seen_turn = np.eye(3) if seen_turn is None else seen_turn
        self.axial, self.rotation, self.bend, self.forceps = axial, rotation, bend, 0.0
        self.log, self.max_force, self.states = [], {}, []
        self.advancing, self.refused, self._advanced = [], 0, False  # forces (N) while advancing

    def step(self):
        st = self.sc.update(self.axial, self.rotation, self.bend, self.forceps)
        if self._advanced:
            self.advancing.append(st.force)
        pose = (st.tip_position, st.tip_direction, st.tip_up)
        if self.rng is not None:
            turn = _rotvec(self.rng.normal(0.0, math.radians(0.3) / math.sqrt(3), 3))
            pose = (st.tip_position + self.rng.normal(0.0, 0.5 / math.sqrt(3), 3), turn @ st.tip_direction,
                    turn @ st.tip_up)
        pose = (pose[0], self.seen_turn @ pose[1], self.seen_turn @ pose[2])
        r = self.guide.update(*pose, max(0.0, self.forceps - CHANNEL), self.bend)
        self.states.append(st)
        self.max_force[st.branch] = max(self.max_force.get(st.branch, 0.0), st.force)
        if not self.log or self.log[-1][1] != r.instruction:
            self.log.append((st.branch, r.instruction))
        self._advanced = False
        if r.action == STEER and r.rotate_deg:
            self.rotation += float(np.clip(r.rotate_deg, -5, 5))
        elif r.bend_to_deg is not None and r.bend_dir:
            self.bend += float(np.clip(r.bend_to_deg - self.bend, -5, 5))
        elif r.action == STEER and r.bend_dir:
            self.bend += 2.0 * r.bend_dir
        elif r.action == ADVANCE:
            if st.force >= FORCE_LIMIT:
                self.refused += 1
            else:
                self.advancing.append(st.force)
                self.axial += 0.5
                self._advanced = True
        elif r.action == RETRACT:
            self.axial -= 0.5
        elif r.action == DELIVER:
            self.forceps = max(self.forceps, CHANNEL) + min(1.0, r.deliver_mm)
        elif r.action == WITHDRAW:
            self.forceps -= 1.0
        return st, r

    def run(self, steps=1500):
        for _ in range(steps):
            st, r = self.step()
            if r.action == AT_TARGET:
                return st, r
        raise AssertionError(f"did not reach the target; last advice: {self.log[-3:]}")


@pytest.mark.parametrize("noise", [None, 7], ids=["exact-pose", "em-noise"])
def test_following_the_instructions_reaches_the_scope_stop_and_then_the_nodule(airway, nodule_plan, noise):
    op = Operator(airway, nodule_plan, rng=None if noise is None else np.random.default_rng(noise))
    st, r = op.run()
    assert st.touches_nodule and st.nodule_distance < 0  # the simulator agrees: the forceps are in it
    assert r.forceps_to_target_mm <= 0.0 and r.forceps_on_plan
    assert st.route == nodule_plan.names[:nodule_plan.stop_index + 1] and st.forceps_branch == "RB2a.2.2.1"
    # the scope got to where it aims from (short of RB2's end, where the bend has room) before the forceps came
    # out, as the guidance saw it (the tracker's noise: 0.5 mm RMS)
    first_out = next(s for s in op.states if s.forceps_protrusion_mm > 0)
    assert nodule_plan.aim_s < nodule_plan.scope_stop_s
    assert abs(nodule_plan.aim_s - first_out.inserted_mm) <= STOP_TOL_MM + (0.0 if noise is None else 1.0)
    said = [text for _, text in op.log]
    for phrase in ("Advance toward RMB", "advance into RUL", "advance into RB2", "Deliver the forceps", "At target"):
        assert any(phrase in t for t in said), phrase
    # never off the plan on the way
    assert all(not t.startswith("Retract") for t in said)
    # gentle bends: the wall never holds the scope back (the slave would refuse to advance at 0.2 N), and the
    # forceps are aimed and delivered below the limit too
    assert op.refused == 0 and len(op.advancing) > 300
    assert max(op.advancing) < 0.15  # below the warning level, too
    assert max(s.force for s in op.states) < FORCE_LIMIT
    assert any("bend up to 4°" in t or "bend down to -4°" in t for t in said)


@pytest.mark.parametrize("noise", [None, 7, 8], ids=["exact-pose", "em-noise-7", "em-noise-8"])
def test_into_lb4_the_usual_gentle_bend_tilts_the_held_tip_enough_and_the_scope_goes_where_the_advice_said(
        airway, noise):
    # the 6.3 mm lingular bronchus leaves the 5.2 mm scope 0.55 mm: the wall holds the tip, but the distal
    # shaft lets the section tilt (2.7° at the usual 4° of bend, over the 2° that enter LB4), so the
    # advice needs no second round, and the scope goes where it said
    lb4 = airway.branch("LB4")
    p = plan(airway, target_point=lb4.point_at(0.8 * lb4.length))
    op = Operator(airway, p, rng=None if noise is None else np.random.default_rng(noise))
    st, r = op.run(3000)
    assert st.route == ("trachea", "LMB", "LUL", "lingular bronchus", "LB4") and st.branch == "LB4"
    said = [text for _, text in op.log]
    assert any("advance into LB4" in t for t in said), said
    assert not any("the wall holds the tip straight" in t or t.startswith("Retract") for t in said), said
    assert op.refused == 0 and max(op.advancing) < FORCE_LIMIT


def lingular_pose(airway, bend):
    """The simulator's scope 5 mm before the lingular bronchus's end, bent `bend`° toward LB4, and a plan
    into LB4."""
    lb4 = airway.branch("LB4")
    p = plan(airway, target_point=lb4.point_at(0.8 * lb4.length))
    path = airway.path(0, airway.branch("lingular bronchus").id)
    end = ENTRY + sum(airway.branches[i].length for i in path)
    sc = scope(airway)
    for axial in np.arange(ENTRY, end - 12.0, 1.0):
        ids = sc.track.ids
        sc.update(axial, *(sc.aim(path[len(ids)]) if len(ids) < len(path) else (0.0, 0.0)))
    rotation = sc.aim("LB4")[0]
    for axial in np.arange(end - 12.0, end - 5.0, 0.5):
        st = sc.update(axial, rotation, bend)
    return p, st


def test_the_held_tip_advice_waits_for_the_average_bends_at_most_to_its_cap_and_then_says_so(airway):
    # A tighter airway, holding the tip straighter than this phantom's do, is stood in for by the lingular
    # pose at less bend than the guidance is told is set: 2.9° shows ~2.11°, 2.45° ~1.87°
    guide_ = Guide(airway, lingular_pose(airway, 2.45)[0], steering=ROBOT)
    p, st = lingular_pose(airway, 2.9)  # told 5°: near the 2.1° it needs, so a few samples first
    said = [guide_.update(st.tip_position, st.tip_direction, st.tip_up, 0.0, 5.0 + 0.01 * (k % 2)).action
            for k in range(12)]  # a bend that jitters by 0.01° is still the same bend
    assert said[0] == STEER and said[-1] == ADVANCE
    # held at ~1.87° with 6° asked (the cap): no more bend and no going round again from 4°
    p, st = lingular_pose(airway, 2.45)
    guide_ = Guide(airway, p, steering=ROBOT)
    last = [guide_.update(st.tip_position, st.tip_direction, st.tip_up, 0.0, 6.0) for _ in range(12)][-1]
    assert last.action == AT_LIMIT and "LB4 cannot be entered from here" in last.instruction, last.instruction


def test_a_tilted_tip_is_not_asked_to_bend_more_for_the_straight_on_airway(airway, nodule_plan):
    # at the trachea's end the RMB is the straight-on child: a tip the pose shows tilted 2.5° toward the LMB
    # with the bend at 0 is straightened or steered, never told the wall holds it
    sc = scope(airway)
    carina = ENTRY + airway.branch("trachea").length
    drive_ = [sc.update(ax, sc.aim("LMB")[0], 2.5) for ax in np.arange(ENTRY, carina - 5.0, 1.0)]
    r = answer(airway, nodule_plan, drive_[-1], bend=0.0)
    assert "the wall holds" not in r.instruction and r.next_name == "RMB", r.instruction


@pytest.mark.parametrize("seed", [0, 5])
def test_with_a_registration_error_on_the_heading_the_forceps_still_end_in_the_nodule(airway, nodule_plan, seed):
    # the heading the guidance sees turned 0.5° about a random axis, with EM noise on top: "At target" is said
    # only once the forceps are delivered to where the advice sends them (not at the target's surface), and
    # only with room on the heading; before both, these two ended outside the nodule in the right airway
    rng = np.random.default_rng(100 + seed)
    axis = rng.normal(size=3)
    op = Operator(airway, nodule_plan, rng=np.random.default_rng(seed),
                  seen_turn=_rotvec(axis / np.linalg.norm(axis) * math.radians(0.5)))
    st, r = op.run()
    assert st.touches_nodule and st.forceps_branch == "RB2a.2.2.1" and r.forceps_on_plan


def test_at_the_target_em_noise_on_the_heading_does_not_call_the_forceps_back(airway, nodule_plan):
    """Forceps in the nodule stay in their airway whatever 0.3° of heading noise predicts: the advice
    holds at "At target" while the operator takes the biopsy (it said "Withdraw" before)."""
    for seed in (0, 1):
        op = Operator(airway, nodule_plan, rng=np.random.default_rng(seed))
        op.run()
        held = [op.step()[1].action for _ in range(300)]  # the scope still, the samples noisy
        assert WITHDRAW not in held and held.count(AT_TARGET) >= 0.95 * len(held), {a: held.count(a) for a in set(held)}


def test_off_the_path_it_says_where_to_back_out_to_and_recovers(airway, nodule_plan):
    sc = scope(airway)
    for ax in np.arange(ENTRY, ENTRY + 170.0, 1.0):  # straight on down the bronchus intermedius
        st = sc.update(ax, 0.0, 0.0)
    assert st.branch == "BI"
    r = answer(airway, nodule_plan, st)
    assert not r.on_path and r.back_to == "RMB" and r.action == RETRACT and r.instruction == "Retract to RMB"
    assert r.arrow_deg is None  # nothing to steer for while backing out
    behind = np.linalg.norm(st.tip_position - airway.branch("RMB").points[-1])
    assert r.route_to_target_mm == pytest.approx(behind + nodule_plan.reach_s - nodule_plan.start_s[2], abs=1.0)
    op = Operator(airway, nodule_plan, axial=ENTRY + 169.0, sc=sc)
    st, r = op.run()
    assert st.touches_nodule
    said = [text for _, text in op.log]
    assert said[0] == "Retract to RMB" and any("advance into RUL" in t for t in said)


def test_the_branch_does_not_flicker_with_em_noise_near_divisions(airway, nodule_plan):
    # straight down trachea → RMB → BI → RLL with 0.5 mm RMS of tracker noise: each division passed once
    rng = np.random.default_rng(11)
    sc, prev, seen, raw_changes, raw_last, truth = scope(airway), None, [], 0, None, []
    for ax in np.arange(ENTRY + 100.0, ENTRY + 175.0, 0.25):
        st = sc.update(ax, 0.0, 0.0)
        if not truth or truth[-1] != st.branch:
            truth.append(st.branch)
        noisy = st.tip_position + rng.normal(0.0, 0.5 / math.sqrt(3), 3)
        b, _ = locate(airway, noisy, prev, nodule_plan)
        if b != prev:
            seen.append(airway.branches[b].name)
        prev = b
        raw = int(airway.nearest(noisy).branch)  # no memory, for comparison
        raw_changes += raw != raw_last
        raw_last = raw
    assert seen == truth == ["trachea", "RMB", "BI", "RLL"]
    assert raw_changes > len(seen)  # the memoryless nearest branch does flicker there


def test_bad_input_is_refused(airway, nodule_plan):
    with pytest.raises(ValueError, match="position"):
        guide(airway, nodule_plan, [np.nan, 0, 0], [0, 0, 1], [0, 1, 0])
    with pytest.raises(ValueError, match="up"):
        guide(airway, nodule_plan, [0, 0, 10], [0, 0, 1], [0, 0, 1])
    with pytest.raises(ValueError, match="forceps_protrusion_mm"):
        guide(airway, nodule_plan, [0, 0, 10], [0, 0, 1], [0, 1, 0], forceps_protrusion_mm=-1)
    with pytest.raises(ValueError, match="bend_deg"):
        guide(airway, nodule_plan, [0, 0, 10], [0, 0, 1], [0, 1, 0], bend_deg=math.inf)


def test_retargeting_plans_anew_and_guides_there(airway):
    g = Guide(airway)
    lb10 = airway.branch("LB10")
    p = g.retarget(lb10.point_at(5.0))
    assert g.plan is p and p.names[-1] == "LB10"
    r = g.update([0.0, 0.0, 60.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    assert r.next_name == "LMB" and r.instruction == "Advance toward LMB (65 mm)"


def test_forceps_too_wide_for_the_last_airways_end_at_their_limit(airway):
    p = plan(airway, forceps_diameter=3.0)  # they stop before RB2a.2.2 (2.7 mm)
    heading = p.forceps_heading  # aimed so that they go down the path as far as they fit
    up = np.cross(heading, [1.0, 0.0, 0.0])
    at = p.forceps_end_s - p.scope_stop_s
    r = guide(airway, p, p.scope_stop_point, heading, up, forceps_protrusion_mm=at - 5.0)
    assert r.action == DELIVER and r.instruction == "Deliver the forceps 5 mm" and r.forceps_on_plan
    r = guide(airway, p, p.scope_stop_point, heading, up, forceps_protrusion_mm=at)
    assert r.action == AT_LIMIT and r.forceps_to_target_mm > 10.0
    assert r.instruction == (f"The forceps can go no further: {r.forceps_to_target_mm:.1f} mm from the target "
                             "(RB2a.2.2 (2.7 mm) is narrower than the 3.0 mm forceps)")


def test_forceps_are_delivered_into_the_target_and_told_back_when_past_it(airway, nodule_plan):
    p = nodule_plan
    up = np.cross(p.forceps_heading, [1.0, 0.0, 0.0])
    into = p.reach_s + 1.0 - p.scope_stop_s

    def at(q, protrusion):
        return guide(airway, q, q.scope_stop_point, q.forceps_heading, up, forceps_protrusion_mm=protrusion)

    r = at(p, into - 12.0)
    assert r.action == DELIVER and r.deliver_mm == pytest.approx(12.0, abs=0.01)
    assert at(p, into).action == AT_TARGET
    # the nodule's airway ends inside it: further on, the forceps stop at its end, still in the nodule
    assert at(p, into + 5.0).action == AT_TARGET
    # a point target halfway down RB2a.2: past it, come back
    b = airway.branch("RB2a.2")
    q = plan(airway, b.point_at(b.length / 2))
    past = q.reach_s - q.scope_stop_s + 3.0
    r = at(q, past)
    assert r.action == WITHDRAW and r.instruction == "Withdraw the forceps 3 mm"
    assert at(q, past - 3.0).action == AT_TARGET
