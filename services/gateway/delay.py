"""A command delay line for the simulated robot: the torque computed for state k reaches the joints at step
k + steps + jitter_k (jitter_k uniform in 0..jitter_steps, seeded, so lockstep runs stay repeatable).

At each step the newest command that has arrived is applied (a late command never overtakes a newer one that
arrived before it); until the first arrives, zero overlay torque (the robot still compensates gravity).
"""

from __future__ import annotations

import numpy as np

from common.config import CommandDelayConfig


class CommandDelay:
    def __init__(self, config: CommandDelayConfig) -> None:
        self.steps, self.jitter = config.steps, config.jitter_steps
        self._rng = np.random.default_rng(config.seed)
        self._in_flight: list[tuple[int, int, np.ndarray]] = []  # (arrival step, sent step, torque)
        self._applied: tuple[int, np.ndarray] | None = None
        self._k = 0

    def __call__(self, tau_nm: np.ndarray) -> np.ndarray:
        """Send ``tau_nm`` now; return the torque [N m] to apply in this step."""
        extra = int(self._rng.integers(0, self.jitter + 1)) if self.jitter else 0
        self._in_flight.append((self._k + self.steps + extra, self._k, np.array(tau_nm, dtype=float)))
        arrived = [c for c in self._in_flight if c[0] <= self._k]
        self._in_flight = [c for c in self._in_flight if c[0] > self._k]
        for _, sent, tau in arrived:
            if self._applied is None or sent > self._applied[0]:
                self._applied = (sent, tau)
        self._k += 1
        return np.zeros_like(np.asarray(tau_nm, dtype=float)) if self._applied is None else self._applied[1]


def command_delay(config: CommandDelayConfig) -> CommandDelay | None:
    """The delay line when ``steps`` or ``jitter_steps`` is set, else None."""
    return CommandDelay(config) if config.steps or config.jitter_steps else None
