"""The trajectory generator's pure core: goals, cancels and overlays in; a reference per robot step out.

No sockets, no clock. Time is the robot's: step ``seq`` is ``seq * sample_time`` seconds, so a plan is a
function of ``seq`` and lockstep sessions repeat exactly. On state ``k`` the core emits the reference
for step ``k + 1`` stamped ``k`` (the controller applies an input stamped ``k`` from step ``k + 1``).
Inputs stamped ``s`` take effect on the first state after ``s``, in the order they were submitted.

A new goal starts from the reference in force and its velocity (and acceleration, for jerk-limited
profiles): no jump and no restart from rest. Goals are checked for reachability before any motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec
import numpy as np

from common.bounds import (
    OVERLAY_BOUNDS,
    TRAJECTORY_BOUNDS,
    WORKSPACE_CENTRE_BASE_M,
    WORKSPACE_RADIUS_M,
    OutOfBounds,
    norm,
    saturate,
    saturate_norm,
)
from common.codec import InvalidMessage, check_finite
from common.config import TrajectoryParams
from common.geometry import matrix_from_quat, quat_multiply, quat_normalize, rotation_angle_between
from common.messages import (
    TRAJECTORY_END_STATES,
    Event,
    Pose,
    PoseReference,
    RobotState,
    TrajectoryCancel,
    TrajectoryGoal,
    TrajectoryOverlay,
    TrajectoryStatus,
)
from services.trajectory.overlays import Overlay
from services.trajectory.plan import CartesianPlan, Limits, Sample
from services.trajectory.profiles import ProfileError
from services.trajectory.reach import ReachChecker

SOURCE = "trajectory"
Input = TrajectoryGoal | TrajectoryCancel | TrajectoryOverlay
TERMINAL = TRAJECTORY_END_STATES


class Rejected(ValueError):
    """An input that was not applied; the message says why."""


@dataclass
class Goal:
    """A validated goal, resolved to an absolute pose in the base frame."""

    goal_id: str
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    limits: Limits
    profile: str
    sync: bool
    position_tolerance_m: float
    rotation_tolerance_rad: float
    settle_timeout_s: float
    warnings: list[str]
    seq: int


@dataclass
class StepOutput:
    reference: PoseReference | None
    status: TrajectoryStatus | None
    events: list[Event] = field(default_factory=list)


@dataclass
class _Active:
    goal: Goal
    plan: CartesianPlan
    start_seq: int
    state: str = "moving"
    reason: str = ""
    cancelling: bool = False


def _finite(message: Input) -> None:
    try:
        check_finite(message)
    except InvalidMessage as exc:
        raise Rejected(str(exc)) from None


def _unit_quat(q: list[float], name: str) -> np.ndarray:
    length = norm(q)  # overflow-free: any finite number may arrive here
    if not 0.5 < length < 2.0:
        raise Rejected(f"{name} has norm {length:.3g}: not a rotation (expected a unit quaternion)")
    return np.asarray(q, float) / length


class TrajectoryGenerator:
    """``submit`` inputs; ``step`` on every robot state; ``set_reference`` tells it where the controller is."""

    def __init__(self, pin_model, params: TrajectoryParams | None = None) -> None:
        self.params = params or TrajectoryParams()
        self.reach = ReachChecker(pin_model)
        self._pending: list[tuple[Input, Goal | None]] = []
        self._ref: Sample | None = None
        """The reference in force when idle (no plan): the controller's, or where the last plan ended."""
        self._active: _Active | None = None
        self._overlay: Overlay | None = None
        self._overlay_id = ""
        self._overlay_start = 0
        self._overlay_state = "off"
        self._last_goal: tuple[str, str] = ("", "")
        """The goal that ended last and its final state, reported in every status."""
        self._last_overlay: tuple[str, str, float] = ("", "", 0.0)
        """The overlay that ended last: its id, how (``OverlayEnd``) and how long it ran [s], in every status."""
        self._terminal: TrajectoryStatus | None = None
        self._q_measured: list[float] | None = None
        """The last state's joint positions [rad], where a goal's reachability check starts."""
        self._dt = 0.001
        self._seq = -1
        self._count = 0

    # -- where the controller is ----------------------------------------------------------------

    @property
    def busy(self) -> bool:
        """A goal or an overlay is running: the core writes the reference."""
        return self._active is not None or self._overlay is not None

    def set_reference(self, reference: PoseReference) -> None:
        """The controller's current reference, used as the start when idle (ignored while busy)."""
        if self.busy:
            return
        zero = np.zeros(6)
        self._ref = Sample(np.asarray(reference.pose_base.position_m, float), quat_normalize(reference.pose_base.quat_wxyz),
                           zero, zero, 0.0, 0.0)

    def preempt(self, reason: str) -> list[Event]:
        """Another source wrote the controller's reference: stop writing it at once."""
        events = []
        if self._active is not None:
            self._finish("preempted", reason)
        if self._overlay is not None:
            self._end_overlay("preempted", self._seq)
            self._overlay = None
            self._overlay_state = "off"
        if self._terminal is not None:
            events.append(self._event("warning", "preempted", reason))
        return events

    def restart(self, reason: str) -> list[Event]:
        """The robot clock started again: stop any goal or overlay, forget the reference and queued inputs."""
        events = self.preempt(reason)
        self._ref, self._pending = None, []
        return events

    # -- inputs ---------------------------------------------------------------------------------

    def submit(self, message: Input) -> tuple[str, list[str], float | None]:
        """Validate and queue an input: returns (id, warnings, planned duration [s] or None); raises ``Rejected``."""
        _finite(message)
        match message:
            case TrajectoryGoal():
                goal, duration = self._validate_goal(message)
                self._pending.append((message, goal))
                return goal.goal_id, goal.warnings, duration
            case TrajectoryCancel():
                if message.goal_id and (self._active is None or self._active.goal.goal_id != message.goal_id) and \
                        not any(g is not None and g.goal_id == message.goal_id for _, g in self._pending):
                    raise Rejected(f"goal {message.goal_id!r} is not running")
                self._pending.append((message, None))
                return message.goal_id, [], None
            case TrajectoryOverlay():
                overlay_id, warnings = self._validate_overlay(message)
                # Only the normal's direction counts: at most unit length, so a huge one cannot overflow the plane maths.
                normal = saturate_norm("normal", message.normal, 1.0, "", [])
                self._pending.append((msgspec.structs.replace(message, overlay_id=overlay_id, normal=normal), None))
                return overlay_id, warnings, None
        raise Rejected(f"unsupported input type {type(message).__name__}")

    def _limit(self, name: str, value: float | None, warnings: list[str]) -> float:
        if value is None:
            return float(getattr(self.params, name))
        try:
            return float(saturate(name, value, TRAJECTORY_BOUNDS[name], warnings))
        except OutOfBounds as exc:
            raise Rejected(str(exc)) from None

    def _start_sample(self, seq: int) -> Sample:
        """The reference in force at step ``seq`` (the start of a goal activated there)."""
        if self._active is not None:
            return self._active.plan.sample(max(seq - self._active.start_seq, 0) * self._dt)
        if self._ref is None:
            raise Rejected("the controller's current reference is not known yet (is the controller running?)")
        return self._ref

    def _validate_goal(self, goal: TrajectoryGoal) -> tuple[Goal, float]:
        warnings: list[str] = []
        names = ("v_max_m_s", "a_max_m_s2", "j_max_m_s3", "omega_max_rad_s", "alpha_max_rad_s2", "zeta_max_rad_s3")
        limits = Limits(*(self._limit(n, getattr(goal, n), warnings) for n in names))
        tol_p = self._limit("position_tolerance_m", goal.position_tolerance_m, warnings)
        tol_r = self._limit("rotation_tolerance_rad", goal.rotation_tolerance_rad, warnings)
        settle = self._limit("settle_timeout_s", goal.settle_timeout_s, warnings)
        quat = _unit_quat(goal.pose.quat_wxyz, "pose.quat_wxyz")
        if self._q_measured is None:
            raise Rejected("no robot state received yet: cannot check the goal is reachable")
        start = self._start_sample(goal.seq + 1 if goal.seq else self._seq + 1)
        # Before any arithmetic on it (a plan toward an absurd goal overflows): longer than this it lies outside the
        # workspace sphere in every frame (a displacement of more than its diameter leaves it).
        length = norm(goal.pose.position_m)
        if length > 2.0 * WORKSPACE_RADIUS_M + norm(WORKSPACE_CENTRE_BASE_M):
            raise Rejected(f"pose.position_m has length {length:g} m: in any frame outside the workspace sphere of "
                           f"radius {WORKSPACE_RADIUS_M} m")
        position = np.asarray(goal.pose.position_m, float)
        if goal.frame == "relative_base":
            position, quat = start.position_m + position, quat_multiply(quat, start.quat_wxyz)
        elif goal.frame == "relative_tool":
            R = matrix_from_quat(start.quat_wxyz)
            position, quat = start.position_m + R @ position, quat_multiply(start.quat_wxyz, quat)
        quat = quat_normalize(quat)
        try:
            plan = CartesianPlan(start.position_m, start.quat_wxyz, start.twist, start.accel, position, quat, limits,
                                 profile=goal.profile, sync=goal.sync)
        except ProfileError as exc:
            raise Rejected(str(exc)) from None
        n = self.params.ik_check_points
        poses = [(s.position_m, s.quat_wxyz) for s in (plan.sample(plan.duration_s * (i + 1) / n) for i in range(n))]
        report = self.reach.check_path(poses, np.asarray(self._q_measured, float), self.params.singularity_warning_sigma)
        if not report.reachable:
            raise Rejected(report.reason)
        warnings.extend(report.warnings)
        self._count += 1
        goal_id = goal.goal_id or f"goal-{self._count}"
        return Goal(goal_id, position, quat, limits, goal.profile, goal.sync, tol_p, tol_r, settle, warnings, goal.seq), \
            float(plan.duration_s)

    def _validate_overlay(self, overlay: TrajectoryOverlay) -> tuple[str, list[str]]:
        warnings: list[str] = []
        for name, bound in OVERLAY_BOUNDS.items():
            value = getattr(overlay, name)
            if value is None:
                continue
            try:
                saturate(name, value, bound, warnings)
            except OutOfBounds as exc:
                raise Rejected(str(exc)) from None
        if warnings:
            raise Rejected("; ".join(warnings).replace("saturated to", "exceeds its maximum"))
        if overlay.kind == "spiral" and overlay.ring_spacing_m is None:
            raise Rejected("a spiral needs ring_spacing_m (the distance between rings) [m]")
        if not norm(overlay.normal) > 1e-9:
            raise Rejected("normal must be a non-zero vector")
        self._count += 1
        return overlay.overlay_id or f"overlay-{self._count}", warnings

    # -- the step -------------------------------------------------------------------------------

    def step(self, state: RobotState) -> StepOutput:
        self._seq, self._dt = state.seq, state.sample_time_s
        self._q_measured = state.q_rad
        events: list[Event] = []
        still = []
        for message, goal in self._pending:
            if message.seq < state.seq or message.seq == 0:
                events.extend(self._apply(message, goal, state.seq))
            else:
                still.append((message, goal))
        self._pending = still
        if not self.busy:
            status = None
            if self._terminal is not None:
                status, self._terminal = self._terminal, None
            elif state.seq % self.params.idle_status_every == 0:
                status = self._idle_status(state)
            return StepOutput(None, status, events)

        # The reference for the next step: the plan (or the resting pose) plus the overlay offset.
        nxt = state.seq + 1
        base = self._start_sample(nxt) if self._active is not None else self._ref
        position, twist = base.position_m, base.twist  # only read, unless an overlay adds to new arrays
        if self._overlay is not None:
            o = self._overlay.sample((nxt - self._overlay_start) * self._dt)
            position = position + o.offset_m
            twist = twist.copy()
            twist[:3] += o.velocity_m_s
            if o.state != self._overlay_state:
                events.append(self._event("info", f"overlay_{o.state}", f"overlay {self._overlay_id}: {o.state}"))
            self._overlay_state = o.state
            if o.state == "off":
                self._end_overlay("cancelled" if self._overlay.cancelled else "finished", nxt)
                self._overlay = None
        reference = PoseReference(pose_base=Pose(position.tolist(), base.quat_wxyz.tolist()), twist_base=twist.tolist(),
                                  seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE)
        status = self._progress(state, base, position, reference, events)
        return StepOutput(reference, status, events)

    def _apply(self, message: Input, goal: Goal | None, seq: int) -> list[Event]:
        events: list[Event] = []
        match message:
            case TrajectoryGoal():
                start = self._start_sample(seq)
                if self._active is not None and self._active.state in ("moving", "settling"):
                    events.append(self._event("info", "replanned", f"goal {self._active.goal.goal_id} replaced by "
                                              f"{goal.goal_id} while {self._active.state}"))
                plan = CartesianPlan(start.position_m, start.quat_wxyz, start.twist, start.accel, goal.position_m,
                                     goal.quat_wxyz, goal.limits, profile=goal.profile, sync=goal.sync)
                self._active = _Active(goal, plan, seq)
                events.append(self._event("info", "goal_started", f"goal {goal.goal_id}: {plan.duration_s:.3f} s, "
                                          f"{plan.length_m:.4f} m, {plan.angle_rad:.4f} rad ({goal.profile})"))
            case TrajectoryCancel():
                if message.motion and self._active is not None and self._active.state in ("moving", "settling"):
                    start = self._start_sample(seq)
                    a = self._active
                    a.plan = CartesianPlan.stop(start.position_m, start.quat_wxyz, start.twist, start.accel,
                                                a.goal.limits, a.goal.profile)
                    a.start_seq, a.cancelling, a.state = seq, True, "moving"
                    events.append(self._event("info", "cancelling", f"goal {a.goal.goal_id}: braking to rest in "
                                              f"{a.plan.duration_s:.3f} s"))
                if message.overlays and self._overlay is not None:
                    self._overlay.cancel((seq - self._overlay_start) * self._dt)
            case TrajectoryOverlay():
                if self._active is None and self._ref is None:
                    events.append(self._event("error", "rejected", "overlay ignored: the controller's reference is not known"))
                    return events
                if self._active is not None and self._active.state != "moving":
                    # Settled or settling: the overlay rides on the goal pose from here on.
                    self._ref = self._start_sample(seq)
                normal = np.asarray(message.normal, float)
                if message.frame == "tool":
                    normal = matrix_from_quat(self._start_sample(seq).quat_wxyz) @ normal
                if self._overlay is not None:
                    self._end_overlay("replaced", seq)
                self._overlay = Overlay(message.kind, message.radius_m, message.speed_m_s, normal,
                                        ring_spacing_m=message.ring_spacing_m, spiral_back=message.spiral_back,
                                        turns=message.turns, fade_s=message.fade_s)
                self._overlay_id, self._overlay_start, self._overlay_state = message.overlay_id, seq, "fading_in"
                events.append(self._event("info", "overlay_started", f"overlay {message.overlay_id}: {message.kind}"))
        return events

    def _progress(self, state: RobotState, base: Sample, target_position: np.ndarray, reference: PoseReference,
                  events: list[Event]) -> TrajectoryStatus:
        a = self._active
        overlay_id = self._overlay_id if self._overlay is not None else ""
        last_overlay_id, last_overlay_end, last_overlay_duration_s = self._last_overlay
        if a is None:
            return TrajectoryStatus(goal_id="", state="idle", reference_base=reference.pose_base,
                                    twist_base=reference.twist_base, overlay_id=overlay_id,
                                    overlay_state=self._overlay_state, seq=state.seq, stamp_ns=state.stamp_ns,
                                    source=SOURCE, last_goal_id=self._last_goal[0], last_goal_state=self._last_goal[1],
                                    last_overlay_id=last_overlay_id, last_overlay_end=last_overlay_end,
                                    last_overlay_duration_s=last_overlay_duration_s)
        plan, goal = a.plan, a.goal
        elapsed = (state.seq - a.start_seq) * self._dt
        # Measured minus (goal + the overlay's share of the reference), per axis in scalar maths (a step's cost).
        (mx, my, mz), (gx, gy, gz) = state.pose_tool_base.position_m, plan.p_goal.tolist()
        (tx, ty, tz), (bx, by, bz) = target_position.tolist(), base.position_m.tolist()
        dx, dy, dz = mx - (gx + (tx - bx)), my - (gy + (ty - by)), mz - (gz + (tz - bz))
        err_p = math.sqrt(dx * dx + dy * dy + dz * dz)
        err_r = rotation_angle_between(state.pose_tool_base.quat_wxyz, plan.q_goal.tolist())
        if elapsed >= plan.duration_s:
            if a.cancelling:
                self._finish("cancelled", "stopped within the limits")
            elif err_p <= goal.position_tolerance_m and err_r <= goal.rotation_tolerance_rad:
                self._finish("done", "")
            elif elapsed - plan.duration_s > goal.settle_timeout_s:
                self._finish("timeout", f"not within tolerance {goal.settle_timeout_s:g} s after the planned end: "
                                        f"{err_p * 1e3:.2f} mm, {err_r:.4f} rad off")
            else:
                a.state = "settling"
        if plan.length_m > 1e-6:
            path = base.path_s / plan.length_m
        elif plan.angle_rad > 1e-6:
            path = base.angle_rad / plan.angle_rad
        else:
            path = 1.0
        status = TrajectoryStatus(
            goal_id=goal.goal_id, state=a.state, reason=a.reason, profile=goal.profile,
            time_elapsed_s=float(elapsed), time_total_s=float(plan.duration_s),
            progress_time=float(min(elapsed / plan.duration_s, 1.0)) if plan.duration_s > 0 else 1.0,
            progress_path=float(min(max(path, 0.0), 1.0)), error_position_m=err_p, error_rotation_rad=err_r,
            reference_base=reference.pose_base, twist_base=reference.twist_base, warnings=goal.warnings,
            overlay_id=overlay_id, overlay_state=self._overlay_state, seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE,
            last_goal_id=self._last_goal[0], last_goal_state=self._last_goal[1], last_overlay_id=last_overlay_id,
            last_overlay_end=last_overlay_end, last_overlay_duration_s=last_overlay_duration_s)
        if a.state in TERMINAL:
            self._last_goal = (goal.goal_id, a.state)
            status.last_goal_id, status.last_goal_state = self._last_goal
            events.append(self._event("info" if a.state in ("done", "cancelled") else "warning", f"goal_{a.state}",
                                      f"goal {goal.goal_id}: {a.state}" + (f" ({a.reason})" if a.reason else "")))
            self._active = None
            if not self.busy:
                self._terminal = None  # this status is the final one
        return status

    def _finish(self, state: str, reason: str) -> None:
        a = self._active
        a.state, a.reason = state, reason
        end = a.plan.sample(a.plan.duration_s)
        # Rest where the plan ended; the controller keeps that reference.
        self._ref = Sample(end.position_m, end.quat_wxyz, np.zeros(6), np.zeros(6), 0.0, 0.0)
        if state == "preempted":
            self._last_goal = (a.goal.goal_id, state)
            self._terminal = TrajectoryStatus(goal_id=a.goal.goal_id, state=state, reason=reason, seq=self._seq,
                                              source=SOURCE, last_goal_id=a.goal.goal_id, last_goal_state=state)
            self._active = None

    def reject_status(self, goal_id: str, reason: str, seq: int) -> TrajectoryStatus:
        """The status a rejected goal gets (published once; the running goal, if any, goes on)."""
        return TrajectoryStatus(goal_id=goal_id, state="rejected", reason=reason, seq=seq, source=SOURCE)

    def _idle_status(self, state: RobotState) -> TrajectoryStatus:
        return TrajectoryStatus(goal_id="", state="idle", seq=state.seq, stamp_ns=state.stamp_ns, source=SOURCE,
                                last_goal_id=self._last_goal[0], last_goal_state=self._last_goal[1],
                                **self._last_overlay_fields())

    def _end_overlay(self, how: str, seq: int) -> None:
        self._last_overlay = (self._overlay_id, how, max(seq - self._overlay_start, 0) * self._dt)

    def _last_overlay_fields(self) -> dict:
        overlay_id, how, duration_s = self._last_overlay
        return {"last_overlay_id": overlay_id, "last_overlay_end": how, "last_overlay_duration_s": duration_s}

    def _event(self, level: str, code: str, message: str) -> Event:
        return Event(level=level, code=code, message=message, key="trajectory", seq=max(self._seq, 0), source=SOURCE)
