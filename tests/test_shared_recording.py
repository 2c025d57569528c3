"""MCAP recording and replay: every message type round-trips, in order, at the right pace."""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import time

import pytest
from mcap.reader import make_reader

from proto import keys
from proto import messages as m
from proto import topics as t
from proto.export_schema import SCHEMA_DIR
from proto.topics import ALL_TOPICS, status_topic
from shared.bus import InMemoryBus
from shared.codec import decode_envelope, encode
from shared.loopback_peers import free_port, peer
from shared.mcap_recording import (
    McapRecorder,
    RecordingRunning,
    part_path,
    read_recording,
    refuse_beside_running,
    replay,
)
from tests.message_samples import sample


def _record(path, n_rounds=2, spacing_s=0.0):
    bus = InMemoryBus()
    recorder = McapRecorder(bus, path)
    sent = []
    for i in range(n_rounds):
        for topic in ALL_TOPICS:
            msg = sample(topic.message, i * 100 + len(sent), size=6)
            key = keys.key(topic, "robot0")
            bus.put(key, encode(msg), topic.qos)
            sent.append((key, msg))
            time.sleep(spacing_s)
    bus.put(keys.key(t.FOOTHOLD, "robot0"), encode(sample(m.GraphStats)), ALL_TOPICS[0].qos)  # wrong type
    recorder.close()
    return sent, recorder


def test_record_and_read_back_every_topic_in_order(tmp_path):
    path = tmp_path / "mission.mcap"
    sent, recorder = _record(path)
    assert recorder.count == len(sent) and recorder.skipped == 1
    back = [(k, msg) for _t, k, msg in read_recording(path)]
    assert back == sent
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas["CameraFrame"] == "jsonschema"  # Foxglove decodes JSON with a JSON Schema
    # The schemas a recording embeds are those proto/schema/ ships, their draft named.
    for schema in summary.schemas.values():
        shipped = json.loads((SCHEMA_DIR / f"{schema.name}.schema.json").read_text())
        assert json.loads(schema.data) == shipped and shipped["$schema"].endswith("/draft/2020-12/schema")
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}


def test_the_recorder_counts_messages_lost_in_sequence_gaps_per_key(tmp_path):
    bus = InMemoryBus()
    recorder = McapRecorder(bus, tmp_path / "gaps.mcap")
    pose, status = keys.key(t.POSE, "robot0"), keys.key(status_topic("decoder"), "robot0")
    # pose: 0 1 [2 lost] 3 [4-6 lost] 7, then its source restarts at 0 (no loss); status: 0 1 2.
    stream = [(pose, "simulator", s) for s in (0, 1, 3, 7, 0, 1)] + [(status, "decoder", s) for s in (0, 1, 2)]
    stream.append((pose, "operator", 5))  # another source on the same key counts on its own
    # A replay of status 100.. beside the live 3..: one source, two interleaved streams, no loss;
    # then the replay loses 103.
    stream += [(status, "decoder", s) for s in (100, 3, 101, 4, 102, 5, 104)]
    for key, source, seq in stream:
        msg = sample(t.POSE.message if key == pose else m.ServiceStatus, seq)
        msg = msg.model_copy(update={"header": msg.header.model_copy(update={"seq": seq, "source": source})})
        bus.put(key, encode(msg), t.POSE.qos)
    recorder.close()
    assert recorder.count == len(stream)
    assert recorder.gaps.missed == {pose: 4, status: 1} and recorder.gaps.restarts == 1
    assert recorder.gaps.summary() == f"5 missed in sequence gaps, {pose} 4, {status} 1; 1 streams started over"


