import math

import numpy as np
import pytest

from console.nav import kinematics as k

L0_RANGE, L_BEND = (0.0, 600.0), 50.0
BEND = (math.radians(-130), math.radians(160))


def test_transform_is_the_seeds_matrix():
    a, b, L0, l0 = 0.7, 1.1, 120.0, 50.0
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    seed = np.array([
        [ca**2 + cb * sa**2, ca * sa * (cb - 1), sa * sb, l0 / b * sa * (1 - cb)],
        [ca * sa * (cb - 1), cb * ca**2 + sa**2, ca * sb, l0 / b * ca * (1 - cb)],
        [-sa * sb, -ca * sb, cb, L0 + l0 / b * sb],
        [0, 0, 0, 1],
    ])
    T = k.tip_transform(L0, a, b, l0)
    assert np.allclose(T, seed, atol=1e-13)
    R = T[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-14) and np.isclose(np.linalg.det(R), 1.0)


def test_straight_limit_is_exact_and_smooth():
    assert np.allclose(k.tip_position(10.0, 0.3, 0.0, 50.0), [0.0, 0.0, 60.0], atol=0)
    for b in (1e-3, 1e-6, 1e-9):
        p = k.tip_position(0.0, 0.0, b, 50.0)
        assert p[1] == pytest.approx(50.0 * b / 2, rel=1e-6)  # (1-cos b)/b ~ b/2
        assert p[2] == pytest.approx(50.0 * (1 - b * b / 6), rel=1e-12)


def test_position_round_trip_over_the_whole_joint_range():
    rng = np.random.default_rng(1)
    n = 3000
    L0 = rng.uniform(*L0_RANGE, n)
    alpha = rng.uniform(-math.pi, math.pi, n)
    beta = rng.uniform(*BEND, n)
    edges = [0.0, 1e-12, 1e-7, -1e-7, k.BETA_AT_MAX_RADIUS, -k.BETA_AT_MAX_RADIUS, *BEND, math.pi / 2]
    beta[: len(edges)] = edges
    worst = 0.0
    for i in range(n):
        p = k.tip_position(L0[i], alpha[i], beta[i], L_BEND)
        for sol in k.inverse_position(p, L_BEND, beta_max=max(abs(beta[i]), BEND[1])):
            q = k.tip_position(sol.L0, sol.alpha, sol.beta, L_BEND)
            worst = max(worst, float(np.max(np.abs(q - p))))
    assert worst <= 1e-9, worst


def test_pose_round_trip_recovers_the_joints():
    rng = np.random.default_rng(2)
    for _ in range(2000):
        L0, a, b = rng.uniform(*L0_RANGE), rng.uniform(-math.pi, math.pi), rng.uniform(*BEND)
        T = k.tip_transform(L0, a, b, L_BEND)
        j = k.to_joint_range(k.inverse_pose(T[:3, 3], T[:3, 2], L_BEND), *BEND)
        assert np.allclose(k.tip_transform(j.L0, j.alpha, j.beta, L_BEND), T, atol=1e-9)
        if abs(b) > 1e-6:
            assert j.L0 == pytest.approx(L0, abs=1e-9)


def test_two_solutions_near_the_top_of_the_range():
    b_hi = math.radians(150)
    p = k.tip_position(100.0, 0.4, b_hi, L_BEND)
    sols = k.inverse_position(p, L_BEND, beta_max=math.radians(160))
    assert len(sols) == 2
    assert sols[0].beta < k.BETA_AT_MAX_RADIUS < sols[1].beta
    assert sols[1].beta == pytest.approx(b_hi, abs=1e-7) and sols[1].L0 == pytest.approx(100.0, abs=1e-6)
    assert len(k.inverse_position(p, L_BEND, beta_max=math.radians(130))) == 1


def test_unreachable_poses_are_reported_not_guessed():
    with pytest.raises(k.Unreachable, match="exceeds the bending section's reach 36.2306 mm"):
        k.inverse_position([37.0, 0.0, 10.0], L_BEND)
    with pytest.raises(k.Unreachable, match="off the arc"):
        k.inverse_pose([5.0, 0.0, 40.0], [0.0, 0.0, 1.0], L_BEND)
    with pytest.raises(k.Unreachable, match="outside"):
        k.to_joint_range(k.Joints(0.0, 0.0, math.radians(170)), *BEND)


def test_vectorized_forward_kinematics_matches_scalar():
    rng = np.random.default_rng(3)
    L0, a, b = rng.uniform(0, 600, 100), rng.uniform(-3, 3, 100), rng.uniform(-2, 2.7, 100)
    P = k.tip_position(L0, a, b, L_BEND)
    assert P.shape == (100, 3)
    for i in (0, 50, 99):
        assert np.allclose(P[i], k.tip_transform(L0[i], a[i], b[i], L_BEND)[:3, 3])
