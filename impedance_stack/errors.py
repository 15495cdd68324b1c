"""What the client raises: one base class, so a script can catch everything the stack says no to at once."""

from __future__ import annotations


class StackError(Exception):
    """The stack cannot do what was asked; the message is one line that says why and what to do.

    ``code`` is the exit status ``impctl`` gives it (1)."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


class Unreachable(StackError):
    """No zenoh router at the endpoint (or the session could not be opened)."""


class NoAnswer(StackError):
    """Nothing answered or arrived in time: the service is not running, or not for this robot."""


class Rejected(StackError):
    """A service refused an input whole (nothing of it was applied); ``reason`` is the service's own words."""

    def __init__(self, message: str, *, key: str, reason: str) -> None:
        super().__init__(message)
        self.key = key
        self.reason = reason


class NotSettled(StackError):
    """The controller's filtered gains did not reach the config in force in time (``status``: the last status seen,
    or None)."""

    def __init__(self, message: str, status=None) -> None:
        super().__init__(message)
        self.status = status


class GoalFailed(StackError):
    """A goal or overlay ended in a state other than ``done`` (``status`` holds its last status)."""

    def __init__(self, message: str, status) -> None:
        super().__init__(message)
        self.status = status
