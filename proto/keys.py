"""Zenoh key expressions: built and parsed here, and nowhere else.

Layout: ``ptp/<robot>/<service>/<topic>/v<schema>``. The schema version is a key chunk,
so a subscriber of one version never matches a publisher of another.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

from proto.messages import LIVELINESS_CHUNK, NAME_CHARS, SCHEMA_VERSION, not_the_liveliness_chunk
from proto.topics import ALL_TOPICS, Topic, status_topic

ROOT = "ptp"
_CHUNK = re.compile(NAME_CHARS, re.ASCII)  # fullmatch: "$" would also match before a final newline
_VERSION = re.compile(r"v([0-9]+)", re.ASCII)
_BY_NAME = {(t.service, t.name): t for t in ALL_TOPICS}


class BadKey(ValueError):
    """A key that is not a ptp key of this schema version."""


@dataclass(frozen=True)
class ParsedKey:
    robot: str
    service: str
    topic: str
    version: int


def _chunk(value: str, what: str) -> str:
    if not _CHUNK.fullmatch(value):
        raise BadKey(f"{what} {value!r} is not a valid key chunk (letters, digits, _ and -)")
    return value


def _robot_chunk(robot: str) -> str:
    try:  # the rule RobotName checks in settings: its data keys would read as other robots' tokens
        not_the_liveliness_chunk(robot)
    except ValueError as exc:
        raise BadKey(f"robot {exc}") from None
    return _chunk(robot, "robot")


def _version_chunk() -> str:
    return f"v{SCHEMA_VERSION}"


def key(topic: Topic, robot: str) -> str:
    """The concrete key of `topic` for one robot."""
    return pattern(topic, robot)


def pattern(topic: Topic, robot: str | None = None) -> str:
    """Key expression matching `topic` of one robot, or of every robot."""
    return "/".join((ROOT, "*" if robot is None else _robot_chunk(robot), topic.service, topic.name, _version_chunk()))


def status_pattern(robot: str | None = None) -> str:
    """Every service's status key."""
    return "/".join((ROOT, "*" if robot is None else _robot_chunk(robot), "*", "status", _version_chunk()))


def everything() -> str:
    return f"{ROOT}/**"


def parse(key_expr: str) -> ParsedKey:
    parts = str(key_expr).split("/")
    if len(parts) != 5 or parts[0] != ROOT or not parts[4].startswith("v"):
        raise BadKey(f"{key_expr!r} is not of the form {ROOT}/<robot>/<service>/<topic>/v<N>")
    robot, service, name = parts[1], parts[2], parts[3]
    _robot_chunk(robot)  # a liveliness token is no data key
    for value, what in ((service, "service"), (name, "topic")):
        _chunk(value, what)
    version = _VERSION.fullmatch(parts[4])  # ASCII digits: str.isdigit() takes "²", which int() refuses
    if version is None:
        raise BadKey(f"{key_expr!r}: schema version chunk {parts[4]!r} is not v<N>")
    return ParsedKey(robot, service, name, int(version.group(1)))


@functools.lru_cache(maxsize=4096)  # every message's key is parsed (decode, replay): a stack has few keys
def topic_of(key_expr: str) -> tuple[str, Topic]:
    """The robot and topic a concrete key belongs to; rejects other schema versions."""
    parsed = parse(key_expr)
    if parsed.version != SCHEMA_VERSION:
        raise BadKey(f"{key_expr!r} is schema v{parsed.version}, this build speaks v{SCHEMA_VERSION}")
    if parsed.topic == "status":
        return parsed.robot, status_topic(parsed.service)
    try:
        return parsed.robot, _BY_NAME[(parsed.service, parsed.topic)]
    except KeyError:
        raise BadKey(f"{key_expr!r}: no topic {parsed.service}/{parsed.topic}") from None


def liveliness(robot: str, service: str) -> str:
    """A running service's token; with the schema version, so a health check counts only the
    services it can talk to."""
    return "/".join((ROOT, LIVELINESS_CHUNK, _robot_chunk(robot), _chunk(service, "service"), _version_chunk()))


def liveliness_pattern(service: str | None = None) -> str:
    """Every robot's token of `service` (of every service if None) of this schema version."""
    return f"{ROOT}/{LIVELINESS_CHUNK}/*/{'*' if service is None else _chunk(service, 'service')}/{_version_chunk()}"


def parse_liveliness(key_expr: str) -> tuple[str, str]:
    parts = str(key_expr).split("/")
    if len(parts) != 5 or parts[:2] != [ROOT, LIVELINESS_CHUNK] or parts[4] != _version_chunk():
        raise BadKey(f"{key_expr!r} is not a v{SCHEMA_VERSION} liveliness key")
    return parts[2], parts[3]
