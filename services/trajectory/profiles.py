"""Scalar motion profiles along one path coordinate: position, velocity and acceleration over time.

``Trapezoid`` is the thesis' profile (eq. 2.13, and 2.14 when the move is too short to reach the
speed limit), generalised to a non-zero start velocity so a new goal can take over a moving
reference, and to a prescribed duration so synchronised plans end together. ``JerkLimited`` wraps
ruckig, which computes time-optimal jerk-limited profiles from any start state.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
import ruckig


class ProfileError(ValueError):
    """Limits or targets a profile cannot be planned with."""


@dataclass(frozen=True)
class Segment:
    t0_s: float
    x0: float
    v0: float
    a: float


class Trapezoid:
    """Constant-acceleration segments from ``(0, v0)`` to ``(distance, 0)``, ``|v| <= v_max``, ``|a| <= a_max``.

    The time-optimal shape accelerates (or brakes) toward a cruise speed, cruises, and brakes to rest;
    when ``v0`` points away from the target or is too fast to stop in time it first overshoots and
    comes back. Given ``duration_s`` longer than optimal, the cruise speed is lowered (acceleration kept)
    so the profile lasts exactly that long.
    """

    def __init__(self, distance: float, v0: float, v_max: float, a_max: float, duration_s: float | None = None) -> None:
        if not (v_max > 0.0 and a_max > 0.0) or not all(map(math.isfinite, (distance, v0, v_max, a_max))):
            raise ProfileError(f"trapezoid needs finite positive limits (v_max={v_max}, a_max={a_max})")
        self.distance, self.v_start, self.v_max, self.a_max = float(distance), float(v0), float(v_max), float(a_max)
        a = a_max
        d_stop = v0 * abs(v0) / (2.0 * a)
        self._sign = 1.0 if distance - d_stop >= -1e-12 else -1.0
        d, u0 = self._sign * distance, self._sign * v0  # normalised: target ahead, cruise positive
        self._d, self._u0 = d, u0
        v_peak = math.sqrt(max(a * d + 0.5 * u0 * u0, 0.0))
        v_cruise = min(v_peak, v_max)
        if u0 > v_max:
            v_cruise = min(v_cruise, v_max)
        self._build(v_cruise)
        self.optimal_duration_s = self.duration_s
        if duration_s is not None and duration_s > self.duration_s + 1e-12:
            self.stretch(duration_s)

    # The three phases in the normalised frame: to v_cruise, cruise, brake to rest.
    def _phases(self, v_cruise: float) -> tuple[float, float, float, float]:
        a, d, u0 = self.a_max, self._d, self._u0
        a1 = math.copysign(a, v_cruise - u0) if v_cruise != u0 else 0.0
        t1 = abs(v_cruise - u0) / a
        d1 = 0.5 * (v_cruise + u0) * t1
        t3 = v_cruise / a
        d3 = 0.5 * v_cruise * t3
        tc = max((d - d1 - d3) / v_cruise, 0.0) if v_cruise > 1e-15 else 0.0
        return a1, t1, tc, t3

    def _build(self, v_cruise: float, rest_s: float = 0.0) -> None:
        a1, t1, tc, t3 = self._phases(v_cruise)
        s = self._sign
        self.v_cruise = s * v_cruise
        self._segments: list[Segment] = []
        t, x, v = 0.0, 0.0, self.v_start
        for duration, acc in ((t1, s * a1), (tc, 0.0), (t3, -s * self.a_max)):
            if duration <= 0.0:
                continue
            self._segments.append(Segment(t, x, v, acc))
            x += v * duration + 0.5 * acc * duration * duration
            v += acc * duration
            t += duration
        self.duration_s = t + rest_s
        self._starts = [seg.t0_s for seg in self._segments]

    def stretch(self, duration_s: float) -> None:
        """Lower the cruise speed so the profile lasts ``duration_s`` (>= the optimal duration)."""
        a, d, u0 = self.a_max, self._d, self._u0
        v_cruise = None
        b = d + u0 * u0 / (2.0 * a)
        disc = (a * duration_s + u0) ** 2 - 4.0 * a * b
        if disc >= 0.0:
            root = 0.5 * ((a * duration_s + u0) - math.sqrt(disc))
            if root >= u0 - 1e-12 and root > 0.0:
                v_cruise = root
        if v_cruise is None and duration_s > u0 / a and u0 > 0.0:
            # Braking first to a slower cruise (the start is faster than needed).
            v_cruise = (d - u0 * u0 / (2.0 * a)) / (duration_s - u0 / a)
            if v_cruise <= 1e-15:
                v_cruise = None
        if v_cruise is None:
            self._build(self.v_cruise * self._sign if self._segments else 0.0, rest_s=duration_s - self.duration_s)
            return
        self._build(min(v_cruise, self.v_max))
        if duration_s > self.duration_s:
            self.duration_s = duration_s  # rounding: rest at the end

    def sample(self, t_s: float) -> tuple[float, float, float]:
        """Position, velocity, acceleration at ``t_s`` (clamped to the ends: at rest at the target after)."""
        if not self._segments or t_s <= 0.0:
            acc = self._segments[0].a if self._segments and t_s == 0.0 else 0.0
            return (0.0, self.v_start if self._segments else 0.0, acc) if t_s <= 0.0 else (self.distance, 0.0, 0.0)
        end = self._segments[-1]
        last_t = end.t0_s + (end.v0 / -end.a if end.a else 0.0)
        if t_s >= last_t:
            return self.distance, 0.0, 0.0
        seg = self._segments[bisect.bisect_right(self._starts, t_s) - 1]
        dt = t_s - seg.t0_s
        return seg.x0 + seg.v0 * dt + 0.5 * seg.a * dt * dt, seg.v0 + seg.a * dt, seg.a


class Still:
    """A coordinate that does not move (zero distance from rest)."""

    duration_s = 0.0
    optimal_duration_s = 0.0

    def sample(self, t_s: float) -> tuple[float, float, float]:
        return 0.0, 0.0, 0.0


class JerkLimited:
    """Several coordinates planned together by ruckig: time-optimal, jerk-limited, from any start state.

    ``synchronise``: all coordinates end together (ruckig's time synchronisation); otherwise each runs
    its own optimal profile. ``minimum_duration_s`` stretches the whole plan (synchronised plans).
    ``stop=True`` plans to rest with the position free (ruckig's velocity interface): a cancel.
    """

    def __init__(self, x0: np.ndarray, v0: np.ndarray, a0: np.ndarray, target: np.ndarray, v_max: np.ndarray,
                 a_max: np.ndarray, j_max: np.ndarray, *, synchronise: bool, minimum_duration_s: float | None = None,
                 stop: bool = False) -> None:
        n = len(x0)
        self.n = n
        otg = ruckig.Ruckig(n)
        inp = ruckig.InputParameter(n)
        inp.current_position, inp.current_velocity, inp.current_acceleration = list(x0), list(v0), list(a0)
        inp.target_position, inp.target_velocity, inp.target_acceleration = list(target), [0.0] * n, [0.0] * n
        # A start state beyond a (lowered) limit is brought back inside, not refused.
        inp.max_velocity = [float(max(v, abs(s))) for v, s in zip(v_max, v0, strict=True)]
        inp.max_acceleration = [float(max(a, abs(s))) for a, s in zip(a_max, a0, strict=True)]
        inp.max_jerk = [float(j) for j in j_max]
        inp.synchronization = ruckig.Synchronization.Time if synchronise else ruckig.Synchronization.No
        if stop:
            inp.control_interface = ruckig.ControlInterface.Velocity
        if minimum_duration_s is not None:
            inp.minimum_duration = float(minimum_duration_s)
        self._trajectory = ruckig.Trajectory(n)
        try:
            result = otg.calculate(inp, self._trajectory)
        except ValueError as exc:  # an error code the binding's Result enum does not name (e.g. -101)
            raise ProfileError(f"jerk-limited profile cannot be planned: ruckig error ({exc})") from None
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise ProfileError(f"jerk-limited profile cannot be planned: {result}")
        self.duration_s = float(self._trajectory.duration)
        self.durations_s = list(self._trajectory.independent_min_durations)
        self.final_position = np.asarray(self._trajectory.at_time(self.duration_s)[0])

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, v, a = self._trajectory.at_time(min(max(t_s, 0.0), self.duration_s))
        if t_s >= self.duration_s:
            return np.asarray(x), np.zeros(self.n), np.zeros(self.n)
        return np.asarray(x), np.asarray(v), np.asarray(a)
