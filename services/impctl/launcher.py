"""``impctl sim``: the router, the sim gateway, the controller and the trajectory generator as local processes.

Start order: router (ready when its TCP port accepts), then gateway, controller and trajectory (ready
when their liveliness tokens are seen); in lockstep the trajectory generator is a clock participant.
While running: one status line a second. On Ctrl-C, SIGTERM, SIGHUP or after ``duration_s``: children are
stopped in reverse order, each with SIGINT, then SIGTERM, then SIGKILL after a grace period (a second
signal shortens the grace periods). Children run in their own session (a terminal's Ctrl-C reaches only
the launcher, which orders the shutdown) and, on Linux, get SIGTERM if the launcher dies.

The launcher's own output never keeps it from stopping the children: a stdout or stderr that breaks
(``| tee`` killed by the same Ctrl-C, ``| head``, a closed terminal) is dropped and taken as a stop request,
as SIGPIPE would end any other program, and the shutdown goes on; the children's output is read to the end
all the same (a child blocked on a full pipe could not stop). A reader that stops reading (``| less``
left alone) makes lines drop, never the launcher wait: a write waits at most ``write_wait_s`` for room.

``run_sim(SimOptions(...))`` is the whole command as a function, for tests and scripts.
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from common.bus import BusError
from common.config import ConfigError, load_config
from common.keys import Keys

ROOT = Path(__file__).resolve().parents[2]
"""The directory that holds ``common/`` and ``services/``: put on the children's PYTHONPATH."""


class LaunchError(Exception):
    """Start-up failed; ``detail`` holds extra lines (a child's last stderr lines)."""

    def __init__(self, message: str, detail: list[str] | None = None) -> None:
        super().__init__(message)
        self.detail = detail or []


@dataclass
class SimOptions:
    config: str | None = None
    """Session config (TOML) for gateway and controller; defaults apply without one."""
    mode: str | None = None
    """``lockstep`` or ``realtime``; ``None``: the config's."""
    port: int = 7447
    duration_s: float | None = None
    ns: str | None = None
    robot: str | None = None
    start_timeout_s: float = 30.0
    grace_s: float = 3.0
    """How long each child gets after SIGINT (and again after SIGTERM) before the next signal."""
    json: bool = False
    status_period_s: float = 1.0
    python: str = sys.executable

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"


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


