"""The estimate's output conditioning: a first-order low-pass in seconds and a continuous deadband."""

from __future__ import annotations

import math

import numpy as np


class LowPass:
    """Per-component first-order low-pass, ``x += (1 - exp(-dt / T)) (u - x)``; ``T = 0`` passes ``u`` through.

    Exact for any ``dt``, so the measured sample time is used. Starts at the first input (no start-up ramp).
    """

    def __init__(self, size: int, value: np.ndarray | None = None, started: np.ndarray | None = None) -> None:
        """``value`` (``size``) and ``started`` (1, nonzero once started): where the filter's state lives (views into
        a larger state array), else arrays of its own."""
        self.value = np.zeros(size) if value is None else value
        self._started = np.zeros(1) if started is None else started
        self._blend_for: tuple[float, bytes] | None = None
        self._blend = np.ones(size)

    @property
    def started(self) -> bool:
        return bool(self._started[0])

    @started.setter
    def started(self, on: bool) -> None:
        self._started[0] = 1.0 if on else 0.0

    def reset(self) -> None:
        self.value[:] = 0.0
        self.started = False

    def step(self, target: np.ndarray, time_constants_s: np.ndarray, dt_s: float) -> np.ndarray:
        if not self.started:
            self.value[:] = target
            self.started = True
            return self.value
        key = (dt_s, time_constants_s.tobytes())
        if key != self._blend_for:  # the blend depends on dt and T only: computed again when one changes
            blend = np.ones_like(self.value)
            positive = time_constants_s > 0.0
            blend[positive] = -np.expm1(-max(dt_s, 0.0) / time_constants_s[positive])
            self._blend, self._blend_for = blend, key
        self.value += self._blend * (target - self.value)
        return self.value


def deadband(vector: np.ndarray, width: float) -> np.ndarray:
    """Zero below the norm ``width``, unchanged above ``2 width``, a continuous ramp between.

    Unlike a subtracting deadband it leaves every value above ``2 width`` unbiased, and unlike a plain
    threshold it does not jump. Acts on the vector's norm, so it does not depend on the frame.
    """
    if width <= 0.0:
        return vector
    norm = math.sqrt(float(vector @ vector))  # what np.linalg.norm computes for a vector, without its overhead
    if norm >= 2.0 * width:
        return vector
    if norm <= width:
        return np.zeros_like(vector)
    return vector * (2.0 * (norm - width) / norm)