def test_replay_publishes_in_time_order_at_speed_or_as_fast_as_possible(tmp_path):
    path = tmp_path / "mission.mcap"
    sent, _ = _record(path, n_rounds=1, spacing_s=0.08)
    times = [t for t, _k, _m in read_recording(path)]
    span = (times[-1] - times[0]) / 1e9
    assert span > 1.0  # 14 gaps of 0.08 s between 15 topics
    bus = InMemoryBus()
    got = []
    bus.subscribe(keys.everything(), lambda k, f: got.append((k, decode_envelope(k, f).message)))

    def timed(speed):
        got.clear()
        t0 = time.monotonic()
        assert replay(bus, path, speed=speed) == len(sent)
        assert got == sent
        return time.monotonic() - t0

    # Lower bounds are the pacing; upper ones leave a loaded machine 0.3-1 s of slack.
    assert timed(None) < 0.5 * span  # as fast as possible: no pacing
    assert 0.9 * span <= timed(1.0) <= span + 1.0
    assert 0.45 * span <= timed(2.0) <= 0.5 * span + 0.3


def test_replay_leaves_out_statuses_unless_asked_and_takes_only_the_topics_named(tmp_path):
    path = tmp_path / "mission.mcap"
    bus = InMemoryBus()
    recorder = McapRecorder(bus, path)
    status = keys.key(status_topic("decoder"), "robot0")
    proprio, foothold = keys.key(t.PROPRIOCEPTION, "robot0"), keys.key(t.FOOTHOLD, "robot0")
    for key, message in ((proprio, m.Proprioception), (status, m.ServiceStatus), (foothold, m.FootholdLabel)):
        bus.put(key, encode(sample(message)), t.POSE.qos)
    recorder.close()

    def replayed(**options):
        target = InMemoryBus()
        got = []
        target.subscribe(keys.everything(), lambda k, f: got.append(k))
        assert replay(target, path, speed=None, **options) == len(got)
        return got

    # A recorded status beside a live stack would pass for a live service.
    assert replayed() == [proprio, foothold]
    assert replayed(statuses=True) == [proprio, status, foothold]
    assert replayed(topics={"proprioception"}) == [proprio]
    assert replayed(topics={"foothold"}, statuses=True) == [status, foothold]


def test_a_file_that_is_not_a_recording_is_one_error_line(tmp_path, monkeypatch, capsys):
    import pytest

    from shared import ptp_command
    from shared.loopback_peers import peer_env
    from shared.mcap_recording import RecordingError

    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        list(read_recording(garbage))
    for key, value in peer_env(free_port(), []).items():
        monkeypatch.setenv(key, value)
    for path in (garbage, tmp_path / "missing.mcap"):
        with pytest.raises(SystemExit) as exit_info:
            ptp_command.main(["replay", str(path)])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("ptp replay: error:") and str(path) in err and "Traceback" not in err


def test_an_empty_or_cut_short_file_is_told_what_its_end_means_not_an_empty_reason(tmp_path, monkeypatch, capsys):
    from shared import ptp_command
    from shared.loopback_peers import peer_env
    from shared.mcap_recording import RecordingError

    recorder = McapRecorder(InMemoryBus(), tmp_path / "rec.mcap")
    recorder._file.flush()
    header_only = recorder.part.read_bytes()  # what a recorder killed before its first chunk leaves
    recorder.close()
    files = {"empty.mcap": b"", "short.mcap": header_only[:5], "killed.mcap": header_only}
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    before_any = (
        "EndOfFile: it ends before its first record: a recording killed before it wrote anything, or not a recording"
    )
    for name in ("empty.mcap", "short.mcap"):
        with pytest.raises(RecordingError) as error:
            list(read_recording(tmp_path / name))
        assert str(error.value) == f"{tmp_path / name}: not an MCAP file, or a truncated one: {before_any}"
    with pytest.raises(
        RecordingError, match="EndOfFile: it ends before its first whole chunk of messages: a recording killed"
    ):
        list(read_recording(tmp_path / "killed.mcap"))
    for key, value in peer_env(free_port(), []).items():
        monkeypatch.setenv(key, value)
    with pytest.raises(SystemExit) as exit_info:
        ptp_command.main(["replay", str(tmp_path / "empty.mcap")])
    assert exit_info.value.code == 2
    assert (
        capsys.readouterr().err
        == f"ptp replay: error: {tmp_path / 'empty.mcap'}: not an MCAP file, or a truncated one: {before_any}\n"
    )


