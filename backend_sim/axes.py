"""One simulated drive axis: trajectory generator, soft limits, drive lag and encoder.

The trajectory (commanded position and velocity) is shaped by max speed and acceleration and
never leaves the soft limits: the velocity is capped so that the axis can always brake before a
limit. The drive follows the commanded position with a first-order lag (its position loop), and
the encoder quantizes what it reports.
"""

from __future__ import annotations

import math

from backend_sim.config import AxisConfig

_EPS_V = 1e-9


class Axis:
    def __init__(self, cfg: AxisConfig):
        self.cfg = cfg
        self.cmd_pos = cfg.start  # trajectory position
        self.cmd_vel = 0.0
        self.actual = cfg.start  # drive position (continuous)
        self.actual_vel = 0.0
        self.mode = "stop"  # "jog" (target velocity), "move" (target position) or "stop"
        self.jog_vel = 0.0
        self.jog_expires = 0.0
        self.move_target = cfg.start
        self.move_speed = cfg.max_speed
        self.decel_factor = 1.0  # >1 during an e-stop

    # -- requests ----------------------------------------------------------------------------
    def jog(self, velocity: float, expires: float) -> None:
        self.mode = "jog"
        self.jog_vel = max(-self.cfg.max_speed, min(self.cfg.max_speed, velocity))
        self.jog_expires = expires
        self.decel_factor = 1.0

    def move_to(self, target: float, speed_fraction: float) -> None:
        self.mode = "move"
        self.move_target = min(self.cfg.max, max(self.cfg.min, target))
        self.move_speed = self.cfg.max_speed * speed_fraction
        self.decel_factor = 1.0

    def stop(self, decel_factor: float = 1.0) -> None:
        self.mode = "stop"
        self.decel_factor = decel_factor

    # -- state --------------------------------------------------------------------------------
    @property
    def measured(self) -> float:
        q = self.cfg.resolution
        return min(self.cfg.max, max(self.cfg.min, round(self.actual / q) * q))

    @property
    def moving(self) -> bool:
        return abs(self.cmd_vel) > _EPS_V or (self.mode == "move" and self.cmd_pos != self.move_target)

    @property
    def at_min(self) -> bool:
        return self.cmd_pos <= self.cfg.min + 0.5 * self.cfg.resolution

    @property
    def at_max(self) -> bool:
        return self.cmd_pos >= self.cfg.max - 0.5 * self.cfg.resolution

    # -- integration --------------------------------------------------------------------------
    def step(self, dt: float, now: float, drives_on: bool) -> None:
        c = self.cfg
        accel = c.max_accel * (self.decel_factor if self.mode == "stop" else 1.0)
        if self.mode == "jog" and now > self.jog_expires:
            self.mode = "stop"  # an expired jog decelerates to a stop
        if self.mode == "jog":
            v_target = self.jog_vel
        elif self.mode == "move":
            d = self.move_target - self.cmd_pos
            if abs(d) <= 1e-12 and abs(self.cmd_vel) <= accel * dt:
                self.cmd_pos, self.cmd_vel, v_target = self.move_target, 0.0, 0.0
            else:
                # Brake so as to arrive: v <= sqrt(2 a d), lowered one step to land without overshoot.
                v_reach = math.sqrt(2.0 * accel * abs(d))
                v_target = math.copysign(min(self.move_speed, v_reach, abs(d) / dt), d)
        else:
            v_target = 0.0

        # Soft limits: never ask for more speed than can be shed before the limit.
        room_up = max(0.0, c.max - self.cmd_pos)
        room_down = max(0.0, self.cmd_pos - c.min)
        v_target = min(v_target, math.sqrt(2.0 * c.max_accel * room_up), room_up / dt)
        v_target = max(v_target, -math.sqrt(2.0 * c.max_accel * room_down), -room_down / dt)

        max_dv = accel * dt
        self.cmd_vel += max(-max_dv, min(max_dv, v_target - self.cmd_vel))
        new_pos = self.cmd_pos + self.cmd_vel * dt
        if new_pos >= c.max:
            new_pos, self.cmd_vel = c.max, min(0.0, self.cmd_vel)
        elif new_pos <= c.min:
            new_pos, self.cmd_vel = c.min, max(0.0, self.cmd_vel)
        self.cmd_pos = new_pos

        if drives_on:
            # Drive position loop: first-order lag behind the trajectory (exact discretization).
            prev = self.actual
            k = 1.0 - math.exp(-dt / (c.tracking_tau_ms * 1e-3))
            self.actual += (self.cmd_pos - self.actual) * k
            self.actual_vel = (self.actual - prev) / dt
        else:
            # Drives off: the axis stays where it is and the trajectory is re-seeded there.
            self.actual_vel = 0.0
            self.cmd_pos, self.cmd_vel = self.actual, 0.0
            if self.mode != "stop":
                self.mode = "stop"
