"""Watching for a controller that stays saturated, so a stuck arm is never silent.

Each step the core names what saturates it (the pose-error clamp, a joint at its limit, the joint torque
limit). Once some cause has been present without a break for ``hold_s`` (robot time, from the stamps), one
``controller_saturated`` warning names the causes; once none has been present for ``hold_s``, one
``controller_saturation_ended`` says for how long it lasted and every cause seen meanwhile. Nothing is sent
per step, and a cause that flickers on and off faster than ``hold_s`` neither starts nor ends it.
"""

from __future__ import annotations

import math

import numpy as np

from common.messages import Event
from services.controller.kernel import any_at_limit

ENTER = "controller_saturated"
EXIT = "controller_saturation_ended"


def saturation_causes(error_true: np.ndarray, clamp_translational_m: float, clamp_rotational_rad: float,
                      joints_at_limit: list[str], tau_nm: np.ndarray, torque_limit_nm: np.ndarray) -> list[tuple[str, str]]:
    """What saturates the controller this step, as (kind, description) pairs; kinds ``error_clamp``,
    ``joint_limit`` and ``torque_limit``. ``error_true`` is the unclamped pose error [m, rad]."""
    causes = []
    ex, ey, ez, rx, ry, rz = error_true.tolist()  # scalar maths: this runs every step
    e_m, e_rad = math.sqrt(ex * ex + ey * ey + ez * ez), math.sqrt(rx * rx + ry * ry + rz * rz)
    if e_m > clamp_translational_m or e_rad > clamp_rotational_rad:
        causes.append(("error_clamp", f"pose error {e_m * 1e3:.0f} mm {np.degrees(e_rad):.1f} deg, clamped to "
                       f"{clamp_translational_m * 1e3:.0f} mm {np.degrees(clamp_rotational_rad):.1f} deg"))
    causes += [("joint_limit", text) for text in joints_at_limit]
    if not any_at_limit(tau_nm, torque_limit_nm):
        return causes
    at_torque_limit = np.flatnonzero(np.abs(tau_nm) >= torque_limit_nm)
    if at_torque_limit.size:
        causes.append(("torque_limit", "torque limit on joint " + ", ".join(
            f"{i + 1} ({tau_nm[i]:.1f} N m)" for i in at_torque_limit)))
    return causes


class SaturationWatch:
    def __init__(self, source: str) -> None:
        self.source = source
        self.reset()

    def reset(self) -> None:
        self.saturated = False
        self._since_ns: int | None = None  # start of the current run of steps with (without, when saturated) a cause
        self._entered_ns = 0
        self._seen: dict[str, None] = {}  # kinds of cause seen while saturated, in order

    def update(self, causes: list[tuple[str, str]], hold_s: float, seq: int, stamp_ns: int) -> list[Event]:
        """``causes``: (kind, description) pairs for this step, e.g. ``("joint_limit", "joint 6 at ...")``.
        Returns the events to send now (none, or one)."""
        hold_ns = int(hold_s * 1e9)
        present = bool(causes)
        if present != self.saturated:
            if self._since_ns is None:
                self._since_ns = stamp_ns
        else:
            self._since_ns = None
        if self.saturated:
            self._seen.update(dict.fromkeys(kind for kind, _ in causes))
        if self._since_ns is None or stamp_ns - self._since_ns < hold_ns:
            return []
        header = {"seq": seq, "stamp_ns": stamp_ns, "source": self.source}
        began_ns, self._since_ns = self._since_ns, None
        if not self.saturated:
            self.saturated, self._entered_ns = True, began_ns
            self._seen = dict.fromkeys(kind for kind, _ in causes)
            text = "; ".join(description for _, description in causes)
            return [Event(level="warning", code=ENTER, message=f"saturated for {(stamp_ns - began_ns) * 1e-9:.2f} s: "
                          f"{text}", **header)]
        self.saturated = False
        return [Event(level="info", code=EXIT, message=f"no longer saturated, after {(began_ns - self._entered_ns) * 1e-9:.2f}"
                      f" s ({', '.join(self._seen)})", **header)]
