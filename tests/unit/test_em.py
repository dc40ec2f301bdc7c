"""The EM tracker: its wire messages, the simulator's sensor model, and the console's EmTrack."""

import math

import msgspec
import numpy as np
import pytest

from backend_sim.config import SimConfig
from backend_sim.em_tracker import EmTracker, hidden_transform
from console.nav.em import EmTrack
from console.nav.kinematics import matrix_from_quaternion, quaternion_from_matrix, rotation_from_vector
from console.wire import protocol as p
from resources import ConfigError

NAN3, NAN4 = [math.nan] * 3, [math.nan] * 4


def em_cfg(**kw):
    return msgspec.structs.replace(SimConfig.load().em, **kw)


def sensor(name="tip", state="ok", position=(1.0, 2.0, 3.0), orientation=(1.0, 0.0, 0.0, 0.0)):
    return p.EmSensor(name, state, list(position), list(orientation))


def sample(seq=1, stamp=100.0, sensors=None):
    return p.EmSample(v=p.PROTOCOL_VERSION, seq=seq, stamp=stamp, sensors=[sensor()] if sensors is None else sensors)


# -- the wire ---------------------------------------------------------------------------------------

def test_em_messages_round_trip_and_nan_is_kept_for_a_sensor_without_pose():
    s = sample(sensors=[sensor(), sensor("reference", "missing", NAN3, NAN4)])
    back = p.decode(p.EmSample, p.encode(s))
    assert back.sensors[0] == s.sensors[0] and back.sensors[1].state == "missing"
    assert all(math.isnan(x) for x in back.sensors[1].position + back.sensors[1].orientation)
    truth = p.EmTruth(v=p.PROTOCOL_VERSION, seq=1, stamp=1.0, rotation=[1.0, 0, 0, 0], translation=[1.0, 2, 3],
                      tip_position=[0.0, 0, 100], tip_direction=[0.0, 0, 1], tip_up=[0.0, 1, 0])
    assert p.decode(p.EmTruth, p.encode(truth)) == truth
    assert p.Keys("r1").em == "tbr/r1/state/em" and p.Keys("r1").sim_em_truth == "tbr/r1/sim/em_truth"


@pytest.mark.parametrize("msg, fragment", [
    (sample(sensors=[sensor(position=(math.nan, 0, 0))]), "position is not a finite"),
    (sample(sensors=[sensor(orientation=(1.0, 1.0, 0, 0))]), "not a unit quaternion"),
    (sample(sensors=[sensor(orientation=(1.0, 0, 0))]), "orientation 4"),
    (sample(sensors=[sensor(position=(1.0, 2.0))]), "position needs 3"),
    (sample(sensors=[sensor(state="lost")]), "unknown state 'lost'"),
    (sample(sensors=[sensor(), sensor()]), "repeated"),
    (sample(sensors=[sensor(name="")]), "empty"),
    (sample(seq=-1), "frame number"),
    (sample(stamp=math.inf), "EM stamp"),
    (p.EmTruth(v=p.PROTOCOL_VERSION, seq=1, stamp=1.0, rotation=[1.0, 0, 0, 0], translation=[1.0, 2], tip_position=[0.0, 0, 1],
               tip_direction=[0.0, 0, 1], tip_up=[0.0, 1, 0]), "translation needs 3"),
])
def test_bad_em_messages_are_rejected_with_a_reason(msg, fragment):
    with pytest.raises(p.ProtocolError, match=fragment):
        p.decode(type(msg), p.encode(msg))


# -- the simulator's tracker ------------------------------------------------------------------------

def test_quaternions_round_trip_through_every_quadrant():
    rng = np.random.default_rng(0)
    for v in [*rng.normal(size=(50, 3)), [math.pi, 0, 0], [0, math.pi - 1e-9, 0], [0, 0, 0]]:
        R = rotation_from_vector(v)
        q = quaternion_from_matrix(R)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        assert np.allclose(matrix_from_quaternion(q), R, atol=1e-12)


def test_seeded_and_explicit_hidden_transforms():
    R, T = hidden_transform(em_cfg())
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(hidden_transform(em_cfg())[0], R)  # the same seed, the same transform
    assert not np.allclose(hidden_transform(em_cfg(seed=8))[0], R)
    R2, T2 = hidden_transform(em_cfg(rotation_deg=[0.0, 0.0, 90.0], translation=[1.0, 2.0, 3.0]))
    assert np.allclose(R2 @ [1.0, 0, 0], [0, 1.0, 0]) and np.allclose(T2, [1.0, 2.0, 3.0])
    # seeded: the working region lands inside the measurement volume
    for seed in range(20):
        cfg = em_cfg(seed=seed)
        R, T = hidden_transform(cfg)
        corners = np.array([[x, y, z] for x in (-80, 80) for y in (-60, 60) for z in (-10, 260)])
        inside = corners @ R.T + T
        assert np.all(inside > cfg.volume_min) and np.all(inside < cfg.volume_max), seed


