"""The tracking trial's profile, commanded position and analysis, on cases computed by hand."""

import math

import numpy as np
import pytest

from console.trial import SEED_TRIAL, Profile, analyse, best_delay, commanded_knots


def test_the_seeds_profiles_go_back_and_forth_over_its_strokes_and_durations():
    rotation, axial = SEED_TRIAL
    assert (rotation.axis, rotation.start, rotation.end, rotation.duration_s) == ("rotation", 0.0, 180.0, 40.0)
    assert (axial.axis, axial.start, axial.end, axial.duration_s) == ("axial", 0.0, 210.0, 30.0)
    # 4 strokes of 10 s with 1 s ramps: 180° in 9 s of cruise-equivalent time
    assert rotation.speed == pytest.approx(20.0) and rotation.accel == pytest.approx(20.0)
    assert axial.speed == pytest.approx(15.0)
    t = np.array([0.0, 0.5, 1.0, 5.0, 10.0, 20.0, 30.0, 40.0, 41.0])
    x = rotation.position(t)
    # 0.5 s into the ramp: ½·20·0.5²; end of the ramp: 10°; mid-stroke at 5 s: 10 + 20·4 = 90°
    assert x.tolist() == pytest.approx([0.0, 2.5, 10.0, 90.0, 180.0, 0.0, 180.0, 0.0, 0.0])
    fine = np.linspace(0.0, 40.0, 400_001)
    v = np.diff(rotation.position(fine)) / np.diff(fine)
    assert np.abs(v).max() == pytest.approx(20.0, rel=1e-6)
    assert np.abs(np.diff(v)).max() < 20.0 * 1e-4 * 1.01, "velocity continuous: accelerations ≤ 20°/s²"


def test_a_profile_needs_room_for_its_ramps():
    with pytest.raises(ValueError, match="ramp"):
        Profile("axial", 0.0, 10.0, strokes=2, duration_s=2.0, ramp_s=0.6)


def test_commanded_position_is_the_integral_of_the_jogs_each_until_the_next_or_its_validity():
    # jogs at 0, 0.1, 0.2, 0.5 s with 10, 20, 0, 5 units/s from 1.0; validity 0.15 s
    t, x = commanded_knots(np.array([0.0, 0.1, 0.2, 0.5]), np.array([10.0, 20.0, 0.0, 5.0]), 0.15, 1.0)
    assert t.tolist() == pytest.approx([0.0, 0.1, 0.1, 0.2, 0.2, 0.35, 0.5, 0.65])
    # 1 + 10·0.1 = 2; + 20·0.1 = 4; the 0 jog holds; the last acts for its validity only: 4 + 5·0.15
    assert x.tolist() == pytest.approx([1.0, 2.0, 2.0, 4.0, 4.0, 4.0, 4.0, 4.75])
    # a gap longer than the validity: the axis stopped when the jog lapsed, 0.15 s after it was sent
    t, x = commanded_knots(np.array([0.0, 1.0]), np.array([2.0, 0.0]), 0.15, 0.0, until=2.0)
    assert np.interp([0.1, 0.5, 1.5, 2.0], t, x).tolist() == pytest.approx([0.2, 0.3, 0.3, 0.3])


def test_error_range_rms_and_delay_of_a_ramp_followed_100_ms_late():
    # commanded: 0 → 1 over the first second, then held; measured: the same 0.1 s later,
    # sampled every 50 ms over 2 s (41 samples)
    t_cmd, p_cmd = np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 1.0])
    t = np.arange(41) * 0.05
    measured = np.clip(t - 0.1, 0.0, 1.0)
    r = analyse(t, measured, t_cmd, p_cmd)
    # error = measured − commanded: −t until 0.1 s, −0.1 until 1.0 s, t − 1.1 until 1.1 s, then 0:
    # samples 0, −0.05, 19 × −0.1 (0.10 … 1.00 s), −0.05, then 19 zeros
    assert r.samples == 41
    assert r.error_min == pytest.approx(-0.1, abs=1e-12)
    assert r.error_max == pytest.approx(0.0, abs=1e-12)
    assert r.error_rms == pytest.approx(math.sqrt((2 * 0.05**2 + 19 * 0.1**2) / 41), abs=1e-12)  # 0.068964
    assert r.delay_ms == pytest.approx(100.0, abs=0.01)
    assert max(abs(r.residual_min), abs(r.residual_max), r.residual_rms) < 1e-5, "the delay explains it all"


def test_a_lag_both_ways_is_a_symmetric_range_and_the_delay_finds_the_shift():
    # a triangle 0 → 10 → 0 at 10 units/s, measured 20 ms late: error −0.2 going up, +0.2 coming back
    t_cmd, p_cmd = np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 10.0, 0.0, 0.0])
    t = np.arange(0, 3001) * 1e-3
    measured = np.interp(t - 0.02, t_cmd, p_cmd)
    r = analyse(t, measured, t_cmd, p_cmd)
    assert (r.error_min, r.error_max) == (pytest.approx(-0.2, abs=1e-9), pytest.approx(0.2, abs=1e-9))
    assert best_delay(t, measured, t_cmd, p_cmd) == pytest.approx(0.02, abs=1e-6)


def test_too_few_samples_is_a_clear_error():
    with pytest.raises(ValueError, match="only 2 telemetry samples"):
        analyse(np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0]), np.array([0.0, 1.0]))
