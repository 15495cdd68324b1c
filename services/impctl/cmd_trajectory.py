"""impctl commands of the trajectory service: goto (via the trajectory), spiral, circle, cancel."""

from __future__ import annotations


def register(command) -> None:
    """Add this module's commands to impctl's parser."""