def test_an_unfinished_recording_gives_back_its_whole_chunks(tmp_path):
    path = tmp_path / "killed.mcap"
    bus = InMemoryBus()
    recorder = McapRecorder(bus, path)
    sent = []
    for i in range(300):  # about 5 MB of base64 images: many of the writer's 256 KB chunks
        msg = sample(m.CameraFrame, i, size=64)
        bus.put(keys.key(t.CAMERA, "robot0"), encode(msg), t.CAMERA.qos)
        sent.append(msg)
    recorder.close()
    whole = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])  # killed mid-write: no footer, a chunk cut short
    back = [msg for _t, _k, msg in read_recording(cut)]
    assert 0 < len(back) < len(sent) and back == sent[: len(back)]


def test_a_status_detail_not_yet_known_is_recorded_as_text(tmp_path):
    status = sample(m.ServiceStatus).model_copy(update={"detail": {"loss_total": float("nan"), "rate": float("inf")}})
    path = tmp_path / "status.mcap"
    bus = InMemoryBus()
    recorder = McapRecorder(bus, path)
    topic = status_topic(status.service)
    bus.put(keys.key(topic, "robot0"), encode(status), topic.qos)
    recorder.close()
    ((_, _, back),) = read_recording(path)
    assert back.detail == {"loss_total": "nan", "rate": "inf"}  # as text: the recording is plain JSON


def test_ptp_record_stopped_by_sigterm_leaves_a_finished_file(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from shared.loopback_peers import peer_env

    out = tmp_path / "rec.mcap"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.ptp_command", "record", str(out)],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root), **peer_env(free_port(), [])},
        stderr=subprocess.PIPE,
        text=True,
    )
    assert "recording" in proc.stderr.readline()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == 0
    assert "0 messages written (0 undecodable skipped; 0 missed in sequence gaps; 0 streams" in proc.stderr.read()
    assert out.read_bytes().endswith(b"\x89MCAP0\r\n")  # finished: footer and closing magic
    assert list(read_recording(out)) == []


def test_a_recording_is_written_beside_its_name_and_takes_it_when_finished(tmp_path):
    path = tmp_path / "rec.mcap"
    path.write_bytes(b"an earlier recording")
    bus = InMemoryBus()
    recorder = McapRecorder(bus, path)
    bus.put(keys.key(t.FOOTHOLD, "robot0"), encode(sample(m.FootholdLabel)), t.FOOTHOLD.qos)
    assert path.read_bytes() == b"an earlier recording" and recorder.part.exists()
    recorder.close()
    assert not recorder.part.exists() and [type(msg) for _t, _k, msg in read_recording(path)] == [m.FootholdLabel]


def _ptp_command(*args, connect: list[int] = ()):
    """The command line of `ptp *args` and its keyword arguments for subprocess, on loopback,
    connecting to the peers listening on the ports `connect` only."""
    import os
    import sys
    from pathlib import Path

    from shared.loopback_peers import peer_env

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), **peer_env(free_port(), list(connect))}
    return [sys.executable, "-m", "shared.ptp_command", *args], {"cwd": root, "env": env, "text": True}


def _ptp(*args, timeout=30, connect: list[int] = ()):
    import subprocess

    command, options = _ptp_command(*args, connect=connect)
    return subprocess.run(command, capture_output=True, timeout=timeout, **options)


def test_ptp_record_keeps_an_existing_file_unless_forced_and_a_bad_key_loses_nothing(tmp_path):
    out = tmp_path / "rec.mcap"
    out.write_bytes(b"an earlier recording")
    refused = _ptp("record", str(out), "--duration", "0.1")
    assert refused.returncode == 2 and "exists (--force replaces it" in refused.stderr
    bad_key = _ptp("record", str(out), "--force", "--key", "ptp//robot0")
    assert bad_key.returncode == 2 and "ptp record: error:" in bad_key.stderr
    assert out.read_bytes() == b"an earlier recording" and sorted(p.name for p in tmp_path.iterdir()) == ["rec.mcap"]


