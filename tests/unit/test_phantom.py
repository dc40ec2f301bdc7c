"""The airway phantom: the data model's queries on a hand-made tree, the file format's errors, and
the generated bronchial tree against the anatomy and morphometry of docs/architecture.md §5."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

import resources
from backend_sim import phantom
from backend_sim.phantom import PhantomParams, segment_distance
from console.nav.airway import LOBES, Airway, AirwayFileError

# -- the model on a tree small enough to check by hand ---------------------------------------------
#
#   trachea (0,0,0)→(0,0,100) r 9;  L (0,0,100)→(30,0,140) r 5→4;  R (0,0,100)→(−30,0,140) r 5→4;
#   L1 (30,0,140)→(30,0,160)→(40,0,170) r 3→2.5→2 (a bent polyline); the nodule beyond L1.

FRAME = {"units": "mm", "origin": "centre of the tracheal lumen at its upper end", "x": "patient left",
         "y": "anterior", "z": "caudal (down the trachea)"}


def small_tree() -> dict:
    def branch(i, name, kind, gen, lobe, parent, children, points, radii):
        return {"id": i, "name": name, "kind": kind, "generation": gen, "lobe": lobe, "parent": parent,
                "children": children, "points": points, "radii": radii}

    return {
        "format": "bronchoconsole-airway", "version": 1, "frame": copy.deepcopy(FRAME), "generator": {},
        "nodule": {"center": [45.0, 0.0, 175.0], "radius": 3.0, "branch": 3},
        "branches": [
            branch(0, "trachea", "trachea", 0, None, None, [1, 2], [[0, 0, 0], [0, 0, 100]], [9, 9]),
            branch(1, "L", "main", 1, None, 0, [3], [[0, 0, 100], [30, 0, 140]], [5, 4]),
            branch(2, "R", "main", 1, None, 0, [], [[0, 0, 100], [-30, 0, 140]], [5, 4]),
            branch(3, "L1", "lobar", 2, "LUL", 1, [], [[30, 0, 140], [30, 0, 160], [40, 0, 170]], [3, 2.5, 2]),
        ],
    }


@pytest.fixture(scope="module")
def small() -> Airway:
    return Airway.from_dict(small_tree())


def test_branch_lookup_by_name_and_id(small):
    assert small.names == ("trachea", "L", "R", "L1")
    assert small.branch("L1").id == 3 and small.branch(3).name == "L1"
    assert small.branch("L1").length == pytest.approx(20 + 10 * math.sqrt(2))
    with pytest.raises(KeyError, match="'nope'"):
        small.branch("nope")


def test_children_come_with_their_directions(small):
    kids = small.children("trachea")
    assert [k.name for k in kids] == ["L", "R"]
    np.testing.assert_allclose(kids[0].direction, [0.6, 0, 0.8])
    np.testing.assert_allclose(kids[1].direction, [-0.6, 0, 0.8])
    assert small.branching_angle("L") == pytest.approx(math.degrees(math.acos(0.8)))
    assert small.children("R") == ()


def test_nearest_point_on_a_straight_branch(small):
    n = small.nearest([5.0, 0.0, 50.0])
    assert (int(n.branch), float(n.s), float(n.distance), float(n.radius)) == pytest.approx((0, 50, 5, 9))
    np.testing.assert_allclose(n.point, [0, 0, 50], atol=1e-12)
    # 3 mm beside L's midpoint (15, 0, 120), perpendicular to it: radius there 4.5
    n = small.nearest([15.0, 3.0, 120.0])
    assert (int(n.branch), float(n.s), float(n.distance), float(n.radius)) == pytest.approx((1, 25, 3, 4.5))


def test_nearest_point_on_a_bent_polyline(small):
    n = small.nearest([36.0, 0.0, 164.0])  # projects onto L1's second segment at its middle, (35, 0, 165)
    assert int(n.branch) == 3
    assert float(n.s) == pytest.approx(20 + 5 * math.sqrt(2))
    assert float(n.distance) == pytest.approx(math.sqrt(2))
    assert float(n.radius) == pytest.approx(2.25)


def test_nearest_among_some_branches_and_many_points(small):
    assert int(small.nearest([15.0, 3.0, 120.0], among=["R"]).branch) == 2
    grid = np.array([[[5, 0, 50], [15, 3, 120]], [[-15, 0, 120], [36, 0, 164]]], dtype=float)
    n = small.nearest(grid)
    assert n.branch.tolist() == [[0, 1], [2, 3]] and n.point.shape == (2, 2, 3)


def test_inside_and_clearance(small):
    assert small.clearance([15.0, 3.0, 120.0]) == pytest.approx(1.5)  # 4.5 mm lumen, 3 mm off axis
    assert small.clearance([15.0, 6.0, 120.0]) == pytest.approx(-1.5)
    assert small.inside([[0, 8.9, 50], [0, 9.1, 50], [45, 0, 175]]).tolist() == [True, False, False]
    # the rounded joint at the division: inside L's and R's start spheres though beside both axes
    assert small.inside([0.0, 4.9, 100.0])


def test_path_goes_up_to_the_common_ancestor_and_down(small):
    assert small.path("trachea", "L1") == [0, 1, 3]
    assert small.path("R", "L1") == [2, 0, 1, 3]
    assert small.path("L1", "L1") == [3]
    assert small.lineage("L1") == [3, 1, 0]


def test_route_samples_the_diameter_along_a_path(small):
    route = small.route(small.path("trachea", "L1"), step=10.0)
    assert route.s[-1] == pytest.approx(100 + 50 + 20 + 10 * math.sqrt(2))
    np.testing.assert_allclose(route.points[[0, -1]], [[0, 0, 0], [40, 0, 170]])
    at_division = np.isclose(route.s, 100.0)
    assert sorted(route.diameter[at_division].tolist()) == [10.0, 18.0]  # the step, both sides
    assert np.all(np.diff(route.s) >= 0) and np.all(np.diff(route.s)[np.diff(route.s) > 0] <= 10.0 + 1e-9)


def test_route_over_the_top_skips_the_common_ancestor(small):
    route = small.route(small.path("R", "L"))
    np.testing.assert_allclose(route.points[[0, -1]], [[-30, 0, 140], [30, 0, 140]])
    assert route.s[-1] == pytest.approx(100.0) and 0 not in route.branch
    np.testing.assert_allclose(route.diameter[[0, -1]], [8.0, 8.0])  # R traversed distal to proximal
    with pytest.raises(ValueError, match="not adjacent"):
        small.route([2, 3])


def test_json_round_trip(small):
    again = Airway.from_dict(json.loads(small.to_json()))
    assert again.to_dict() == small.to_dict()


# -- bad files: a clear error that names the field ------------------------------------------------

def _set(path, value):
    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        if value is KeyError:
            del target[path[-1]]
        else:
            target[path[-1]] = value
    return mutate


def _shift_start(d):
    d["branches"][3]["points"][0] = [31, 0, 140]


@pytest.mark.parametrize("mutate, field", [
    (_set(("format",), "something-else"), "format"),
    (_set(("version",), 2), "version: unsupported version 2"),
    (_set(("frame", "y"), "posterior"), "frame"),
    (_set(("branches", 2, "radii"), KeyError), "branches[2].radii: missing"),
    (_set(("branches", 2, "radii"), [5.0]), "branches[2].radii"),
    (_set(("branches", 1, "radii"), [5.0, -1.0]), "branches[1].radii"),
    (_set(("branches", 1, "points"), [[0, 0, 100], [30, 0]]), "branches[1].points"),
    (_set(("branches", 1, "points"), "abc"), "branches[1].points"),
    (_set(("branches", 3, "parent"), 2), "branches[3].parent"),
    (_set(("branches", 3, "parent"), 7), "branches[3].parent"),
    (_set(("branches", 0, "children"), [1, 2, 9]), "branches[0].children"),
    (_set(("branches", 2, "name"), "L"), "branches[2].name"),
    (_set(("branches", 3, "lobe"), "RXL"), "branches[3].lobe"),
    (_set(("branches", 3, "kind"), "twig"), "branches[3].kind"),
    (_set(("branches", 3, "generation"), 5), "branches[3].generation"),
    (_set(("branches", 2, "id"), 7), "branches[2].id"),
    (_shift_start, "branches[3].points: must start where branch 1 ends"),
    (_set(("nodule", "radius"), -1.0), "nodule.radius"),
    (_set(("nodule", "radius"), "big"), "nodule.radius"),
    (_set(("nodule", "branch"), 9), "nodule.branch"),
    (_set(("nodule", "center"), [1, 2]), "nodule.center"),
    (_set(("nodule",), KeyError), "nodule: missing"),
])
def test_a_corrupted_file_names_the_bad_field(tmp_path, mutate, field):
    data = small_tree()
    mutate(data)
    file = tmp_path / "bad.json"
    file.write_text(json.dumps(data))
    with pytest.raises(AirwayFileError) as err:
        Airway.load(file)
    assert str(err.value).startswith(f"{file}: ") and field in str(err.value)
    assert isinstance(err.value, resources.ConfigError)


def test_unreadable_and_non_json_files(tmp_path):
    with pytest.raises(AirwayFileError, match="cannot read airway file"):
        Airway.load(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text('{"format": ')
    with pytest.raises(AirwayFileError, match="not JSON"):
        Airway.load(tmp_path / "x.json")


# -- the generated phantom -------------------------------------------------------------------------

# docs/architecture.md §5 (Weibel 1997) for generations 0-6, Weibel's model A for 7-8: diameter, length in mm.
WEIBEL = {0: (18.0, 120.0), 1: (12.2, 47.6), 2: (8.3, 19.0), 3: (5.6, 7.6), 4: (4.5, 12.7), 5: (3.5, 10.7),
          6: (2.8, 9.0), 7: (2.3, 7.6), 8: (1.86, 6.4)}
HORSFIELD_DEG = {4: 35.0, 5: 39.0, 6: 34.0}
DIAMETER_TOLERANCE, LENGTH_TOLERANCE = 0.10, 0.15  # relative, on per-generation means
SEGMENTS = {"RB1": "RUL", "RB2": "RUL", "RB3": "RUL", "RB4": "RML", "RB5": "RML", "RB6": "RLL", "RB7": "RLL",
            "RB8": "RLL", "RB9": "RLL", "RB10": "RLL", "LB1+2": "LUL", "LB3": "LUL", "LB4": "LUL", "LB5": "LUL",
            "LB6": "LLL", "LB7+8": "LLL", "LB9": "LLL", "LB10": "LLL"}
PARENTS = {"RUL": "RMB", "BI": "RMB", "RB1": "RUL", "RB2": "RUL", "RB3": "RUL", "RML": "BI", "RLL": "BI",
           "RB4": "RML", "RB5": "RML", "RB6": "RLL", "right basal trunk": "RLL", "RB7": "right basal trunk",
           "RB8": "RB8-10 trunk", "RB9": "RB9-10 trunk", "RB10": "RB9-10 trunk", "LUL": "LMB", "LLL": "LMB",
           "upper division": "LUL", "lingular bronchus": "LUL", "LB1+2": "upper division", "LB3": "upper division",
           "LB4": "lingular bronchus", "LB5": "lingular bronchus", "LB6": "LLL", "left basal trunk": "LLL",
           "LB7+8": "left basal trunk", "LB9": "LB9-10 trunk", "LB10": "LB9-10 trunk"}
_cache: dict[int, Airway] = {}


def generated(seed: int) -> Airway:
    if seed not in _cache:
        _cache[seed] = phantom.generate(PhantomParams(seed=seed))
    return _cache[seed]


@pytest.fixture(scope="module")
def default() -> Airway:
    return Airway.load()


def territory(airway: Airway, name: str) -> np.ndarray:
    """Mean distal end of a branch and everything below it."""
    ends, todo = [], [airway.branch(name).id]
    while todo:
        b = airway.branches[todo.pop()]
        ends.append(b.points[-1])
        todo.extend(b.children)
    return np.mean(ends, axis=0)


def test_the_committed_default_is_what_the_generator_makes(tmp_path):
    out = tmp_path / "default.json"
    assert phantom.main(["--seed", str(phantom.DEFAULT_SEED), "--out", str(out)]) == 0
    committed = resources.path("phantom/default.json").read_text(encoding="utf-8")
    assert out.read_text(encoding="utf-8") == committed
    assert phantom.params_of(Airway.load()) == PhantomParams()


def test_a_seed_gives_the_same_tree_every_time_and_another_seed_another():
    again = phantom.generate(PhantomParams(seed=2))
    assert again.to_json() == generated(2).to_json()
    assert generated(2).to_json() != generated(1).to_json()


def test_every_segment_is_named_exactly_once_in_its_lobe(default):
    for name, lobe in SEGMENTS.items():
        assert default.names.count(name) == 1, name
        b = default.branch(name)
        assert (b.kind, b.generation, b.lobe) == ("segmental", 3, lobe), name
    assert sorted(b.name for b in default.branches if b.kind == "segmental") == sorted(SEGMENTS)
    assert len(set(default.names)) == len(default.names)


def test_lobar_and_segmental_topology(default):
    for child, parent in PARENTS.items():
        assert default.branches[default.branch(child).parent].name == parent, child
    assert default.branch("RB8-10 trunk").parent == default.branch("right basal trunk").id
    assert [c.name for c in default.children("trachea")] == ["RMB", "LMB"]
    assert {b.name for b in default.branches if b.kind == "lobar"} == set(LOBES)


def test_derived_names_follow_their_segment(default):
    rb1a = default.branch("RB1a")
    assert (rb1a.kind, rb1a.generation, default.branches[rb1a.parent].name) == ("distal", 4, "RB1")
    assert [c.name for c in default.children("RB1a")] == ["RB1a.1", "RB1a.2"]
    assert default.branch("RB1a.1").diameter >= default.branch("RB1a.2").diameter  # .1 is the major daughter
    for b in default.branches:
        if b.kind == "distal":
            assert b.name.startswith(default.branches[b.parent].name)


@pytest.mark.parametrize("seed", [1, 2])
def test_directions_are_anatomical(seed):
    aw = generated(seed)
    z = {n: territory(aw, n)[2] for n in SEGMENTS}
    y = {n: territory(aw, n)[1] for n in SEGMENTS}
    x = {n: territory(aw, n)[0] for n in SEGMENTS}
    carina_z = aw.branch("trachea").points[-1, 2]
    assert z["RB1"] < carina_z and z["LB1+2"] < carina_z  # apical segments rise beside the trachea
    assert max(z[n] for n in ("RB1", "RB2", "RB3", "LB1+2", "LB3")) < min(
        z[n] for n in ("RB7", "RB8", "RB9", "RB10", "LB7+8", "LB9", "LB10"))  # upper lobes above the bases
    assert y["RB3"] > y["RB2"] and y["LB3"] > y["LB1+2"]  # anterior vs posterior upper segments
    assert y["RB8"] > y["RB10"] and y["LB7+8"] > y["LB10"]  # anterior vs posterior basal segments
    assert y["RB4"] > y["RB6"] and y["LB4"] > y["LB6"]  # middle lobe / lingula in front, superior segments behind
    assert x["RB7"] > x["RB9"] and x["LB9"] > x["LB7+8"]  # medial vs lateral basal
    for b in aw.branches:  # each lung on its own side of the midline
        if b.lobe:
            assert np.all(np.sign(b.points[1:, 0]) == (1 if b.lobe[0] == "L" else -1)), b.name


@pytest.mark.parametrize("seed", [1, 2])
def test_every_segment_is_grown_to_generation_8(seed):
    aw = generated(seed)
    assert max(b.generation for b in aw.branches) == 8
    for seg in SEGMENTS:  # RB1's subtree is RB1a... and RB1b..., not RB10...
        assert any(b.generation == 8 and b.name[: len(seg) + 1] in (seg + "a", seg + "b") for b in aw.branches), seg


@pytest.mark.parametrize("seed", [1, 2])
def test_per_generation_means_are_weibels(seed):
    aw = generated(seed)
    for g, (diameter, length) in WEIBEL.items():
        bs = [b for b in aw.branches if b.generation == g and b.kind != "trunk"]
        mean_d = np.mean([b.diameter for b in bs])
        assert abs(mean_d / diameter - 1) <= DIAMETER_TOLERANCE, (g, mean_d)
        if g != 1:  # generation 1: the asymmetric main bronchi (below; docs/architecture.md §5)
            mean_l = np.mean([b.length for b in bs])
            assert abs(mean_l / length - 1) <= LENGTH_TOLERANCE, (g, mean_l)


@pytest.mark.parametrize("seed", [1, 2])
def test_right_main_bronchus_is_short_steep_and_wide(seed):
    aw = generated(seed)
    rmb, lmb = aw.branch("RMB"), aw.branch("LMB")
    assert 22 <= aw.branching_angle("RMB") <= 25 and 35 <= aw.branching_angle("LMB") <= 36
    assert rmb.length == pytest.approx(25, rel=0.1) and lmb.length == pytest.approx(50, rel=0.1)
    assert rmb.diameter > lmb.diameter
    assert aw.branch("trachea").direction.tolist() == [0.0, 0.0, 1.0]  # the frame's z is the tracheal axis


@pytest.mark.parametrize("seed", [1, 2])
def test_no_child_is_wider_than_its_parent(seed):
    aw = generated(seed)
    for b in aw.branches[1:]:
        assert b.radii.max() < aw.branches[b.parent].radii.min(), b.name


@pytest.mark.parametrize("seed", [1, 2])
def test_branching_angles_are_plausible(seed):
    aw = generated(seed)
    angles = {b.id: aw.branching_angle(b.id) for b in aw.branches[1:]}
    assert all(0 <= a <= 100 for a in angles.values())
    for b in aw.branches:  # at a division, at most one child carries the airway straight on
        assert sum(angles[c] < 15 for c in b.children) <= 1, b.name
    distal = [b for b in aw.branches if b.kind == "distal"]
    assert all(15 <= angles[b.id] <= 65 for b in distal)
    for g, expected in HORSFIELD_DEG.items():
        assert np.mean([angles[b.id] for b in distal if b.generation == g]) == pytest.approx(expected, abs=4)


@pytest.mark.parametrize("seed", [1, 2])
def test_lumens_do_not_cross_away_from_a_shared_division(seed):
    """Airways four or more edges apart in the tree (cousins and farther) never overlap; closer kin
    merge near their common division, as real airways do."""
    aw = generated(seed)
    s = np.array([b.points[0] for b in aw.branches])
    e = np.array([b.points[-1] for b in aw.branches])
    r = np.array([b.radii.max() for b in aw.branches])
    gap = segment_distance(s[:, None], e[:, None], s[None], e[None]) - r[:, None] - r[None]
    crossing = [(aw.branches[i].name, aw.branches[j].name) for i, j in np.argwhere(np.triu(gap < 0, 1))
                if len(aw.path(int(i), int(j))) - 1 >= 4]
    assert crossing == []


def test_the_nodule_is_peripheral_beyond_the_scopes_reach(default):
    n = default.nodule
    b = default.branch(n.branch)
    assert b.generation >= 6 and b.diameter < phantom.SCOPE_DIAMETER_MM and b.children == ()
    assert (b.lobe, b.name[:3]) == ("RUL", "RB2")
    assert n.radius == 5.0  # a 10 mm lesion
    beyond = n.center - b.points[-1]
    assert np.dot(beyond, b.end_direction) > 0 and np.linalg.norm(beyond) < n.radius  # the airway leads into it
    assert not default.inside(n.center)
    for other in default.branches:  # no other airway runs through it
        if other.id != b.id:
            gap = phantom.point_segment_distance(n.center, other.points[:-1], other.points[1:]) - other.radii.max()
            assert np.all(gap > n.radius), other.name
    reach = phantom.scope_reach(default)
    assert default.branch(reach["scope_reaches"]).generation in (2, 3, 4)  # 3rd-4th (docs/architecture.md §5)
    assert reach["forceps_beyond_scope_mm"] > 20


def test_queries_on_the_default_phantom(default):
    n = default.nearest([0.0, 0.0, 60.0])
    assert (int(n.branch), float(n.s), float(n.distance)) == (0, 60.0, 0.0)
    assert default.inside([[0, 0, 60], [0, 8, 60]]).tolist() == [True, True]
    assert not default.inside([0.0, 12.0, 60.0])  # beside the 18 mm trachea
    assert [c.name for c in default.children("RUL")] == ["RB1", "RB2", "RB3"]
    assert default.branch("RB1").direction[2] < 0  # the apical bronchus heads up
    route = default.route(default.path("trachea", "RB6"))
    assert [default.branches[i].name for i in dict.fromkeys(route.branch)] == ["trachea", "RMB", "BI", "RLL", "RB6"]
    assert route.diameter[0] > 17 and route.diameter[-1] < 6.5


def test_nearest_agrees_with_brute_force(default):
    rng = np.random.default_rng(3)
    ends = np.concatenate([b.points for b in default.branches])
    pts = ends[rng.integers(len(ends), size=300)] + rng.normal(0, 4, (300, 3))
    n = default.nearest(pts)
    brute = np.min([phantom.point_segment_distance(pts[:, None], b.points[:-1], b.points[1:]).min(axis=1)
                    for b in default.branches], axis=0)
    np.testing.assert_allclose(n.distance, brute, atol=1e-9)
    on_branch = np.array([default.branch(int(i)).point_at(s) for i, s in zip(n.branch, n.s)])
    np.testing.assert_allclose(on_branch, n.point, atol=1e-9)
    three = [default.branch(name) for name in ("RB6", "RLL", "right basal trunk")]
    brute3 = np.min([phantom.point_segment_distance(pts[:, None], b.points[:-1], b.points[1:]).min(axis=1)
                     for b in three], axis=0)
    n3 = default.nearest(pts, among=[b.name for b in three])
    np.testing.assert_allclose(n3.distance, brute3, atol=1e-9)
    assert set(n3.branch.tolist()) <= {b.id for b in three}
    # every centerline point is in the lumen, at its own radius' depth or deeper
    mids = np.array([b.point_at(b.length / 2) for b in default.branches])
    radii = np.array([b.radius_at(b.length / 2) for b in default.branches])
    assert np.all(default.clearance(mids) >= radii - 1e-9)


def test_the_picture_renders(tmp_path):
    import cv2

    phantom.render_png(Airway.from_dict(small_tree()), tmp_path / "p.png")
    img = cv2.imread(str(tmp_path / "p.png"))
    assert img is not None and img.shape[1] > img.shape[0] / 2
    assert np.mean(img < 200) > 0.02  # something was drawn
