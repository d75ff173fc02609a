"""The motion model of an emulated XM430-W350: a move's profile, planned with the firmware's formulas.

Motion in the position modes follows the firmware's velocity-based profile (e-Manual "Profile Velocity"):
with V = Profile Velocity (0.229 rpm) and A = Profile Acceleration (214.577 rev/min²), the acceleration
time is t1 = 64·V/A ms and deceleration starts at t2 = 64·Δpos/V ms, so a trapezoidal move lasts t1 + t2;
when t2 <= t1 the profile is triangular, A = 0 gives a rectangular profile and V = 0 moves at the Velocity
Limit. Drive Mode bit 2 selects the time-based profile (V = total time, A = acceleration time, in ms).

``plan_profile`` plans one move; ``Profile`` gives position, velocity and acceleration along it (the servo,
``lightdome.sim.servos.servo``, samples it lazily at the emulator's virtual time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PROFILE_STEP, PROFILE_RECTANGULAR, PROFILE_TRIANGULAR, PROFILE_TRAPEZOIDAL = 0, 1, 2, 3


@dataclass
class Profile:
    """One planned move. Times in ms of virtual time since ``t0`` (virtual seconds)."""

    t0: float
    start: float
    goal: int
    duration_ms: float
    accel_ms: float
    peak: float  # ticks per ms
    kind: int

    @property
    def distance(self) -> float:
        return abs(self.goal - self.start)

    def at(self, t: float) -> tuple[float, float]:
        """(position ticks, velocity ticks/ms) at virtual time ``t``."""
        tau = (t - self.t0) * 1000.0
        d, T, ta, vp = self.distance, self.duration_ms, self.accel_ms, self.peak
        sign = 1.0 if self.goal >= self.start else -1.0
        if tau <= 0:
            return self.start, 0.0
        if tau >= T:
            return float(self.goal), 0.0
        a = vp / ta if ta > 0 else 0.0
        if ta > 0 and tau < ta:
            s, v = 0.5 * a * tau * tau, a * tau
        elif tau < T - ta:
            s, v = 0.5 * vp * ta + vp * (tau - ta), vp
        else:
            rem = T - tau
            s, v = d - 0.5 * a * rem * rem, a * rem
        return self.start + sign * min(s, d), sign * v

    def acceleration(self, t: float) -> float:
        """|acceleration| in ticks/ms² at ``t`` (0 while cruising or stopped)."""
        tau = (t - self.t0) * 1000.0
        if self.accel_ms <= 0 or tau <= 0 or tau >= self.duration_ms:
            return 0.0
        if tau < self.accel_ms or tau > self.duration_ms - self.accel_ms:
            return self.peak / self.accel_ms
        return 0.0

    def time_at_position(self, position: float) -> float | None:
        """Virtual time at which the profile passes ``position`` (bisection; None if never)."""
        lo_pos, hi_pos = sorted((self.start, float(self.goal)))
        if not lo_pos <= position <= hi_pos:
            return None
        sign = 1.0 if self.goal >= self.start else -1.0
        lo, hi = self.t0, self.t0 + self.duration_ms / 1000.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if sign * (self.at(mid)[0] - position) < 0:
                lo = mid
            else:
                hi = mid
        return hi


def plan_profile(t0: float, start: float, goal: int, velocity: int, acceleration: int,
                 drive_mode: int, velocity_limit: int) -> Profile:
    """Plan a move with the firmware's formulas (see module docstring)."""
    d = abs(goal - start)
    if drive_mode & 0x04:  # time-based profile
        total = float(velocity)
        if total <= 0 or d == 0:
            return Profile(t0, start, goal, 0.0, 0.0, 0.0, PROFILE_STEP)
        accel = min(float(acceleration), total / 2.0)
        peak = d / (total - accel)
        kind = PROFILE_RECTANGULAR if accel == 0 else \
            PROFILE_TRIANGULAR if accel >= total / 2.0 else PROFILE_TRAPEZOIDAL
        return Profile(t0, start, goal, total, accel, peak, kind)
    kind = PROFILE_TRAPEZOIDAL
    v = velocity
    if v <= 0:
        v = velocity_limit if velocity_limit > 0 else 1023
        kind = PROFILE_STEP
    if d == 0:
        return Profile(t0, start, goal, 0.0, 0.0, 0.0, kind)
    t2 = 64.0 * d / v
    if acceleration <= 0:
        return Profile(t0, start, goal, t2, 0.0, v / 64.0,
                       PROFILE_RECTANGULAR if kind != PROFILE_STEP else kind)
    t1 = 64.0 * v / acceleration
    if t2 > t1:
        return Profile(t0, start, goal, t1 + t2, t1, v / 64.0, kind)
    # Triangular: Profile Velocity is never reached. Same acceleration a = A/4096 ticks/ms².
    a = acceleration / 4096.0
    ta = math.sqrt(d / a)
    return Profile(t0, start, goal, 2.0 * ta, ta, a * ta,
                   PROFILE_TRIANGULAR if kind != PROFILE_STEP else kind)