def test_ptp_record_keeps_a_killed_recorders_part_until_a_forced_recording_is_finished(tmp_path):
    import signal
    import subprocess

    out = tmp_path / "rec.mcap"
    command, options = _ptp_command("record", str(out))
    killed = subprocess.Popen(command, stderr=subprocess.PIPE, **options)
    assert "recording" in killed.stderr.readline()
    killed.send_signal(signal.SIGKILL)
    killed.wait(20)
    killed.stderr.close()
    (leftover,) = tmp_path.iterdir()  # its .part, with what it had written
    data = leftover.read_bytes()
    refused = _ptp("record", str(out), "--duration", "0.1")
    assert refused.returncode == 2 and f"{leftover} exists (--force replaces it" in refused.stderr
    bad_key = _ptp("record", str(out), "--force", "--key", "ptp//robot0")
    assert bad_key.returncode == 2 and "ptp record: error:" in bad_key.stderr
    assert list(tmp_path.iterdir()) == [leftover] and leftover.read_bytes() == data
    forced = _ptp("record", str(out), "--force", "--duration", "0.1")
    assert forced.returncode == 0, forced.stderr
    assert list(tmp_path.iterdir()) == [out] and list(read_recording(out)) == []


def test_ptp_record_refuses_to_record_beside_a_running_recording_forced_or_not(tmp_path):
    out = tmp_path / "rec.mcap"
    running = McapRecorder(InMemoryBus(), out)
    try:
        for force in ((), ("--force",)):
            refused = _ptp("record", str(out), *force, "--duration", "0.1")
            assert (
                refused.returncode == 2 and f"a recording to {out} is running (into {running.part})" in refused.stderr
            )
        assert list(tmp_path.iterdir()) == [running.part]
    finally:
        running.close()
    assert list(tmp_path.iterdir()) == [out] and list(read_recording(out)) == []


def test_a_recorder_refuses_to_start_beside_a_running_one_it_was_not_checked_against(tmp_path):
    """Two `ptp record` started at once both pass the command's check; the recorder checks again
    with its own part locked, so the later one refuses and leaves nothing."""
    out = tmp_path / "rec.mcap"
    bus = InMemoryBus()
    running = McapRecorder(bus, out)
    try:
        with pytest.raises(RecordingRunning, match=f"a recording to {out} is running \\(into {running.part}\\)"):
            McapRecorder(bus, out)
        assert list(tmp_path.iterdir()) == [running.part]
        bus.put(keys.key(t.FOOTHOLD, "robot0"), encode(sample(m.FootholdLabel, 0)), t.FOOTHOLD.qos)
    finally:
        running.close()
    assert [type(message) for _, _, message in read_recording(out)] == [m.FootholdLabel]


def test_a_killed_recordings_part_that_another_start_is_checking_is_not_taken_for_a_running_one(tmp_path):
    out = tmp_path / "rec.mcap"
    killed = part_path(out, "dead")
    killed.write_bytes(b"what a killed recorder left")
    with open(killed, "rb") as checking:  # another `ptp record` starting, in its check of the part
        fcntl.flock(checking, fcntl.LOCK_SH | fcntl.LOCK_NB)
        refuse_beside_running(out)
        recorder = McapRecorder(InMemoryBus(), out)
    recorder.close()
    assert sorted(tmp_path.iterdir()) == sorted([out, killed])


def test_ptp_record_refuses_a_folder_at_once_forced_or_not(tmp_path):
    for force in ((), ("--force",)):
        refused = _ptp("record", str(tmp_path), *force, "--duration", "30")
        assert refused.returncode == 2 and f"{tmp_path} is a folder: record to a file in it" in refused.stderr
    assert list(tmp_path.iterdir()) == []


