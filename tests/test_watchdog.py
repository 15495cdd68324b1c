"""The realtime command supervisor: fresh, late, missed, hold and resume, in robot steps."""

from common.messages import JointTorqueCommand
from services.gateway.watchdog import CommandSupervisor


def cmd(seq):
    return JointTorqueCommand(seq=seq, tau_nm=[0.0] * 7)


def test_fresh_late_and_missed_are_told_apart_and_counted():
    s = CommandSupervisor(timeout_s=0.005, period_s=0.001)
    assert s.select(0, cmd(0)).kind == "fresh"
    assert s.select(1, cmd(0)).kind == "late"
    d = s.select(2, cmd(0))
    assert d.kind == "missed" and d.command is None and not d.hold  # never reapplied
    assert s.counts == (1, 1, 1)


def test_hold_after_the_timeout_and_resume_on_the_next_answer():
    s = CommandSupervisor(timeout_s=0.005, period_s=0.001)
    s.select(0, cmd(0))
    decisions = [s.select(k, cmd(0)) for k in range(1, 10)]
    events = [(k, d.event) for k, d in enumerate(decisions, start=1) if d.event]
    assert events == [(7, "hold")]  # step 1 applied the late answer; hold 5 steps (the timeout) later, +1
    assert all(d.hold for d in decisions[6:])
    d = s.select(10, cmd(9))  # a late answer ends the hold too
    assert d.event == "resume" and d.command is not None and not d.hold


def test_no_command_at_all_holds_after_the_timeout_from_start():
    s = CommandSupervisor(timeout_s=0.003, period_s=0.001)
    holds = [k for k in range(100, 110) if s.select(k, None).event == "hold"]
    assert holds == [104]
