"""Start services from the service table as separate processes; restart crashes with back-off.

`python -m shared.launcher [service ...]` (or `ptp up`) runs the whole stack or a subset.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from shared import service_logging
from shared.service_table import EXIT_CANNOT_START, SERVICES, ServiceSpec, spec

log = logging.getLogger("launcher")
ROOT = Path(__file__).resolve().parents[1]
STOP_GRACE_S = 5.0
MAX_LOG_BYTES = 64 * 1024 * 1024  # a service log is set aside (as <name>.log.1) once it grows beyond this


class LogPump:
    """Copies a service's output from a pipe to <name>.log. The launcher, not the service, holds
    the file, so it can set the log aside while the service runs: a service writing to the file
    itself would go on writing to the one set aside. A write that fails (a full disk) drops that
    output and the pump goes on draining: a pipe nobody reads would block the service."""

    def __init__(self, path: Path):
        self.path = path
        self._file = open(path, "ab")  # noqa: SIM115 - here, so a log that cannot be opened is known before the start
        self._size = self._file.tell()
        self._failing = False
        self._thread: threading.Thread | None = None

    def start(self, pipe) -> None:
        self._thread = threading.Thread(target=self._copy, args=(pipe,), name=f"log-{self.path.stem}", daemon=True)
        self._thread.start()

    def _copy(self, pipe) -> None:
        try:
            while chunk := os.read(pipe.fileno(), 65536):
                try:
                    self._write(chunk)
                except OSError as exc:
                    if not self._failing:
                        log.error("cannot write %s (%s): its output is dropped until it can", self.path, exc)
                    self._failing = True
                    self._close_file()  # opened again for the next chunk
        finally:
            pipe.close()
            self._close_file()

    def _write(self, chunk: bytes) -> None:
        if self._file is None:
            self._file = open(self.path, "ab")  # noqa: SIM115
            self._size = self._file.tell()
        if self._size >= MAX_LOG_BYTES:  # one old log kept beside it
            self._close_file()
            with contextlib.suppress(FileNotFoundError):  # someone removed it: nothing to set aside
                self.path.replace(self.path.with_name(self.path.name + ".1"))
            self._file, self._size = open(self.path, "ab"), 0  # noqa: SIM115
        self._file.write(chunk)
        self._file.flush()  # as it comes: someone may be reading it (tail -f)
        self._size += len(chunk)
        if self._failing:
            self._failing = False
            log.info("writing %s again", self.path)

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):  # the buffered bytes of a failed write fail again
                f.close()

    def join(self, timeout_s: float) -> None:
        """Until the process's last output is in the file (its pipe closes when it exits)."""
        if self._thread is not None:
            self._thread.join(timeout_s)


def service_command(s: ServiceSpec) -> list[str]:
    """The command line that runs one service; docker-compose.yml uses exactly this too."""
    return ["python", "-m", s.module]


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
    log_pump: LogPump | None = field(default=None, repr=False)

    def start(self) -> None:
        cmd = [sys.executable if a == "python" else a for a in service_command(self.spec)]
        self.log_pump = None
        if self.log_dir is not None:
            path = self.log_dir / f"{self.spec.name}.log"
            try:
                self.log_dir.mkdir(parents=True, exist_ok=True)
                self.log_pump = LogPump(path)
            except OSError as exc:
                log.error("cannot open %s (%s): %s's output goes to this terminal", path, exc, self.spec.name)
        to_log = self.log_pump is not None
        self.proc = subprocess.Popen(
            cmd,
            cwd=ROOT,
            env=self.env,
            stdout=subprocess.PIPE if to_log else None,
            stderr=subprocess.STDOUT if to_log else None,
        )
        if to_log:
            self.log_pump.start(self.proc.stdout)
        self.started_at = time.monotonic()
        log.info("started %s (pid %d): %s", self.spec.name, self.proc.pid, " ".join(cmd))

    def poll(self, now: float) -> None:
        if self.proc is None:
            if not self.given_up and now >= self.next_start:
                self.start()
            return
        code = self.proc.poll()
        if code is None:
            if now - self.started_at > 30.0:
                self.backoff_s = 1.0  # it ran a while: the next crash starts the back-off afresh
            return
        if self.log_pump is not None:  # its last lines (why it exited) in the log before anyone reads of the exit
            self.log_pump.join(STOP_GRACE_S)
        if code == EXIT_CANNOT_START:
            self.proc, self.given_up = None, True
            log.error("%s cannot start with its settings or files (its log says why): not restarting", self.spec.name)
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

    def wait(self, deadline: float) -> None:
        if self.proc is None:
            return
        try:
            self.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in time; killing", self.spec.name)
            self.proc.kill()
            self.proc.wait()
        if self.log_pump is not None:
            self.log_pump.join(STOP_GRACE_S)


class Launcher:
    def __init__(
        self,
        names: Sequence[str] = (),
        *,
        env: dict[str, str] | None = None,
        log_dir: Path | None = None,
    ):
        specs = [spec(n) for n in names] if names else list(SERVICES)
        # PTP_LAUNCHER_PID: a service stops when this process dies, however it dies (service_main).
        base_env = {**os.environ, **(env or {}), "PYTHONPATH": str(ROOT), "PTP_LAUNCHER_PID": str(os.getpid())}
        self.processes = [ManagedProcess(s, base_env, log_dir) for s in specs]
        self._stop = threading.Event()

    def run(self, until: threading.Event | None = None, poll_s: float = 0.2) -> None:
        until = until or self._stop
        try:
            while not until.is_set():
                now = time.monotonic()
                for p in self.processes:
                    p.poll(now)
                if all(p.given_up for p in self.processes):
                    log.error("no service can start: stopping")
                    break
                until.wait(poll_s)
        finally:
            self.stop()

    def start(self) -> threading.Thread:
        th = threading.Thread(target=self.run, name="launcher", daemon=True)
        th.start()
        return th

    def request_stop(self) -> None:
        self._stop.set()

    def stop(self) -> None:
        for p in self.processes:
            p.stop()
        deadline = time.monotonic() + STOP_GRACE_S
        for p in self.processes:
            p.wait(deadline)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="ptp up", description=__doc__)
    parser.add_argument("services", nargs="*", help="subset to start (default: all)")
    parser.add_argument("--log-dir", type=Path, default=None, help="write each service's output here")
    parser.add_argument("--no-status", action="store_true", help="do not print the status table")
    args = parser.parse_args(argv)
    service_logging.configure("launcher")
    launcher = Launcher(args.services, log_dir=args.log_dir)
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
    if all(p.given_up for p in launcher.processes):
        raise SystemExit(EXIT_CANNOT_START)


if __name__ == "__main__":
    main()
