"""Structured log lines: one JSON object per line with PTP_LOG_FORMAT=json, else key=value text."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Mapping

LOG_FORMATS = ("text", "json")


def log_format(environ: Mapping[str, str]) -> str:
    """PTP_LOG_FORMAT, text where unset; any other value is refused (a service refuses it at start,
    in ServiceSettings.refuse_unknown_environment)."""
    value = environ.get("PTP_LOG_FORMAT", "text")
    if value not in LOG_FORMATS:
        raise ValueError(f"PTP_LOG_FORMAT must be one of {', '.join(LOG_FORMATS)}, not {value!r}")
    return value


class _JsonFormatter(logging.Formatter):
    def __init__(self, service: str):
        super().__init__()
        self._service = service

    def format(self, record: logging.LogRecord) -> str:
        entry = {
            "ts": round(record.created, 3),
            "level": record.levelname,
            "service": self._service,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        if record.exc_info:
            entry["exc"] = self.formatException(record.exc_info)
        return json.dumps(entry)


def configure(service: str, level: str = "INFO") -> None:
    handler = logging.StreamHandler(sys.stderr)
    try:  # a value a service refuses (at start, with log_format's line) is written as text until then
        json_lines = log_format(os.environ) == "json"
    except ValueError:
        json_lines = False
    if json_lines:
        handler.setFormatter(_JsonFormatter(service))
    else:
        fmt = logging.Formatter(f"%(asctime)s level=%(levelname)s service={service} logger=%(name)s msg=%(message)s")
        fmt.converter = time.gmtime
        handler.setFormatter(fmt)
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
