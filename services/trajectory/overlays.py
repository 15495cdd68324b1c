"""Search motions added on top of the goal motion: an Archimedean spiral and a circle, in a plane.

Each is a pure function of the time since its start: an offset [m] and its velocity [m/s] in the base
frame. The path speed ramps up and down with a smoothstep over ``fade_s`` (so the velocity is
continuous); a cancel blends the offset itself to zero over ``fade_s`` with the same smoothstep.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def smoothstep(x: float) -> float:
    """``3x^2 - 2x^3`` on [0, 1]: zero slope at both ends."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _smoothstep_rate(x: float) -> float:
    return 6.0 * x * (1.0 - x) if 0.0 < x < 1.0 else 0.0


class SpeedRamp:
    """Distance along a path of length ``length_m`` at ``speed_m_s``, ramped up and down over ``ramp_s``."""

    def __init__(self, length_m: float, speed_m_s: float, ramp_s: float) -> None:
        self.length_m, self.speed = length_m, speed_m_s
        # Each ramp covers speed * ramp / 2; shorten the ramps when the path is shorter than both.
        self.ramp_s = min(ramp_s, length_m / speed_m_s) if length_m > 0 else 0.0
        self.duration_s = length_m / speed_m_s + self.ramp_s if length_m > 0 else 0.0

    def _up(self, t: float) -> tuple[float, float]:
        """Distance and speed of the ramp-up part at ``t`` in [0, ramp]."""
        if self.ramp_s <= 0.0:
            return self.speed * t, self.speed
        x = t / self.ramp_s
        return self.speed * self.ramp_s * (x ** 3 - 0.5 * x ** 4), self.speed * smoothstep(x)

    def at(self, t_s: float) -> tuple[float, float]:
        """Distance covered [m] and path speed [m/s] at ``t_s``."""
        if t_s <= 0.0:
            return 0.0, 0.0
        if t_s >= self.duration_s:
            return self.length_m, 0.0
        r = self.ramp_s
        if t_s < r:
            return self._up(t_s)
        if t_s <= self.duration_s - r:
            return self.speed * (t_s - 0.5 * r), self.speed
        d, v = self._up(self.duration_s - t_s)
        return self.length_m - d, v


