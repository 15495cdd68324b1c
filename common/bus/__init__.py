"""The bus: how a node reaches the others. Two implementations with one interface.

- ``ZenohBus``: one zenoh session per process (the default deployment).
- ``LocalBus``: synchronous, in one process, for composing several cores and for tests.
"""

from common.bus.base import Bus, BusError, Publisher, key_matches, serve_input
from common.bus.local import LocalBus

__all__ = ["Bus", "BusError", "LocalBus", "Publisher", "key_matches", "serve_input", "ZenohBus", "zenoh_config"]


def __getattr__(name: str):
    # zenoh is imported only by processes that use it.
    if name in ("ZenohBus", "zenoh_config"):
        from common.bus import zenoh_bus

        return getattr(zenoh_bus, name)
    raise AttributeError(name)
