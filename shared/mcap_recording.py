"""Record every ptp key to MCAP (JSON messages with JSON Schema: Foxglove shows them) and replay.

Each MCAP message's log_time is the receive time (for 1x replay pacing: the monotonic clock, from
the wall time the recording started) and its publish_time the message's header stamp (simulation time).
"""

from __future__ import annotations

import fcntl
import glob
import json
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, Writer

from proto import keys
from proto.messages import Message, ServiceStatus
from proto.topics import Topic
from proto.wire_format import json_schema
from shared.bus import Bus
from shared.codec import DecodeError, Frame, decode_envelope, encode

log = logging.getLogger(__name__)


@dataclass(eq=False)
class _Stream:
    last: int
    heard: int
    pending: int = 0  # a jump from `parent`: lost messages, unless `parent` goes on counting
    parent: _Stream | None = None


class SequenceGaps:
    """Messages a subscriber never saw, from the header's sequence numbers: every key's stream
    counts 0, 1, 2, ... per source (HeaderFactory), so a jump is that many samples lost on the way
    (best-effort keys drop when the subscriber is slow).

    One source name can count on several streams at once: a restarted source, or a replay beside
    the live service. Each number continues the stream standing just below it, and a jump is held
    as a new stream's pending loss until the stream it jumped from goes on counting (then it was
    another publisher, not a loss). What the numbers cannot tell: a restarted stream that loses the
    very number where it passes the old stream's last is read as the old one going on (a loss
    undercounted)."""

    MAX_STREAMS = 4  # per key and source; the least recently heard one is forgotten beyond this

    def __init__(self):
        self._streams: dict[tuple[str, str], list[_Stream]] = {}
        self._heard = 0
        self._confirmed: dict[str, int] = {}
        self.restarts = 0  # numbers that no stream stood below: a source that started over

    def see(self, key: str, source: str, seq: int) -> None:
        self._heard += 1
        streams = self._streams.setdefault((key, source), [])
        below = [s for s in streams if s.last < seq]
        if not below:
            if streams:
                self.restarts += 1
            self._add(key, streams, _Stream(seq, self._heard))
            return
        stream = max(below, key=lambda s: (s.last, s.heard))  # a tie: the one heard last
        if seq == stream.last + 1:
            stream.last, stream.heard = seq, self._heard
            for other in streams:  # it went on: whatever jumped from it was another publisher
                if other.parent is stream:
                    other.pending, other.parent = 0, None
        else:
            self._add(key, streams, _Stream(seq, self._heard, seq - stream.last - 1, stream))

    def _add(self, key: str, streams: list[_Stream], stream: _Stream) -> None:
        if len(streams) >= self.MAX_STREAMS:
            gone = min(streams, key=lambda s: s.heard)
            streams.remove(gone)
            self._confirmed[key] = self._confirmed.get(key, 0) + gone.pending
            for other in streams:
                if other.parent is gone:
                    other.parent = None  # it can no longer go on: the jump stands as a loss
        streams.append(stream)

    @property
    def missed(self) -> dict[str, int]:
        """Messages lost per key, as far as the numbers seen so far tell."""
        out = dict(self._confirmed)
        for (key, _source), streams in self._streams.items():
            out[key] = out.get(key, 0) + sum(s.pending for s in streams)
        return {k: n for k, n in out.items() if n}

    @property
    def total(self) -> int:
        return sum(self.missed.values())

    def summary(self, most: int = 3) -> str:
        """The total and the keys that lost most, for one line of output."""
        worst = sorted(self.missed.items(), key=lambda kv: -kv[1])[:most]
        keys_text = "".join(f", {key} {n}" for key, n in worst)
        return f"{self.total} missed in sequence gaps{keys_text}; {self.restarts} streams started over"


def part_path(path: Path, tag: str) -> Path:
    """Where the recording `tag` to `path` is written until it is finished (and what it leaves if
    killed): each recording its own, so none overwrites another's."""
    return path.with_name(f"{path.name}.part.{tag}")


def unfinished_parts(path: Path) -> list[Path]:
    """The .part files of the recordings to `path` not finished: killed ones (or still running)."""
    return sorted(path.parent.glob(glob.escape(part_path(path, "").name) + "*"))


