"""Fading between the torques a realtime sim gateway applies, so that no change of source is a step. Pure.

A realtime step applies one of three torques: the controller's command (fresh or late), zero overlay (a missed
step: a stale torque is never reapplied) or the hold torque (the watchdog holds the arm). Switching between them
at once would put the whole difference on the joints in one period: a controller's 38 N m gone in 1 ms when its
commands stop, or the hold's torque replaced by the controller's when it is back. Each switch starts instead a
linear cross-fade over ``fade_steps`` periods from the torque applied last to the new source, followed live
(a fading command keeps changing; it is the blend that is linear). The controller's own rate limit still bounds
every command; the fade bounds only the switches, the same way the FRI gateway fades its torques in after a hold.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Source = Literal["command", "zero", "hold"]


class TorqueFade:
    """The torque applied at each step, given the source the supervisor chose and that source's torque."""

    def __init__(self, fade_steps: int, n_joints: int = 7) -> None:
        if fade_steps < 0:
            raise ValueError(f"fade_steps must be >= 0, not {fade_steps}")
        self.fade_steps = fade_steps
        self.source: Source | None = None
        self.applied_nm = np.zeros(n_joints)
        self._from_nm = np.zeros(n_joints)
        self._step_in_fade = 0

    def apply(self, source: Source, target_nm: np.ndarray) -> np.ndarray:
        """The torque to apply this step [N m]; ``target_nm`` is the chosen source's torque for this step."""
        if source != self.source:  # the first step too: it fades in from the zero applied before
            self.source = source
            self._from_nm = self.applied_nm.copy()
            self._step_in_fade = 0
        if self._step_in_fade < self.fade_steps:
            self._step_in_fade += 1
            a = self._step_in_fade / (self.fade_steps + 1)
            self.applied_nm = (1.0 - a) * self._from_nm + a * np.asarray(target_nm, dtype=float)
        else:
            self.applied_nm = np.array(target_nm, dtype=float)
        return self.applied_nm
