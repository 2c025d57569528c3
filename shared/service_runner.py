"""The thin shell around a ServiceCore: subscribe, decode, queue, step, publish, report.

Reliable topics queue in a bounded FIFO whose full state pushes back on the transport;
latest-only topics keep one slot per key, so a slow core never works on a stale frame and
memory never grows. Bad payloads are rejected here, before they reach the core.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from proto import keys
from proto.messages import ServiceStatus
from proto.topics import QoS
from shared import service_table
from shared.bus import Bus, Closeable, alive_services
from shared.codec import DecodeError, Frame, decode_envelope, encode
from shared.rate_limited_log import RateLimitedLog
from shared.service_core import Envelope, HeaderFactory, InputDelivery, ServiceCore, StreamClocks
from shared.service_table import ServiceSpec
from shared.settings import ServiceSettings

log = logging.getLogger(__name__)

QUERY_TIMEOUT_S = 5.0
MAX_ROBOT_CLOCKS = 256  # robots whose data time status keeps; the least recent is forgotten first
# Reliable samples waiting for the core; beyond it a push blocks the transport's thread (latest-only
# samples take one slot per key and are not counted).
INBOX_CAPACITY = 256

WAIT_POLL_S = 0.2  # how often run() looks for the services it waits for


class Inbox:
    """What arrived and is not processed yet. Callbacks push from transport threads."""

    def __init__(self, capacity: int = INBOX_CAPACITY):
        self._cv = threading.Condition()
        self._fifo: deque[tuple[str, Frame]] = deque()
        self._latest: OrderedDict[str, Frame] = OrderedDict()
        self.capacity = capacity
        self._closing = False
        self.superseded = 0  # latest-only samples replaced before they were processed

    def push(self, key: str, payload: Frame, qos: QoS) -> bool:
        with self._cv:
            if qos is QoS.LATEST:
                if self._latest.pop(key, None) is not None:
                    self.superseded += 1
                self._latest[key] = payload
            else:
                while len(self._fifo) >= self.capacity and not self._closing:
                    self._cv.wait(0.05)
                if self._closing:
                    return False
                self._fifo.append((key, payload))
            self._cv.notify_all()
            return True

    def pop(self, timeout_s: float):
        """The oldest reliable sample, else the oldest latest-only slot, as (key, payload); or None."""
        with self._cv:
            if not (self._fifo or self._latest) and timeout_s > 0:
                self._cv.wait(timeout_s)
            if self._fifo:
                item = self._fifo.popleft()
                self._cv.notify_all()
                return item
            if self._latest:
                return self._latest.popitem(last=False)
            return None

    def close(self) -> None:
        with self._cv:
            self._closing = True
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._fifo) + len(self._latest)


@dataclass
class RunnerStats:
    received: int = 0
    published: int = 0
    rejected: int = 0
    errors: int = 0
    last_error: str = ""
    window_steps: int = 0
    window_outputs: int = 0  # publications of the spec's rate_topic
    window_errors: int = 0
    window_seconds: float = 0.0
    window_start: float = field(default_factory=time.monotonic)
    # Per robot: each robot's clock is its own, and one that starts over moves only its own.
    # Status is stamped with the newest of any robot's.
    robot_clocks: StreamClocks = field(default_factory=lambda: StreamClocks(MAX_ROBOT_CLOCKS))


RESYNC_BEHIND_S = 1.0  # a ticker this far behind its schedule starts it over instead of bursting


def next_tick_due(due: float, period: float, now: float, resync_after: float) -> float:
    """When a ticker that ticked for `due` is due next: on its own schedule, `due + period`,
    unless that is more than `resync_after` behind `now` (then from now). Any unit, used alike."""
    following = due + period
    return now if now - following > resync_after else following


def tick_period_s(spec: ServiceSpec, settings: ServiceSettings) -> float | None:
    """Seconds between a service's ticks: the table's rate unless its settings override it; 0 for as
    fast as possible, None for a service that does not tick."""
    if not spec.ticks:
        return None
    hz = settings.tick_hz if settings.tick_hz is not None else spec.rate_hz
    return 0.0 if hz <= 0 else 1.0 / hz


class ServiceRunner:
    def __init__(
        self,
        core: ServiceCore,
        spec: ServiceSpec,
        bus: Bus,
        settings: ServiceSettings,
        *,
        clock: Callable[[], float] = time.monotonic,
    ):
        if core.name != spec.name:
            raise ValueError(f"core {core.name!r} does not implement service {spec.name!r}")
        self.core, self.spec, self.bus, self.settings = core, spec, bus, settings
        self._deliver = InputDelivery(core)
        self.robot = settings.robot
        self.inbox = Inbox()
        self.stats = RunnerStats(window_start=clock())
        self._clock = clock
        self._handles: list[Closeable] = []
        self._writes = {(t.service, t.name) for t in (*spec.writes, spec.status_topic)}
        self._queries = {(t.service, t.name) for t in spec.queries}
        self._headers = HeaderFactory(spec.name)
        self._log = RateLimitedLog(log, clock=clock)
        self._state = "starting"
        self._core_lock = threading.RLock()

    # --- wiring --------------------------------------------------------------------------

    def _pattern(self, topic) -> str:
        # Only a service the table marks multi_robot (the decoder) hears every robot; the others
        # keep per-robot state and hear their own robot only.
        return keys.pattern(topic, None if self.spec.multi_robot else self.robot)

    def start(self) -> None:
        for topic in self.spec.reads:
            self._handles.append(
                self.bus.subscribe(self._pattern(topic), lambda k, p, q=topic.qos: self._on_sample(k, p, q))
            )
        for topic in self.spec.serves:
            self._handles.append(self.bus.serve(self._pattern(topic), self._on_query))
        self._handles.append(self.bus.declare_liveliness(keys.liveliness(self.robot, self.spec.name)))
        self._state = "running"

    def _on_sample(self, key: str, payload: Frame, qos: QoS) -> None:
        self.stats.received += 1
        self.inbox.push(key, payload, qos)

    def _on_query(self, key: str, payload: Frame, reply: Callable[[Frame | None], None]) -> None:
        # Answered in the transport's thread, under the core lock, so a querier waits for the
        # answer only, not for this service's whole inbox.
        self.stats.received += 1
        envelope = self._decode(key, payload, want_request=True)
        answer = self._timed(self.core.answer, envelope) if envelope else None
        reply(encode(answer) if answer is not None else None)

    # --- processing ----------------------------------------------------------------------

    def _reject(self, key: str, reason: str) -> None:
        self.stats.rejected += 1
        self.stats.last_error = reason[:500]
        # One log period per topic, not per key: a stream of robot names must not grow the log's table.
        try:
            topic = keys.topic_of(key)[1].name
        except keys.BadKey:
            topic = "an unknown key"
        self._log.warning(f"reject:{topic}", f"rejected payload on {key}: {reason}")

    def _timed(self, fn, *args):
        with self._core_lock:
            t0 = self._clock()
            try:
                return fn(*args)
            except Exception as exc:  # a core bug must not take the service down
                self._core_failed(exc, "input dropped")
                return None
            finally:
                self.stats.window_steps += 1
                self.stats.window_seconds += self._clock() - t0

    def _core_failed(self, exc: Exception, lost: str, where: str = "core") -> None:
        """Count and log (with its traceback: call it while handling `exc`) an exception of the core;
        logs are rate-limited per `where` and exception type."""
        self.stats.errors += 1
        self.stats.window_errors += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"[:500]
        self._log.exception(
            f"{where}:{type(exc).__name__}", f"{self.spec.name} core raised; {lost}, service carries on"
        )

    def _decode(self, key: str, payload: Frame, want_request: bool) -> Envelope | None:
        try:
            envelope = decode_envelope(key, payload, request=want_request)
        except DecodeError as exc:
            self._reject(key, str(exc))
            return None
        if not want_request:  # a request is stamped with its asker's clock, not this robot's data time
            self._note_stamp(envelope)
        return envelope

    def _note_stamp(self, envelope: Envelope) -> None:
        if not envelope.topic.data_time:  # a command stamped 0 is not the robot starting over
            return
        with self._core_lock:  # queries are decoded in the transport's thread
            self.stats.robot_clocks.note(envelope.robot, envelope.message.header.stamp_ns)

    def _handle(self, item: tuple[str, Frame]) -> None:
        key, payload = item
        envelope = self._decode(key, payload, want_request=False)
        if envelope is not None:
            self._emit(self._timed(self._deliver, envelope) or [])

    def _emit(self, envelopes: list[Envelope]) -> None:
        pending = deque(envelopes)
        while pending:
            env = pending.popleft()
            declared = self._queries if env.is_query else self._writes
            if (env.topic.service, env.topic.name) not in declared:
                what = "queried" if env.is_query else "emitted"
                raise RuntimeError(f"{self.spec.name} {what} {env.topic.name}, which the service table does not list")
            key = keys.key(env.topic, env.robot)
            if env.is_query:
                for reply_key, data in self.bus.query(key, encode(env.message), QUERY_TIMEOUT_S):
                    reply = self._decode(reply_key, data, want_request=False)
                    if reply is not None:
                        pending.extend(self._timed(self._deliver, reply) or [])
                continue
            self.bus.put(key, encode(env.message), env.topic.qos)
            self.stats.published += 1
            self.stats.window_outputs += env.topic == self.spec.rate_topic
            self._note_stamp(env)

    def process_pending(self, limit: int | None = None) -> int:
        """Process what is queued now, in this thread (deterministic unit tests, replay)."""
        done = 0
        while limit is None or done < limit:
            item = self.inbox.pop(0.0)
            if item is None:
                break
            self._handle(item)
            done += 1
        return done

    def tick_once(self) -> None:
        self._emit(self._timed(self.core.tick) or [])

    def run_ticks(self, n: int) -> None:
        for _ in range(n):
            self.tick_once()
            self.process_pending()

    # --- status --------------------------------------------------------------------------

    def status(self) -> ServiceStatus:
        now = self._clock()
        s = self.stats
        elapsed = max(now - s.window_start, 1e-9)
        rate = s.window_steps / elapsed
        output_rate = rate if self.spec.rate_topic is None else s.window_outputs / elapsed
        latency = 1000.0 * s.window_seconds / s.window_steps if s.window_steps else 0.0
        # A core that fails on most of what it handles is broken, even though the service runs on.
        failing = s.window_errors > 0 and 2 * s.window_errors >= s.window_steps
        header = self._headers.make(self.spec.status_topic, self._status_stamp())  # one seq, even on a fallback

        def message(state: str, core_detail: dict) -> ServiceStatus:
            detail = {
                "errors": s.errors,
                "superseded": self.inbox.superseded,
                "queued": len(self.inbox),
                # Not the process's restarts (the launcher's to count): its inputs' sources that started over.
                "sources_restarted": self._deliver.restarts,
                **core_detail,
            }
            return ServiceStatus(
                header=header,
                service=self.spec.name,
                state=state,
                received=s.received,
                published=s.published,
                rejected=s.rejected,
                rate_hz=rate,
                output_hz=output_rate,
                latency_ms=latency,
                last_error=s.last_error,
                detail=detail,
            )

        try:
            with self._core_lock:  # the core answers queries in the transport's threads
                state = self._state if self._state != "running" else ("error" if failing else self.core.state())
                status = message(state, self.core.status_detail())
        except Exception as exc:  # a core's state or detail raised, or ServiceStatus refused them
            self._core_failed(exc, "status without its detail", where="status")
            status = message(self._state if self._state != "running" else "error", {})
        # Reset once the message is built: should building raise after all, the next status has the window.
        s.window_steps, s.window_seconds, s.window_start, s.window_errors, s.window_outputs = 0, 0.0, now, 0, 0
        return status

    def _status_stamp(self) -> int:
        with self._core_lock:
            return self.stats.robot_clocks.newest()

    def publish_status(self) -> ServiceStatus:
        status = self.status()
        self.bus.put(keys.key(self.spec.status_topic, self.robot), encode(status), self.spec.status_topic.qos)
        return status

    # --- the loop ------------------------------------------------------------------------

    def awaited_services(self) -> tuple[str, ...]:
        """The services whose liveliness run() waits for, up to settings.wait_for_s, before its
        first tick: those downstream of it if the table says it waits for them (else none)."""
        if not self.spec.waits_for_downstream or self.settings.wait_for_s <= 0:
            return ()
        return service_table.downstream_of(self.spec.name)

    def missing_services(self, names) -> list[str]:
        """Those of `names` whose liveliness is not seen: a per-robot service counts for this robot
        only, a multi-robot one (the decoder, which serves every robot under its own name) for any."""
        alive = alive_services(self.bus, timeout_s=1.0)
        wanted = set(names)  # only these are looked up: a token of a service not in the table is no error
        seen = {n for robot, n in alive if n in wanted and (robot == self.robot or service_table.spec(n).multi_robot)}
        return sorted(wanted - seen)

    def run(self, stop: threading.Event) -> None:
        """Serve inputs, publish status and tick until `stop`; ticking starts once the awaited
        services are alive or wait_for_s has passed (inputs are served and status kept meanwhile,
        as `waiting`)."""
        period = tick_period_s(self.spec, self.settings)
        awaited = self.awaited_services()
        waiting_until = self._clock() + self.settings.wait_for_s if awaited else None
        if awaited:
            self._state = "waiting"
            log.info("waiting up to %.0f s for %s", self.settings.wait_for_s, ", ".join(awaited))
        next_check = next_tick = next_status = self._clock()
        while not stop.is_set():
            now = self._clock()
            if waiting_until is not None and now >= next_check:
                missing = self.missing_services(awaited)
                now = self._clock()
                if missing and now < waiting_until:
                    next_check = now + WAIT_POLL_S
                else:
                    if missing:
                        log.warning(
                            "%s not alive after %.0f s: starting without %s",
                            ", ".join(missing),
                            self.settings.wait_for_s,
                            "it" if len(missing) == 1 else "them",
                        )
                    else:
                        log.info("%s alive: starting", ", ".join(awaited))
                    waiting_until, self._state, next_tick = None, "running", now
            if now >= next_status:
                self.publish_status()
                next_status = now + self.settings.status_period_s
            ticking = period is not None and waiting_until is None
            if ticking and now >= next_tick:
                self.tick_once()
                now = self._clock()
                next_tick = next_tick_due(next_tick, period, now, RESYNC_BEHIND_S)
            # After a tick too: with tick_hz=0, or a tick slower than its period, a tick is always
            # due, and the inbox must still be served (commands applied, reliable queue drained).
            wait = next_status - now
            if ticking:
                wait = min(wait, next_tick - now)
            if waiting_until is not None:
                wait = min(wait, next_check - now)
            item = self.inbox.pop(max(0.0, min(wait, 0.1)))
            if item is not None:
                self._handle(item)
                # With a tick always due, one message per tick would let the queue grow: serve
                # what has already arrived (bounded by the inbox) before the next tick.
                if ticking and self._clock() >= next_tick:
                    self.process_pending(limit=self.inbox.capacity)

    def close(self) -> None:
        self._state = "stopping"
        self.inbox.close()
        for handle in reversed(self._handles):
            handle.close()
        self._handles.clear()
        try:
            self.publish_status()
        except Exception:  # the transport may already be gone; closing must not fail
            log.debug("final status not published", exc_info=True)
