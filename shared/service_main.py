"""`python -m services.<name>`: one service alone, over Zenoh, until SIGINT/SIGTERM.

A service that cannot start says why in one line (once its settings parse, `--log-level DEBUG`
adds the traceback).
Settings, files or a store it cannot use exit with EXIT_CANNOT_START, which the launcher does not
restart (a restart would fail the same way); a Zenoh session that cannot open (its port taken:
another copy running) exits 1 before anything is loaded, and is restarted with back-off.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence

import zenoh
from pydantic import ValidationError

from shared import service_logging, service_table
from shared.service_runner import ServiceRunner
from shared.zenoh_bus import ZenohBus
from shared.zenoh_config import build_config, zenoh_error_text

log = logging.getLogger(__name__)

# What restarting cannot mend: a setting that fails validation (pydantic's errors are ValueErrors;
# so are unreadable checkpoints and a store of another layout), a missing or unreadable file.
CANNOT_START_ERRORS = (ValueError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)


def load_service(name: str):
    """The service module holding `Settings` and `build_core`, per the service table."""
    spec = service_table.spec(name)
    return spec, importlib.import_module(f"{spec.module}.service")


def load_settings(spec: service_table.ServiceSpec, module, **init):
    """The service's settings as it runs on them (`init` as Settings takes them: CLI arguments or
    values), refusing what it would ignore without a word: a PTP_<SERVICE>_* variable naming no
    setting, and a setting the service has no use for. ValueError for those and for invalid values."""
    module.Settings.refuse_unknown_environment(os.environ)
    settings = module.Settings(**init)
    spec.refuse_unused_settings(settings)
    return settings


def one_line_reason(exc: BaseException) -> str:
    """`Type: what went wrong` in one line: pydantic's multi-line report of a ValidationError as
    each error's `field: message`, joined by `; `."""
    if isinstance(exc, ValidationError):
        what = "; ".join(
            f"{'.'.join(map(str, error['loc']))}: {error['msg']}" if error["loc"] else error["msg"]
            for error in exc.errors()
        )
    else:
        what = zenoh_error_text(exc)
    return f"{type(exc).__name__}: {what}"


def cannot_start_line(name: str, exc: BaseException) -> str:
    """What a service that cannot start says, in one line (the lockstep mission says it the same way)."""
    return f"{name}: cannot start: {one_line_reason(exc)}"


def _cannot_start(name: str, exc: BaseException, code: int):
    # "cannot start" is for what a restart cannot mend (exit 2); a session that cannot open yet (a
    # router not up, a port still held) may open on the restart its launcher or Docker makes.
    line = (
        cannot_start_line(name, exc)
        if code == service_table.EXIT_CANNOT_START
        else f"{name}: cannot open its Zenoh session yet (exit 1: to be restarted): {one_line_reason(exc)}"
    )
    print(line, file=sys.stderr, flush=True)
    log.debug("%s: startup failure", name, exc_info=exc)
    raise SystemExit(code)


def _stop_with_the_launcher() -> None:
    """Under a launcher (PTP_LAUNCHER_PID), have the kernel send SIGTERM when the launcher dies,
    even by SIGKILL: an orphaned service would hold its port, and the next launcher's copy would
    restart forever on "address in use"."""
    launcher = os.environ.get("PTP_LAUNCHER_PID", "")
    if not launcher.isascii() or not launcher.isdigit() or not sys.platform.startswith("linux"):
        return
    pr_set_pdeathsig = 1
    if ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM) != 0:
        log.warning("cannot ask to stop with the launcher (prctl: errno %d)", ctypes.get_errno())
    if os.getppid() != int(launcher):  # it died before we asked: nothing to run for
        raise SystemExit(0)


def main(name: str, argv: Sequence[str] | None = None) -> None:
    spec, module = load_service(name)
    args = list(sys.argv[1:] if argv is None else argv)
    stop = threading.Event()

    def on_signal(signum, _frame):
        if not stop.is_set():  # Ctrl-C under the launcher brings SIGINT and the launcher's SIGTERM
            log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    # From the start: a signal while models load stops the service once they have loaded.
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    _stop_with_the_launcher()
    try:
        settings = load_settings(spec, module, _cli_parse_args=args, _cli_prog_name=f"python -m {spec.module}")
        service_logging.configure(name, settings.log_level)
        settings.configure_process()
        config = build_config(spec.port)
    except (*CANNOT_START_ERRORS, zenoh.ZError) as exc:  # a ZError here: a malformed endpoint or config file
        _cannot_start(name, exc, service_table.EXIT_CANNOT_START)
    try:
        bus = ZenohBus(config)
    except zenoh.ZError as exc:
        hint = f" (is another {name} running? `ptp status` lists them)" if "in use" in str(exc) else ""
        _cannot_start(name, RuntimeError(f"{zenoh_error_text(exc)}{hint}"), 1)
    try:
        core = module.build_core(settings)
    except CANNOT_START_ERRORS as exc:
        bus.close()
        _cannot_start(name, exc, service_table.EXIT_CANNOT_START)
    runner = ServiceRunner(core, spec, bus, settings)
    runner.start()
    log.info("%s running for %s", name, "every robot" if spec.multi_robot else f"robot {settings.robot}")
    try:
        runner.run(stop)
    finally:
        runner.close()
        core.close()
        bus.close()
        log.info("%s stopped", name)
