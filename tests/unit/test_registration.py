"""Registration of the EM tracker to the airway: Kabsch, the landmarks, ICP refinement on phantom trails."""

import math

import numpy as np
import pytest

from console.nav.airway import Airway
from console.nav.kinematics import rotation_from_vector
from console.nav.registration import LANDMARKS, Registration, RegistrationError, decimate, kabsch
from tests.helpers import LANDMARK_AIM, landmark_procedure


@pytest.fixture(scope="module")
def airway():
    return Airway.load()


def random_rigid(rng, shift=200.0):
    R = rotation_from_vector(rng.normal(size=3))
    return R, rng.uniform(-shift, shift, 3)


def test_kabsch_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    for _ in range(20):
        R, t = random_rigid(rng)
        src = rng.uniform(-50, 50, (int(rng.integers(3, 30)), 3))
        R_est, t_est = kabsch(src, src @ R.T + t)
        assert np.allclose(R_est, R, atol=1e-9) and np.allclose(t_est, t, atol=1e-8)
        assert np.linalg.det(R_est) == pytest.approx(1.0)


def test_kabsch_with_noise_is_near_and_weights_drop_points():
    rng = np.random.default_rng(2)
    R, t = random_rigid(rng)
    src = rng.uniform(-50, 50, (200, 3))
    dst = src @ R.T + t + rng.normal(0, 0.3, src.shape)
    R_est, t_est = kabsch(src, dst)
    assert np.degrees(np.arccos((np.trace(R_est @ R.T) - 1) / 2)) < 0.1
    dst[:20] += 100.0  # gross outliers, weighted out
    w = np.ones(200)
    w[:20] = 0.0
    R_w, t_w = kabsch(src, dst, w)
    assert np.allclose(R_w, R_est, atol=1e-2) and np.linalg.norm(t_w - t) < 0.5


def test_kabsch_never_returns_a_reflection():
    # The target is the source's mirror image: the best orthogonal fit is a reflection (det -1), which
    # the plain SVD solution returns; the sign fix gives the best proper rotation instead.
    rng = np.random.default_rng(3)
    src = rng.uniform(-50, 50, (10, 3))
    src[:, 2] *= 0.01  # nearly planar: where the plain SVD solution flips
    dst = src * np.array([-1.0, 1.0, 1.0])
    a, b = src - src.mean(0), dst - dst.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    assert np.linalg.det(Vt.T @ U.T) < 0  # the naive answer is a reflection
    R, t = kabsch(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0) and np.allclose(R @ R.T, np.eye(3))
    # for nearly planar points the best proper fit is near the turn by 180° about the in-plane y axis,
    # which leaves only the points' small z out of place, and no worse than it
    R_y = np.diag([-1.0, 1.0, -1.0])
    assert np.allclose(R, R_y, atol=1e-2)
    residual = lambda R_, t_: np.sqrt(np.mean(np.sum((src @ R_.T + t_ - dst) ** 2, axis=1)))  # noqa: E731
    assert residual(R, t) <= residual(R_y, dst.mean(0) - R_y @ src.mean(0)) + 1e-12


