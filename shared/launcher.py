"""Start services from the service table as separate processes; restart crashes with back-off.

`python -m shared.launcher [service ...]` (or `ptp up`) runs the whole stack or a subset.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from shared import service_logging
from shared.atomic_file import replaced_on_success
from shared.project_root import ROOT
from shared.service_table import EXIT_CANNOT_START, SERVICES, ServiceSpec, spec, unknown_services
from shared.zenoh_config import LOOPBACK, session_settings

log = logging.getLogger("launcher")
STOP_GRACE_S = 5.0
MAX_LOG_BYTES = 64 * 1024 * 1024  # a service log is set aside (as <name>.log.1) once it grows beyond this
LOG_RETRY_S = 60.0  # after a set-aside failed: not a 64 MB copy every poll onto a full disk


def set_aside_if_large(path: Path) -> bool:
    """Copy a log beyond MAX_LOG_BYTES to <name>.log.1 and empty it, while its service writes on;
    False if that failed (a full disk: the log grows on and the old .1 is kept whole).
    The service's output is the file itself, opened for appending, so it never waits for the
    launcher, and its last lines land even if the launcher was killed; the price is that a line
    written between the copy and the truncation is lost (logrotate's copytruncate)."""
    aside = path.with_name(path.name + ".1")
    try:
        if path.stat().st_size <= MAX_LOG_BYTES:
            return True
        with replaced_on_success(aside) as tmp:
            shutil.copyfile(path, tmp)
        os.truncate(path, 0)  # appends go on at the new end
    except FileNotFoundError:  # removed by someone: the service writes to what it has open
        return True
    except OSError as exc:
        log.warning("cannot set %s aside (%s): tried again in %.0f s", path, exc, LOG_RETRY_S)
        return False
    return True


def service_command(s: ServiceSpec) -> list[str]:
    """The command line that runs one service; docker-compose.yml uses exactly this too."""
    return ["python", "-m", s.module]


def service_env(overrides: dict[str, str] | None = None, *, stop_with_this_process: bool) -> dict[str, str]:
    """The environment a service process of this checkout runs in: this one's, with `overrides`."""
    env = {
        **os.environ,
        **(overrides or {}),
        "PYTHONPATH": str(ROOT),
        # The launcher runs it in the caller's directory, whose `shared` or `services` must not shadow the repo's.
        "PYTHONSAFEPATH": "1",
    }
    if stop_with_this_process:  # the service stops when this process dies, however it dies (service_main)
        env["PTP_LAUNCHER_PID"] = str(os.getpid())
    return env


@dataclass
class ManagedProcess:
    spec: ServiceSpec
    env: dict[str, str]
    log_dir: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    given_up: bool = False  # it exited EXIT_CANNOT_START: restarting would fail the same way
    backoff_s: float = 1.0
    next_start: float = 0.0
    started_at: float = 0.0
    _log_file: object = field(default=None, repr=False)
    _next_set_aside: float = 0.0  # monotonic time the log may be set aside again

    @property
    def log_path(self) -> Path | None:
        return self.log_dir / f"{self.spec.name}.log" if self.log_dir is not None else None

    def start(self) -> None:
        cmd = [sys.executable if a == "python" else a for a in service_command(self.spec)]
        if self._log_file is not None:  # the last run's: a service restarting for days must not run out of files
            self._log_file.close()
            self._log_file = None
        if self.log_path is not None:
            try:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                set_aside_if_large(self.log_path)
                self._log_file = open(self.log_path, "ab")  # noqa: SIM115 - lives with the process
            except OSError as exc:
                log.error("cannot open %s (%s): %s's output goes to this terminal", self.log_path, exc, self.spec.name)
        out = self._log_file
        # In the launcher's directory: relative paths (var/, PTP_*_PATH, --log-dir) mean what they
        # mean to a service run alone there.
        self.proc = subprocess.Popen(cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT if out else None)
        self.started_at = time.monotonic()
        log.info("started %s (pid %d): %s", self.spec.name, self.proc.pid, " ".join(cmd))

    def poll(self, now: float) -> None:
        if self.proc is None:
            if not self.given_up and now >= self.next_start:
                self.start()
            return
        code = self.proc.poll()
        if code is None:
            due = self._log_file is not None and now >= self._next_set_aside
            if due and not set_aside_if_large(self.log_path):
                self._next_set_aside = now + LOG_RETRY_S
            if now - self.started_at > 30.0:
                self.backoff_s = 1.0  # it ran a while: the next crash starts the back-off afresh
            return
        if code == EXIT_CANNOT_START:
            self.proc, self.given_up = None, True
            # Where its output went: its log, or (no --log-dir, or a log that would not open) this terminal.
            why = f"its log {self.log_path} says why" if self._log_file is not None else "its output above says why"
            log.error("%s cannot start with its settings or files (%s): not restarting", self.spec.name, why)
            return
        delay = self.backoff_s
        self.next_start = now + delay
        self.backoff_s = min(delay * 2, 30.0)
        self.proc = None
        # Counted last: whoever sees the new count (status, tests) sees the back-off that goes with it.
        self.restarts += 1
        log.warning("%s exited with %s; restart %d in %.0f s", self.spec.name, code, self.restarts, delay)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def wait(self, deadline: float) -> bool:
        """Wait for it to exit by `deadline`, then kill it; whether it had to be killed."""
        if self.proc is None:
            return False
        try:
            self.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in time; killing", self.spec.name)
            self.proc.kill()
            self.proc.wait()
            return True
        return False


class PortTaken(RuntimeError):
    """A service's port in the table already has a listener: the service would exit on "address in
    use" and be restarted without end (each restart reloading torch on shared cores)."""


def _listen_port(endpoint: str) -> tuple[int | None, tuple[int, str] | None]:
    """The port of a listen endpoint (None for a form without one), and where to probe it on this
    host: (address family, address) for a loopback or wildcard host, None for any other (a probe of
    another address may be answered by something on the way, not by a listener here)."""
    found = re.fullmatch(r"(tcp|udp|quic|tls)/(.+):([0-9]+)(#.*)?", endpoint)
    if found is None:
        return None, None
    protocol, host, port = found.group(1), found.group(2), int(found.group(3))
    if protocol != "tcp":
        return port, None
    if host in ("0.0.0.0", "localhost") or host.startswith("127."):
        return port, (socket.AF_INET, LOOPBACK)
    if host in ("[::]", "[::1]"):
        return port, (socket.AF_INET6, "::1")
    return port, None


def _listening(family: int, address: str, port: int) -> bool:
    with socket.socket(family) as probe:
        probe.settimeout(0.5)
        try:
            return probe.connect_ex((address, port)) == 0
        except OSError:  # no IPv6 here, say: nothing listens there
            return False


def refuse_taken_ports(specs: Sequence[ServiceSpec], env: Mapping[str, str]) -> None:
    """PortTaken if something listens where a service in `specs` would listen (its endpoints as
    its session will have them: the table's port, or PTP_ZENOH_LISTEN's; none for a client), or
    if PTP_ZENOH_LISTEN gives several of them one fixed port. A connect, not a bind: a port a
    stopped stack left in TIME_WAIT is free to take."""
    listen = {s.name: [_listen_port(e) for e in session_settings(s.port, env)["listen"] or []] for s in specs}
    fixed = sorted({port for ports in listen.values() for port, _ in ports if port})
    if "PTP_ZENOH_LISTEN" in env and len(specs) > 1 and fixed:
        raise PortTaken(
            f"PTP_ZENOH_LISTEN gives all {len(specs)} services started here port {', '.join(map(str, fixed))}: "
            "start one service per `ptp up` with it, or leave it unset for the table's ports"
        )
    taken = [
        f"{port} ({name})"
        for name, ports in listen.items()
        for port, where in ports
        if port and where is not None and _listening(*where, port)
    ]
    if taken:
        raise PortTaken(
            f"port {', '.join(taken)} already taken: another `ptp up`, or a service run alone? (`ptp status` "
            "shows what runs) Stop it, or give these services other ports (PTP_ZENOH_LISTEN)"
        )


class Launcher:
    def __init__(
        self,
        names: Sequence[str] = (),
        *,
        env: dict[str, str] | None = None,
        log_dir: Path | None = None,
    ):
        specs = [spec(n) for n in names] if names else list(SERVICES)
        base_env = service_env(env, stop_with_this_process=True)
        refuse_taken_ports(specs, base_env)
        self.processes = [ManagedProcess(s, base_env, log_dir) for s in specs]
        self._stop = threading.Event()
        # run()'s own stop and a caller's (the demo's) may overlap: the second waits, then finds none running.
        self._stopping = threading.Lock()

    def run(self, until: threading.Event | None = None, poll_s: float = 0.2) -> None:
        until = until or self._stop
        try:
            while not until.is_set():
                now = time.monotonic()
                for p in self.processes:
                    p.poll(now)
                given_up = self.given_up()
                if given_up:  # the others would run on without it (no trainer: nothing learns)
                    if len(given_up) < len(self.processes):
                        log.error("%s cannot start: stopping the others", ", ".join(given_up))
                    break
                until.wait(poll_s)
        finally:
            self.stop()

    def given_up(self) -> list[str]:
        """The services that cannot start (exited EXIT_CANNOT_START), by name."""
        return [p.spec.name for p in self.processes if p.given_up]

    def start(self) -> threading.Thread:
        th = threading.Thread(target=self.run, name="launcher", daemon=True)
        th.start()
        return th

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        with self._stopping:
            self._stop_running()

    def _stop_running(self) -> None:
        # Those still running: a second stop (the demo's, after run's own) finds none, and says nothing.
        running = [p for p in self.processes if p.proc is not None and p.proc.poll() is None]
        if not running:  # every one gave up, waits to restart or has stopped: nothing to stop, nothing to say
            return
        # Said, as a stop takes up to the grace period: a Ctrl-C was heard, and it ended.
        log.info("stopping %d services", len(running))
        began = time.monotonic()
        for p in running:
            p.stop()
        killed = [p.spec.name for p in running if p.wait(began + STOP_GRACE_S)]
        took_s = time.monotonic() - began
        if killed:
            log.warning(
                "stopped %d services in %.1f s; killed after the %g s grace period: %s",
                len(running),
                took_s,
                STOP_GRACE_S,
                ", ".join(killed),
            )
        else:
            log.info("stopped %d services in %.1f s", len(running), took_s)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ptp up", description=__doc__)
    parser.add_argument("services", nargs="*", help="subset to start (default: all)")
    parser.add_argument("--log-dir", type=Path, default=None, help="write each service's output here")
    parser.add_argument("--no-status", action="store_true", help="do not print the status table")
    args = parser.parse_intermixed_args(argv)  # options before, after or between the names
    twice = sorted({n for n in args.services if args.services.count(n) > 1})
    problem = unknown_services(args.services) or (twice and f"named more than once: {', '.join(twice)}")
    if problem:
        parser.error(problem)
    return args


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    service_logging.configure("launcher")
    try:
        launcher = Launcher(args.services, log_dir=args.log_dir)
    except (PortTaken, ValueError) as exc:  # ValueError: a PTP_ZENOH_MODE the services would refuse too
        log.error("cannot start: %s", exc)
        raise SystemExit(EXIT_CANNOT_START) from None
    signal.signal(signal.SIGTERM, lambda *_: launcher.request_stop())
    signal.signal(signal.SIGINT, lambda *_: launcher.request_stop())
    monitor = None
    if not args.no_status:
        from shared.status_monitor import StatusMonitor

        monitor = StatusMonitor()
        monitor.print_every(5.0, launcher._stop)
    try:
        launcher.run()
    finally:
        if monitor is not None:
            monitor.close()
    if launcher.given_up():
        raise SystemExit(EXIT_CANNOT_START)


if __name__ == "__main__":
    main()
