"""What several impctl command modules share: the non-negative seconds type and JSON output.

Kept apart from ``build`` (command-line values to messages) since these only shape the command line.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def print_json(data: Any) -> None:
    """One JSON document a line on stdout, flushed so that a reader of a pipe sees it at once."""
    print(json.dumps(data), flush=True)


def non_negative(text: str) -> float:
    """``argparse`` type: a finite number >= 0 (seconds, rates, sizes: 0 often means "off" or "no limit")."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    # `not >=` also refuses NaN
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value
