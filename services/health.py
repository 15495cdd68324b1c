"""``python -m services.health``: the health check of deploy/compose.yaml, also run in-process by ``impctl up``.

``--listen tcp/HOST:PORT``: healthy when a TCP connection to the port succeeds (the router; 0.0.0.0 is
probed on 127.0.0.1). ``--endpoint E --alive KEY``: healthy when the liveliness token ``KEY`` is seen
through the router at ``E``. Exit 0 when healthy, 1 when not, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import re
import socket
import sys
from dataclasses import dataclass

_ENDPOINT = re.compile(r"^(?:tcp|tls)/(?P<host>\[[^\]]+\]|[^:/]+):(?P<port>\d{1,5})$")


class HealthError(ValueError):
    """A health check that cannot be understood."""


@dataclass(frozen=True)
class HealthCheck:
    """Either a TCP port that must accept (``listen``) or a liveliness token that must exist (``alive``)."""

    listen: str | None = None
    endpoint: str | None = None
    alive: str | None = None

    def __post_init__(self) -> None:
        if (self.listen is None) == (self.alive is None):
            raise HealthError("a health check is either --listen ENDPOINT or --endpoint ENDPOINT --alive KEY")
        if self.alive is not None and self.endpoint is None:
            raise HealthError("--alive needs --endpoint (the router to ask)")
        for endpoint in (self.listen, self.endpoint):
            if endpoint is not None and not _ENDPOINT.match(endpoint):
                raise HealthError(f"endpoint {endpoint!r} is not tcp/HOST:PORT or tls/HOST:PORT")

    def with_endpoint(self, endpoint: str) -> HealthCheck:
        """The same check against another router (``impctl up`` rewrites container names to loopback)."""
        if self.listen is not None:
            return HealthCheck(listen=endpoint)
        return HealthCheck(endpoint=endpoint, alive=self.alive)

    def port_ok(self, timeout_s: float = 0.3) -> bool:
        match = _ENDPOINT.match(self.listen)
        host = match["host"].strip("[]")
        host = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        try:
            with socket.create_connection((host, int(match["port"])), timeout=timeout_s):
                return True
        except OSError:
            return False

    def token_ok(self, bus, timeout_s: float = 0.5) -> bool:
        return self.alive in bus.alive(self.alive, timeout_s=timeout_s)


def parse(argv: list[str]) -> HealthCheck:
    parser = argparse.ArgumentParser(prog="python -m services.health", exit_on_error=False)
    parser.add_argument("--listen")
    parser.add_argument("--endpoint")
    parser.add_argument("--alive")
    try:
        args = parser.parse_args(argv)
    except (argparse.ArgumentError, SystemExit) as exc:
        raise HealthError(f"bad health check arguments {' '.join(argv)!r}: {exc}") from None
    return HealthCheck(listen=args.listen, endpoint=args.endpoint, alive=args.alive)


def main(argv: list[str] | None = None) -> int:
    try:
        check = parse(sys.argv[1:] if argv is None else argv)
    except HealthError as exc:
        print(f"health: {exc}", file=sys.stderr)
        return 2
    if check.listen is not None:
        return 0 if check.port_ok(1.0) else 1
    from common.bus import BusError, ZenohBus
    from common.config import BusConfig

    try:
        bus = ZenohBus(BusConfig(endpoint=check.endpoint), mode="client")
    except BusError as exc:
        print(f"health: {exc}", file=sys.stderr)
        return 1
    try:
        return 0 if check.token_ok(bus, 2.0) else 1
    finally:
        bus.close()


if __name__ == "__main__":
    sys.exit(main())
