"""Validated per-service configuration: defaults, then PTP_<SERVICE>_* environment, then CLI."""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Mapping
from contextlib import contextmanager

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from proto.messages import RobotName
from shared import service_logging
from shared.service_table import SERVICES

DEFAULT_ROBOT = "robot0"
# The variables every ptp process may read besides its service's own PTP_<SERVICE>_* settings.
PROCESS_VARIABLES = frozenset(
    {"PTP_ZENOH_MODE", "PTP_ZENOH_CONNECT", "PTP_ZENOH_LISTEN", "PTP_LOG_FORMAT", "PTP_LAUNCHER_PID"}
)
MAX_STATUS_PERIOD_S = 6.0


class ServiceSettings(BaseSettings):
    """Fields every service has. Subclasses set ``model_config = service_config("decoder")``."""

    model_config = SettingsConfigDict(env_prefix="PTP_", extra="forbid")

    robot: RobotName = DEFAULT_ROBOT
    log_level: str = "INFO"
    # The container health check hears a status within what its timeout leaves (healthcheck.py):
    # a longer period would fail it on a healthy service.
    status_period_s: float = Field(
        default=1.0, gt=0, le=MAX_STATUS_PERIOD_S, description="seconds between status messages"
    )
    tick_hz: float | None = Field(
        default=None,
        ge=0,
        description="override the table's tick rate; 0 = as fast as possible (a service that does not tick refuses it)",
    )
    wait_for_s: float = Field(
        default=60.0,
        ge=0,
        description="how long the first tick waits for the services the table says it waits for; 0 = not at all "
        "(a service that waits for none refuses it)",
    )

    @classmethod
    def refuse_unknown_environment(cls, environ: Mapping[str, str]) -> None:
        """pydantic-settings reads only the names it knows, so a misspelled PTP_<SERVICE>_* variable
        would be ignored without a word and the service would run on the default: refuse it, and
        what every ptp process refuses (refuse_unknown_process_environment)."""
        prefix = cls.model_config["env_prefix"].upper()
        known = sorted(name.upper() for name in cls.model_fields)
        for var in sorted(environ):
            upper = var.upper()
            name = upper.removeprefix(prefix)
            if upper.startswith(prefix) and name not in known:
                close = difflib.get_close_matches(name, known, n=1)  # by the name alone: all share the prefix
                hint = f" (did you mean {prefix}{close[0]}?)" if close else ""
                raise ValueError(f"{var} names no setting of this service{hint}")
        refuse_unknown_process_environment(environ)

    def configure_process(self) -> None:
        """Process-wide settings. Whatever runs a core as its process applies them (the service
        entry point, the lockstep mission, process replay); ``build_core`` never does, so building
        a core inside another program leaves that program as it was."""

    @contextmanager
    def process_configured(self) -> Iterator[None]:
        """These process-wide settings for the length of a block, then the caller's again: for a
        program that runs a core as that service would run (a benchmark, an evaluation)."""
        saved = self._process_state()
        self.configure_process()
        try:
            yield
        finally:
            self._restore_process_state(saved)

    def _process_state(self) -> object:
        return None

    def _restore_process_state(self, state: object) -> None:
        pass


class TorchServiceSettings(ServiceSettings):
    """Settings of a service whose core runs torch."""

    torch_threads: int = Field(default=1, ge=1, description="torch intra-op threads; the stack shares few cores")

    def configure_process(self) -> None:
        import torch  # here, so that services without torch do not load it

        torch.set_num_threads(self.torch_threads)

    def _process_state(self) -> object:
        import torch

        return torch.get_num_threads()

    def _restore_process_state(self, state: object) -> None:
        import torch

        torch.set_num_threads(state)


def refuse_unknown_process_environment(environ: Mapping[str, str]) -> None:
    """What every ptp process refuses, a service as a tool (`ptp status`): a PTP_* variable of no
    service that names nothing ptp reads (PTP_ZENOH_MOD, PTP_TRAINR_LEARNING_RATE), which would be
    ignored without a word, and a log format ptp does not write. ValueError, with the name it
    probably meant: a process variable, or itself under the service prefix it nearly has."""
    services = tuple(f"PTP_{s.name.upper()}_" for s in SERVICES)
    for var in sorted(environ):
        upper = var.upper()
        # Exact: Zenoh's and the log's variables are read as written, in capitals.
        if upper.startswith("PTP_") and not upper.startswith(services) and var not in PROCESS_VARIABLES:
            # Cutoff 0.75: the names share PTP_, so the default 0.6 took PTP_ROBOT for PTP_LOG_FORMAT.
            candidates = [*sorted(PROCESS_VARIABLES), *_with_a_services_prefix(upper)]
            close = difflib.get_close_matches(upper, candidates, n=1, cutoff=0.75)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(f"{var} names nothing ptp reads{hint}")
    service_logging.log_format(environ)


def _with_a_services_prefix(var: str) -> list[str]:
    """`var` with the PTP_<SERVICE>_ prefix it nearly starts with put right (PTP_TRAINR_LEARNING_RATE:
    PTP_TRAINER_LEARNING_RATE), for the hint; the service then says whether the rest names a setting."""
    mended = []
    for s in SERVICES:
        prefix = f"PTP_{s.name.upper()}_"
        # Where the misspelled prefix ends: a letter dropped, added or changed, or two.
        ratio, cut = max((difflib.SequenceMatcher(None, var[:k], prefix).ratio(), k) for k in range(4, len(prefix) + 3))
        rest = var[cut:].lstrip("_-")  # PTP_INFERENCE-BACKEND: the separator was the slip
        if ratio >= 0.85 and len(rest) >= 3:  # a setting's name, not the end of a longer prefix (PTP_TRAINERS)
            mended.append(prefix + rest)
    return mended


def service_config(service: str) -> SettingsConfigDict:
    return SettingsConfigDict(env_prefix=f"PTP_{service.upper()}_", extra="forbid", cli_kebab_case=True)
