"""``impctl up``: a compose deployment run as local processes, supervised.

Start order from ``depends_on``; each dependency waited for as its condition says (started, healthy by
its health check: a port that accepts, or a liveliness token). During start-up a service that exits
ends the launch with its last lines of output (a missing model, a bad config, a port in use). Once
ready, restart policies apply: ``on-failure[:N]`` restarts after a non-zero exit (or a signal),
``always`` and ``unless-stopped`` after any exit, with a growing back-off. On Ctrl-C, SIGTERM, SIGHUP or
after ``duration_s`` the services stop in reverse start order (SIGINT, then SIGTERM, then SIGKILL after a
grace period each; a second signal shortens them), so the recorder, started early, finalises its file
after the others stopped. That shutdown happens whatever ended the run: a broken stdout or stderr (a
``| tee`` that died with the same Ctrl-C, ``| head``, a closed terminal) silences the launcher's own output
and stops the launch, and any exception in the launcher still stops every service.

The state of a launch (supervisor pid and its start time, services, pids, restarts) is kept in
``<state_dir>/up.json`` and every service's output in ``<state_dir>/logs/<service>.log``, for ``impctl
down`` and ``impctl logs``. A state whose supervisor is gone (or whose pid now belongs to another process)
is stale and does not block the next launch (``launch_running``).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from services.impctl.compose import Deployment, ServiceSpec
from services.impctl.launcher import (
    ROOT,
    Child,
    Console,
    LaunchError,
    StopFlag,
    _die_with_parent,
    restore_signals,
    stop_signals,
)

STATE_FILE = "up.json"
STATE_WINDOW_S = 0.3
"""Before each status line the robot state is sampled this long (the rate and the newest state come from it)."""


def process_start_ticks(pid: int) -> int | None:
    """When process ``pid`` started (clock ticks since boot, Linux ``/proc``), or None if unknown or gone:
    tells a live launch from a later process that got the same pid."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def launch_running(data: dict) -> bool:
    """Whether the launch that wrote ``data`` (an ``up.json``) still runs: its supervisor pid is alive,
    is the same process (start time, where known) and the state is not final."""
    try:
        pid = int(data["pid"])
        os.kill(pid, 0)
    except (OSError, KeyError, ValueError, TypeError):
        return False
    recorded, now = data.get("pid_start"), process_start_ticks(pid)
    if recorded is not None and now is not None and recorded != now:
        return False  # the pid was reused
    return data.get("state") in ("starting", "ready", "stopping")


@dataclass
class UpOptions:
    prefix: str
    """``<ns>/<robot>`` of the deployment: where its robot state is watched."""
    endpoint: str
    state_dir: Path
    duration_s: float | None = None
    start_timeout_s: float = 60.0
    grace_s: float = 5.0
    json: bool = False
    echo: bool = True
    """Echo the services' output on stderr (off when detached: it goes to the log files only)."""
    status_period_s: float = 1.0
    python: str = sys.executable
    description: str = ""


@dataclass
class Running:
    spec: ServiceSpec
    child: Child | None = None
    status: str = "waiting"
    """waiting, starting, up, exited, restarting, failed, stopped."""
    restarts: int = 0
    exit_code: int | None = None
    restart_at: float | None = None
    last_health: float = 0.0
    started_at: float = 0.0
    history: list[dict] = field(default_factory=list)


