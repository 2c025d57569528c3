"""The `ptp` command: up, status, echo, record, replay, command, release."""

from __future__ import annotations

import argparse
import contextlib
import difflib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from proto import keys
from proto import messages as m
from proto import topics as t
from proto.messages import SCHEMA_VERSION
from shared.argument_types import bounded
from shared.bus import alive_services, is_alive
from shared.codec import DecodeError, Frame, decode_envelope, encode
from shared.healthcheck import LIVELINESS_QUERY_S  # answered as soon as those reachable have: bounds a slow one
from shared.service_table import SERVICES
from shared.settings import DEFAULT_ROBOT, refuse_unknown_process_environment
from shared.zenoh_bus import ZenohBus
from shared.zenoh_config import build_config, zenoh_error_text


def _summary(message: m.Message) -> dict:
    """JSON-friendly view: arrays and blobs as shape/dtype/size, not bytes."""

    def walk(value):
        if isinstance(value, dict):
            if set(value) == {"dtype", "shape", "data"}:
                return {"dtype": value["dtype"], "shape": value["shape"]}
            return {k: walk(v) for k, v in value.items()}
        if isinstance(value, list):
            return [walk(v) for v in value]
        if isinstance(value, bytes):
            return f"<{len(value)} bytes>"
        return value

    return walk(message.model_dump())


# What a subscriber can hear: every topic and status. Liveliness tokens are not samples (`ptp status` lists them).
_HEARD_TOPICS = (*t.ALL_TOPICS, *(s.status_topic for s in SERVICES))


def _nearest_keys(key_expr: str) -> list[str]:
    """The topic and status keys most like `key_expr`, of its robot where it names one."""
    parts = key_expr.split("/")
    try:
        candidates = [keys.pattern(topic, parts[1]) for topic in _HEARD_TOPICS]
    except (IndexError, keys.BadKey):  # no robot, or a wildcard in its place: every robot's
        candidates = [keys.pattern(topic) for topic in _HEARD_TOPICS]
    return difflib.get_close_matches(key_expr, candidates, n=3, cutoff=0.6)


def refuse_what_no_ptp_key_matches(key_expr: str) -> None:
    """A ValueError for a key expression that intersects no key of this schema version's topics
    and statuses (a misspelled service or topic, another schema version, no version chunk, only
    liveliness tokens): listened to, nothing would ever arrive. zenoh.ZError for an invalid one."""
    asked = zenoh.KeyExpr(key_expr)
    tokens = [zenoh.KeyExpr(keys.liveliness_pattern(s.name)) for s in SERVICES]  # each service's: any
    # service's would take ptp/*/decodr/estimate/v3 for robot decodr's token
    robot_chunk = key_expr.split("/")[1:2]
    if robot_chunk != [keys.LIVELINESS_CHUNK] and any(  # no robot is named so: only tokens are there
        asked.intersects(zenoh.KeyExpr(keys.pattern(topic))) for topic in _HEARD_TOPICS
    ):
        return
    if robot_chunk == [keys.LIVELINESS_CHUNK] or any(asked.intersects(token) for token in tokens):
        hint = "liveliness tokens are not messages: `ptp status` lists who is alive"
    else:
        nearest = _nearest_keys(key_expr)
        hint = f"did you mean {' or '.join(nearest)}?" if nearest else f"{keys.everything()} matches every one"
    raise ValueError(
        f"{key_expr} matches no key of a v{SCHEMA_VERSION} ptp topic or status, so nothing would arrive ({hint})"
    )


def cmd_status(args) -> None:
    from shared.status_monitor import StatusMonitor

    monitor = StatusMonitor()
    try:
        with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C: the table of what was heard so far
            time.sleep(args.wait)
        alone = not _warn_if_alone(monitor.bus, "no service shows as alive")
        print(monitor.table())
    finally:  # its Zenoh session would keep the process alive
        monitor.close()
    if alone:  # for a script: nothing to report on is not a healthy stack
        raise SystemExit(1)


def cmd_echo(args) -> None:
    refuse_what_no_ptp_key_matches(args.key)
    bus = ZenohBus(build_config())
    done = threading.Event()
    count = [0]
    lock = threading.Lock()  # samples arrive on several Zenoh threads; --count is exact

    def on_sample(key: str, frame: Frame) -> None:
        with lock:
            if done.is_set():
                return
            try:
                print(json.dumps({"key": key, **_summary(decode_envelope(key, frame).message)}), flush=True)
            except DecodeError as exc:
                print(json.dumps({"key": key, "error": str(exc)}), file=sys.stderr, flush=True)
            except BrokenPipeError:
                # The reader went away (`ptp echo ... | head`): stop, as the end of --count does.
                # Python's exit would flush stdout into the closed pipe again; point it elsewhere.
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                done.set()
                return
            count[0] += 1
            if args.count and count[0] >= args.count:
                done.set()

    try:
        bus.subscribe(args.key, on_sample)
        print(f"listening on {args.key}; Ctrl-C to stop", file=sys.stderr, flush=True)
        _warn_if_alone(bus, "nothing arrives")
        with contextlib.suppress(KeyboardInterrupt):
            done.wait(args.timeout or None)
    finally:
        bus.close()


