"""The one helper that builds every Zenoh session config in ptp.

Default: peer mode, multicast scouting off (no network here, and Docker does not carry
multicast), explicit loopback endpoints: each service listens on its own port from the service
table and connects to every other service's port; tools listen on an ephemeral loopback port.
Overrides, for compose and multi-host:
  ZENOH_CONFIG=path.json5    start from this Zenoh config file
  PTP_ZENOH_MODE=client|peer
  PTP_ZENOH_CONNECT=tcp/router:7447[,..]   replaces the default connect endpoints
  PTP_ZENOH_LISTEN=tcp/0.0.0.0:7451[,..]    replaces the default listen endpoints
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping

import zenoh

from shared.service_table import SERVICES

LOOPBACK = "127.0.0.1"


def _endpoints(value: str) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()]


def session_settings(own_port: int | None, env: Mapping[str, str] | None = None) -> dict:
    """The effective settings as plain data (so tests can check them without a session). `listen`
    is None where the config file's endpoints stay: a client has no listen endpoints of its own,
    so only PTP_ZENOH_LISTEN replaces the file's (set empty included: with none)."""
    env = os.environ if env is None else env
    mode = env.get("PTP_ZENOH_MODE", "peer")
    if mode not in ("peer", "client"):
        raise ValueError(f"PTP_ZENOH_MODE must be 'peer' or 'client', not {mode!r}")
    if "PTP_ZENOH_CONNECT" in env:
        connect = _endpoints(env["PTP_ZENOH_CONNECT"])
    else:
        connect = [f"tcp/{LOOPBACK}:{s.port}" for s in SERVICES if s.port != own_port]
    if "PTP_ZENOH_LISTEN" in env:
        listen = _endpoints(env["PTP_ZENOH_LISTEN"])
    elif mode == "client":
        listen = None
    else:
        listen = [f"tcp/{LOOPBACK}:{own_port or 0}"]
    return {"mode": mode, "connect": connect, "listen": listen, "file": env.get("ZENOH_CONFIG")}


def zenoh_error_text(exc: BaseException) -> str:
    """An error's message; a Zenoh error's alone: without the Rust source locations in it
    (`at /root/.cargo/...rs:447.`) and out of the config parser's wrapper (`Json5Err(Message { msg: "...", location: ... })`)."""
    if not isinstance(exc, zenoh.ZError):
        return str(exc)
    text = str(exc).strip()
    wrapped = re.search(r'msg: "(.*?)", location', text)
    unlocated = re.sub(r"\s+at \S+\.rs:\d+\.?", "", wrapped.group(1) if wrapped else text)
    return " ".join(unlocated.split())  # a JSON5 syntax error quotes the file over several lines


def build_config(own_port: int | None = None, env: Mapping[str, str] | None = None) -> zenoh.Config:
    s = session_settings(own_port, env)
    if s["file"] and not os.path.isfile(s["file"]):  # Zenoh's own error does not name it
        raise FileNotFoundError(f"ZENOH_CONFIG {s['file']}: no such file (or not a file)")
    config = zenoh.Config.from_file(s["file"]) if s["file"] else zenoh.Config()
    config.insert_json5("mode", json.dumps(s["mode"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps(s["connect"]))
    if s["listen"] is not None:
        config.insert_json5("listen/endpoints", json.dumps(s["listen"]))
    return config
