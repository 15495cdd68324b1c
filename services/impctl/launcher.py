"""What ``impctl up`` launches with: child processes whose output threads read, the launcher's console
(one-line messages, JSON lines, a status line), the stop flag its signals set, and the errors of a start-up.

Children run in their own session (a terminal's Ctrl-C reaches only the launcher, which orders the shutdown)
and, on Linux, get SIGTERM if the launcher dies.

The launcher's own output never keeps it from stopping the children: a stdout or stderr that breaks
(``| tee`` killed by the same Ctrl-C, ``| head``, a closed terminal) is dropped and taken as a stop request,
as SIGPIPE would end any other program, and the shutdown goes on; the children's output is read to the end
all the same (a child blocked on a full pipe could not stop). A reader that stops reading (``| less``
left alone) makes lines drop, never the launcher wait: a write waits at most ``write_wait_s`` for room.
"""

from __future__ import annotations

import collections
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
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


class StopFlag:
    """A stop request that a signal handler can set without taking a lock.

    A ``threading.Event`` is not safe there: the handler runs on the main thread between two bytecodes,
    possibly while that thread holds the event's own lock inside ``wait``, and ``set`` would deadlock.
    This is a counter (the first request stops, a second one hurries) that ``wait`` polls.
    """

    poll_s = 0.05

    def __init__(self) -> None:
        self.count = 0

    def set(self) -> None:
        self.count += 1

    def request(self) -> None:
        """Stop, without counting as a second request (no hurry)."""
        self.count = max(self.count, 1)

    def is_set(self) -> bool:
        return self.count > 0

    @property
    def hurried(self) -> bool:
        return self.count > 1

    def wait(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            time.sleep(min(left, self.poll_s))
        return True


def stop_signals(stop: StopFlag) -> dict[int, Any]:
    """Install SIGINT, SIGTERM and SIGHUP handlers (main thread only) that count into ``stop``. Returns the
    previous handlers, for ``restore_signals``."""
    def handler(signum, frame) -> None:
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, handler)
    return previous


def restore_signals(previous: dict[int, Any]) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _silence(stream) -> None:
    """Point a broken standard stream at /dev/null, so that the interpreter's last flush does not fail."""
    try:
        fd = stream.fileno()
    except (OSError, ValueError, AttributeError):
        return
    if fd not in (1, 2):
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass


HURRIED_GRACE_S = 1.0
"""Grace period per signal once a second stop signal came."""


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
                try:
                    echo(self.name, line)
                except Exception:  # noqa: BLE001 - keep draining: a child blocked on a full pipe cannot stop
                    pass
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

    def stop(self, grace_s: float, stop: StopFlag | None = None) -> tuple[int | None, str]:
        """SIGINT, then SIGTERM, then SIGKILL; returns the exit code and the signal that ended it. Once a
        second stop request came (``stop.hurried``), each grace period is cut to at most ``HURRIED_GRACE_S``."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                break
            start, limit = time.monotonic(), grace_s if sig != signal.SIGKILL else 5.0
            while True:
                try:
                    self.proc.wait(0.1)
                    return self.proc.returncode, sig.name
                except subprocess.TimeoutExpired:
                    pass
                waited = time.monotonic() - start
                if waited >= limit or (stop is not None and stop.hurried and waited >= HURRIED_GRACE_S):
                    break
        return self.proc.poll(), "exited"


class Console:
    """A launcher's own output: one-line messages, JSON lines with ``--json``, and on a terminal a status line
    redrawn in place (cleared before anything else is printed)."""

    name = "impctl"
    """How its messages begin."""

    write_wait_s = 0.5
    """How long a line waits for room in a stalled output (or for another line being written) before it is
    dropped; once one was dropped the next ones do not wait until the output takes lines again. Output is
    best effort, stopping the services is not."""

    def __init__(self, out: TextIO | None, err: TextIO | None, json_lines: bool) -> None:
        self.out: TextIO | None = out or sys.stdout
        self.err: TextIO | None = err or sys.stderr
        self.json_lines = json_lines
        self._print_lock = threading.Lock()
        self._tty = not json_lines and hasattr(self.out, "isatty") and self.out.isatty()
        self._line_drawn = False
        self._stalled: set[str] = set()
        self.on_broken = None
        """Called (once per stream) when ``out`` or ``err`` breaks: launchers stop then."""

    def _write(self, which: str, text: str) -> None:
        """Write to ``out`` or ``err`` (lock held); a stream that fails (EPIPE, EIO after a hang-up, closed) is
        dropped for good instead of raising."""
        stream = getattr(self, which)
        if stream is None:
            return
        try:
            try:
                fd = stream.fileno()
            except (OSError, ValueError, AttributeError):  # not a file (a test's StringIO): cannot stall
                stream.write(text)
                stream.flush()
                return
            stream.flush()
            data = text.encode(getattr(stream, "encoding", None) or "utf-8", errors="replace")
            while data:
                # Write only what fits now (at most PIPE_BUF once select says there is room): never block.
                wait = 0.0 if which in self._stalled else self.write_wait_s
                if not select.select([], [fd], [], wait)[1]:
                    self._stalled.add(which)
                    return
                self._stalled.discard(which)
                data = data[os.write(fd, data[:4096]):]
        except (OSError, ValueError):
            setattr(self, which, None)
            if which == "out":
                self._tty = self._line_drawn = False
            _silence(stream)
            if self.on_broken is not None:
                self.on_broken()

    def _output(self, *parts: tuple[str, str], clear: bool = True) -> None:
        if not self._print_lock.acquire(timeout=self.write_wait_s):
            return
        try:
            if clear:
                self._clear_line()
            for which, text in parts:
                self._write(which, text)
        finally:
            self._print_lock.release()

    def _clear_line(self) -> None:
        if self._line_drawn:
            self._line_drawn = False
            self._write("out", "\r\033[K")

    def say(self, text: str) -> None:
        self._output(*([] if self.json_lines else [("out", text + "\n")]))

    def emit(self, event: str, **data: Any) -> None:
        """A JSON line for ``--json`` (stdout holds nothing else then)."""
        if self.json_lines:
            self._output(("out", json.dumps({"event": event, **data}) + "\n"), clear=False)

    def echo(self, name: str, line: str) -> None:
        self._output(("err", f"[{name}] {line}\n"))

    def error(self, text: str) -> None:
        """One line on stderr."""
        self._output(("err", text + "\n"))

    def status_line(self, text: str) -> None:
        if self._tty:
            self._output(("out", "\r\033[K" + text), clear=False)
            self._line_drawn = self.out is not None
        else:
            self._output(("out", text + "\n"), clear=False)

    def fail(self, exc: LaunchError) -> None:
        """A start-up failure: its line, then the child's last lines indented."""
        self._output(("err", f"{self.name}: {exc}\n"), *[("err", f"    {line}\n") for line in exc.detail])