def cmd_record(args) -> None:
    from shared.mcap_recording import McapRecorder, refuse_beside_running, unfinished_parts

    refuse_what_no_ptp_key_matches(args.key)
    if args.out.is_dir():  # the final rename would fail, a whole recording later; --force cannot mend it
        raise IsADirectoryError(f"{args.out} is a folder: record to a file in it")
    refuse_beside_running(args.out)  # first: --force cannot mend it (the recorder checks again as it starts)
    leftovers = unfinished_parts(args.out)  # a killed one's .part holds its data too
    existing = [args.out, *leftovers] if args.out.exists() else leftovers
    if existing and not args.force:
        verb, them = ("exists", "it") if len(existing) == 1 else ("exist", "them")
        names = ", ".join(map(str, existing))
        raise ValueError(f"{names} {verb} (--force replaces {them} once the new recording is finished)")
    # A SIGTERM (kill, timeout, docker stop) ends it as Ctrl-C does: the file is finished, readable.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    bus = ZenohBus(build_config())
    try:
        recorder = McapRecorder(bus, args.out, [args.key])
    except BaseException:  # a bad key expression, or another recording started meanwhile
        bus.close()
        raise
    try:
        print(f"recording {args.key} to {args.out}; Ctrl-C to stop", file=sys.stderr, flush=True)
        _warn_if_alone(bus, "nothing is recorded")
        end = time.monotonic() + args.duration if args.duration else None
        while end is None or time.monotonic() < end:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):  # a second one must not cut the file short
            signal.signal(signum, signal.SIG_IGN)
        recorder.close()
        bus.close()
    for part in leftovers:  # only now: the new recording is finished
        part.unlink(missing_ok=True)
    print(
        f"{recorder.count} messages written ({recorder.skipped} undecodable skipped; {recorder.gaps.summary()})",
        file=sys.stderr,
    )


def _warn_if_alone(bus: ZenohBus, consequence: str) -> bool:
    """Whether `bus` reaches a service or router; says so, with `consequence`, when it does not."""
    reached = bus.reaches_anyone()
    if not reached:
        print(
            f"no ptp service or router is reachable yet ({consequence} until one is): tools reach each "
            "other only through one (`ptp up <service>`, or a router: PTP_ZENOH_CONNECT)",
            file=sys.stderr,
            flush=True,
        )
    return reached


def _replayed_beside_their_writers(alive: set[tuple[str, str]], only: set[str] | None) -> list[str]:
    """A warning for each running service whose own topics the replay puts out too (replay's rule;
    statuses are none of a service's `writes`): their readers would get the recorded and the live."""
    warnings = []
    for s in SERVICES:
        both = [topic.name for topic in s.writes if only is None or topic.name in only]
        robots = sorted(robot for robot, service in alive if service == s.name)
        if robots and both:
            warnings.append(
                f"{s.name} is running (for {', '.join(robots)}) and writes {', '.join(both)} itself: whatever of "
                "them this recording holds for its robot is replayed beside its own, and their readers get both "
                "(--topic can leave them out)"
            )
    return warnings


def cmd_replay(args) -> None:
    from shared.mcap_recording import replay

    bus = ZenohBus(build_config())
    try:
        time.sleep(0.5)  # let subscribers connect before the first message
        only = set(args.topic) if args.topic else None
        # Asked before the replay starts, whose pacing a slow answer would bunch up.
        beside_writers = _replayed_beside_their_writers(alive_services(bus, LIVELINESS_QUERY_S), only)

        def before_first() -> None:  # said only once the recording has been found readable
            _warn_if_alone(bus, "nothing receives this replay")
            for warning in beside_writers:
                print(warning, file=sys.stderr, flush=True)

        n = replay(
            bus,
            args.recording,
            speed=None if args.fast else args.speed,
            topics=only,
            statuses=args.statuses,
            on_first=before_first,
        )
        named = f" of the topics named ({', '.join(sorted(only))})" if only else ""
        heard = "" if bus.reaches_anyone() else ", to no one: no ptp service or router was reachable"
        print(f"{n} messages replayed{named}{heard}", file=sys.stderr)
    except KeyboardInterrupt:
        print("replay stopped", file=sys.stderr)
    finally:
        bus.close()


def _send(topic, message: m.Message, robot: str) -> str:
    """Put `message` on the simulator's key for `robot`; a ValueError when no simulator runs there."""
    key = keys.key(topic, robot)
    bus = ZenohBus(build_config())
    try:
        # Its liveliness token also gives the simulator's subscriber the time to match.
        if not is_alive(bus, robot, "simulator", LIVELINESS_QUERY_S):
            raise ValueError(f"no simulator is running for {robot} (`ptp status` lists what runs): nothing sent")
        time.sleep(0.2)
        bus.put(key, encode(message), topic.qos)
    finally:
        bus.close()
    return key


