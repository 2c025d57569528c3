"""The contract between a service's pure logic and the shell that carries it over a bus.

A core never touches the network or the wall clock for data time: it receives envelopes,
returns envelopes, and stamps what it emits with the time of what it received.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections import OrderedDict, defaultdict
from dataclasses import dataclass

from proto.messages import DEFAULT_FRAME, Header, Message
from proto.topics import Topic
from shared.rate_limited_log import RateLimitedLog

log = logging.getLogger(__name__)

# Data time only moves forward, except when its source starts over (a relaunched simulator, a
# recording replayed again): a stamp this far behind the newest one seen means that, not lateness.
STREAM_RESTART_NS = 2_000_000_000


def started_over(newest_ns: int | None, stamp_ns: int) -> bool:
    """Whether ``stamp_ns``, against the newest stamp seen from its source, means the source
    started over (rather than a late message)."""
    return newest_ns is not None and newest_ns - stamp_ns > STREAM_RESTART_NS


@dataclass(frozen=True)
class Envelope:
    """A message with the topic and robot it travels on.

    An envelope whose topic is a queryable (``topic.request`` set) and whose message is that
    request type is a query: the runner sends it and hands each reply back to the core as an input.
    """

    topic: Topic
    robot: str
    message: Message

    @property
    def is_query(self) -> bool:
        return self.topic.request is not None and isinstance(self.message, self.topic.request)


class HeaderFactory:
    """Sequence numbers for one source, counted per key: per topic and, for a source that
    publishes for several robots, per robot, so each key's stream counts 0, 1, 2, ..."""

    def __init__(self, source: str):
        self.source = source
        self._seq: dict[tuple[Topic, str], int] = defaultdict(int)

    def make(self, topic: Topic, stamp_ns: int, frame_id: str = DEFAULT_FRAME, *, robot: str = "") -> Header:
        key = (topic, robot)
        seq = self._seq[key]
        self._seq[key] = seq + 1
        return Header(stamp_ns=int(stamp_ns), seq=seq, source=self.source, frame_id=frame_id)

    def forget(self, robot: str) -> None:
        """Drop a robot's counts (one that is no longer served); if it returns, it counts from 0."""
        for key in [k for k in self._seq if k[1] == robot]:
            del self._seq[key]


class ServiceCore(ABC):
    """Pure logic of one service. Subclasses set ``name`` to their service-table name."""

    name: str = ""

    @abstractmethod
    def step(self, envelope: Envelope) -> list[Envelope]:
        """React to one decoded, validated input message."""

    def tick(self) -> list[Envelope]:
        """Called by the runner at the service's rate (sources and loops); default: nothing."""
        return []

    def answer(self, envelope: Envelope) -> Message | None:
        """Answer a query on one of the queryables this service serves; default: none."""
        return None

    def state(self) -> str:
        """'running', or 'waiting' while the core has nothing to work on."""
        return "running"

    def status_detail(self) -> dict[str, float | int | str]:
        return {}

    def source_restarted(self, envelope: Envelope) -> None:  # noqa: B027 - optional hook
        """Called just before ``step(envelope)`` when its stamp is far behind the newest seen on
        its key: its source started over (a relaunched simulator, a recording
        replayed again). A core whose state follows data time drops or rebases it here."""

    def close(self) -> None:  # noqa: B027 - optional hook, most cores hold nothing
        """Flush and release what the core holds (files, stores)."""


class StreamClocks:
    """The newest stamp on each key, following a source that starts over; past ``max_keys``
    the least recently heard key is forgotten first."""

    def __init__(self, max_keys: int):
        self.max_keys = max_keys
        self._newest: OrderedDict = OrderedDict()

    def restarted_from(self, key, stamp_ns: int) -> int | None:
        """The newest stamp on ``key`` if ``stamp_ns`` means its source started over, else None."""
        last = self._newest.get(key)
        return last if started_over(last, stamp_ns) else None

    def note(self, key, stamp_ns: int) -> None:
        """Take ``stamp_ns`` on ``key``: the newest so far, or the first after a restart."""
        last = self._newest.pop(key, None)  # re-inserted: the dict runs from least to most recent
        self._newest[key] = stamp_ns if last is None or started_over(last, stamp_ns) else max(last, stamp_ns)
        if len(self._newest) > self.max_keys:
            del self._newest[next(iter(self._newest))]

    def newest(self) -> int:
        """The newest stamp of any key (0 before any)."""
        return max(self._newest.values(), default=0)


class InputDelivery:
    """Hands a core its inputs, for every shell (the service runner, the lockstep mission).

    It keeps the newest stamp on each input key (topic and robot) and, when a stamp is far
    behind it, calls the core's ``source_restarted`` before stepping: one place decides what a
    restart is by its stamps, each core what of its state follows data time (a core may also tell
    one from its content: the decoder restarts a robot at a segment start behind its window, a
    relaunch too soon for its stamps to be far behind, and counts it in its own robot_restarts). The clock moves only once the
    core has been told, so a hook that raised is called again on the next input. It counts and
    logs each restart (``sources_restarted``, in every service's status), so the hooks only reset state.
    ``max_keys`` must exceed the keys a core keeps state for (the decoder: 2 x its 64 robots),
    else a key forgotten here would hide that source's restart from the core.
    """

    def __init__(self, core: ServiceCore, max_keys: int = 1024):
        self.core = core
        self._clocks = StreamClocks(max_keys)
        self.restarts = 0
        # Info, not a warning: a relaunched simulator or a restarted stack starts its stamps over as
        # it should. Limited per key: a replay beside the live stream restarts a key on every message.
        self._log = RateLimitedLog(log)

    def __call__(self, envelope: Envelope) -> list[Envelope]:
        if not envelope.topic.data_time:  # an operator's stamps say nothing of a source starting over
            return self.core.step(envelope)
        key, stamp = (envelope.topic, envelope.robot), envelope.message.header.stamp_ns
        newest = self._clocks.restarted_from(key, stamp)
        if newest is not None:
            self.core.source_restarted(envelope)
            self.restarts += 1
            self._log.info(
                (f"{envelope.topic.name} started over", envelope.robot),
                f"{self.core.name}: {envelope.topic.name} of {envelope.robot} at {stamp} ns is "
                f"{(newest - stamp) / 1e9:.1f} s behind the newest on its key: its source started over",
            )
        self._clocks.note(key, stamp)
        return self.core.step(envelope)
