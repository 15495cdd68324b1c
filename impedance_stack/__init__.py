"""A Python client of a running impedance stack, for scripts and notebooks.

::

    import impedance_stack as imp

    with imp.connect("tcp/127.0.0.1:7447", robot="iiwa") as robot:
        state = robot.state()                       # the newest RobotState (msgspec struct, SI units)
        warnings = robot.set_stiffness(translational=800)   # confirmed; Rejected with the reason if refused
        robot.goto([0.0, 0.05, 0.0], relative=True)  # along a trajectory; waits until it is done
        for state in robot.states(count=100):       # every state as it comes
            ...
        print(robot.wrench_estimate().wrench_tool_base)

Everything goes through the same validated inputs as ``impctl`` (which is built on this client): values out
of bounds are saturated by the service with a warning (returned), invalid ones are rejected whole
(``Rejected``). Every error is a ``StackError`` with a one-line message.
"""

from impedance_stack.client import DEFAULT_ENDPOINT, GoalReply, Robot, SubmitResult, Subscription, connect
from impedance_stack.errors import GoalFailed, NoAnswer, NotSettled, Rejected, StackError, Unreachable

__all__ = ["DEFAULT_ENDPOINT", "GoalFailed", "GoalReply", "NoAnswer", "NotSettled", "Rejected", "Robot", "StackError",
           "SubmitResult", "Subscription", "Unreachable", "connect"]
