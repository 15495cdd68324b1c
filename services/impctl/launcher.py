"""What ``impctl up`` launches with: child processes whose output threads read, the launcher's console
(one-line messages, JSON lines, a status line), and the errors of a start-up.

Children run in their own session (a terminal's Ctrl-C reaches only the launcher, which orders the shutdown)
and, on Linux, get SIGTERM if the launcher dies.
"""

from __future__ import annotations

import collections
import json
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any, TextIO

ROOT = Path(__file__).resolve().parents[2]
"""The directory that holds ``common/`` and ``services/``: put on the children's PYTHONPATH."""


class LaunchError(Exception):
    """Start-up failed; ``detail`` holds extra lines (a child's last stderr lines)."""

    def __init__(self, message: str, detail: list[str] | None = None) -> None:
        super().__init__(message)
        self.detail = detail or []


def port_in_use(port: int, host: str = "127.0.0.1") -> bool:
    """True when a TCP listener could not bind ``host:port`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        # SO_REUSEADDR: a port left in TIME_WAIT by a previous run is free for a new listener.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return True
    return False


def _die_with_parent():
    """A ``preexec_fn`` that asks Linux to SIGTERM the child when the launcher dies; ``None`` elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig = 1

    def preexec() -> None:
        prctl(pr_set_pdeathsig, int(signal.SIGTERM))

    return preexec


class Child:
    """One service process; its stdout and stderr are read by threads, echoed and the tail kept."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], preexec) -> None:
        self.name = name
        self.argv = argv
        self.tail: collections.deque[str] = collections.deque(maxlen=20)
        self.err_tail: collections.deque[str] = collections.deque(maxlen=20)
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env=env, start_new_session=True, preexec_fn=preexec, text=True, bufsize=1)
        self._threads: list[threading.Thread] = []

    @property
    def pid(self) -> int:
        return self.proc.pid

    def start_readers(self, echo) -> None:
        for stream, is_err in ((self.proc.stdout, False), (self.proc.stderr, True)):
            thread = threading.Thread(target=self._read, args=(stream, is_err, echo), name=f"{self.name}-out", daemon=True)
            thread.start()
            self._threads.append(thread)

    def _read(self, stream, is_err: bool, echo) -> None:
        try:
            for line in stream:
                line = line.rstrip("\n")
                self.tail.append(line)
                if is_err:
                    self.err_tail.append(line)
                echo(self.name, line)
        except (OSError, ValueError):
            pass  # the pipe was closed at shutdown

    def last_lines(self, n: int = 8) -> list[str]:
        lines = list(self.err_tail) or list(self.tail)
        return lines[-n:]

    def drain(self, timeout_s: float = 1.0) -> None:
        """Wait for the reader threads to reach the end of the pipes (after the process exited)."""
        for thread in self._threads:
            thread.join(timeout_s)

    def close_pipes(self) -> None:
        for stream in (self.proc.stdout, self.proc.stderr):
            try:
                stream.close()
            except (OSError, ValueError):
                pass

    def stop(self, grace_s: float) -> tuple[int | None, str]:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code and the signal that ended it."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(grace_s if sig != signal.SIGKILL else 5.0)
                return self.proc.returncode, sig.name
            except subprocess.TimeoutExpired:
                continue
        return self.proc.poll(), "exited"


class Console:
    """A launcher's own output: one-line messages, JSON lines with ``--json``, and on a terminal a status line
    redrawn in place (cleared before anything else is printed)."""

    name = "impctl"
    """How its messages begin."""

    def __init__(self, out: TextIO | None, err: TextIO | None, json_lines: bool) -> None:
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self.json_lines = json_lines
        self._print_lock = threading.Lock()
        self._tty = not json_lines and hasattr(self.out, "isatty") and self.out.isatty()
        self._line_drawn = False

    def _clear_line(self) -> None:
        if self._line_drawn:
            self.out.write("\r\033[K")
            self.out.flush()
            self._line_drawn = False

    def say(self, text: str) -> None:
        with self._print_lock:
            self._clear_line()
            if self.json_lines:
                return
            print(text, file=self.out, flush=True)

    def emit(self, event: str, **data: Any) -> None:
        """A JSON line for ``--json`` (stdout holds nothing else then)."""
        if self.json_lines:
            with self._print_lock:
                print(json.dumps({"event": event, **data}), file=self.out, flush=True)

    def echo(self, name: str, line: str) -> None:
        with self._print_lock:
            self._clear_line()
            print(f"[{name}] {line}", file=self.err, flush=True)

    def status_line(self, text: str) -> None:
        with self._print_lock:
            if self._tty:
                self.out.write("\r\033[K" + text)
                self._line_drawn = True
                self.out.flush()
            else:
                print(text, file=self.out, flush=True)

    def fail(self, exc: LaunchError) -> None:
        """A start-up failure: its line, then the child's last lines indented."""
        with self._print_lock:
            self._clear_line()
            print(f"{self.name}: {exc}", file=self.err, flush=True)
            for line in exc.detail:
                print(f"    {line}", file=self.err, flush=True)