def test_tip_pose_noise_has_the_configured_rms_and_the_frame_follows_the_tip():
    tracker = EmTracker(em_cfg(position_noise_mm=0.5, orientation_noise_deg=0.3))
    assert tracker.sample(1.0)[0].sensors[0].state == "missing"  # no tip pose yet
    position, direction, up = np.array([1.0, -2.0, 120.0]), np.array([0.0, 0.6, 0.8]), np.array([0.0, 0.8, -0.6])
    tracker.set_tip(position, direction, up)
    true_p = tracker.R @ position + tracker.T
    errors, angles = [], []
    for i in range(4000):
        s, truth = tracker.sample(float(i))
        tip = s.sensors[0]
        assert tip.state == "ok" and truth.seq == s.seq
        errors.append(np.array(tip.position) - true_p)
        R_s = matrix_from_quaternion(tip.orientation)
        assert np.dot(R_s[:, 2], tracker.R @ direction) > 0.999 and np.dot(R_s[:, 1], tracker.R @ up) > 0.999
        R_true = tracker.R @ np.column_stack([np.cross(up, direction), up, direction])
        angles.append(math.acos(min(1.0, (np.trace(R_s @ R_true.T) - 1) / 2)))
    errors = np.array(errors)
    assert np.sqrt(np.mean(np.sum(errors**2, axis=1))) == pytest.approx(0.5, rel=0.05)
    assert np.abs(errors.mean(axis=0)).max() < 0.02  # unbiased
    assert math.degrees(np.sqrt(np.mean(np.square(angles)))) == pytest.approx(0.3, rel=0.05)
    # the truth inverts the hidden transform
    R_ta = matrix_from_quaternion(truth.rotation)
    assert np.allclose(R_ta @ true_p + truth.translation, position)


def test_out_of_volume_and_missing_sensors_report_nan():
    cfg = em_cfg(rotation_deg=[0.0, 0.0, 0.0], translation=[0.0, 0.0, 300.0], volume_min=[-250.0, -250.0, 350.0],
                 reference=True, missing=["reference"])
    tracker = EmTracker(cfg)
    tracker.set_tip([0.0, 0.0, 20.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])  # tracker z 320: outside
    tip, ref = tracker.sample(1.0)[0].sensors
    assert tip.state == "out_of_volume" and ref.state == "missing" and ref.name == "reference"
    assert all(math.isnan(x) for x in tip.position + tip.orientation + ref.position)
    tracker.set_tip([0.0, 0.0, 80.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    assert tracker.sample(2.0)[0].sensors[0].state == "ok"
    with_ref = EmTracker(em_cfg(reference=True, position_noise_mm=0.0, orientation_noise_deg=0.0))
    ref = with_ref.sample(1.0)[0].sensors[1]
    assert ref.state == "ok" and np.allclose(ref.position, with_ref.R @ cfg.reference_position + with_ref.T)


@pytest.mark.parametrize("text, fragment", [
    ("[em]\nrate_hz = 0.0\n", "'em.rate_hz': expected `float` > 0.0"),
    ("[em]\nposition_noise_mm = -1.0\n", "'em.position_noise_mm': expected `float` >= 0.0"),
    ("[em]\nrotation_deg = [1.0, 2.0]\n", "'em.rotation_deg': must be 3 numbers or []"),
    ("[em]\nvolume_max = [250.0, 250.0, 10.0]\n", "must be below volume_max [250.0, 250.0, 10.0]"),
    ("[em]\nmissing = [\"reference\"]\n", "no sensor 'reference'"),
    ("[em]\nseeds = 3\n", "unknown config key 'em.seeds'"),
    ("[em]\ntruth = 1\n", "'em.truth': expected `bool`, got `int`"),
])
def test_bad_em_config_names_the_key(tmp_path, text, fragment):
    f = tmp_path / "sim.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
        SimConfig.load(f)


# -- the console's EmTrack --------------------------------------------------------------------------

class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_em_track_watchdog_health_and_problem():
    clock = Clock()
    track = EmTrack(clock)
    assert track.stale and track.stale_reason == "no EM samples yet" and not track.tip_ok
    track.take(sample(seq=1), clock.t)
    assert not track.stale and track.tip_ok and track.problem == "" and track.health == {"tip": "ok"}
    clock.t += 0.4
    assert not track.stale
    clock.t += 0.2
    assert track.stale and track.stale_reason == "no EM sample for 0.6 s" and not track.tip_ok
    assert track.tip_pose() is None and track.problem == "no EM sample for 0.6 s"
    track.take(sample(seq=5, sensors=[sensor(state="out_of_volume", position=NAN3, orientation=NAN4),
                                      sensor("reference", "missing", NAN3, NAN4)]), clock.t)
    assert track.lost == 3 and not track.stale and not track.tip_ok
    assert track.problem == "tip sensor outside the field generator's volume; reference sensor missing (not detected)"
    with pytest.raises(ValueError, match="outside the field generator"):
        track.average()


def test_em_track_trail_ring_average_and_rate():
    clock = Clock()
    track = EmTrack(clock, trail_s=2.0)
    for i in range(301):  # 7.5 s at 40 Hz; every 10th sample has no pose
        clock.t += 0.025
        ok = i % 10 != 9
        s = sensor(position=(float(i), 0.0, 0.0)) if ok else sensor(state="missing", position=NAN3, orientation=NAN4)
        track.take(sample(seq=i + 1, stamp=500.0 + 0.025 * i, sensors=[s]), clock.t)
    stamps, xyz = track.trail()
    assert stamps[-1] == pytest.approx(500.0 + 0.025 * 300) and stamps[-1] - stamps[0] <= 2.0
    assert len(xyz) in (72, 73) and np.all(np.diff(stamps) > 0)  # 2 s at 40 Hz less the missing tenth
    assert np.all(xyz[:, 0] % 10 != 9)
    assert len(track.trail(0.5)[0]) == 19
    mean, spread, n = track.average(0.5)
    assert n == 19 and mean[0] == pytest.approx(xyz[-19:, 0].mean()) and spread > 5.0  # moving: large spread
    assert track.rate_hz == pytest.approx(40.0, rel=1e-6)
    position, R = track.tip_pose()
    assert np.allclose(position, [300.0, 0, 0]) and np.allclose(R, np.eye(3))
    track.clear_trail()
    assert len(track.trail()[0]) == 0