def _operator_header() -> m.Header:
    return m.Header(stamp_ns=0, seq=0, source="operator")


def cmd_command(args) -> None:
    from services.simulator.command_schedules import beyond_the_limits  # numpy only, not pybullet

    why = beyond_the_limits(args.vx, args.vy, args.yaw_rate)
    if why is not None:  # refused here, it is not reported as sent
        raise ValueError(f"{why}: the simulator would refuse it; nothing sent")
    msg = m.VelocityCommand(header=_operator_header(), vx=args.vx, vy=args.vy, yaw_rate=args.yaw_rate)
    key = _send(t.COMMAND, msg, args.robot)
    print(
        f"sent vx={msg.vx} vy={msg.vy} yaw_rate={msg.yaw_rate} on {key}: it holds until the next command "
        "(`ptp command 0 0 0` stops the robot, `ptp release` hands it back to its scenario's schedule)",
        file=sys.stderr,
    )


def cmd_release(args) -> None:
    key = _send(t.COMMAND_RELEASE, m.CommandRelease(header=_operator_header()), args.robot)
    print(f"sent a release on {key}: the robot follows its scenario's schedule again", file=sys.stderr)


_positive = bounded(0, above=True)
_at_least_0 = bounded(0)
_count = bounded(0, whole=True)
# A command component, within what VelocityCommand takes (cmd_command then refuses what the
# simulator's robot cannot do, as the simulator would).
_velocity = bounded(-m.VELOCITY_LIMIT, m.VELOCITY_LIMIT)


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["up"]:  # the launcher parses its own options, before or after the names
        from shared import launcher

        _refuse_unknown_environment("up")
        launcher.main(argv[1:])
        return
    parser = argparse.ArgumentParser(prog="ptp", description="physical terrain parameters from vision")
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser("up", help="start services (all, or those named; ptp up --help)")  # run above
    p = sub.add_parser(
        "status",
        help="every service's liveliness, rate and rejected count",
        description="Every service's liveliness, rate and rejected count. Exits 1 when no ptp service or router "
        "is reachable (the table is then empty), 0 otherwise.",
    )
    p.add_argument("--wait", type=_positive, default=1.5, help="seconds to listen for status messages")
    p.set_defaults(fn=cmd_status)
    p = sub.add_parser("echo", help="decode and print a key expression")
    p.add_argument("key", help=f"key expression, e.g. {keys.pattern(t.FOOTHOLD)} or {keys.everything()}")
    p.add_argument("--count", type=_count, default=0, help="stop after this many messages; 0 = no limit")
    p.add_argument("--timeout", type=_at_least_0, default=0, help="seconds; 0 = until Ctrl-C")
    p.set_defaults(fn=cmd_echo)
    p = sub.add_parser("record", help="record keys to MCAP (Foxglove-viewable JSON)")
    p.add_argument("out", type=Path)
    p.add_argument("--key", default=keys.everything())
    p.add_argument("--duration", type=_at_least_0, default=0, help="seconds; 0 = until Ctrl-C")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an existing file and killed recordings' .part files, once this one is finished (a "
        "running recording to the same file refuses it, forced or not)",
    )
    p.set_defaults(fn=cmd_record)
    p = sub.add_parser("replay", help="publish an MCAP recording back in time order")
    p.add_argument("recording", type=Path)
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=_positive, default=1.0, help="times real time (--fast: as fast as possible)")
    pace.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument(
        "--topic",
        action="append",
        choices=sorted({topic.name for topic in t.ALL_TOPICS}),
        help="replay only this topic (repeat for more); e.g. proprioception, height_samples, camera, pose",
    )
    p.add_argument(
        "--statuses", action="store_true", help="also the recorded service statuses (off: they pass for live)"
    )
    p.set_defaults(fn=cmd_replay)
    p = sub.add_parser("command", help="send a velocity command (operator override)")
    p.add_argument("vx", type=_velocity, help="m/s")
    p.add_argument("vy", type=_velocity, help="m/s")
    p.add_argument("yaw_rate", type=_velocity, help="rad/s")
    p.add_argument("--robot", default=DEFAULT_ROBOT)
    p.set_defaults(fn=cmd_command)
    p = sub.add_parser("release", help="end the operator override: back to the scenario's schedule")
    p.add_argument("--robot", default=DEFAULT_ROBOT)
    p.set_defaults(fn=cmd_release)
    args = parser.parse_args(argv)
    _refuse_unknown_environment(args.cmd)
    try:
        args.fn(args)
    except (ValueError, OSError, zenoh.ZError) as exc:  # bad input, a missing file, a bad key or endpoint
        parser.exit(2, f"ptp {args.cmd}: error: {zenoh_error_text(exc)}\n")


def _refuse_unknown_environment(cmd: str) -> None:
    """What a service refuses in its environment, a tool refuses too (a misspelled PTP_ZENOH_CONNECT
    would leave it connecting to no one): exit 2, in one line."""
    try:
        refuse_unknown_process_environment(os.environ)
    except ValueError as exc:
        print(f"ptp {cmd}: error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
