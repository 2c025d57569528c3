"""Validated per-service configuration: defaults, then PTP_<SERVICE>_* environment, then CLI."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class ServiceSettings(BaseSettings):
    """Fields every service has. Subclasses set ``model_config = service_config("decoder")``."""

    model_config = SettingsConfigDict(env_prefix="PTP_", extra="forbid")

    robot: str = Field(default="robot0", pattern=r"^[A-Za-z0-9_\-]+$")
    log_level: str = "INFO"
    status_period_s: float = Field(default=1.0, gt=0)
    tick_hz: float | None = Field(
        default=None, ge=0, description="override the table's tick rate; 0 = as fast as possible"
    )


def service_config(service: str) -> SettingsConfigDict:
    return SettingsConfigDict(env_prefix=f"PTP_{service.upper()}_", extra="forbid", cli_kebab_case=True)