def test_ptp_replay_echo_and_record_say_when_no_service_or_router_is_reachable(tmp_path):
    recording = tmp_path / "rec.mcap"
    bus = InMemoryBus()
    recorder = McapRecorder(bus, recording)
    bus.put(keys.key(t.FOOTHOLD, "robot0"), encode(sample(m.FootholdLabel, 0)), t.FOOTHOLD.qos)
    recorder.close()
    replayed = _ptp("replay", str(recording), "--fast")  # connecting to no one (_ptp_command)
    assert replayed.returncode == 0, replayed.stderr
    assert "no ptp service or router is reachable yet (nothing receives this replay" in replayed.stderr
    assert "1 messages replayed, to no one" in replayed.stderr
    echoed = _ptp("echo", keys.everything(), "--timeout", "0.5")
    assert echoed.returncode == 0 and "(nothing arrives until one is)" in echoed.stderr
    recorded = _ptp("record", str(tmp_path / "alone.mcap"), "--duration", "0.1")
    assert recorded.returncode == 0 and "(nothing is recorded until one is)" in recorded.stderr
    port = free_port()
    with contextlib.closing(peer(port, [])):  # a service's session, say
        reached = _ptp("replay", str(recording), "--fast", connect=[port])
    assert reached.returncode == 0 and reached.stderr.strip().splitlines()[-1] == "1 messages replayed"
    assert "reachable" not in reached.stderr


def test_log_times_follow_the_monotonic_clock_through_wall_clock_steps(tmp_path, monkeypatch):
    real_time_ns, step = time.time_ns, [0]
    monkeypatch.setattr(time, "time_ns", lambda: real_time_ns() + step[0])
    path = tmp_path / "rec.mcap"
    bus = InMemoryBus()
    started = time.time_ns()
    recorder = McapRecorder(bus, path)
    for i in range(6):
        step[0] += {2: 3600 * 10**9, 4: -7200 * 10**9}.get(i, 0)  # NTP steps the clock an hour on, then back
        bus.put(keys.key(t.FOOTHOLD, "robot0"), encode(sample(m.FootholdLabel, i)), t.FOOTHOLD.qos)
        time.sleep(0.05)
    recorder.close()
    times = [log_time for log_time, _k, _m in read_recording(path)]
    assert abs(times[0] - started) < 10**9, "anchored to the wall time the recording started"
    gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(times)]
    assert all(0.04 <= gap < 0.5 for gap in gaps), gaps  # neither a pause nor a burst in 1x replay


def test_ptp_replay_warns_once_per_running_service_whose_own_topics_it_replays(tmp_path):
    recording = tmp_path / "rec.mcap"
    bus = InMemoryBus()
    recorder = McapRecorder(bus, recording)
    for topic in (t.PROPRIOCEPTION, t.DECODER_ESTIMATE, t.FOOTHOLD):
        bus.put(keys.key(topic, "robot0"), encode(sample(topic.message, 0)), topic.qos)
    recorder.close()
    port = free_port()
    with contextlib.closing(peer(port, [])) as decoder:
        decoder.declare_liveliness(keys.liveliness("robot0", "decoder"))  # as a running decoder does

        def warnings(*topics):
            replayed = _ptp("replay", str(recording), "--fast", *topics, connect=[port])
            assert replayed.returncode == 0, replayed.stderr
            return [line for line in replayed.stderr.splitlines() if line.startswith("decoder is running")]

        beside = "itself: whatever of them this recording holds for its robot is replayed beside its own, and their readers get both"
        assert warnings() == [
            f"decoder is running (for robot0) and writes estimate, foothold {beside} (--topic can leave them out)"
        ]
        assert warnings("--topic", "foothold", "--topic", "proprioception") == [
            f"decoder is running (for robot0) and writes foothold {beside} (--topic can leave them out)"
        ]
        assert warnings("--topic", "proprioception") == []


def test_ptp_status_says_when_no_service_or_router_is_reachable_and_exits_1():
    alone = _ptp("status", "--wait", "0.2")  # connecting to no one (_ptp_command)
    assert alone.returncode == 1 and alone.stdout.startswith("robot")
    assert alone.stderr.startswith("no ptp service or router is reachable yet (no service shows as alive until one is)")
    port = free_port()
    with contextlib.closing(peer(port, [])):
        reached = _ptp("status", "--wait", "1.0", connect=[port])  # time for the link under load
    assert reached.returncode == 0 and "reachable" not in reached.stderr