def _accepts(port: int, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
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


class Launcher(Console):
    name = "impctl sim"

    def __init__(self, options: SimOptions, out: TextIO | None = None, err: TextIO | None = None) -> None:
        super().__init__(out, err, options.json)
        self.o = options
        self.children: list[Child] = []
        self.stop_event = StopFlag()
        self.on_broken = self.stop_event.request
        self.bus = None

    # -- lifecycle ----------------------------------------------------------------------------------

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(var, "1")
        return env

    def _service_args(self, participants: list[str] | None = None) -> list[str]:
        args = ["--endpoint", self.o.endpoint]
        if participants is not None:
            args += ["--lockstep-participants", ",".join(participants)]
        if self.o.config:
            args += ["--config", str(Path(self.o.config).resolve())]
        if self.o.mode:
            args += ["--mode", self.o.mode]
        if self.o.ns:
            args += ["--ns", self.o.ns]
        if self.o.robot:
            args += ["--robot", self.o.robot]
        return args

    def _spawn(self, name: str, argv: list[str]) -> Child:
        child = Child(name, [self.o.python, "-m", *argv], self._env(), _die_with_parent())
        self.children.append(child)
        return child

    def _fail_if_exited(self, child: Child, during: str) -> None:
        if child.proc.poll() is not None:
            child.drain()
            code = child.proc.returncode
            how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
            raise LaunchError(f"{child.name} {how} {during}", child.last_lines())

    def _wait_router(self, router: Child) -> None:
        deadline = time.monotonic() + min(self.o.start_timeout_s, 15.0)
        while not _accepts(self.o.port):
            if router.proc.poll() is not None:
                # No reader threads yet: the router's output is small, read it directly.
                out, err = router.proc.communicate(timeout=2.0)
                lines = [ln for ln in (err or out or "").splitlines() if ln.strip()][-8:]
                raise LaunchError(f"router exited with code {router.proc.returncode} during start-up "
                                  f"(is port {self.o.port} in use?)", lines)
            if self.stop_event.is_set():
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                raise LaunchError(f"router did not listen on {self.o.endpoint} within {min(self.o.start_timeout_s, 15.0):g} s")
            time.sleep(0.05)

    def _wait_alive(self, keys: Keys, services: list[Child]) -> None:
        deadline = time.monotonic() + self.o.start_timeout_s
        waiting = {c.name for c in services}
        while waiting:
            for child in services:
                self._fail_if_exited(child, "during start-up")
            if self.stop_event.is_set():
                raise KeyboardInterrupt
            alive = {k.rsplit("/", 1)[-1] for k in self.bus.alive(keys.alive_all, timeout_s=0.5)}
            waiting -= alive
            if waiting and time.monotonic() > deadline:
                child = next(c for c in services if c.name in waiting)
                raise LaunchError(f"{child.name} did not come up within {self.o.start_timeout_s:g} s "
                                  f"(no liveliness token on {keys.alive(child.name)})", child.last_lines())
            if waiting:
                self.stop_event.wait(0.2)

    def start(self, keys: Keys) -> None:
        from common.bus import ZenohBus
        from common.config import BusConfig

        router = self._spawn("router", ["services.router", "--listen", self.o.endpoint])
        self._wait_router(router)
        configured = load_config(self.o.config).gateway.lockstep_participants
        service_args = self._service_args(sorted({*configured, "trajectory"}))
        gateway = self._spawn("gateway", ["services.gateway", *service_args])
        controller = self._spawn("controller", ["services.controller", *service_args])
        trajectory = self._spawn("trajectory", ["services.trajectory", *service_args])
        # Reader threads only after the last fork: preexec_fn runs in the child before exec.
        for child in self.children:
            child.start_readers(self.echo)
        self.bus = ZenohBus(BusConfig(endpoint=self.o.endpoint), mode="client")
        self._wait_alive(keys, [gateway, controller, trajectory])

    def shutdown(self) -> dict[str, Any]:
        """Close the launcher's session, then stop the children in reverse order."""
        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:  # closing must not keep the children running
                pass
            self.bus = None
        results = {}
        for child in reversed(self.children):
            try:
                code, how = child.stop(self.o.grace_s, self.stop_event)
            except Exception as exc:  # noqa: BLE001 - the next child is stopped all the same
                child.proc.kill()
                code, how = child.proc.poll(), f"SIGKILL ({type(exc).__name__})"
            child.drain(0.5)
            child.close_pipes()
            results[child.name] = {"pid": child.pid, "exit_code": code, "stopped_by": how}
        return results

    def run(self, install_signals: bool = True) -> int:
        o = self.o
        previous = stop_signals(self.stop_event) if install_signals else {}
        code = 0
        try:
            try:
                config = load_config(o.config)
                keys = Keys(o.ns or config.ns, o.robot or config.robot)
                mode = o.mode or config.gateway.mode
            except (ConfigError, ValueError) as exc:
                raise LaunchError(" ".join(str(exc).split())) from None
            if port_in_use(o.port):
                raise LaunchError(f"port {o.port} on 127.0.0.1 is already in use (another `impctl sim` or zenoh router?): "
                                  f"stop it, or choose another port with --port")
            self.start(keys)
            pids = {c.name: c.pid for c in self.children}
            self.emit("started", endpoint=o.endpoint, prefix=keys.prefix, mode=mode, pids=pids)
            self.say(f"impctl sim: up at {o.endpoint} as {keys.prefix} ({mode}); pids: "
                     + ", ".join(f"{n} {p}" for n, p in pids.items()) + "; Ctrl-C to stop")
            self._monitor(keys)
        except LaunchError as exc:
            self.fail(exc)
            code = 1
        except (BusError, OSError) as exc:
            self.error(f"impctl sim: {' '.join(str(exc).split())}")
            code = 1
        except KeyboardInterrupt:
            pass  # stopping during start-up is a normal stop
        except Exception as exc:  # noqa: BLE001 - the children must still be stopped
            self.error(f"impctl sim: {' '.join(str(exc).split()) or type(exc).__name__}")
            code = 1
        finally:
            if self.children:
                self.say("impctl sim: stopping " + ", ".join(c.name for c in reversed(self.children)))
            results = self.shutdown()
            self.emit("stopped", children=results, exit_code=code)
            forced = [n for n, r in results.items() if r["stopped_by"].startswith(("SIGTERM", "SIGKILL"))]
            if self.children:
                self.say("impctl sim: stopped" + (f" ({', '.join(forced)} needed SIGTERM/SIGKILL)" if forced else ""))
            restore_signals(previous)
        return code

    def _monitor(self, keys: Keys) -> None:
        from services.impctl.client import Sampler, summarize_state
        from services.impctl.render import sim_line

        sampler = Sampler()
        self.bus.subscribe(keys.state, sampler)
        started = time.monotonic()
        while not self.stop_event.is_set():
            if self.o.duration_s is not None and time.monotonic() - started >= self.o.duration_s:
                break
            wait = self.o.status_period_s
            if self.o.duration_s is not None:
                wait = min(wait, max(0.0, started + self.o.duration_s - time.monotonic()))
            if self.stop_event.wait(wait):
                break
            for child in self.children:
                self._fail_if_exited(child, "unexpectedly")
            state = summarize_state(*sampler.snapshot())
            sampler.reset()
            if self.o.json:
                self.emit("status", state=state)
            else:
                self.status_line(sim_line(state))


def run_sim(options: SimOptions, out: TextIO | None = None, err: TextIO | None = None, *,
            install_signals: bool = True) -> int:
    """Run the launcher until stopped; returns the exit code (0 after a requested stop)."""
    return Launcher(options, out, err).run(install_signals=install_signals)