class Supervisor(Console):
    name = "impctl up"

    def __init__(self, deployment: Deployment, options: UpOptions, out: TextIO | None = None,
                 err: TextIO | None = None) -> None:
        super().__init__(out, err, options.json)
        self.d, self.o = deployment, options
        self.services = {name: Running(deployment.services[name]) for name in deployment.order}
        self.stop_event = StopFlag()
        self.on_broken = self.stop_event.request
        self.bus = None
        self._logs: dict[str, Any] = {}
        self.state = "starting"
        self.started = time.monotonic()

    # -- output -------------------------------------------------------------------------------------

    def _echo(self, name: str, line: str) -> None:
        log = self._logs.get(name)
        if log is not None:
            try:
                log.write(line + "\n")
                log.flush()
            except (OSError, ValueError):
                pass
        if self.o.echo:
            self.echo(name, line)

    def _write_state(self) -> None:
        data = {
            "pid": os.getpid(), "pid_start": process_start_ticks(os.getpid()), "state": self.state,
            "compose": str(self.d.path), "endpoint": self.o.endpoint,
            "prefix": self.o.prefix, "description": self.o.description, "logs": str(self.o.state_dir / "logs"),
            "services": {n: {"pid": r.child.pid if r.child else None, "status": r.status, "restarts": r.restarts,
                             "exit_code": r.exit_code, "restart": r.spec.restart} for n, r in self.services.items()},
        }
        tmp = self.o.state_dir / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(data, indent=1))
        tmp.replace(self.o.state_dir / STATE_FILE)

    # -- processes ----------------------------------------------------------------------------------

    def _env(self, spec: ServiceSpec) -> dict[str, str]:
        env = dict(os.environ)
        env.update(spec.environment)
        env["PYTHONUNBUFFERED"] = "1"
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
        return env

    def _argv(self, spec: ServiceSpec) -> list[str]:
        argv = list(spec.command)
        if argv[0] in ("python", "python3"):
            argv[0] = self.o.python  # the interpreter (and virtualenv) impctl runs in
        return argv

    def _spawn(self, running: Running) -> None:
        name = running.spec.name
        if name not in self._logs:
            self._logs[name] = open(self.o.state_dir / "logs" / f"{name}.log", "a", encoding="utf-8")  # noqa: SIM115
        try:
            child = Child(name, self._argv(running.spec), self._env(running.spec), _die_with_parent())
        except OSError as exc:
            raise LaunchError(f"{name}: cannot start {running.spec.command[0]!r}: {exc.strerror or exc}") from None
        child.start_readers(self._echo)
        running.child, running.status, running.started_at = child, "starting", time.monotonic()
        running.exit_code, running.restart_at = None, None
        self._echo(name, f"--- started pid {child.pid}: {' '.join(running.spec.command)}")

    def _healthy(self, running: Running) -> bool:
        check = running.spec.health
        if check is None:
            return running.child is not None and running.child.proc.poll() is None
        if check.listen is not None:
            return check.port_ok()
        if self.bus is None:
            from common.bus import ZenohBus
            from common.config import BusConfig

            self.bus = ZenohBus(BusConfig(endpoint=self.o.endpoint), mode="client")
        return check.token_ok(self.bus, timeout_s=0.3)

    def _exited(self, running: Running, during: str) -> LaunchError:
        child = running.child
        child.drain(0.5)
        code = child.proc.returncode
        how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
        return LaunchError(f"{running.spec.name} {how} {during}", child.last_lines())

    def _condition_met(self, dep: str, condition: str) -> bool:
        r = self.services[dep]
        if condition == "service_started":
            return r.child is not None
        if condition == "service_completed_successfully":
            return r.child is not None and r.child.proc.poll() == 0
        return r.status == "up"

    # -- start --------------------------------------------------------------------------------------

    def start(self) -> None:
        deadline = time.monotonic() + self.o.start_timeout_s
        pending = list(self.d.order)
        while pending or any(r.status == "starting" for r in self.services.values()):
            if self.stop_event.is_set():
                raise KeyboardInterrupt
            for r in self.services.values():
                if r.child is not None and r.status == "starting":
                    if r.child.proc.poll() is not None and r.spec.name not in self._completed_ok():
                        raise self._exited(r, "during start-up")
                    if self._healthy(r):
                        r.status = "up"
                        self.say(f"impctl up: {r.spec.name} is up (pid {r.child.pid})")
                        self._write_state()
            for name in list(pending):
                spec = self.d.services[name]
                if all(self._condition_met(dep, cond) for dep, cond in spec.depends_on.items()):
                    self._spawn(self.services[name])
                    pending.remove(name)
                    self._write_state()
            if time.monotonic() > deadline:
                late = [r for r in self.services.values() if r.status in ("starting", "waiting")]
                r = late[0]
                what = "never started: it waits for " + ", ".join(
                    f"{d} ({c})" for d, c in r.spec.depends_on.items() if not self._condition_met(d, c)) \
                    if r.child is None else self._health_text(r)
                raise LaunchError(f"{r.spec.name} did not come up within {self.o.start_timeout_s:g} s: {what}",
                                  r.child.last_lines() if r.child else [])
            self.stop_event.wait(0.1)

    def _completed_ok(self) -> set[str]:
        return {n for n, r in self.services.items() if r.child is not None and r.child.proc.poll() == 0}

    @staticmethod
    def _health_text(r: Running) -> str:
        check = r.spec.health
        if check is None:
            return "not running"
        if check.listen is not None:
            return f"nothing accepts on {check.listen}"
        return f"no liveliness token {check.alive}"

    # -- supervision --------------------------------------------------------------------------------

    def _supervise_once(self) -> None:
        now = time.monotonic()
        for r in self.services.values():
            if r.child is None:
                continue
            code = r.child.proc.poll()
            if r.status in ("up", "starting") and code is not None:
                r.child.drain(0.5)
                r.exit_code = code
                how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
                restart = r.spec.restart in ("always", "unless-stopped") or (r.spec.restart == "on-failure" and code != 0)
                if restart and r.spec.max_restarts is not None and r.restarts >= r.spec.max_restarts:
                    restart = False
                    how += f", {r.restarts} restarts used up"
                if restart:
                    delay = min(0.5 * 2 ** min(r.restarts, 4), 5.0)
                    r.status, r.restart_at = "restarting", now + delay
                    self.say(f"impctl up: {r.spec.name} stopped ({how}); restarting in {delay:g} s ({r.spec.restart})")
                else:
                    r.status = "failed" if code != 0 else "exited"
                    self.say(f"impctl up: {r.spec.name} stopped ({how}); not restarted (restart: {r.spec.restart})")
                self.emit("service_exit", service=r.spec.name, exit_code=code, restarting=restart)
                self._write_state()
            elif r.status == "restarting" and now >= r.restart_at:
                r.restarts += 1
                r.child.close_pipes()
                self._spawn(r)
                self.emit("service_restart", service=r.spec.name, restarts=r.restarts, pid=r.child.pid)
                self._write_state()
            elif r.status == "starting" and now - r.last_health > 0.5:
                r.last_health = now
                if self._healthy(r):
                    r.status = "up"
                    self.say(f"impctl up: {r.spec.name} is up again (pid {r.child.pid}, restart {r.restarts})")
                    self._write_state()

    def status(self, robot: dict | None) -> dict:
        return {"state": self.state, "uptime_s": round(time.monotonic() - self.started, 1),
                "services": {n: {"status": r.status, "pid": r.child.pid if r.child else None, "restarts": r.restarts}
                             for n, r in self.services.items()},
                "robot": robot}

    def _status_line(self, status: dict) -> str:
        from services.impctl.render import sim_line

        parts = []
        for name, s in status["services"].items():
            mark = {"up": "up", "starting": "starting", "restarting": "restarting"}.get(s["status"], s["status"].upper())
            parts.append(f"{name} {mark}" + (f" ({s['restarts']}x)" if s["restarts"] else ""))
        return f"{status['uptime_s']:.0f} s | " + ", ".join(parts) + " | " + sim_line(status["robot"])

    def monitor(self) -> None:
        from services.impctl.client import Sampler, summarize_state

        sampler = Sampler()
        if self.bus is None:
            self._healthy(next(iter(self.services.values())))  # opens the session if no check did
        started = time.monotonic()
        next_status = started + self.o.status_period_s
        end_window = None
        while not self.stop_event.is_set():
            if self.o.duration_s is not None and time.monotonic() - started >= self.o.duration_s:
                break
            self._supervise_once()
            now = time.monotonic()
            if end_window is None and self.bus is not None and now >= next_status - STATE_WINDOW_S:
                # The robot's states are sampled over a short window before each status line only: the rest of
                # the time the robot's 1 kHz stream is not sent to this process at all.
                sampler.reset()
                end_window = self.bus.subscription(f"{self.o.prefix}/robot/state", sampler)
            if now >= next_status:
                next_status += self.o.status_period_s
                if end_window is not None:
                    end_window()
                    end_window = None
                robot = summarize_state(*sampler.snapshot())
                sampler.reset()
                status = self.status(robot)
                if self.o.json:
                    self.emit("status", **status)
                else:
                    self.status_line(self._status_line(status)[:200] if self._tty else self._status_line(status))
            self.stop_event.wait(0.1)
        if end_window is not None:
            end_window()

    # -- stop ---------------------------------------------------------------------------------------

    def shutdown(self) -> dict[str, Any]:
        """Stop every service in reverse start order; nothing here may keep a later service running."""
        self.state = "stopping"
        self._try_write_state()
        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:  # closing must not keep the services running
                pass
            self.bus = None
        results = {}
        for name in reversed(self.d.order):
            r = self.services[name]
            if r.child is None:
                continue
            try:
                code, how = r.child.stop(self.o.grace_s, self.stop_event)
            except Exception as exc:  # noqa: BLE001 - the next service is stopped all the same
                r.child.proc.kill()
                code, how = r.child.proc.poll(), f"SIGKILL ({type(exc).__name__})"
            r.child.drain(0.5)
            r.child.close_pipes()
            r.status = "stopped"
            results[name] = {"pid": r.child.pid, "exit_code": code, "stopped_by": how, "restarts": r.restarts}
        for log in self._logs.values():
            try:
                log.close()
            except OSError:
                pass
        return results

    def _try_write_state(self) -> None:
        try:
            self._write_state()
        except OSError as exc:
            self.error(f"impctl up: cannot write {self.o.state_dir / STATE_FILE}: {exc.strerror or exc}")

    def run(self, install_signals: bool = True) -> int:
        previous = stop_signals(self.stop_event) if install_signals else {}
        code = 0
        try:
            (self.o.state_dir / "logs").mkdir(parents=True, exist_ok=True)
            self._write_state()
            self.start()
            self.state = "ready"
            self._write_state()
            pids = {n: r.child.pid for n, r in self.services.items() if r.child}
            self.emit("ready", endpoint=self.o.endpoint, prefix=self.o.prefix, pids=pids, compose=str(self.d.path))
            self.say(f"impctl up: ready at {self.o.endpoint} as {self.o.prefix} ({self.o.description}); pids: "
                     + ", ".join(f"{n} {p}" for n, p in pids.items()) + "; Ctrl-C to stop")
            self.monitor()
        except LaunchError as exc:
            self.state = "failed"
            self.fail(exc)
            code = 1
        except KeyboardInterrupt:
            pass  # a stop during start-up is a normal stop
        except Exception as exc:  # noqa: BLE001 - the services must still be stopped
            self.state = "failed"
            self.error(f"impctl up: {' '.join(str(exc).split()) or type(exc).__name__}")
            code = 1
        finally:
            running = [n for n in reversed(self.d.order) if self.services[n].child is not None]
            if running:
                self.say("impctl up: stopping " + ", ".join(running))
            results = self.shutdown()
            self.state = "stopped" if code == 0 else "failed"
            self._try_write_state()
            self.emit("stopped", services=results, exit_code=code)
            forced = [n for n, r in results.items() if r["stopped_by"].startswith(("SIGTERM", "SIGKILL"))]
            if running:
                self.say("impctl up: stopped" + (f" ({', '.join(forced)} needed SIGTERM/SIGKILL)" if forced else ""))
            restore_signals(previous)
        return code
