"""The controller's output guards: finiteness, torque-rate limit [N m/s] and joint torque limits [N m]."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.controller import kernel


@dataclass
class GuardResult:
    tau_nm: np.ndarray
    rate_limited: bool
    torque_limited: bool
    non_finite: bool


class TorqueGuard:
    """Clamp each joint's overlay torque change to ``rate * dt`` and its value to the joint limit.

    The rate budget uses the measured dt, so the limit holds in N m/s at any control rate.
    A non-finite law output is replaced by the last safe torque moved toward zero.
    """

    def __init__(self, torque_limit_nm: np.ndarray, buffer: np.ndarray | None = None) -> None:
        """``buffer``: where the last torque lives (a view into a larger state array), else an array of its own."""
        self.torque_limit_nm = np.asarray(torque_limit_nm, dtype=float)
        self.last_nm = np.zeros_like(self.torque_limit_nm) if buffer is None else buffer
        self.last_nm[:] = 0.0

    def reset(self, tau_nm: np.ndarray | None = None) -> None:
        self.last_nm[:] = 0.0 if tau_nm is None else tau_nm

    def apply(self, tau_nm: np.ndarray, rate_limit_nm_s: float, dt_s: float,
              feedforward_nm: np.ndarray | None = None) -> GuardResult:
        """Guard the law's torque; ``feedforward_nm`` (model gravity, a smooth function of q) is added
        after the rate limit, so a controller that compensates gravity holds the arm from its first step."""
        step = rate_limit_nm_s * max(dt_s, 0.0)
        if kernel.COMPILED:  # the same rules in one compiled pass (tests/test_fast_law.py compares the two)
            has_ff = feedforward_nm is not None
            out = np.empty_like(self.last_nm)
            flags = kernel.torque_guard(tau_nm, feedforward_nm if has_ff else self.last_nm, has_ff, self.last_nm,
                                        self.torque_limit_nm, step, out)
            return GuardResult(out, bool(flags & 2), bool(flags & 4), bool(flags & 1))
        return self.apply_reference(tau_nm, step, feedforward_nm)

    def apply_reference(self, tau_nm: np.ndarray, step_nm: float, feedforward_nm: np.ndarray | None) -> GuardResult:
        """The guard's rules in NumPy, for a torque change budget of ``step_nm`` this step."""
        non_finite = not bool(np.all(np.isfinite(tau_nm)))
        if feedforward_nm is not None and not np.all(np.isfinite(feedforward_nm)):
            non_finite, feedforward_nm = True, None
        target = np.zeros_like(self.last_nm) if non_finite else tau_nm
        limited = np.clip(target, self.last_nm - step_nm, self.last_nm + step_nm)
        rate_limited = bool(np.any(limited != target))
        total = limited if feedforward_nm is None else limited + feedforward_nm
        clamped = np.clip(total, -self.torque_limit_nm, self.torque_limit_nm)
        torque_limited = bool(np.any(clamped != total))
        # What the rate limit tracks is the law's part as really sent.
        self.last_nm[:] = clamped if feedforward_nm is None else clamped - feedforward_nm
        return GuardResult(clamped, rate_limited, torque_limited, non_finite)
