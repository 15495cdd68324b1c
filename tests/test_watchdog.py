"""The realtime command supervisor: fresh, late, missed, hold and resume, in robot steps."""

from common.messages import JointTorqueCommand
from services.gateway.watchdog import CommandSupervisor, hold_cause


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


def test_the_hold_event_names_its_cause():
    assert hold_cause(60, None, None, 0.05, 1000.0) == "no command has arrived yet: is the controller running?"
    late = hold_cause(1200, 1195, 0.001, 0.05, 1000.0)  # answers keep coming, five steps behind
    assert late.startswith("commands still arrive, but 5 steps behind") and "slower than 1000 Hz" in late
    assert "control_rate_hz" in late and "--layout composed" in late
    stopped = hold_cause(1200, 1149, 0.049, 0.05, 1000.0)  # the last answer came late, then none
    assert stopped.startswith("the last command arrived 49 ms ago (it answered step 1149, 51 steps ago)")
    assert "stopped answering" in hold_cause(1200, 1100, 0.3, 0.05, 1000.0)
