"""First-order filters with time constants in seconds, stepped with the measured dt."""

from __future__ import annotations

import math

import numpy as np

from common.geometry import slerp
from services.controller import kernel


def blend(tau_s: float, dt_s: float) -> float:
    """Share of the way to the target one step of ``dt_s`` covers: ``1 - exp(-dt/tau)``; 1 when ``tau = 0``.

    Exact for any dt, so a step response reaches 63.2% after one time constant whatever the rate.
    """
    if tau_s <= 0.0:
        return 1.0
    if dt_s <= 0.0:
        return 0.0
    return -math.expm1(-dt_s / tau_s)


class LowPass:
    """Vector first-order low-pass: ``x += blend(tau, dt) * (target - x)``."""

    def __init__(self, initial: np.ndarray, buffer: np.ndarray | None = None) -> None:
        """``buffer``: where the value lives (a view into a larger state array), else an array of its own."""
        if buffer is None:
            self.value = np.array(initial, dtype=float)
        else:
            buffer[:] = initial
            self.value = buffer
        self._delta = np.empty_like(self.value)

    def step(self, target: np.ndarray, tau_s: float, dt_s: float) -> np.ndarray:
        # value += blend * (target - value), in place: no temporaries on the control path.
        delta = np.subtract(target, self.value, out=self._delta)
        delta *= blend(tau_s, dt_s)
        self.value += delta
        return self.value


class PoseLowPass:
    """First-order filter on a pose: linear on position, slerp on orientation (w, x, y, z)."""

    def __init__(self, position_m: np.ndarray, quat_wxyz: np.ndarray,
                 buffer: np.ndarray | None = None) -> None:
        """``buffer`` (7): where position and quaternion live, as for ``LowPass``."""
        buffer = np.empty(7) if buffer is None else buffer
        self.position_m, self.quat_wxyz = buffer[0:3], buffer[3:7]
        self.reset(position_m, quat_wxyz)

    def reset(self, position_m: np.ndarray, quat_wxyz: np.ndarray) -> None:
        self.position_m[:] = position_m
        self.quat_wxyz[:] = quat_wxyz

    def step(self, position_m: np.ndarray, quat_wxyz: np.ndarray, tau_s: float, dt_s: float) -> None:
        a = blend(tau_s, dt_s)
        self.position_m += a * (position_m - self.position_m)
        if a >= 1.0:
            self.quat_wxyz[:] = quat_wxyz
        elif a > 0.0:
            if kernel.COMPILED:  # the same slerp, compiled (tests/test_fast_law.py compares the two)
                kernel.slerp_into(self.quat_wxyz, quat_wxyz, a, self.quat_wxyz)
            else:
                self.quat_wxyz[:] = slerp(self.quat_wxyz, quat_wxyz, a)