@pytest.mark.parametrize("src, fragment", [
    (np.zeros((2, 3)), "at least 3"),
    (np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0.1, 0]]), "on a line"),
    (np.array([[0.0, 0, 0], [10, 0, 0], [np.nan, 5, 0]]), "finite"),
    (np.zeros((3, 2)), "(n, 3)"),
])
def test_kabsch_rejects_degenerate_input(src, fragment):
    with pytest.raises(RegistrationError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        kabsch(src, src)


def test_the_landmarks_are_the_named_divisions(airway):
    reg = Registration(airway)
    assert list(reg.landmarks) == ["main_carina", "right_upper_carina", "right_middle_carina",
                                   "left_secondary_carina"]
    for name, _, branch, instruction in LANDMARKS:
        lm = reg.landmarks[name]
        assert np.allclose(lm.point, airway.branch(branch).points[-1]) and "Record" in instruction
    # the main carina is where both main bronchi start
    assert np.allclose(reg.landmarks["main_carina"].point, airway.branch("LMB").points[0])


def test_landmarks_are_where_the_scope_tip_gets(airway):
    """With the simulator's scope model (backend_sim.lumen), the drives docs/navigation.md gives put
    the tip on each landmark."""
    from backend_sim.config import SimConfig
    from backend_sim.lumen import ScopeInLumen

    cfg = SimConfig.load()
    at_carina = ScopeInLumen.from_config(airway, cfg.rod, entry_offset=cfg.lumen.entry_offset)
    at_carina.update(cfg.lumen.entry_offset + airway.branch("trachea").length - 1.0, 0.0, 0.0)
    for side, rotation in LANDMARK_AIM.items():
        assert rotation == pytest.approx(at_carina.aim(side)[0], abs=0.01)
    reg = Registration(airway)
    scope = ScopeInLumen.from_config(airway, cfg.rod, entry_offset=cfg.lumen.entry_offset)
    pose = {"axial": 0.0, "rotation": 0.0, "bend": 0.0}
    for name, targets in landmark_procedure(airway, cfg.lumen.entry_offset):
        for target in targets:
            start = dict(pose)
            for f in np.linspace(0.0, 1.0, 10)[1:]:  # in steps, as the drive moves
                pose.update({k: start[k] + f * (v - start[k]) for k, v in target.items()})
                st = scope.update(pose["axial"], pose["rotation"], pose["bend"])
                assert st.force < 0.2, f"{name}: the wall force {st.force:.2f} N would stop the advance"
        assert np.linalg.norm(st.tip_position - reg.landmarks[name].point) < 0.01, (name, st.route)


def test_registration_flow_and_errors(airway):
    reg = Registration(airway)
    assert reg.state == "none" and not reg.registered and reg.next_landmark.name == "main_carina"
    with pytest.raises(RegistrationError, match="not registered"):
        reg.to_airway([0, 0, 0])
    with pytest.raises(RegistrationError, match="no landmark 'uvula'"):
        reg.record("uvula", [0, 0, 0])
    with pytest.raises(RegistrationError, match="3 finite numbers"):
        reg.record("main_carina", [0, np.nan, 0])
    rng = np.random.default_rng(4)
    R, t = random_rigid(rng)  # tracker -> airway, the truth
    to_tracker = lambda p: (np.asarray(p) - t) @ R  # noqa: E731
    reg.record("main_carina", to_tracker(reg.landmarks["main_carina"].point))
    reg.record("right_upper_carina", to_tracker(reg.landmarks["right_upper_carina"].point))
    with pytest.raises(RegistrationError, match="need 3 landmarks, have 2: record Right middle"):
        reg.solve()
    with pytest.raises(RegistrationError, match="register on landmarks first"):
        reg.refine(np.zeros((100, 3)))
    reg.record("left_secondary_carina", to_tracker(reg.landmarks["left_secondary_carina"].point) + [0.0, 0.0, 1.0])
    fre = reg.solve()
    assert reg.state == "landmark" and 0.0 < fre < 1.0 and set(reg.errors_mm) == set(reg.recorded)
    assert reg.next_landmark.name == "right_middle_carina"
    p = np.array([-56.0, -37.0, 136.0])
    assert np.linalg.norm(reg.to_airway(to_tracker(p)) - p) < 2.0
    assert np.allclose(reg.to_tracker(reg.to_airway([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])
    assert np.allclose(reg.transform[:3, :3], reg.R) and reg.summary()["state"] == "landmark"
    with pytest.raises(RegistrationError, match="the trail has 1 places"):
        reg.refine(np.zeros((100, 3)))
    # the carinae of the right side lie within 1 mm of a line in this phantom: no solution from them
    for name in ("main_carina", "right_upper_carina", "right_middle_carina"):
        reg.record(name, to_tracker(reg.landmarks[name].point))
    del reg.recorded["left_secondary_carina"]
    with pytest.raises(RegistrationError, match="on a line"):
        reg.solve()
    assert reg.state == "none" and reg.fre_mm is None  # the previous solution does not hold either
    reg.reset()
    assert reg.state == "none" and reg.recorded == {} and reg.fre_mm is None


def phantom_trail(airway, rng, noise_mm=0.5):
    """An EM trail along the landmark route, on the centerlines, with tracker noise."""
    trail = np.vstack([airway.route(airway.path(0, name), step=0.4).points for name in ("BI", "LMB")])
    return trail + rng.normal(0, noise_mm / math.sqrt(3), trail.shape)


def tre(reg, R, t, points):
    """Target registration error at airway points, given the true tracker -> airway (R, t)."""
    points = np.atleast_2d(points)
    return np.linalg.norm(reg.to_airway((points - t) @ R) - points, axis=1)


@pytest.mark.parametrize("landmark_error_mm, outliers", [(5.0, 0.0), (3.0, 0.2)])
def test_icp_converges_from_off_landmarks_on_a_phantom_trail(airway, landmark_error_mm, outliers):
    rng = np.random.default_rng(5)
    R, t = random_rigid(rng)
    to_tracker = lambda p: (np.asarray(p) - t) @ R  # noqa: E731
    reg = Registration(airway)
    for name, lm in reg.landmarks.items():  # each landmark touched `landmark_error_mm` short of the division
        back = airway.branch(lm.branch).end_direction
        reg.record(name, to_tracker(lm.point - landmark_error_mm * back))
    reg.solve()
    route = airway.route(airway.path(0, airway.nodule.branch)).points
    targets = np.vstack([route, airway.nodule.center])
    before = tre(reg, R, t, targets).max()
    assert before > landmark_error_mm * 0.5
    trail = phantom_trail(airway, rng)
    n_out = int(outliers * len(trail))
    trail[:n_out] += rng.normal(0, 15.0, (n_out, 3))  # glitches: far off any airway
    residual = reg.refine(to_tracker(trail))
    after = tre(reg, R, t, targets)
    assert reg.state == "refined" and after.max() < 0.5, (before, after.max(), reg.refinement)
    assert residual < 0.6 and reg.refinement["iterations"] < 40
    assert reg.fre_mm > landmark_error_mm * 0.7  # the landmarks' own error shows, honestly, in the FRE


def test_icp_from_a_perturbed_transform(airway):
    rng = np.random.default_rng(6)
    R, t = random_rigid(rng)
    reg = Registration(airway)
    for name, lm in reg.landmarks.items():
        reg.record(name, (lm.point - t) @ R)
    reg.solve()
    turn = rotation_from_vector(np.radians([4.0, -3.0, 3.0]))  # ~5.8° about the carina, then ~5.4 mm
    carina = reg.landmarks["main_carina"].point
    reg.R, reg.t = turn @ reg.R, turn @ (reg.t - carina) + carina + np.array([3.0, -4.0, 2.0])
    nodule = airway.nodule.center
    assert tre(reg, R, t, nodule)[0] > 5.0
    reg.refine((phantom_trail(airway, rng) - t) @ R, landmark_weight=0.0)
    assert tre(reg, R, t, nodule)[0] < 0.5


def test_decimate_merges_a_resting_tip():
    rng = np.random.default_rng(7)
    rest = rng.normal(0, 0.1, (400, 3)) + 0.7
    path = np.column_stack([np.zeros(50), np.zeros(50), np.linspace(10, 60, 50)])
    out = decimate(np.vstack([rest, path, [[np.nan] * 3]]), 1.5)
    assert len(out) < 50 and np.all(np.isfinite(out))