def is_being_recorded(part: Path) -> bool:
    """Whether a live recorder holds `part` (its lock; the kernel drops a killed one's)."""
    try:
        with open(part, "rb") as f:
            # Shared: two checkers of one killed part do not take each other for its recorder.
            fcntl.flock(f, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except FileNotFoundError:  # finished meanwhile
        return False
    return False


class RecordingRunning(ValueError):
    """Another live recorder records to the same path: whichever finished last would replace the
    other's file."""

    def __init__(self, path: Path, part: Path):
        super().__init__(f"a recording to {path} is running (into {part}): stop it, or record to another file")


def refuse_beside_running(path: Path, own_part: Path | None = None) -> None:
    """Raise RecordingRunning if a live recorder other than the one writing `own_part` records to `path`."""
    for part in unfinished_parts(path):
        if part != own_part and is_being_recorded(part):
            raise RecordingRunning(path, part)


class McapRecorder:
    """Records into its own ``<path>.part.<tag>``, renamed to ``path`` when closed: a file already
    at ``path`` and other recordings' .part files stay as they were, and one that cannot start (a
    bad key expression) leaves nothing. A recorder killed mid-way leaves its .part, whose whole
    chunks read_recording reads. It holds a lock on its .part while it records, so that another
    ``ptp record`` can tell a running recording from a killed one (is_being_recorded), and it
    refuses to start beside a running one (RecordingRunning)."""

    def __init__(self, bus: Bus, path: Path, key_exprs: Sequence[str] = (keys.everything(),)):
        self.path = Path(path)
        self.part = part_path(self.path, secrets.token_hex(4))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.part, "xb")  # noqa: SIM115 - closed in close(); "x": never another's file
        fcntl.flock(self._file, fcntl.LOCK_EX)  # a new file of its own: nobody else holds it
        # Checked with its own part locked, so two started at once cannot both go on (both may
        # refuse: each then sees the other's lock).
        try:
            refuse_beside_running(self.path, own_part=self.part)
        except RecordingRunning:
            self.part.unlink()  # before unlocking it: an unlocked part is a killed recording's
            self._file.close()
            raise
        # Chunks of 256 KB: a recorder killed before it finishes its file loses at most its last one
        # (a status-only recording fills one in minutes, not in the hour a 1 MB chunk would take).
        self._writer = Writer(self._file, chunk_size=256 * 1024)
        self._writer.start(profile="", library="ptp")
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self.count = 0
        self.skipped = 0
        self.gaps = SequenceGaps()
        # Log times on the monotonic clock: a wall-clock step (NTP) would be a pause or a burst in replay.
        self._wall_start, self._mono_start = time.time_ns(), time.monotonic_ns()
        self._last_log_time = 0
        self._subs = []
        try:
            for k in key_exprs:
                self._subs.append(bus.subscribe(k, self._on_sample))
        except BaseException:
            for sub in self._subs:
                sub.close()
            self._file.close()
            self.part.unlink()
            raise

    def _channel(self, key: str, message_type: type[Message]) -> int:
        if message_type not in self._schemas:
            schema = json.dumps(json_schema(message_type)).encode()
            self._schemas[message_type] = self._writer.register_schema(
                name=message_type.__name__, encoding="jsonschema", data=schema
            )
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                topic=key, message_encoding="json", schema_id=self._schemas[message_type]
            )
        return self._channels[key]

    def _on_sample(self, key: str, frame: Frame) -> None:
        try:
            envelope = decode_envelope(key, frame)
        except DecodeError:
            with self._lock:  # samples arrive on several Zenoh threads
                self.skipped += 1
            return
        topic, message = envelope.topic, envelope.message
        data = message.model_dump_json().encode()  # the costly part, outside the lock
        with self._lock:
            if self._file.closed:
                return
            # Strictly increasing, so log-time order is arrival order even within one clock tick.
            now = self._wall_start + time.monotonic_ns() - self._mono_start
            self._last_log_time = max(now, self._last_log_time + 1)
            self._writer.add_message(
                channel_id=self._channel(key, topic.message),
                log_time=self._last_log_time,
                publish_time=message.header.stamp_ns,
                sequence=message.header.seq % 2**32,
                data=data,
            )
            self.count += 1
            self.gaps.see(key, message.header.source, message.header.seq)

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        with self._lock:
            self._writer.finish()
            self._file.flush()
            # Renamed while still locked: once unlocked, a .part is a killed recording's to remove.
            os.replace(self.part, self.path)
            self._file.close()


