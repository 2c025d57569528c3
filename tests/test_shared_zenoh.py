"""Real Zenoh peers on loopback: every message type crosses, and a dead subscriber harms no one."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from proto import keys
from proto import messages as m
from proto import topics as t
from proto.topics import QoS
from shared.codec import Frame, decode, encode
from shared.loopback_peers import free_port, peer, until_connected, wait_for
from shared.service_runner import ServiceRunner
from shared.settings import ServiceSettings
from shared.zenoh_config import build_config, session_settings
from tests.message_samples import restamped, sample
from tests.probe_core import PROBE_SPEC, ProbeCore

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def two_peers():
    pa, pb = free_port(), free_port()
    a = peer(pa, [pb])
    b = peer(pb, [pa])
    yield a, b
    a.close()
    b.close()


def test_default_config_is_loopback_peer_without_multicast():
    s = session_settings(7452, env={})
    assert s["mode"] == "peer"
    assert s["listen"] == ["tcp/127.0.0.1:7452"]
    assert "tcp/127.0.0.1:7452" not in s["connect"] and all(e.startswith("tcp/127.0.0.1:") for e in s["connect"])
    cfg = build_config(7452, env={})
    assert '"enabled":false' in cfg.get_json("scouting/multicast").replace(" ", "")
    client = session_settings(None, env={"PTP_ZENOH_MODE": "client", "PTP_ZENOH_CONNECT": "tcp/router:7447"})
    assert client == {"mode": "client", "connect": ["tcp/router:7447"], "listen": None, "file": None}
    with pytest.raises(ValueError):
        session_settings(None, env={"PTP_ZENOH_MODE": "router"})


def test_a_client_keeps_the_config_files_listen_endpoints_unless_ptp_zenoh_listen_is_set_even_empty(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:9999"] } }')
    client = {"ZENOH_CONFIG": str(path), "PTP_ZENOH_MODE": "client"}

    def listen(env):
        return build_config(None, env=env).get_json("listen/endpoints").replace(" ", "")

    assert listen(client) == '["tcp/127.0.0.1:9999"]'  # a client has no default of its own
    assert listen({**client, "PTP_ZENOH_LISTEN": "tcp/127.0.0.1:7460"}) == '["tcp/127.0.0.1:7460"]'
    assert listen({**client, "PTP_ZENOH_LISTEN": ""}) == "[]", "set empty replaces them with none"


def test_every_message_type_crosses_two_real_peers(two_peers):
    a, b = two_peers
    got: dict[str, Frame] = {}
    b.subscribe("ptp/**", lambda k, p: got.__setitem__(k, p))
    assert until_connected(a, b)
    sent = {}
    for i, message_type in enumerate(m.ALL_MESSAGES):
        key = f"ptp/r1/test/{message_type.__name__}/v{m.SCHEMA_VERSION}"
        msg = sample(message_type, i, size=16)
        sent[key] = msg
        a.put(key, encode(msg), QoS.RELIABLE)
    assert wait_for(lambda: len(got) == len(sent), 5.0), f"got {len(got)} of {len(sent)}"
    for key, msg in sent.items():
        assert decode(got[key], type(msg), key) == msg


def test_publishers_beyond_the_bound_are_undeclared_and_declared_again_when_used(two_peers, monkeypatch):
    from shared import zenoh_bus

    monkeypatch.setattr(zenoh_bus, "MAX_PUBLISHERS", 3)
    a, b = two_peers
    got: list[str] = []
    b.subscribe("ptp/**", lambda k, p: got.append(k))
    assert until_connected(a, b)
    robots = [f"r{i}" for i in range(5)]
    for robot in robots:
        a.put(keys.key(t.DECODER_ESTIMATE, robot), encode(sample(m.DecoderEstimate, 0)), QoS.RELIABLE)
    assert list(a._publishers) == [keys.key(t.DECODER_ESTIMATE, r) for r in robots[-3:]]
    a.put(keys.key(t.DECODER_ESTIMATE, "r0"), encode(sample(m.DecoderEstimate, 1)), QoS.RELIABLE)  # evicted: again
    assert wait_for(lambda: len(got) == 6, 5.0), got
    assert got[-1] == keys.key(t.DECODER_ESTIMATE, "r0") and len(a._publishers) == 3

    # A put that read a publisher just before another thread's put evicted it: declared again, sent.
    r4 = keys.key(t.DECODER_ESTIMATE, "r4")
    stale = a._publishers[r4]
    for robot in ("r5", "r6", "r7"):  # r4 evicted and undeclared
        a.put(keys.key(t.DECODER_ESTIMATE, robot), encode(sample(m.DecoderEstimate, 2)), QoS.RELIABLE)

    class ReadBeforeEviction(dict):
        stale_reads = 1  # put's first, lock-free read

        def get(self, key, default=None):
            if key == r4 and self.stale_reads:
                self.stale_reads -= 1
                return stale
            return super().get(key, default)

    a._publishers = ReadBeforeEviction(a._publishers)
    a.put(r4, encode(sample(m.DecoderEstimate, 3)), QoS.RELIABLE)
    assert wait_for(lambda: got[-1] == r4 and len(got) == 10, 5.0), got


def test_ptp_command_and_release_reach_the_simulators_keys_over_zenoh(monkeypatch, capsys):
    from shared import ptp_command
    from shared.loopback_peers import peer_env

    listen = free_port()
    simulator_side = peer(listen, [])
    got: list[tuple[str, m.Message]] = []
    for topic in (t.COMMAND, t.COMMAND_RELEASE):
        simulator_side.subscribe(
            keys.pattern(topic, "robot0"), lambda k, p, topic=topic: got.append((k, decode(p, topic.message, k)))
        )
    for key, value in peer_env(free_port(), [listen]).items():
        monkeypatch.setenv(key, value)
    try:
        with pytest.raises(SystemExit) as no_simulator:  # nobody would hear it: one error line, nothing sent
            ptp_command.main(["command", "0.4", "0", "0.1"])
        assert no_simulator.value.code == 2 and "no simulator is running for robot0" in capsys.readouterr().err
        token = simulator_side.declare_liveliness(keys.liveliness("robot0", "simulator"))
        ptp_command.main(["command", "0.4", "0", "0.1"])
        ptp_command.main(["release"])
        assert wait_for(lambda: len(got) == 2, 5.0), got
        token.close()
    finally:
        simulator_side.close()
    (command_key, command), (release_key, release) = got
    assert command_key == keys.key(t.COMMAND, "robot0") and (command.vx, command.yaw_rate) == (0.4, 0.1)
    assert release_key == keys.key(t.COMMAND_RELEASE, "robot0") and isinstance(release, m.CommandRelease)
    assert "ptp release" in capsys.readouterr().err


def test_ptp_echo_ends_quietly_when_its_reader_goes_away():
    from shared.loopback_peers import peer_env

    listen = free_port()
    publisher = peer(listen, [])
    env = {**os.environ, "PYTHONPATH": str(ROOT), **peer_env(free_port(), [listen])}
    key = keys.key(t.FOOTHOLD, "r1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "shared.ptp_command", "echo", key],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        frame = encode(sample(m.FootholdLabel, 1))
        # `ptp echo ... | head -n 1`: the reader takes one line and leaves.
        line = []
        reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()))
        reader.start()
        assert wait_for(lambda: line or publisher.put(key, frame, QoS.RELIABLE), 20.0)
        reader.join()
        proc.stdout.close()
        end = time.monotonic() + 10.0
        while proc.poll() is None and time.monotonic() < end:
            publisher.put(key, frame, QoS.RELIABLE)
            time.sleep(0.05)
        assert proc.poll() == 0, "ptp echo went on after its reader left"
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        publisher.close()


def test_runner_over_zenoh_answers_queries_and_reports_liveliness(two_peers):
    a, b = two_peers
    core = ProbeCore()
    runner = ServiceRunner(core, PROBE_SPEC, b, ServiceSettings(robot="r1"))
    runner.start()
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,))
    th.start()
    try:
        assert until_connected(a, b)  # the runner's subscriptions, declared at its start, reach a
        assert wait_for(lambda: keys.liveliness("r1", "self_supervision") in a.alive(keys.liveliness_pattern()), 5.0)
        a.put(keys.key(t.FOOTHOLD, "r1"), encode(sample(m.FootholdLabel, 1)), QoS.RELIABLE)
        a.put(keys.key(t.FOOTHOLD, "r1"), Frame(b"", b"\x00bad"), QoS.RELIABLE)
        assert wait_for(lambda: len(core.footholds) == 1 and runner.stats.rejected == 1, 5.0)
        replies = a.query(keys.key(t.TRAINING_BATCH, "r1"), encode(sample(m.TrainingBatchRequest)), 2.0)
        assert len(replies) == 1 and decode(replies[0][1], m.TrainingBatch).node_count == 1
    finally:
        stop.set()
        th.join(2.0)
        runner.close()
    assert not th.is_alive()


def test_publisher_carries_on_when_a_subscriber_process_is_killed():
    pa, pb, pc = free_port(), free_port(), free_port()
    publisher = peer(pa, [pb, pc])
    live = peer(pc, [pa])  # a subscriber that stays: it must get everything, before and after
    got: list[int] = []
    live.subscribe(keys.key(t.FOOTHOLD, "r1"), lambda k, f: got.append(decode(f, m.FootholdLabel, k).header.seq))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.zenoh_subscriber_process", str(pb), str(pa)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    # The child's lines through a thread, so that no read can block past a timeout.
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line.strip()) for line in proc.stdout], daemon=True).start()
    try:
        # Only what is put after the live subscription reached the publisher is guaranteed to it.
        assert until_connected(publisher, live)
        assert lines.get(timeout=20.0) == "ready"
        key = keys.key(t.FOOTHOLD, "r1")

        def numbered(seq):
            return encode(restamped(sample(m.FootholdLabel, seq), seq, seq))

        # Publish until the child hears one: its subscription may take a while to reach us.
        seq, deadline = 0, time.monotonic() + 20.0
        while lines.empty() and time.monotonic() < deadline:
            publisher.put(key, numbered(seq), QoS.RELIABLE)
            seq += 1
            time.sleep(0.01)
        assert lines.get(timeout=1.0).isdigit()  # it was receiving
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
        t0 = time.monotonic()
        total = seq + 200
        for n in range(seq, total):
            publisher.put(key, numbered(n), QoS.RELIABLE)
        assert time.monotonic() - t0 < 5.0  # no blocking on the dead peer
        assert wait_for(lambda: len(got) == total, 10.0), f"the live subscriber got {len(got)} of {total}"
        assert got == list(range(total))  # every message, in order
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        publisher.close()
        live.close()


def test_zenoh_errors_are_said_without_rust_source_paths_and_a_missing_config_file_is_named(tmp_path):
    import zenoh

    from shared.zenoh_config import zenoh_error_text

    with pytest.raises(zenoh.ZError) as bad_endpoint:
        zenoh.open(build_config(env={"PTP_ZENOH_CONNECT": "garbage"}))
    assert ".rs:" in str(bad_endpoint.value), "what the text is cleaned of"
    assert zenoh_error_text(bad_endpoint.value) == (
        "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: garbage"
    )
    missing = tmp_path / "missing.json5"
    with pytest.raises(FileNotFoundError, match=f"ZENOH_CONFIG {missing}: no such file"):
        build_config(env={"ZENOH_CONFIG": str(missing)})


@pytest.mark.parametrize(
    "env, says",
    [
        ({"PTP_ZENOH_MODE": "client", "PTP_ZENOH_CONNECT": "tcp/127.0.0.1:{port}"}, "Unable to connect to any of"),
        ({"ZENOH_CONFIG": "/nonexistent/zenoh.json5"}, "ZENOH_CONFIG /nonexistent/zenoh.json5: no such file"),
    ],
    ids=["no-router", "no-config-file"],
)
def test_the_healthcheck_without_a_zenoh_session_is_unhealthy_in_one_line(env, says):
    env = {**os.environ, **{k: v.format(port=free_port()) for k, v in env.items()}}
    done = subprocess.run(
        [sys.executable, "-m", "shared.healthcheck", "decoder"], env=env, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    assert done.stdout.startswith(f"decoder (robot0): unhealthy: no Zenoh session: {says}"), done.stdout
    assert ".rs:" not in done.stdout


def test_healthcheck_reads_the_robot_and_status_period_as_the_service_does(monkeypatch):
    from shared.healthcheck import shared_settings_of

    monkeypatch.setenv("ptp_decoder_robot", "robot3")  # names are not case-sensitive for the service either
    monkeypatch.setenv("PTP_DECODER_STATUS_PERIOD_S", "2")
    settings = shared_settings_of("decoder")
    assert (settings.robot, settings.status_period_s) == ("robot3", 2.0)
    monkeypatch.setenv("PTP_DECODER_STATUS_PERIOD_S", "-1")
    with pytest.raises(ValueError):
        shared_settings_of("decoder")


def test_the_healthcheck_waits_longer_than_the_slowest_status_period_a_service_accepts(monkeypatch):
    from shared.healthcheck import shared_settings_of, status_wait_s
    from shared.settings import MAX_STATUS_PERIOD_S

    monkeypatch.setenv("PTP_DECODER_STATUS_PERIOD_S", str(MAX_STATUS_PERIOD_S))
    slowest = shared_settings_of("decoder").status_period_s
    assert status_wait_s(slowest) >= slowest + 1.0, "a whole period, and a second for the subscription"
    monkeypatch.setenv("PTP_DECODER_STATUS_PERIOD_S", str(MAX_STATUS_PERIOD_S + 0.1))
    with pytest.raises(ValueError, match="less than or equal"):
        shared_settings_of("decoder")


def test_healthcheck_wants_a_live_session_and_a_status_that_is_not_error(two_peers):
    from shared.healthcheck import check

    a, b = two_peers
    assert check(a, "self_supervision", "r1") == (False, "not alive (no liveliness token)")
    token_key = keys.liveliness("r1", "self_supervision")
    token = b.declare_liveliness(token_key)  # a session, but no working core
    assert wait_for(lambda: token_key in a.alive(keys.liveliness_pattern(), 0.5), 5.0)
    healthy, why = check(a, "self_supervision", "r1")
    assert not healthy and "no status" in why
    token.close()
    runner = ServiceRunner(ProbeCore(), PROBE_SPEC, b, ServiceSettings(robot="r1", status_period_s=0.2))
    runner.start()
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,))
    th.start()
    try:
        assert wait_for(lambda: check(a, "self_supervision", "r1")[0], 10.0)
        status_key = keys.key(t.status_topic("self_supervision"), "r1")
        failing = sample(m.ServiceStatus).model_copy(update={"service": "self_supervision", "state": "error"})
        stop.set()  # the runner stops publishing its own status; one that says error comes instead
        th.join(2.0)
        publisher = threading.Thread(
            target=lambda: [(b.put(status_key, encode(failing), QoS.RELIABLE), time.sleep(0.2)) for _ in range(20)]
        )
        publisher.start()
        healthy, why = check(a, "self_supervision", "r1")
        publisher.join()
        assert not healthy and "error" in why
    finally:
        stop.set()
        th.join(2.0)
        runner.close()
