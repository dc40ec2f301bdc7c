"""The seed's tracking-performance trial through the whole stack: console → zenoh → slave → telemetry.

The seed (robotic performance verification) commanded reciprocating motions — radial rotation 0° → 180°
for 40 s, axial advancement over 210 mm for 30 s — and compared encoder and displacement sensor with the
master's commands: rotation error −0.472° to 0.365°, axial −0.06 to 0.06 mm, "slight hysteresis due to
communication delays".

Here each motion is a `Profile`: back and forth between two positions, every stroke a trapezoidal
velocity profile (the point-to-point profile of a drive). The console streams it as jog velocities
(`c.JogVelocity`, a `Jog` on the wire) every `period_s`, each aimed to reach the profile's position at the
next send: our MoveTo is point-to-point (the slave plans a stop at every target), so a stream of move
targets would trail by a braking distance, while a jog is a velocity the slave integrates as it comes.

Commanded position: what the console asked for, the integral of the velocities it sent over their send
times (each acts until the next one, at most its validity), from where the axis stood. Measured: the
slave's encoder in its joint telemetry, on the slave's clock. Both are UNIX time; with the bundled
simulator they are one host's clock (a slave elsewhere needs synchronised clocks, or the delay carries
the offset). Error = measured − commanded at each telemetry sample; the delay is the shift of the
commanded curve that best explains the measured one (least squares), and the same against the slave's
own trajectory (`commanded` in its telemetry) tells the link's share from the drive's.

`TrackingTrial` is Qt-free and driven by its host's loop (`step()` every ~10 ms): the CLI's loop
(`run_headless`), or a timer in the GUI's Trials page. It refuses to start without control of a homed,
READY robot; it stops on its own when the robot leaves READY/MOVING (E-STOP, protective stop...), when
control is lost or when the slave refuses one of its commands.
"""

from __future__ import annotations

import gc
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from console import commands as c
from console import logs
from console.model import Permission
from console.report import Figure, Result, Series, Table
from console.wire import protocol as p

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Profile:
    """Reciprocating motion of one axis: `strokes` strokes start → end → start ... over `duration_s`,
    each a trapezoidal velocity profile with `ramp_s` of constant acceleration at both ends."""

    axis: str
    start: float
    end: float
    strokes: int
    duration_s: float
    ramp_s: float
    seed_range: tuple[float, float] | None = None  # the seed's measured error range, axis units

    def __post_init__(self) -> None:
        if self.strokes < 1 or not 0 < 2 * self.ramp_s <= self.stroke_s:
            raise ValueError(f"{self.axis} profile: need strokes >= 1 and 0 < 2 ramp <= stroke time")

    @property
    def stroke_s(self) -> float:
        return self.duration_s / self.strokes

    @property
    def speed(self) -> float:
        """Cruise speed, units/s."""
        return abs(self.end - self.start) / (self.stroke_s - self.ramp_s)

    @property
    def accel(self) -> float:
        return self.speed / self.ramp_s

    def position(self, t) -> np.ndarray:
        """The profile's position at `t` seconds from its start (held at the ends outside)."""
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration_s)
        T, r, v, a = self.stroke_s, self.ramp_s, self.speed, self.accel
        k = np.minimum(np.floor(t / T), self.strokes - 1)
        u = t - k * T
        length = abs(self.end - self.start)
        s = np.where(u < r, 0.5 * a * u * u,
                     np.where(u < T - r, 0.5 * a * r * r + v * (u - r), length - 0.5 * a * (T - u) ** 2))
        sign = math.copysign(1.0, self.end - self.start)
        return np.where(k % 2 == 0, self.start + sign * s, self.end - sign * s)

    def describe(self, unit: str) -> str:
        return (f"{self.axis} {self.start:g} → {self.end:g} {unit} and back, {self.strokes} strokes in "
                f"{self.duration_s:g} s (cruise {self.speed:.3g} {unit}/s)")


