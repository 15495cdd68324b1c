"""Which command a realtime step applies, and when the arm must be held. Pure: robot time only.

At step ``k`` the newest command is *fresh* if it answers state ``k``, *late* if it answers ``k - 1``;
either is applied. Anything older is never reapplied (a stale torque held through missed deadlines
makes the arm run away): the step gets zero overlay, counts as *missed*, and once the last applied
command is older than the timeout the gateway *holds* the arm until a fresh or late command comes back.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from common.messages import JointTorqueCommand


@dataclass
class Decision:
    kind: Literal["fresh", "late", "missed"]
    command: JointTorqueCommand | None
    hold: bool
    event: str | None
    """``"hold"`` when holding starts, ``"resume"`` when it ends, else None."""


class CommandSupervisor:
    """Counts fresh, late and missed steps and runs the stale-command watchdog."""

    def __init__(self, timeout_s: float, period_s: float) -> None:
        self.timeout_steps = max(1, int(round(timeout_s / period_s)))
        self.holding = False
        self.last_applied_seq: int | None = None
        self.fresh = 0
        self.late = 0
        self.missed = 0

    def select(self, seq: int, newest: JointTorqueCommand | None) -> Decision:
        if self.last_applied_seq is None:
            self.last_applied_seq = seq  # the watchdog's clock starts with the first step it sees
        kind: Literal["fresh", "late", "missed"]
        if newest is not None and newest.seq == seq:
            kind = "fresh"
        elif newest is not None and newest.seq == seq - 1:
            kind = "late"
        else:
            kind = "missed"
        event = None
        if self.holding and kind != "missed":
            # An answer to the current or the previous state ends a hold: the controller is back.
            # (Requiring a fresh one kept a controller that is always one step late held for good.)
            self.holding = False
            event = "resume"
        if not self.holding and kind != "missed":
            self.last_applied_seq = seq
            if kind == "fresh":
                self.fresh += 1
            else:
                self.late += 1
            return Decision(kind, newest, False, event)
        self.missed += 1
        if not self.holding and seq - self.last_applied_seq > self.timeout_steps:
            self.holding = True
            event = "hold"
        return Decision("missed", None, self.holding, event)

    @property
    def counts(self) -> tuple[int, int, int]:
        return self.fresh, self.late, self.missed


def hold_cause(seq: int, newest_seq: int | None, since_newest_s: float | None, timeout_s: float,
               rate_hz: float) -> str:
    """Why the watchdog holds at step ``seq``, for the event: no controller, a controller that stopped, or one that
    still answers but too late for this clock (``since_newest_s``: wall time since the newest command arrived)."""
    if newest_seq is None or since_newest_s is None:
        return "no command has arrived yet: is the controller running?"
    behind = seq - newest_seq
    # Commands answering too late still come about every period; a stopped controller's last one is about a timeout
    # old when the hold starts (less a period when it came late): half the timeout tells the two apart.
    if since_newest_s <= 0.5 * timeout_s:
        return (f"commands still arrive, but {behind} steps behind the state they should answer: the controller is "
                f"slower than {rate_hz:g} Hz here (lower [gateway] control_rate_hz, or run the controller in the robot's "
                "process: impctl up --layout composed)")
    return (f"the last command arrived {since_newest_s * 1e3:.0f} ms ago (it answered step {newest_seq}, {behind} steps "
            "ago): the controller stopped answering, or the link to it is down")
