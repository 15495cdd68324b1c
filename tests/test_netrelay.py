"""tests/netrelay.py, the two-host test's delaying link: each direction delayed by what its file says, in order."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

from tests.procs import ROOT, free_port


def _echo_server() -> tuple[socket.socket, int]:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            while data := conn.recv(4096):
                conn.sendall(data)

    threading.Thread(target=serve, daemon=True).start()
    return server, server.getsockname()[1]


def test_the_relay_delays_both_directions_by_its_file_and_keeps_the_order(tmp_path):
    server, echo_port = _echo_server()
    port = free_port()
    delay_file = tmp_path / "delay"
    delay_file.write_text("0")
    relay = subprocess.Popen([sys.executable, "-m", "tests.netrelay", f"127.0.0.1:{port}", f"127.0.0.1:{echo_port}",
                              str(delay_file)], cwd=ROOT)
    try:
        deadline = time.monotonic() + 10
        while True:
            try:
                client = socket.create_connection(("127.0.0.1", port), timeout=2)
                break
            except OSError:
                assert time.monotonic() < deadline, "the relay did not listen"
                time.sleep(0.05)

        def round_trip(payload: bytes) -> float:
            t0 = time.monotonic()
            client.sendall(payload)
            got = b""
            while len(got) < len(payload):
                got += client.recv(4096)
            assert got == payload
            return time.monotonic() - t0

        fast = min(round_trip(b"x" * 10) for _ in range(5))
        delay_file.write_text("0.05")
        time.sleep(0.3)  # the relay re-reads its file every 0.1 s
        slow = min(round_trip(bytes([i]) * 100) for i in range(5))
        assert fast < 0.05 and 0.1 <= slow < 0.3, (fast, slow)  # 50 ms each way
        client.close()
    finally:
        relay.terminate()
        assert relay.wait(10) == 0
        server.close()