# The seed's trial; the quick one keeps its cruise speeds on short strokes, so its ranges compare.
SEED_TRIAL = (
    Profile("rotation", 0.0, 180.0, strokes=4, duration_s=40.0, ramp_s=1.0, seed_range=(-0.472, 0.365)),
    Profile("axial", 0.0, 210.0, strokes=2, duration_s=30.0, ramp_s=1.0, seed_range=(-0.06, 0.06)),
)
QUICK_TRIAL = (
    Profile("rotation", 0.0, 30.0, strokes=2, duration_s=4.0, ramp_s=0.5, seed_range=(-0.472, 0.365)),
    Profile("axial", 0.0, 22.5, strokes=2, duration_s=4.0, ramp_s=0.5, seed_range=(-0.06, 0.06)),
)


def trial_profiles(quick: bool = False, axes: tuple[str, ...] = ("rotation", "axial")) -> tuple[Profile, ...]:
    return tuple(pr for pr in (QUICK_TRIAL if quick else SEED_TRIAL) if pr.axis in axes)


# -- analysis (pure) ---------------------------------------------------------------------------------
def commanded_knots(sent: np.ndarray, velocity: np.ndarray, validity_s: float, p0: float,
                    until: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The commanded position as a piecewise-linear curve (times, positions): jog i, sent at `sent[i]`
    with `velocity[i]`, acts until the next jog or for `validity_s`, whichever is first; from `p0`."""
    sent = np.asarray(sent, dtype=float)
    velocity = np.asarray(velocity, dtype=float)
    if len(sent) == 0:
        return np.array([0.0 if until is None else until]), np.array([p0])
    if np.any(np.diff(sent) < 0):
        raise ValueError("jog send times must ascend")
    gaps = np.append(np.diff(sent), np.inf)
    acts = np.minimum(gaps, validity_s)
    starts = p0 + np.concatenate(([0.0], np.cumsum(velocity * acts)[:-1]))
    t = np.column_stack((sent, sent + acts)).ravel()
    x = np.column_stack((starts, starts + velocity * acts)).ravel()
    if until is not None and until > t[-1]:
        t, x = np.append(t, until), np.append(x, x[-1])
    return t, x


@dataclass
class Tracking:
    """Error figures of one axis (axis units; delays in ms)."""

    samples: int
    error_min: float
    error_max: float
    error_rms: float
    delay_ms: float  # command → measured motion
    residual_min: float  # error left once the commanded curve is shifted by the delay
    residual_max: float
    residual_rms: float


def best_delay(t: np.ndarray, measured: np.ndarray, t_cmd: np.ndarray, p_cmd: np.ndarray,
               search_s: tuple[float, float] = (-0.1, 0.5)) -> float:
    """The shift D (seconds) minimising the sum of (measured(t) − commanded(t − D))²: a 5 ms grid on
    ≤ 2000 of the samples, a 0.5 ms grid around its best on all, then golden-section search to 1 µs.
    Coarse first, so a 40 s run at 250 Hz takes ~20 ms (it runs on the GUI thread between runs)."""
    def cost(d: float, every: int = 1) -> float:
        r = measured[::every] - np.interp(t[::every] - d, t_cmd, p_cmd)
        return float((r * r).sum())  # not np.dot: BLAS threads cost 4x here

    def best_of(grid: np.ndarray, every: int = 1) -> float:
        return float(grid[int(np.argmin([cost(d, every) for d in grid]))])

    d = best_of(np.arange(search_s[0], search_s[1] + 1e-9, 0.005), max(1, len(t) // 2000))
    d = best_of(np.arange(d - 0.005, d + 0.005 + 1e-9, 0.0005))
    lo, hi = d - 0.0005, d + 0.0005
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    while hi - lo > 1e-6:
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    return 0.5 * (lo + hi)


def analyse(t: np.ndarray, measured: np.ndarray, t_cmd: np.ndarray, p_cmd: np.ndarray) -> Tracking:
    """Error = measured − commanded at the measured samples (commanded interpolated), and the delay."""
    t, measured = np.asarray(t, dtype=float), np.asarray(measured, dtype=float)
    if len(t) < 3:
        raise ValueError(f"only {len(t)} telemetry samples: nothing to analyse")
    error = measured - np.interp(t, t_cmd, p_cmd)
    delay = best_delay(t, measured, t_cmd, p_cmd)
    residual = measured - np.interp(t - delay, t_cmd, p_cmd)

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x * x)))

    return Tracking(len(t), float(error.min()), float(error.max()), rms(error), delay * 1e3,
                    float(residual.min()), float(residual.max()), rms(residual))


# -- the run -------------------------------------------------------------------------------------------
@dataclass
class AxisRun:
    """One profile's data: the jogs sent and the telemetry received, UNIX seconds."""

    profile: Profile
    unit: str
    p0: float = 0.0  # commanded position at the first jog (the axis's commanded position then)
    t0: float = 0.0  # the profile's start
    t_end: float = 0.0  # the last jog (velocity 0)
    sent: list[float] = field(default_factory=list)
    velocity: list[float] = field(default_factory=list)
    stamp: list[float] = field(default_factory=list)
    measured: list[float] = field(default_factory=list)
    slave_commanded: list[float] = field(default_factory=list)  # the slave's trajectory
    x_last: float = 0.0  # commanded position at the newest jog's send
    tracking: Tracking | None = None
    link_delay_ms: float = float("nan")  # console command → the slave's trajectory

    def knots(self, validity_s: float) -> tuple[np.ndarray, np.ndarray]:
        return commanded_knots(np.array(self.sent), np.array(self.velocity), validity_s, self.p0,
                               until=self.stamp[-1] if self.stamp else None)

    def window(self, settle_s: float) -> np.ndarray:
        """The telemetry samples from the profile's start to `settle_s` after its last jog."""
        s = np.array(self.stamp)
        return (s >= self.t0) & (s <= self.t_end + settle_s)

    def finish(self, validity_s: float, settle_s: float) -> None:
        t_cmd, p_cmd = self.knots(validity_s)
        inside = self.window(settle_s)
        t = np.array(self.stamp)[inside]
        self.tracking = analyse(t, np.array(self.measured)[inside], t_cmd, p_cmd)
        self.link_delay_ms = best_delay(t, np.array(self.slave_commanded)[inside], t_cmd, p_cmd) * 1e3


class TrialResults:
    """What a trial leaves: its runs and how they were commanded, its outcome, its recording. A live
    `TrackingTrial` is one; `load_recording` makes one from a recording alone."""

    runs: list[AxisRun]
    validity_s: float  # how long each jog acts at most
    settle_s: float  # telemetry kept after a run's last jog
    dwell_s: float  # rest before a run's first jog
    state: str  # "done", "stopped" (or "running", "idle" for a live trial)
    message: str
    recording: Path | None = None
    recording_error: str = ""

    def numbers(self) -> dict:
        out: dict = {"state": self.state, "message": self.message}
        for r in self.runs:
            if r.tracking is None:
                continue
            pr = r.profile
            out[pr.axis] = {
                "unit": r.unit, **{k: round(v, 6) if isinstance(v, float) else v for k, v in asdict(r.tracking).items()},
                "link_delay_ms": round(r.link_delay_ms, 3), "stroke": [pr.start, pr.end], "strokes": pr.strokes,
                "duration_s": pr.duration_s, "cruise_speed": round(pr.speed, 6),
                "seed_range": list(pr.seed_range) if pr.seed_range else None,
            }
        if self.recording is not None:
            out["recording"] = str(self.recording)
        if self.recording_error:
            out["recording_error"] = self.recording_error
        return out

    def run_numbers(self) -> list[dict]:
        """What the recording needs to analyse the trial again: each run's profile, start and end."""
        return [{"profile": asdict(r.profile), "unit": r.unit, "p0": r.p0, "t0": r.t0, "t_end": r.t_end}
                for r in self.runs]


def can_start(model, profiles: tuple[Profile, ...]) -> Permission:
    """May a trial of `profiles` start now? Only with control of a homed, READY robot."""
    m = model
    if not m.has_control:
        return Permission(False, "take control of the robot first")
    if m.state != p.State.READY.value:
        return Permission(False, f"the robot must be READY (it is {m.state.replace('_', ' ')})")
    if not m.status.homed:
        return Permission(False, "home the robot first")
    missing = [pr.axis for pr in profiles if pr.axis not in m.limits]
    if missing:
        return Permission(False, f"no robot info for {', '.join(missing)}")
    return Permission(True)


class TrackingTrial(TrialResults):
    """The profiles one after another on a ConsoleModel. Host: call `step()` every ~`period_s` (and the
    model's `poll()` as usual). `state`: idle → running (`phase`: preparing, dwell, running, settling per
    axis) → done, or stopped with `message` saying why."""

    def __init__(self, model, profiles: tuple[Profile, ...], *, period_s: float = 0.01, settle_s: float = 0.5,
                 dwell_s: float = 0.3, prepare_speed: float = 0.5, record_to: Path | None = None,
                 clock=time.time):
        if not profiles:
            raise ValueError("a trial needs at least one profile")
        self.model = model
        self.profiles = profiles
        self.period_s, self.settle_s, self.dwell_s = period_s, settle_s, dwell_s
        self.prepare_speed = prepare_speed
        self.record_to = record_to
        self.recording: Path | None = None  # the MCAP file this trial went to
        self.recording_error = ""  # why that recording failed ("" if it did not)
        self._recorder = None  # our own recorder once stopped: it completes the file in the background
        self._own_recording = False
        self._clock = clock
        self.state = "idle"
        self.phase = "idle"
        self.message = ""
        self.runs: list[AxisRun] = []
        self._index = 0
        self._phase_t = 0.0
        self._deadline = 0.0
        self._seen = model.history.count  # history samples already looked at
        self._refusal_at_start = None
        self._target: dict[str, float] = {}
        self._pending: tuple[list, list, list] = ([], [], [])  # the dwell's telemetry, before its run exists
        self.validity_s = model.cfg.jog_validity_ms * 1e-3

    # -- what the host asks -------------------------------------------------------------------------
    def can_start(self) -> Permission:
        if self.state == "running":
            return Permission(False, "a trial is running")
        return can_start(self.model, self.profiles)

    @property
    def current_axis(self) -> str:
        return self.profiles[min(self._index, len(self.profiles) - 1)].axis

    @property
    def recording_complete(self) -> bool:
        """The trial's own recording is a complete file (or the trial went into the operator's)."""
        rec = self._recorder
        if rec is not None and rec.state == "error":
            self.recording_error = rec.message
        return rec is None or rec.state != "recording"

    @property
    def finished(self) -> bool:
        return self.state in ("done", "stopped")

    @property
    def total_s(self) -> float:
        return sum(pr.duration_s for pr in self.profiles)

    @property
    def progress(self) -> float:
        """0..1 over the profiles' motion time."""
        if self.state == "done":
            return 1.0
        done = sum(pr.duration_s for pr in self.profiles[: self._index])
        if self.phase == "running" and self._index < len(self.profiles):
            done += min(self._clock() - self.runs[-1].t0, self.profiles[self._index].duration_s)
        elif self.phase == "settling":
            done += self.profiles[self._index].duration_s
        return done / self.total_s

    def start(self) -> None:
        perm = self.can_start()
        if not perm:
            raise RuntimeError(f"cannot start the trial: {perm.reason}")
        m = self.model
        if self.record_to is not None and not m.recording:
            self.recording = m.start_recording(self.record_to).path
            self._own_recording = True
        elif m.recording:
            self.recording = m.recorder.path  # the operator's recording goes on and holds the trial
        self.state, self.message, self.runs, self._index = "running", "", [], 0
        self._seen = m.history.count
        self._refusal_at_start = m.status.last_refusal
        log.info("tracking trial: %s", "; ".join(pr.describe(m.limits[pr.axis].unit) for pr in self.profiles))
        self._enter("preparing")

    def stop(self, reason: str = "stopped by the operator") -> None:
        if self.state != "running":
            return
        if self.phase in ("preparing", "dwell", "running", "settling") and self.model.permission("jog"):
            # a zero velocity stops these axes whatever they do (a move to the start included)
            self.model.submit(c.JogVelocity({a: 0.0 for a in {**self._target, self.profiles[self._index].axis: 0}}))
        self.state, self.phase, self.message = "stopped", "stopped", reason
        log.warning("tracking trial stopped: %s", reason)
        self._close_recording()

    def step(self) -> None:
        if self.state != "running":
            return
        why = self._why_not_running()
        if why:
            self.stop(why)
            return
        now = self._clock()
        self._collect()
        pr = self.profiles[self._index]
        if self.phase == "preparing":
            if self._at_start(pr):
                self._enter("dwell")
            elif now > self._deadline:
                self.stop(f"{pr.axis} did not reach its start {pr.start:g} in time")
        elif self.phase == "dwell":
            if now - self._phase_t >= self.dwell_s:
                self._begin_run(pr, now)
        elif self.phase == "running":
            run = self.runs[-1]
            gap = now - run.sent[-1]
            if gap > self.validity_s:  # the slave let the jog lapse and braked: not what was commanded
                self.stop(f"the console sent no jog for {gap * 1e3:.0f} ms (a jog acts {self.validity_s * 1e3:.0f} ms): "
                          "this thread was held up, the run is void")
            elif now - run.t0 >= pr.duration_s:
                run.t_end = self._send(run, now, 0.0)
                self._enter("settling")
            else:
                aim = float(pr.position(now - run.t0 + self.period_s))
                vmax = self.model.limits[pr.axis].max_speed
                self._send(run, now, max(-vmax, min(vmax, (aim - self._commanded_now(run, now)) / self.period_s)))
        elif self.phase == "settling":
            run = self.runs[-1]
            if now - run.t_end >= self.settle_s and run.stamp and run.stamp[-1] >= run.t_end + self.settle_s:
                run.finish(self.validity_s, self.settle_s)
                self._index += 1
                if self._index < len(self.profiles):
                    self._enter("preparing")
                else:
                    self._done()

    # -- internals ------------------------------------------------------------------------------------
    def _why_not_running(self) -> str:
        m = self.model
        if not m.connected:
            return "lost the connection to the robot"
        if not m.has_control:
            return f"lost control of the robot (held by {m.holder or 'nobody'})"
        if m.state not in (p.State.READY.value, p.State.MOVING.value):
            return f"robot {m.state.replace('_', ' ')}: {m.status.reason}"
        r = m.status.last_refusal
        if r is not None and r != self._refusal_at_start and r.master == m.master_id:
            return f"the robot refused: {r.reason}"
        return ""

    def _enter(self, phase: str) -> None:
        self.phase, self._phase_t = phase, self._clock()
        if phase == "preparing":
            pr = self.profiles[self._index]
            m = self.model
            target = {pr.axis: pr.start}
            if "bend" in m.limits and pr.axis != "bend":
                target["bend"] = 0.0  # the scope straight: the trial moves one axis, nothing touches a wall
            far = max(abs(m.axes[a].measured - x) / (m.limits[a].max_speed * self.prepare_speed)
                      for a, x in target.items()) if m.axes else 0.0
            self._deadline = self._phase_t + far + 5.0
            self._target = target
            m.submit(c.MoveAxes(target, self.prepare_speed))

    def _at_start(self, pr: Profile) -> bool:
        m = self.model
        if m.state != p.State.READY.value:
            return False
        for axis, x in self._target.items():
            a = m.axes.get(axis)
            if a is None or abs(a.commanded - x) > 1e-9 or abs(a.measured - x) > m.limits[axis].resolution:
                return False
        return True

    def _begin_run(self, pr: Profile, now: float) -> None:
        a = self.model.axes[pr.axis]
        run = AxisRun(pr, self.model.limits[pr.axis].unit, p0=a.commanded, t0=now, x_last=a.commanded)
        # the dwell's samples stay in: the plots show the axis at rest before the motion
        run.stamp, run.measured, run.slave_commanded = self._pending
        self._pending = ([], [], [])
        self.runs.append(run)
        self.phase, self._phase_t = "running", now
        run.t0 = self._send(run, now, (float(pr.position(self.period_s)) - run.p0) / self.period_s)

    def _send(self, run: AxisRun, now: float, v: float) -> float:
        """Ask for `v`; log what left on the wire (its send time, and the velocity it carried for the axis,
        held buttons included); return that send time."""
        m, axis = self.model, run.profile.axis
        before = m.last_jog
        m.submit(c.JogVelocity({axis: v}))
        jog = m.last_jog
        if jog is None or jog is before:  # nothing left (link down): the next step stops the trial
            return now
        run.x_last = self._commanded_now(run, jog.header.sent)
        run.sent.append(jog.header.sent)
        run.velocity.append(jog.velocity.get(axis, 0.0))
        return jog.header.sent

    def _commanded_now(self, run: AxisRun, now: float) -> float:
        """Where the jogs sent so far put the command at `now` (as commanded_knots, one jog at a time)."""
        if not run.sent:
            return run.p0
        return run.x_last + run.velocity[-1] * min(now - run.sent[-1], self.validity_s)

    def _collect(self) -> None:
        """Take the telemetry samples that arrived since the last step (from the model's history)."""
        axis = self.profiles[self._index].axis
        h = self.model.history
        new, self._seen = h.count - self._seen, h.count
        if new <= 0:
            return
        w = h.window(axis, math.inf)  # every sample it holds (views): the newest `new` are ours
        stamps, cmd, meas = w.stamp[-new:].tolist(), w.commanded[-new:].tolist(), w.measured[-new:].tolist()
        if self.phase == "dwell":
            s, mm, cc = self._pending
            self._pending = (s + stamps, mm + meas, cc + cmd)
        elif self.phase in ("running", "settling"):
            run = self.runs[-1]
            run.stamp += stamps
            run.measured += meas
            run.slave_commanded += cmd

    def _done(self) -> None:
        self.state, self.phase = "done", "done"
        self.message = "; ".join(
            f"{r.profile.axis}: error {r.tracking.error_min:+.3f} … {r.tracking.error_max:+.3f} {r.unit}, "
            f"delay {r.tracking.delay_ms:.1f} ms" for r in self.runs)
        log.info("tracking trial done: %s", self.message)
        self._close_recording()

    def _close_recording(self) -> None:
        m = self.model
        if self._own_recording and m.recorder.state == "error":
            self.recording_error = m.recorder.message
        if m.recording:
            m.recorder.add_metadata("trial", {"state": self.state, "message": self.message, "numbers": self.numbers(),
                                              "runs": self.run_numbers(), "validity_s": self.validity_s,
                                              "settle_s": self.settle_s, "dwell_s": self.dwell_s})
        if self._own_recording:
            self._recorder = m.recorder
            m.stop_recording(wait_s=0.0)  # the host's thread does not wait for the file's index
            self._own_recording = False

    # -- results ----------------------------------------------------------------------------------------
# -- report -------------------------------------------------------------------------------------------
_COMMANDED, _MEASURED, _ERROR, _SEED = "#ff7f0e", "#1f77b4", "#9467bd", "#7f7f7f"
AXIS_TITLES = {"rotation": "Radial rotation", "axial": "Axial movement"}


def report(trial: TrialResults) -> Result:
    """Tables (per axis: every telemetry sample; a summary), the seed's plots per axis (commanded and
    measured against time, error against time, error against commanded position) and summary.md."""
    tables, figures, rows = [], [], []
    for r in trial.runs:
        if r.tracking is None:
            continue
        pr, tr, u = r.profile, r.tracking, r.unit
        t_cmd, p_cmd = r.knots(trial.validity_s)
        t = np.array(r.stamp)
        measured = np.array(r.measured)
        commanded = np.interp(t, t_cmd, p_cmd)
        error = measured - commanded
        rel = t - r.t0
        name, title = f"tracking-{pr.axis}", AXIS_TITLES.get(pr.axis, pr.axis)
        tables.append(Table(name, ["t_s", "commanded", "measured", "error", "slave_commanded"],
                            np.column_stack((rel, commanded, measured, error, r.slave_commanded))))
        shown = (t_cmd >= t[0]) & (t_cmd <= t[-1])
        figures.append(Figure(f"{name}-position", f"{title}: commanded and measured", "time (s)",
                              f"{pr.axis} ({u})", [Series("commanded", t_cmd[shown] - r.t0, p_cmd[shown],
                                                          color=_COMMANDED, width=4.0),
                                                   Series("measured", rel, measured, color=_MEASURED, width=1.5)],
                              y_si_prefix=False))
        seed = []
        if pr.seed_range:
            span = np.array([rel[0], rel[-1]])
            seed = [Series("seed's range", span, np.full(2, pr.seed_range[0]), color=_SEED, width=1.0),
                    Series("", span, np.full(2, pr.seed_range[1]), color=_SEED, width=1.0)]
        figures.append(Figure(f"{name}-error", f"{title}: error = measured − commanded", "time (s)",
                              f"error ({u})", [Series("error", rel, error, color=_ERROR, width=1.5), *seed],
                              y_si_prefix=False))
        inside = r.window(trial.settle_s)
        figures.append(Figure(f"{name}-hysteresis", f"{title}: error against commanded position",
                              f"commanded {pr.axis} ({u})", f"error ({u})",
                              [Series("error", commanded[inside], error[inside], color=_ERROR, width=1.5)],
                              y_si_prefix=False))
        seed_lo, seed_hi = pr.seed_range or (float("nan"), float("nan"))
        rows.append([pr.axis, u, tr.samples, tr.error_min, tr.error_max, tr.error_rms, tr.delay_ms,
                     r.link_delay_ms, tr.residual_min, tr.residual_max, tr.residual_rms, seed_lo, seed_hi])
    tables.append(Table("tracking-summary", ["axis", "unit", "samples", "error_min", "error_max", "error_rms",
                                             "delay_ms", "link_delay_ms", "residual_min", "residual_max",
                                             "residual_rms", "seed_min", "seed_max"], rows))
    return Result("tracking", summary_markdown(trial), tables, figures, trial.numbers())


def summary_markdown(trial: TrialResults) -> str:
    lines = ["# Tracking performance trial", "",
             "The seed's robotic performance verification through the whole stack (console → zenoh → slave → "
             "telemetry): error = measured − commanded, where commanded is the integral of the jog velocities "
             "the console sent and measured is the slave's encoder.", ""]
    if trial.state != "done":
        lines += [f"**Not completed: {trial.message}**", ""]
    lines += ["| motion | stroke | duration | cruise speed | error range | RMS | delay (link) | "
              "error with the delay removed | seed's range |", "|---|---|---|---|---|---|---|---|---|"]
    for r in trial.runs:
        if r.tracking is None:
            continue
        pr, tr, u = r.profile, r.tracking, r.unit
        seed = f"{pr.seed_range[0]:g} to {pr.seed_range[1]:g} {u}" if pr.seed_range else "—"
        lines.append(f"| {AXIS_TITLES.get(pr.axis, pr.axis)} | {pr.start:g} → {pr.end:g} {u}, {pr.strokes} strokes | "
                     f"{pr.duration_s:g} s | {pr.speed:.3g} {u}/s | {tr.error_min:+.3f} to {tr.error_max:+.3f} {u} | "
                     f"{tr.error_rms:.3f} {u} | {tr.delay_ms:.1f} ms ({r.link_delay_ms:.2f} ms) | "
                     f"{tr.residual_min:+.4f} to {tr.residual_max:+.4f} {u} | {seed} |")
    lines += ["", "Delay: the shift of the commanded curve that best fits the measured one (least squares); in "
              "brackets the same against the slave's own trajectory, i.e. the link's share; the rest is the "
              "drive's lag. With the delay removed what is left is encoder quantisation and jitter.", ""]
    if trial.recording is not None:
        failed = f" — **failed: {trial.recording_error}**" if trial.recording_error else ""
        lines += [f"Recording: `{trial.recording}`{failed}", ""]
    for r in trial.runs:
        if r.tracking is not None:
            name = f"tracking-{r.profile.axis}"
            lines += [f"![{name}]({name}-position.png)", "", f"![{name}]({name}-error.png)", "",
                      f"![{name}]({name}-hysteresis.png)", ""]
    return "\n".join(lines)


# -- the recording, analysed again ----------------------------------------------------------------------
class RecordedTrial(TrialResults):
    def __init__(self, path: Path, meta: dict[str, str]):
        import json

        self.recording = path
        self.state, self.message = meta["state"], meta["message"]
        self.validity_s, self.settle_s, self.dwell_s = (json.loads(meta[k]) for k in ("validity_s", "settle_s", "dwell_s"))
        self.runs = []
        for r in json.loads(meta["runs"]):
            pr = r["profile"]
            profile = Profile(**{**pr, "seed_range": tuple(pr["seed_range"]) if pr["seed_range"] else None})
            self.runs.append(AxisRun(profile, r["unit"], p0=r["p0"], t0=r["t0"], t_end=r["t_end"]))


def load_recording(path: str | Path) -> RecordedTrial:
    """A trial from its MCAP recording alone: the jogs (/cmd/jog) of the console that ran it, the telemetry
    (/state/joints) and the "trial" metadata record (profiles, start and end of each run); every run
    analysed again as it was live."""
    import msgspec

    from console.recording.recorder import Contents, stream

    path = Path(path)
    contents = Contents()
    jogs, joints = [], []
    for msg in stream(path, contents):
        topic = contents.channels[msg.channel_id].topic
        if topic == "/cmd/jog":
            jogs.append(msgspec.json.decode(msg.data, type=p.Jog))
        elif topic == "/state/joints":
            joints.append(msgspec.json.decode(msg.data, type=p.JointState))
    meta = {m.name: m.metadata for m in contents.metadata}
    if "trial" not in meta:
        raise ValueError(f"{path}: no trial in this recording (no \"trial\" metadata record; cut short?)")
    master = meta["session"]["master_id"]
    trial = RecordedTrial(path, meta["trial"])
    for run in trial.runs:
        axis = run.profile.axis
        for j in jogs:  # the last one (velocity 0) leaves just after t_end was taken
            if j.header.master == master and run.t0 <= j.header.sent <= run.t_end:
                run.sent.append(j.header.sent)
                run.velocity.append(j.velocity.get(axis, 0.0))
        for js in joints:
            if run.t0 - trial.dwell_s <= js.stamp <= run.t_end + trial.settle_s:
                a = next(a for a in js.axes if a.name == axis)
                run.stamp.append(js.stamp)
                run.measured.append(a.measured)
                run.slave_commanded.append(a.commanded)
        if run.stamp:
            run.finish(trial.validity_s, trial.settle_s)
    return trial


# -- headless: the bundled simulator, the trial, the files ---------------------------------------------
def default_out_dir(now: float | None = None) -> Path:
    """<per-user data folder>/trials/YYYYMMDD-HHMMSS (beside the recordings)."""
    return logs.user_recordings_dir().parent / "trials" / time.strftime("%Y%m%d-%H%M%S", time.localtime(now))


def drive(model, until, timeout_s: float, what: str, step=None, period_s: float = 0.01) -> None:
    """Poll the model (and step `step`) every `period_s`, as a GUI's timers would, until `until()`."""
    end = time.monotonic() + timeout_s
    next_t = time.monotonic()
    while not until():
        if time.monotonic() > end:
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what} (robot {model.state})")
        model.poll()
        if step is not None:
            step()
        next_t += period_s
        time.sleep(max(0.0, next_t - time.monotonic()))


