"""Generalised-momentum observer of the external joint torques (no joint acceleration needed).

With the generalised momentum ``p = M(q) dq`` and ``Mdot = C + C^T``, the arm's dynamics
``M ddq + C dq + g = tau + tau_ext`` read

    dp/dt = tau + tau_ext - beta(q, dq),        beta = g(q) - C(q, dq)^T dq

and the observer ``dr/dt = K (dp/dt - tau + beta - r)`` gives ``r = K / (s + K) tau_ext``: the
external torque through a first-order lag of bandwidth ``K`` [1/s] per joint. It is integrated here
exactly for a torque held over each step (the robot and the simulator hold it, zero-order):

    r_k = r_{k-1} + (1 - exp(-K dt)) ((p_k - p_{k-1}) / dt - tau_k + beta_{k-1} - r_{k-1})

so any gain is stable at any rate and the measured ``dt`` is used. ``tau_k`` is the joint torque the
drives applied over the step that ended at state ``k`` (``RobotState.tau_measured_nm``, which holds the
robot's own gravity compensation when it does that): ``beta`` holds the model's ``g(q)``, so the
observer is right whichever side compensates gravity. ``beta`` is taken at the start of the step, where
the plant evaluated its forces.
"""

from __future__ import annotations

import math

import numpy as np


class MomentumObserver:
    """One joint-space observer; ``update`` once per robot state, in order.

    Its numbers live in ``state`` when given (rows: last momentum, last beta, estimate, and the flag "anchored" in
    row 3, column 0; e.g. views into the FT estimator's one state array, which the compiled step updates too), else
    in an array of its own."""

    def __init__(self, nv: int, state: np.ndarray | None = None) -> None:
        self.nv = nv
        self._state = np.zeros((4, nv)) if state is None else state
        self._p_prev, self._beta_prev, self.tau_external_nm = self._state[0, :nv], self._state[1, :nv], self._state[2, :nv]

    def reset(self) -> None:
        """Forget everything: the estimate restarts from zero."""
        self.tau_external_nm[:] = 0.0
        self.reanchor()

    def reanchor(self) -> None:
        """Keep the estimate but start the momentum balance afresh (after a gap in the states)."""
        self._state[3, 0] = 0.0

    def update(self, momentum: np.ndarray, beta: np.ndarray, tau_nm: np.ndarray, dt_s: float, gain_1_s: float) -> np.ndarray:
        """Advance by one step of ``dt_s`` [s]; ``momentum`` = M(q) dq and ``beta`` = g - C^T dq at the new state.

        Returns the estimate [N m] (the same array every call: copy it to keep it).
        """
        if self._state[3, 0] != 0.0 and dt_s > 0.0:
            blend = -math.expm1(-gain_1_s * dt_s)
            residual = (momentum - self._p_prev) / dt_s - tau_nm + self._beta_prev
            self.tau_external_nm += blend * (residual - self.tau_external_nm)
        self._p_prev[:] = momentum
        self._beta_prev[:] = beta
        self._state[3, 0] = 1.0
        return self.tau_external_nm
