"""Watch every service's status and liveliness from outside: `ptp status`, the launcher, the demo."""

from __future__ import annotations

import threading

from proto import keys
from proto import messages as m
from shared.bus import Bus
from shared.codec import DecodeError, Frame, decode_envelope
from shared.service_table import SERVICES
from shared.settings import DEFAULT_ROBOT
from shared.zenoh_bus import ZenohBus
from shared.zenoh_config import build_config


def _heard(service: str, heard: set[tuple[str, str]]) -> bool:
    return any(name == service for _robot, name in heard)


class StatusMonitor:
    def __init__(self, bus: Bus | None = None):
        self._own_bus = bus is None
        self.bus = bus or ZenohBus(build_config())
        self.latest: dict[tuple[str, str], m.ServiceStatus] = {}  # (robot, service): one row each
        self._lock = threading.Lock()
        self._sub = self.bus.subscribe(keys.status_pattern(), self._on_status)

    def _on_status(self, key: str, frame: Frame) -> None:
        try:
            envelope = decode_envelope(key, frame)  # a bad key is a DecodeError too
        except DecodeError:
            return
        with self._lock:
            self.latest[(envelope.robot, envelope.message.service)] = envelope.message

    def alive(self) -> set[tuple[str, str]]:
        """(robot, service) of every liveliness token."""
        return {keys.parse_liveliness(k) for k in self.bus.alive(keys.liveliness_pattern(), 1.0)}

    def table(self) -> str:
        alive = self.alive()
        with self._lock:
            latest = dict(self.latest)
        robots = sorted({r for r, _ in latest} | {r for r, _ in alive}) or [DEFAULT_ROBOT]
        width = max(10, *(len(r) + 2 for r in robots))  # names may be up to 64 characters
        rows = [
            f"{'robot':<{width}}{'service':<17}{'alive':<7}{'state':<9}{'out Hz':>8}{'target':>8}{'steps/s':>9}{'lat ms':>8}"
            f"{'recv':>8}{'pub':>8}{'rej':>6}  detail"
        ]
        heard = set(latest) | alive
        for robot in robots:
            for s in SERVICES:
                # A multi-robot service (the decoder) serves every robot under its own name: a row
                # only there, or under the first robot while none is heard.
                if s.multi_robot and (robot, s.name) not in heard and (robot != robots[0] or _heard(s.name, heard)):
                    continue
                st = latest.get((robot, s.name))
                head = f"{robot:<{width}}{s.name:<17}{'yes' if (robot, s.name) in alive else 'no':<7}"
                if st is None:
                    rows.append(f"{head}{'-':<9}")
                    continue
                out = "-" if s.rate_topic is None else f"{st.output_hz:.1f}"  # it follows its inputs
                detail = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in st.detail.items())
                rows.append(
                    f"{head}{st.state:<9}{out:>8}{s.rate_hz:>8.1f}{st.rate_hz:>9.1f}{st.latency_ms:>8.1f}"
                    f"{st.received:>8}{st.published:>8}{st.rejected:>6}  {detail}"
                )
        return "\n".join(rows)

    def print_every(self, period_s: float, stop: threading.Event) -> threading.Thread:
        def loop():
            while not stop.wait(period_s):
                print(self.table(), flush=True)

        th = threading.Thread(target=loop, daemon=True, name="status-printer")
        th.start()
        return th

    def close(self) -> None:
        self._sub.close()
        if self._own_bus:
            self.bus.close()