def _unused(path: Path) -> Path:
    """`path`, or path-2, path-3... if it exists (a recording is never overwritten)."""
    n, candidate = 1, path
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate


def run_headless(out: Path, quick: bool = False, sim_config: Path | None = None,
                 log_level: str = "WARNING") -> TrackingTrial:
    """Start the bundled simulator, take control, enable, home, run the trial recorded to
    `out/tracking.mcap`; return the finished trial (done, or stopped with its reason)."""
    from console.config import ConsoleConfig
    from console.wire.link import ZenohLink
    from console.model import ConsoleModel
    from console.simproc import free_port, start_simulator, stop_simulator

    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ConsoleConfig.load(robot_id="trial", connect=endpoint)
    sim = start_simulator(endpoint, cfg.robot_id, sim_config, log_level)
    model = ConsoleModel(cfg, ZenohLink(endpoint))
    gc.collect()
    gc.freeze()  # as the window does (ui.app.build_window): a long full collection would starve the heartbeats
    try:
        model.start()
        drive(model, lambda: model.has_control and model.status is not None, 60.0, "control of the simulator")
        model.submit(c.RequestAction(p.ActionName.ENABLE))
        drive(model, lambda: model.state == "READY", 10.0, "READY")
        model.submit(c.RequestAction(p.ActionName.HOME))
        drive(model, lambda: model.status.homed and model.state == "READY", 60.0, "homed")
        trial = TrackingTrial(model, trial_profiles(quick), record_to=_unused(out / "tracking.mcap"))
        trial.start()
        timeout = trial.total_s + 60.0 * len(trial.profiles)
        drive(model, lambda: trial.finished, timeout, "the trial", step=trial.step, period_s=trial.period_s)
        drive(model, lambda: trial.recording_complete, 60.0, "the recording to be written")
        return trial
    finally:
        model.close()
        stop_simulator(sim)
