"""The airway phantom: the data model's queries on a hand-made tree, the file format's errors, and
the generated bronchial tree against the anatomy and morphometry of DESIGN.md §4."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

import resources
from backend_sim import phantom
from backend_sim.phantom import PhantomParams, segment_distance
from console.airway import LOBES, Airway, AirwayFileError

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
