"""The joint telemetry ring behind the plots: order, wraparound, time windows, fixed memory."""

import numpy as np

from console.history import JointHistory
from console.wire import protocol as p


def joints(stamp: float, commanded: float, measured: float, names=p.AXES) -> p.JointState:
    axes = [p.AxisState(name=n, commanded=commanded, measured=measured, velocity=0.0, at_min=False, at_max=False)
            for n in names]
    return p.JointState(v=p.PROTOCOL_VERSION, seq=0, stamp=stamp, axes=axes, echo_master="", echo_seq=-1,
                        coil_turns=0.0)


def test_window_is_in_time_order_before_and_after_wraparound():
    h = JointHistory(seconds=1.0, max_rate_hz=10.0)  # 10 samples
    assert h.capacity == 10 and len(h.window("axial", 5.0).stamp) == 0
    for k in range(7):
        h.append(joints(100.0 + k, k, k + 0.5))
    w = h.window("axial", 100.0)
    assert list(w.stamp) == [100.0 + k for k in range(7)]
    for k in range(7, 25):  # wraps twice
        h.append(joints(100.0 + k, k, k + 0.5))
    w = h.window("bend", 100.0)
    assert list(w.stamp) == [100.0 + k for k in range(15, 25)], "the newest `capacity` samples, oldest first"
    assert list(w.commanded) == list(range(15, 25))
    assert np.allclose(w.measured - w.commanded, 0.5)


def test_window_keeps_only_the_last_seconds_at_any_rate():
    h = JointHistory(seconds=30.0, max_rate_hz=1000.0)
    for k in range(250 * 40):  # 40 s at 250 Hz
        h.append(joints(k / 250.0, 0.0, 0.0))
    w = h.window("jaw", 30.0)
    assert w.stamp[-1] == (250 * 40 - 1) / 250.0
    assert w.stamp[-1] - w.stamp[0] <= 30.0 and len(w.stamp) in (30 * 250, 30 * 250 + 1)  # edge: rounding
    assert len(h.window("jaw", 2.0).stamp) in (2 * 250, 2 * 250 + 1)


def test_memory_is_fixed_and_the_window_is_a_view():
    h = JointHistory()
    before = h.nbytes
    assert before == 11 * 2 * 30_000 * 8  # stamp + 5 axes × (commanded, measured), doubled ring, float64
    for k in range(70_000):
        h.append(joints(float(k), 1.0, 2.0))
    assert h.nbytes == before and len(h) == h.capacity
    w = h.window("axial", 1e9)
    assert w.stamp.base is not None and len(w.stamp) == h.capacity, "a slice of the ring, not a copy"


def test_an_axis_missing_from_a_sample_is_a_gap():
    h = JointHistory()
    h.append(joints(1.0, 1.0, 1.0))
    h.append(joints(2.0, 2.0, 2.0, names=("axial",)))
    assert np.isnan(h.window("jaw", 10.0).measured[-1])
    assert h.window("axial", 10.0).measured[-1] == 2.0
