"""`python -m services.<name>`: one service alone, over Zenoh, until SIGINT/SIGTERM."""

from __future__ import annotations

import importlib
import logging
import signal
import sys
import threading
from collections.abc import Sequence

from shared import service_logging, service_table
from shared.service_runner import ServiceRunner
from shared.zenoh_bus import ZenohBus
from shared.zenoh_config import build_config

log = logging.getLogger(__name__)


def load_service(name: str):
    """The service module holding `Settings` and `build_core`, per the service table."""
    spec = service_table.spec(name)
    return spec, importlib.import_module(f"{spec.module}.service")


def main(name: str, argv: Sequence[str] | None = None) -> None:
    spec, module = load_service(name)
    args = list(sys.argv[1:] if argv is None else argv)
    settings = module.Settings(_cli_parse_args=args, _cli_prog_name=f"python -m {spec.module}")
    service_logging.configure(name, settings.log_level)
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    settings.configure_process()
    core = module.build_core(settings)
    bus = ZenohBus(build_config(spec.port))
    runner = ServiceRunner(core, spec, bus, settings)
    runner.start()
    log.info("%s running for robot %s", name, settings.robot)
    try:
        runner.run(stop)
    finally:
        runner.close()
        core.close()
        bus.close()
        log.info("%s stopped", name)
