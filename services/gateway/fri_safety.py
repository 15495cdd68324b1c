"""The FRI gateway core's command shaping and safety rules: which controller command a reply may carry,
every hold (start guard, re-entry, velocity limit, stale command, safety state), the torque ramp and clamp,
and the joint position that follows the measurement. Part of ``FriGatewayCore`` (``fri_core``)."""

from __future__ import annotations

import math

from common.fri import wire
from common.fri.wire import (
    COMMANDING_ACTIVE,
    N_JOINTS,
)
from common.messages import FriResume, JointTorqueCommand
from services.gateway.fri_session import SAFETY_NORMAL


class CommandShaping:
    """The controller's commands in, the overlay torque and joint position a reply may send out."""

    def submit_command(self, command: JointTorqueCommand, key: str = "") -> bool:
        """Take the controller's newest command (already decoded and finite). Returns False when refused."""
        if command.seq > self.seq:
            self._emit("error", "rejected", f"command for step {command.seq} is ahead of the robot's step {self.seq}: "
                       "not from this gateway's session; ignored", now_ns=self._last_rx_ns or 0, key=key)
            return False
        if self._command is None or command.seq >= self._command.seq:
            self._command = command
        return True

    def resume(self, request: FriResume | None = None, key: str = "") -> tuple[bool, str]:
        """Clear a hold that needs a person (re-entry, velocity limit). Returns (accepted, what happened)."""
        who = f" ({request.source or 'unnamed'}{': ' + request.reason if request and request.reason else ''})" if request else ""
        if not self._latched:
            text = f"nothing to resume: no re-entry or velocity hold is active (hold: {self._hold_reason or 'none'})"
            self._emit("warning", "fri_resume_refused", text + who, key=key)
            return False, text
        if self.robot.session != COMMANDING_ACTIVE:
            text = (f"cannot resume while the session is {wire.name_of(wire.SESSION_STATES, self.robot.session)}: "
                    "resume acts on a hold in COMMANDING_ACTIVE")
            self._emit("warning", "fri_resume_refused", text + who, key=key)
            return False, text
        was = self._latched
        self._latched = ""
        text = f"resumed after the {was} hold: controller torques ramp in over {self.cfg.torque_ramp_s:g} s"
        self._emit("info", "fri_resumed", text + who, key=key)
        return True, text

    def _overlay(self, now_ns: int) -> list[float]:
        """The torque to send in COMMANDING_ACTIVE / TORQUE, after every hold rule, the ramp and the clamp."""
        r = self.robot
        cmd = self._command
        age = None if cmd is None else (self.seq - cmd.seq) * r.send_period_s
        self._command_age_s = age
        fresh = age is not None and 0.0 <= age <= self.cfg.stale_timeout_s + 1e-9
        if self._latched:
            reason = self._latched
        elif r.safety != SAFETY_NORMAL:
            reason = "safety_state"
        elif self.stamp_ns - self._active_since_ns < self.cfg.start_guard_s * 1e9 - 1:
            reason = "start_guard"
        elif not fresh:
            reason = "stale_command"
        else:
            reason = ""
        previous = self._hold_reason
        if reason != previous:
            if reason == "stale_command":
                what = "none has arrived" if age is None else f"the newest is {age * 1e3:.1f} ms old"
                self._emit("warning", "fri_stale_command", f"no controller command within {self.cfg.stale_timeout_s * 1e3:g} ms "
                           f"({what}): zero overlay torque, joint position follows the measurement")
            elif reason == "velocity_limit" or reason == "safety_state":
                pass  # announced where it is detected
            elif reason == "" and previous:
                self._emit("info", "fri_applying", f"controller torques applied again (after {previous}); they ramp in over "
                           f"{self.cfg.torque_ramp_s:g} s")
        self._hold_reason = reason
        if reason:
            self._ramp_start_ns = None
            self._ramp = 0.0
            if reason == "stale_command":
                self.missed += 1
            return [0.0] * N_JOINTS
        if self._ramp_start_ns is None:
            self._ramp_start_ns = self.stamp_ns
        ramp_s = self.cfg.torque_ramp_s
        self._ramp = 1.0 if ramp_s <= 0.0 else min(1.0, (self.stamp_ns - self._ramp_start_ns) * 1e-9 / ramp_s)
        if age <= r.send_period_s * 1.0000001:
            self.fresh += 1
        else:
            self.late += 1
        ramp = self._ramp
        out = [t * ramp for t in cmd.tau_nm]
        if max(out) <= self._tau_max_least and min(out) >= -self._tau_max_least:
            return out  # within every joint's limit: the common case, without a loop over the joints
        clamped = []
        for i, (t, lim) in enumerate(zip(out, self._tau_max, strict=True)):
            if t > lim or t < -lim:
                clamped.append(f"tau[{i}] {t:.1f} -> {math.copysign(lim, t):g} N m")
                out[i] = math.copysign(lim, t)
        if clamped:
            self._emit("warning", "fri_torque_clamped", "overlay torque clamped: " + ", ".join(clamped), now_ns=now_ns)
        return out

    def _follow(self, q: list[float], now_ns: int) -> list[float]:
        """The measured position, each joint's step since the last sent one limited to vmax * dt."""
        prev = self._q_sent
        if prev is None:
            return q
        dt = max(1, self.seq - self._q_sent_seq) * self.robot.send_period_s
        frac = self.cfg.position_step_fraction
        steps = [a - b for a, b in zip(q, prev, strict=True)]
        least = frac * self._vmax_least * dt
        if max(steps) <= least and min(steps) >= -least:
            return [b + step for b, step in zip(prev, steps, strict=True)]  # every step within the slowest joint's: no limit
        out = []
        limited = []
        for i, (a, b, vmax) in enumerate(zip(q, prev, self._vmax, strict=True)):
            step = a - b
            lim = frac * vmax * dt
            if step > lim or step < -lim:
                limited.append(f"joint {i + 1} {step:+.4f} rad")
                step = math.copysign(lim, step)
            out.append(b + step)
        if limited:
            self._emit("warning", "fri_position_step_limited", f"joint position step over {frac:g} x vmax x {dt * 1e3:g} ms "
                       "limited: " + ", ".join(limited), now_ns=now_ns)
        return out

    def _check_velocity(self) -> None:
        frac = self.cfg.velocity_limit_fraction
        least = frac * self._vmax_least
        if max(self.dq) <= least and min(self.dq) >= -least:
            return  # every joint slower than the slowest joint's limit
        for i, (v, vmax) in enumerate(zip(self.dq, self._vmax, strict=True)):
            if abs(v) > frac * vmax:
                self._latched = "velocity_limit"
                self._hold_reason = "velocity_limit"
                self._emit("error", "fri_velocity_limit", f"joint {i + 1} moves at {v:+.3f} rad/s, over {frac:g} x its "
                           f"maximum {vmax:.3f} rad/s: zero overlay torque until resumed")
                return