def plane_basis(normal_base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``(e_a, e_b, n)``, right-handed, with ``e_a`` and ``e_b`` spanning the plane normal to ``n``."""
    n = np.asarray(normal_base, float)
    norm = float(np.linalg.norm(n))
    if not norm > 1e-9:
        raise ValueError("overlay normal must be a non-zero vector")
    n = n / norm
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    e_a = np.cross(helper, n)
    e_a /= np.linalg.norm(e_a)
    return e_a, np.cross(n, e_a), n


def spiral_arc_length(phi: float, pitch_m_rad: float) -> float:
    """Arc length of ``r = pitch * phi`` from 0 to ``phi`` [m]."""
    return 0.5 * pitch_m_rad * (phi * math.sqrt(1.0 + phi * phi) + math.asinh(phi))


def spiral_angle(arc_m: float, pitch_m_rad: float) -> float:
    """Inverse of ``spiral_arc_length`` by Newton's method (monotonic, converges in a few steps)."""
    if arc_m <= 0.0:
        return 0.0
    phi = math.sqrt(2.0 * arc_m / pitch_m_rad)  # the large-phi approximation s ~ pitch phi^2 / 2
    for _ in range(30):
        f = spiral_arc_length(phi, pitch_m_rad) - arc_m
        step = f / (pitch_m_rad * math.sqrt(1.0 + phi * phi))
        phi -= step
        if abs(step) < 1e-13:
            break
    return max(phi, 0.0)


@dataclass
class OverlaySample:
    offset_m: np.ndarray
    velocity_m_s: np.ndarray
    state: str
    """``fading_in``, ``on``, ``fading_out`` or ``off`` (finished: the offset is zero again)."""


class Overlay:
    """A spiral or circle offset over time, cancellable with a fade-out."""

    def __init__(self, kind: str, radius_m: float, speed_m_s: float, normal_base: np.ndarray, *,
                 ring_spacing_m: float | None = None, spiral_back: bool = False, turns: float | None = None,
                 fade_s: float = 0.5) -> None:
        self.kind, self.radius_m, self.speed, self.fade_s = kind, radius_m, speed_m_s, fade_s
        self.e_a, self.e_b, self.normal = plane_basis(normal_base)
        self._plane = (tuple(self.e_a.tolist()), tuple(self.e_b.tolist()))
        self.spiral_back, self.turns = spiral_back, turns
        self._cancel_at: float | None = None
        self._frozen: tuple[np.ndarray, np.ndarray] | None = None
        if kind == "spiral":
            if ring_spacing_m is None:
                raise ValueError("a spiral needs ring_spacing_m")
            self.pitch = ring_spacing_m / (2.0 * math.pi)
            self.phi_max = radius_m / self.pitch
            self.out_m = spiral_arc_length(self.phi_max, self.pitch)
            # Out, and back along the same curve: each leg ramps to rest so the turn-around has no jump.
            self.ramp = SpeedRamp(self.out_m, speed_m_s, fade_s)
        elif kind == "circle":
            length = math.inf if turns is None else 2.0 * math.pi * radius_m * turns
            self.ramp = None if turns is None else SpeedRamp(length, speed_m_s, fade_s)
            # The radius grows in along a smoothstep, whose peak rate is 1.5 R / fade: keep it <= speed.
            self.radial_fade_s = max(fade_s, 1.5 * radius_m / speed_m_s)
        else:
            raise ValueError(f"unknown overlay kind {kind!r}: use spiral or circle")

    @property
    def duration_s(self) -> float | None:
        """Time until the overlay ends by itself (a spiral back in, a circle of set turns), else None."""
        if self.kind == "spiral":
            return 2.0 * self.ramp.duration_s if self.spiral_back else None
        return None if self.ramp is None else self.ramp.duration_s + self.radial_fade_s

    @property
    def cancelled(self) -> bool:
        """A cancel started its fade-out."""
        return self._cancel_at is not None

    def cancel(self, t_s: float) -> None:
        """Start fading the offset out at ``t_s`` (time since the overlay's start)."""
        if self._cancel_at is None:
            self._cancel_at = t_s

    def _raw(self, t_s: float) -> tuple[np.ndarray, np.ndarray, str]:
        if self.kind == "spiral":
            return self._spiral(t_s)
        return self._circle(t_s)

    def _spiral(self, t_s: float) -> tuple[np.ndarray, np.ndarray, str]:
        leg = self.ramp.duration_s
        inward = self.spiral_back and t_s > leg
        arc, speed = self.ramp.at(2.0 * leg - t_s if inward else t_s)
        phi = spiral_angle(arc, self.pitch)
        r = self.pitch * phi
        c, s = math.cos(phi), math.sin(phi)
        # In the plane's axes (e_a, e_b): radial (c, s), tangent (-s, c); d/dphi of r(phi) (c, s) is
        # pitch * radial + r * tangent, and the velocity is its unit vector times the path speed (scalar maths:
        # this runs every step).
        da, db = self.pitch * c - r * s, self.pitch * s + r * c
        along = (-speed if inward else speed) / math.hypot(da, db)
        (ax, ay, az), (bx, by, bz) = self._plane
        offset = np.array((r * (c * ax + s * bx), r * (c * ay + s * by), r * (c * az + s * bz)))
        velocity = np.array((along * (da * ax + db * bx), along * (da * ay + db * by), along * (da * az + db * bz)))
        end = 2.0 * leg if self.spiral_back else leg
        if t_s < self.ramp.ramp_s:
            state = "fading_in"
        elif t_s >= end:
            state = "off" if self.spiral_back else "on"
        elif t_s > end - self.ramp.ramp_s:
            state = "fading_out"
        else:
            state = "on"
        return offset, velocity, state

    def _circle(self, t_s: float) -> tuple[np.ndarray, np.ndarray, str]:
        R, fade = self.radius_m, self.radial_fade_s
        if self.ramp is None:
            arc, speed = (self.speed * (t_s - 0.5 * fade), self.speed) if t_s >= fade else \
                SpeedRamp(math.inf, self.speed, fade)._up(t_s) if fade > 0 else (self.speed * t_s, self.speed)
            end = math.inf
        else:
            arc, speed = self.ramp.at(t_s)
            end = self.ramp.duration_s
        # The radius grows in over the fade, and shrinks out over a fade after the last turn.
        if fade > 0:
            g, dg = smoothstep(t_s / fade), _smoothstep_rate(t_s / fade) / fade
            if t_s > end:
                x = (t_s - end) / fade
                g, dg = 1.0 - smoothstep(x), -_smoothstep_rate(x) / fade
        else:
            g, dg = (1.0, 0.0) if t_s <= end else (0.0, 0.0)
        phi = arc / R
        radial = math.cos(phi) * self.e_a + math.sin(phi) * self.e_b
        tangent = -math.sin(phi) * self.e_a + math.cos(phi) * self.e_b
        offset = R * g * radial
        velocity = R * dg * radial + g * speed * tangent
        if t_s < fade:
            state = "fading_in"
        elif t_s > end + fade:
            state = "off"
        elif t_s > end:
            state = "fading_out"
        else:
            state = "on"
        return offset, velocity, state

    def sample(self, t_s: float) -> OverlaySample:
        offset, velocity, state = self._raw(t_s)
        if self._cancel_at is not None and t_s >= self._cancel_at:
            # Blend the offset to zero: o(t) * (1 - h(x)) with x the fade progress.
            x = (t_s - self._cancel_at) / self.fade_s if self.fade_s > 0 else 1.0
            if x >= 1.0:
                return OverlaySample(np.zeros(3), np.zeros(3), "off")
            w, dw = 1.0 - smoothstep(x), -_smoothstep_rate(x) / self.fade_s
            return OverlaySample(offset * w, velocity * w + offset * dw, "fading_out")
        return OverlaySample(offset, velocity, state)