class RecordingError(ValueError):
    """A file that is not a ptp MCAP recording."""


def _finished(f) -> bool:
    f.seek(0, os.SEEK_END)
    if f.tell() < 2 * len(MCAP0_MAGIC):
        return False
    f.seek(-len(MCAP0_MAGIC), os.SEEK_END)
    finished = f.read() == MCAP0_MAGIC
    f.seek(0)
    return finished


def _not_mcap(path: Path, exc: Exception, records_read: int | None = None) -> RecordingError:
    """The error for a file the MCAP reader failed on; `records_read` of it, where known, tells
    what an error without text (the reader's EndOfFile has none) means."""
    what = str(exc).strip()
    if not what and isinstance(exc, EndOfFile):
        if records_read == 0:
            what = "it ends before its first record: a recording killed before it wrote anything, or not a recording"
        elif records_read is not None:
            what = "it ends before its first whole chunk of messages: a recording killed before it wrote one"
        else:
            what = "it ends inside a record: a truncated recording"
    elif not what:
        what = "the MCAP reader gives no reason"
    return RecordingError(f"{path}: not an MCAP file, or a truncated one: {type(exc).__name__}: {what}")


def _records_of_an_unfinished_file(path: Path, f):
    """(log_time, topic, data) of every message in the chunks written whole, in write order: a
    recorder killed before it finished its file (power cut, SIGKILL) loses only its last chunk."""
    channels: dict[int, str] = {}
    n = 0
    records_read = 0
    try:
        for record in StreamReader(f).records:
            records_read += 1
            if isinstance(record, McapChannel):
                channels[record.id] = record.topic
            elif isinstance(record, McapMessage):
                n += 1
                yield record.log_time, channels[record.channel_id], record.data
    except Exception as exc:  # the cut-off tail: struct.error, EndOfFile, a bad CRC...
        if not n:
            raise _not_mcap(path, exc, records_read) from None
    log.warning("%s was not finished (its recorder was killed?): read %d messages of its whole chunks", path, n)


def _records(path: Path, f):
    if not _finished(f):
        yield from _records_of_an_unfinished_file(path, f)
        return
    for _schema, channel, record in make_reader(f).iter_messages(log_time_order=True):
        yield record.log_time, channel.topic, record.data


def read_recording(path: Path, wanted: Callable[[Topic], bool] | None = None):
    """(log_time_ns, key, message) in log-time order, of the topics ``wanted`` takes (all if None;
    the others are not parsed); RecordingError for a file that is not one."""
    with open(path, "rb") as f:
        try:
            for log_time, key, data in _records(path, f):
                _robot, topic = keys.topic_of(key)
                if wanted is None or wanted(topic):
                    yield log_time, key, topic.message.model_validate_json(data)
        except RecordingError:
            raise
        except ValueError as exc:  # keys.BadKey and pydantic's errors among them
            raise RecordingError(f"{path}: not a ptp recording: {exc}") from None
        except Exception as exc:  # the MCAP reader raises struct.error and its own types on a foreign file
            raise _not_mcap(path, exc) from None


def replay(
    bus: Bus,
    path: Path,
    *,
    speed: float | None = 1.0,
    topics: set[str] | None = None,
    statuses: bool = False,
    on_first: Callable[[], None] | None = None,
) -> int:
    """Publish a recording back in time order; speed None = as fast as possible. ``topics``: only
    these topic names (all when None). Service statuses only with ``statuses`` (whatever
    ``topics`` says): replayed beside a live stack, a recorded status would pass for a live
    service's in `ptp status`. ``on_first`` is called before the first message is put (the
    recording has been found readable)."""

    def wanted(topic: Topic) -> bool:
        return statuses if topic.message is ServiceStatus else topics is None or topic.name in topics

    start_wall = time.monotonic()
    first = None
    n = 0
    for log_time, key, message in read_recording(path, wanted):
        if speed is not None:
            first = log_time if first is None else first
            due = start_wall + (log_time - first) / 1e9 / speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        if not n and on_first:
            on_first()
        bus.put(key, encode(message), keys.topic_of(key)[1].qos)
        n += 1
    return n
