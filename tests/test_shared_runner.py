"""The service runner over the in-memory bus: decoding, rejection, QoS, queries, status."""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import pytest

from proto import keys
from proto import messages as m
from proto import topics as t
from proto.topics import QoS
from shared.bus import InMemoryBus, key_matches
from shared.codec import Frame, decode, encode
from shared.service_core import Envelope, InputDelivery
from shared.service_runner import Inbox, ServiceRunner, tick_period_s
from shared.settings import ServiceSettings
from tests.message_samples import restamped, sample
from tests.probe_core import PROBE_SPEC, ProbeCore


def _runner(core=None, spec=PROBE_SPEC, clock=time.monotonic, **settings):
    bus = InMemoryBus()
    core = core or ProbeCore()
    runner = ServiceRunner(core, spec, bus, ServiceSettings(robot="r1", **settings), clock=clock)
    runner.start()
    return bus, core, runner


def _foothold(seq, foot=0):
    msg = sample(m.FootholdLabel, seq)
    return msg.model_copy(
        update={"foot": foot, "header": msg.header.model_copy(update={"seq": seq, "stamp_ns": 1000 + seq})}
    )


def test_key_matching():
    assert key_matches("ptp/*/decoder/foothold/v1", "ptp/r1/decoder/foothold/v1")
    assert key_matches("ptp/**", "ptp/r1/decoder/foothold/v1")
    assert not key_matches("ptp/*/decoder/foothold/v1", "ptp/r1/decoder/foothold/v2")
    assert not key_matches("ptp/*/decoder", "ptp/r1/decoder/foothold/v1")


def test_messages_flow_through_the_core_and_out():
    bus, core, runner = _runner()
    key = keys.key(t.FOOTHOLD, "r1")
    for i in range(3):
        bus.put(key, encode(_foothold(i)), QoS.RELIABLE)
    assert runner.process_pending() == 3
    assert [f.header.seq for f in core.footholds] == [0, 1, 2]
    out = [(k, p) for k, p in bus.published if k == keys.key(t.GRAPH_STATS, "r1")]
    assert decode(out[-1][1], m.GraphStats).foothold_count == 3
    assert runner.stats.published == 3


def test_bad_payloads_are_rejected_counted_and_the_service_carries_on():
    bus, core, runner = _runner()
    key = keys.key(t.FOOTHOLD, "r1")
    bus.put(key, Frame(b"", b"garbage"), QoS.RELIABLE)
    bus.put(key, encode(sample(m.GraphStats)), QoS.RELIABLE)  # right bytes, wrong type for the key
    bus.put("ptp/r1/decoder/foothold/v9", encode(_foothold(1)), QoS.RELIABLE)  # not subscribed: other schema
    bus.put(key, encode(_foothold(5)), QoS.RELIABLE)
    runner.process_pending()
    assert runner.stats.rejected == 2
    assert "foothold" in runner.stats.last_error
    assert [f.header.seq for f in core.footholds] == [5]
    status = runner.status()
    assert status.rejected == 2 and status.state == "running"


def test_rejections_log_once_a_period_per_topic_whatever_the_robot(caplog):
    bus, core, runner = _runner(spec=dataclasses.replace(PROBE_SPEC, multi_robot=True))
    with caplog.at_level("WARNING"):
        for i in range(20):  # a stream of robot names, each with a bad payload
            bus.put(keys.key(t.FOOTHOLD, f"r{i}"), Frame(b"", b"garbage"), QoS.RELIABLE)
        runner.process_pending()
    assert runner.stats.rejected == 20
    assert len([r for r in caplog.records if "rejected payload" in r.getMessage()]) == 1


def test_a_status_detail_not_yet_known_is_text_so_status_stays_plain_json():
    class NoLossYet(ProbeCore):
        def status_detail(self):
            return {"loss_total": float("nan"), "steps": 0}

    _bus, _core, runner = _runner(NoLossYet())
    detail = runner.status().detail
    assert detail["loss_total"] == "nan" and detail["steps"] == 0
    assert "NaN" not in runner.status().model_dump_json()


class _BadStatusDetail(ProbeCore):
    def __init__(self, detail):
        super().__init__()
        self.detail = detail

    def status_detail(self):
        if isinstance(self.detail, Exception):
            raise self.detail
        return self.detail


@pytest.mark.parametrize(
    "detail, error",
    [
        (RuntimeError("detail told to fail"), "RuntimeError: detail told to fail"),
        ({"history": [1.0, 2.0]}, "detail.history"),
        ({"loss": None}, "detail.loss"),
    ],
    ids=["raises", "a-list", "none"],
)
def test_a_status_detail_that_raises_or_is_refused_is_an_error_status_and_the_service_runs_on(detail, error, caplog):
    now = [100.0]
    bus, core, runner = _runner(_BadStatusDetail(detail), clock=lambda: now[0])
    runner.run_ticks(4)
    now[0] += 2.0
    with caplog.at_level("ERROR"):
        status = runner.publish_status()
    assert status.state == "error" and error in status.last_error and "core raised" in caplog.text
    assert status.detail["errors"] == runner.stats.errors == 1
    assert status.rate_hz == pytest.approx(4 / 2.0), "the window is in the error status, not lost"
    assert decode(bus.published[-1][1], m.ServiceStatus) == status
    # The loop carries on: it ticks, and publishes a status in error each period.
    bus, core, runner = _runner(_BadStatusDetail(detail), status_period_s=0.05)
    running, _ = _run_for(runner, 0.4)
    status_key = keys.key(PROBE_SPEC.status_topic, "r1")
    states = [decode(p, m.ServiceStatus).state for k, p in bus.published if k == status_key]
    assert running and core.ticks > 0 and len(states) >= 3 and set(states) == {"error"}
    # Closing, it says so even then.
    runner.close()
    assert decode(bus.published[-1][1], m.ServiceStatus).state == "stopping"


def test_a_failing_status_does_not_silence_a_failing_step_of_the_same_exception(caplog):
    # Rate-limited apart: a status detail that raises RuntimeError each period must not hide
    # that the core's steps raise it too.
    bus, core, runner = _runner(_BadStatusDetail(RuntimeError("detail told to fail")), clock=lambda: 100.0)
    core.fail_on_foot = 2
    with caplog.at_level("ERROR"):
        runner.publish_status()
        bus.put(keys.key(t.FOOTHOLD, "r1"), encode(_foothold(0, foot=2)), QoS.RELIABLE)
        runner.process_pending()
    assert "status without its detail" in caplog.text and "input dropped" in caplog.text


def test_a_core_exception_is_contained():
    bus, core, runner = _runner(ProbeCore(fail_on_foot=2))
    key = keys.key(t.FOOTHOLD, "r1")
    bus.put(key, encode(_foothold(0, foot=2)), QoS.RELIABLE)
    bus.put(key, encode(_foothold(1, foot=1)), QoS.RELIABLE)
    runner.process_pending()
    assert runner.stats.errors == 1 and "probe told to fail" in runner.stats.last_error
    assert len(core.footholds) == 1


def test_a_core_failing_on_most_input_says_error_and_logs_each_failure_once_a_period(caplog):
    now = [0.0]
    bus, core, runner = _runner(ProbeCore(fail_on_foot=2), clock=lambda: now[0])
    key = keys.key(t.FOOTHOLD, "r1")
    with caplog.at_level("ERROR"):
        for seq in range(10):
            bus.put(key, encode(_foothold(seq, foot=2 if seq % 5 else 1)), QoS.RELIABLE)
        runner.process_pending()
        assert runner.stats.errors == 8 and len(core.footholds) == 2
        assert caplog.text.count("core raised") == 1 and "probe told to fail" in caplog.text  # with its traceback
        now[0] += 5.0  # the next period: one more line, saying how many were held back
        bus.put(key, encode(_foothold(10, foot=2)), QoS.RELIABLE)
        runner.process_pending()
    assert caplog.text.count("core raised") == 2 and "7 more suppressed" in caplog.text
    assert runner.status().state == "error"
    bus.put(key, encode(_foothold(20, foot=1)), QoS.RELIABLE)
    runner.process_pending()
    now[0] += 1.0
    assert runner.status().state == "running", "a window without failures is healthy again"


def test_latest_only_topics_never_process_a_stale_frame():
    bus, core, runner = _runner()
    key = keys.key(t.CAMERA, "r1")
    for seq in range(5):
        frame = sample(m.CameraFrame, seq)
        bus.put(
            key, encode(frame.model_copy(update={"header": frame.header.model_copy(update={"seq": seq})})), QoS.LATEST
        )
    runner.process_pending()
    assert core.frames == [4]
    assert runner.inbox.superseded == 4


def test_reliable_inbox_is_bounded_and_pushes_back():
    inbox = Inbox(capacity=2)
    assert inbox.push("a", b"1", QoS.RELIABLE) and inbox.push("a", b"2", QoS.RELIABLE)
    done = threading.Event()
    threading.Thread(target=lambda: (inbox.push("a", b"3", QoS.RELIABLE), done.set()), daemon=True).start()
    assert not done.wait(0.2)  # blocked: full
    assert inbox.pop(0) == ("a", b"1")
    assert done.wait(1.0)  # room again: nothing was lost
    assert [inbox.pop(0)[1] for _ in range(2)] == [b"2", b"3"]
    inbox.close()
    assert inbox.push("a", b"4", QoS.RELIABLE) is False  # closing never blocks


def test_queries_are_answered_and_replies_fed_back():
    bus, core, runner = _runner()
    bus.put(keys.key(t.FOOTHOLD, "r1"), encode(_foothold(0)), QoS.RELIABLE)
    runner.process_pending()
    request = sample(m.TrainingBatchRequest)
    replies = bus.query(keys.key(t.TRAINING_BATCH, "r1"), encode(request), 1.0)
    assert len(replies) == 1
    batch = decode(replies[0][1], m.TrainingBatch)
    assert batch.node_count == 1 and float(batch.features.to_numpy()[0, 0]) == request.seed
    assert bus.query(keys.key(t.TRAINING_BATCH, "r1"), Frame(b"", b"junk"), 1.0) == []
    assert runner.stats.rejected == 1


def test_cores_may_only_emit_what_the_table_declares():
    bus, core, runner = _runner()
    with pytest.raises(RuntimeError, match="does not list"):
        runner._emit([Envelope(t.WEIGHTS, "r1", sample(m.ModelWeights))])


def test_a_query_must_be_listed_in_the_table_too():
    bus, core, runner = _runner()  # PROBE_SPEC serves batches but queries nothing
    query = Envelope(t.TRAINING_BATCH, "r1", sample(m.TrainingBatchRequest))
    assert query.is_query
    with pytest.raises(RuntimeError, match="queried batch, which the service table does not list"):
        runner._emit([query])
    asking_bus, _, asker = _runner(spec=dataclasses.replace(PROBE_SPEC, serves=(), queries=(t.TRAINING_BATCH,)))
    sent = []
    query_bus = asking_bus.query
    asking_bus.query = lambda key, frame, timeout: (sent.append(key), query_bus(key, frame, timeout))[1]
    asker._emit([query])  # listed: sent (no queryable on this bus answers it)
    assert sent == [keys.key(t.TRAINING_BATCH, "r1")]


def test_a_single_robot_service_hears_its_own_robot_only():
    bus, core, runner = _runner()
    bus.put(keys.key(t.FOOTHOLD, "r2"), encode(_foothold(0)), QoS.RELIABLE)
    bus.put(keys.key(t.CAMERA, "r2"), encode(sample(m.CameraFrame)), QoS.LATEST)
    assert bus.query(keys.key(t.TRAINING_BATCH, "r2"), encode(sample(m.TrainingBatchRequest)), 0.1) == []
    assert runner.process_pending() == 0 and runner.stats.received == 0
    assert core.footholds == [] and core.frames == []
    bus.put(keys.key(t.FOOTHOLD, "r1"), encode(_foothold(1)), QoS.RELIABLE)
    assert runner.process_pending() == 1 and [f.header.seq for f in core.footholds] == [1]


def test_a_multi_robot_service_hears_every_robot():
    bus, core, runner = _runner(spec=dataclasses.replace(PROBE_SPEC, multi_robot=True))
    for seq, robot in enumerate(("r1", "r2")):
        bus.put(keys.key(t.FOOTHOLD, robot), encode(_foothold(seq)), QoS.RELIABLE)
    assert runner.process_pending() == 2 and [f.header.seq for f in core.footholds] == [0, 1]
    assert len(bus.query(keys.key(t.TRAINING_BATCH, "r2"), encode(sample(m.TrainingBatchRequest)), 1.0)) == 1


def test_status_goes_out_with_the_status_topics_qos():
    bus, core, runner = _runner()
    sent = []
    put = bus.put
    bus.put = lambda key, frame, qos: (sent.append((key, qos)), put(key, frame, qos))
    runner.publish_status()
    assert sent == [(keys.key(PROBE_SPEC.status_topic, "r1"), PROBE_SPEC.status_topic.qos)]


def test_status_reports_rate_and_liveliness():
    now = [100.0]
    bus, core, runner = _runner(clock=lambda: now[0])
    assert bus.alive(keys.liveliness_pattern()) == [keys.liveliness("r1", "self_supervision")]
    runner.run_ticks(4)
    now[0] += 2.0
    status = runner.publish_status()
    assert status.service == "self_supervision" and status.rate_hz == pytest.approx(4 / 2.0)
    assert status.output_hz == status.rate_hz, "no rated output: its steps"
    assert decode(bus.published[-1][1], m.ServiceStatus) == status
    runner.close()
    assert bus.alive(keys.liveliness_pattern()) == []


def test_status_output_rate_counts_the_rated_topic_only():
    now = [100.0]
    bus, core, runner = _runner(spec=dataclasses.replace(PROBE_SPEC, rate_topic=t.GRAPH_STATS), clock=lambda: now[0])
    for seq in range(3):  # three footholds: three graph statistics out
        bus.put(keys.key(t.FOOTHOLD, "r1"), encode(_foothold(seq)), QoS.RELIABLE)
    bus.put(keys.key(t.CAMERA, "r1"), encode(sample(m.CameraFrame)), QoS.LATEST)  # a step with no output
    runner.process_pending()
    now[0] += 2.0
    status = runner.status()
    assert status.rate_hz == pytest.approx(4 / 2.0) and status.output_hz == pytest.approx(3 / 2.0)
    runner.close()


def _run_for(runner, seconds: float) -> tuple[bool, float]:
    """Run the runner's loop in a thread for `seconds`: whether it was still running then, and
    how long it took to stop once told (inf if it did not within 2 s)."""
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,))
    th.start()
    time.sleep(seconds)
    running = th.is_alive()
    t0 = time.monotonic()
    stop.set()
    th.join(2.0)
    return running, float("inf") if th.is_alive() else time.monotonic() - t0


def test_run_loop_ticks_at_rate_and_stops_promptly():
    bus, core, runner = _runner()
    _, stopping_s = _run_for(runner, 0.55)
    assert stopping_s < 0.5
    assert 3 <= core.ticks <= 8  # 10 Hz for ~0.55 s


def test_run_loop_ticks_at_exactly_its_rate_on_its_clock():
    # Time passes while the loop waits for input and while a tick runs (30 ms of the 100 ms period):
    # ticks fall on the schedule, not a period after the last one ended (which gives about 77).
    now = [0.0]

    class TakesTime(ProbeCore):
        def tick(self):
            now[0] += 0.03
            return super().tick()

    bus, core, runner = _runner(TakesTime(), clock=lambda: now[0])
    stop = threading.Event()

    def pop(timeout):
        now[0] += timeout
        if now[0] >= 10.0:  # 10 s of the clock at the probe's 10 Hz
            stop.set()
        return None

    runner.inbox.pop = pop
    runner.run(stop)
    assert core.ticks in (100, 101)  # at 0, 0.1, ..., 9.9 s (and 10.0 if the last wait ends on it)


class _SlowTickProbe(ProbeCore):
    def __init__(self, tick_s: float):
        super().__init__()
        self.tick_s = tick_s

    def tick(self):
        time.sleep(self.tick_s)
        return super().tick()


@pytest.mark.parametrize(
    "tick_hz, tick_s, max_ticks",
    [(0.0, 0.0, None), (100.0, 0.03, 10)],
    ids=["as-fast-as-possible", "tick-slower-than-its-period"],
)
def test_a_ticking_core_that_is_always_due_still_gets_its_messages(tick_hz, tick_s, max_ticks):
    bus, core, runner = _runner(_SlowTickProbe(tick_s), tick_hz=tick_hz)
    assert tick_period_s(runner.spec, runner.settings) == (0.0 if tick_hz == 0 else 1.0 / tick_hz)
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,))
    key = keys.key(t.FOOTHOLD, "r1")
    sent = 40
    for seq in range(sent):  # all queued before the loop starts: the count of ticks does not race the puts
        bus.put(key, encode(_foothold(seq)), QoS.RELIABLE)
    th.start()
    try:
        end = time.monotonic() + 5.0
        while len(core.footholds) < sent and time.monotonic() < end:
            time.sleep(0.001)
        ticks_when_served = core.ticks
        assert [f.header.seq for f in core.footholds] == list(range(sent))
        assert len(runner.inbox) == 0 and core.ticks >= 1
        if max_ticks is not None:  # what had arrived was served together, not one message per tick
            assert ticks_when_served <= max_ticks
    finally:
        stop.set()
        th.join(2.0)
    assert not th.is_alive()


def test_status_stamp_is_the_newest_data_time_and_follows_a_source_that_starts_over():
    bus, core, runner = _runner()
    key = keys.key(t.FOOTHOLD, "r1")

    for seq, stamp in enumerate((10_000_000_000, 9_500_000_000)):  # a late message does not move it back
        bus.put(key, encode(restamped(_foothold(seq), stamp)), QoS.RELIABLE)
    runner.process_pending()
    assert runner.status().header.stamp_ns == 10_000_000_000
    bus.put(key, encode(restamped(_foothold(5), 1_000)), QoS.RELIABLE)  # 10 s behind: the source started over
    runner.process_pending()
    assert runner.status().header.stamp_ns == 1_000


def test_an_operators_command_stamped_0_leaves_the_status_stamp_at_the_data_time():
    bus, core, runner = _runner(spec=dataclasses.replace(PROBE_SPEC, reads=(*PROBE_SPEC.reads, t.COMMAND)))
    bus.put(keys.key(t.FOOTHOLD, "r1"), encode(restamped(_foothold(0), 10_000_000_000)), QoS.RELIABLE)
    command = m.VelocityCommand(header=m.Header(stamp_ns=0, seq=0, source="operator"), vx=0.5, vy=0, yaw_rate=0)
    later = command.model_copy(update={"header": restamped(command, 30_000_000_000).header})
    for sent in (later, command):  # a tool that stamps commands with data time, then `ptp command`
        bus.put(keys.key(t.COMMAND, "r1"), encode(sent), QoS.RELIABLE)
    runner.process_pending()
    status = runner.status()
    assert core.commands == 2 and status.header.stamp_ns == 10_000_000_000
    assert status.detail["sources_restarted"] == 0, "nor is it a source starting over"
    # Nor does a query: it carries its asker's clock (a trainer's is 0 at its start).
    request = m.TrainingBatchRequest(header=m.Header(stamp_ns=0, seq=0, source="t"), max_pixels=1, max_nodes=1, seed=0)
    assert bus.query(keys.key(t.TRAINING_BATCH, "r1"), encode(request), 1.0)
    assert runner.status().header.stamp_ns == 10_000_000_000


def test_the_core_is_told_once_when_an_inputs_source_starts_over_and_each_key_is_its_own():
    bus, core, runner = _runner(spec=dataclasses.replace(PROBE_SPEC, multi_robot=True))
    sent = (
        ("r1", t.FOOTHOLD, 60_000_000_000),
        ("r1", t.FOOTHOLD, 59_000_000_000),  # 1 s late: not a restart
        ("r2", t.FOOTHOLD, 5_000_000_000),  # another robot's clock, behind r1's: not a restart
        ("r1", t.CAMERA, 1_000_000_000),  # another topic's clock: not a restart
        ("r1", t.FOOTHOLD, 2_000_000_000),  # 58 s behind r1's footholds: their source started over
        ("r1", t.FOOTHOLD, 2_020_000_000),
    )
    for seq, (robot, topic, stamp) in enumerate(sent):
        msg = _foothold(seq) if topic == t.FOOTHOLD else sample(m.CameraFrame, seq)
        bus.put(keys.key(topic, robot), encode(restamped(msg, stamp, seq)), topic.qos)
        runner.process_pending()
    # Told before the message is stepped (3 footholds stepped by then), so the core works on it
    # as the new stream's first.
    assert core.restarts == [("foothold", "r1", 2_000_000_000, 3)]
    assert [f.header.stamp_ns for f in core.footholds][-2:] == [2_000_000_000, 2_020_000_000]


def test_a_restart_hook_that_raises_is_called_again_on_the_next_input():
    class FailsOnce(ProbeCore):
        def source_restarted(self, envelope):
            super().source_restarted(envelope)
            if len(self.restarts) == 1:
                raise RuntimeError("hook failed")

    bus, core, runner = _runner(FailsOnce())
    for seq, stamp in enumerate((60_000_000_000, 1_000_000_000, 1_020_000_000, 1_040_000_000)):
        bus.put(keys.key(t.FOOTHOLD, "r1"), encode(restamped(_foothold(seq), stamp, seq)), QoS.RELIABLE)
    runner.process_pending()
    assert [r[2] for r in core.restarts] == [1_000_000_000, 1_020_000_000]  # told again, then no more
    assert runner.stats.errors == 1 and [f.header.stamp_ns for f in core.footholds][1:] == [
        1_020_000_000,
        1_040_000_000,
    ]


def test_status_stamp_of_several_robots_is_the_newest_and_each_clock_is_its_own():
    bus, core, runner = _runner(spec=dataclasses.replace(PROBE_SPEC, multi_robot=True))

    # r2's clock runs 50 s behind r1's: neither pulls the other's data time back.
    for seq, (robot, stamp) in enumerate((("r1", 60_000_000_000), ("r2", 10_000_000_000), ("r2", 10_100_000_000))):
        bus.put(keys.key(t.FOOTHOLD, robot), encode(restamped(_foothold(seq), stamp)), QoS.RELIABLE)
        runner.process_pending()
        assert runner.status().header.stamp_ns == 60_000_000_000


def _put_status(bus, service: str, **fields) -> m.ServiceStatus:
    """A running status of `service` for robot0, put on its key; `fields` override the counts."""
    status = m.ServiceStatus(
        **{
            "header": m.Header(stamp_ns=0, seq=0, source=service),
            "service": service,
            "state": "running",
            "received": 1,
            "published": 1,
            "rejected": 0,
            "rate_hz": 1.0,
            **fields,
        }
    )
    bus.put(keys.key(t.status_topic(service), "robot0"), encode(status), QoS.LATEST)
    return status


def test_status_table_rates_each_service_by_its_rated_output():
    from shared.status_monitor import StatusMonitor

    bus = InMemoryBus()
    monitor = StatusMonitor(bus)
    for service, steps, out in (("decoder", 100.0, 50.0), ("self_supervision", 33.0, 33.0)):
        status = _put_status(
            bus, service, rate_hz=steps, output_hz=out, latency_ms=1.0, detail={"a_long_detail_field": "kept whole"}
        )
    # Another robot's decoder, in error: its own row, not robot0's.
    failing = status.model_copy(update={"service": "decoder", "state": "error"})
    bus.put(keys.key(t.status_topic("decoder"), "robot1"), encode(failing), QoS.LATEST)
    rows = {tuple(line.split()[:2]): line.split() for line in monitor.table().splitlines()[1:]}
    assert rows[("robot0", "decoder")][3:7] == ["running", "50.0", "50.0", "100.0"]  # out Hz, target, steps/s
    assert rows[("robot0", "self_supervision")][4:7] == ["-", "5.0", "33.0"], "it follows its inputs: no rated output"
    assert rows[("robot1", "decoder")][3] == "error" and rows[("robot1", "trainer")][3] == "-"
    # The decoder serves every robot under its own name: no row of it under a robot it is not heard as.
    bus.put(
        keys.key(t.status_topic("trainer"), "robot2"),
        encode(status.model_copy(update={"service": "trainer"})),
        QoS.LATEST,
    )
    rows = {tuple(line.split()[:2]) for line in monitor.table().splitlines()[1:]}
    assert ("robot2", "trainer") in rows and ("robot2", "decoder") not in rows and ("robot2", "inference") in rows
    assert "a_long_detail_field=kept whole" in monitor.table()
    monitor.close()


def test_status_table_says_which_services_are_alive_and_skips_a_status_it_cannot_read():
    from shared.status_monitor import StatusMonitor

    bus = InMemoryBus()
    monitor = StatusMonitor(bus)
    token = bus.declare_liveliness(keys.liveliness("robot0", "trainer"))
    # A junk frame on a status key is dropped, not a crash of the table.
    bus.put(keys.key(t.status_topic("inference"), "robot0"), Frame(b"", b"junk"), QoS.LATEST)

    def alive_column():
        return {tuple(line.split()[:2]): line.split()[2] for line in monitor.table().splitlines()[1:]}

    rows = alive_column()
    assert rows[("robot0", "trainer")] == "yes" and rows[("robot0", "inference")] == "no"
    assert monitor.latest == {}
    token.close()  # its session ended: no longer alive
    assert alive_column()[("robot0", "trainer")] == "no"
    monitor.close()


def test_status_table_shows_a_service_stale_once_its_statuses_stop_coming(monkeypatch):
    from shared.status_monitor import StatusMonitor

    monkeypatch.delenv("PTP_INFERENCE_STATUS_PERIOD_S", raising=False)  # every 1 s: stale after 2.5 s
    monkeypatch.setenv("PTP_TRAINER_STATUS_PERIOD_S", "4")  # stale after 2.5 of its periods, at most 8 s
    now = [100.0]
    bus = InMemoryBus()
    monitor = StatusMonitor(bus, clock=lambda: now[0])
    token = bus.declare_liveliness(keys.liveliness("robot0", "inference"))

    def report(service):
        _put_status(bus, service, received=10, published=9, rejected=1, rate_hz=5.0, output_hz=5.0, latency_ms=40.0)

    def row(service):
        return next(line.split() for line in monitor.table().splitlines() if line.split()[:2] == ["robot0", service])

    report("inference")
    report("trainer")
    assert row("inference")[2:7] == ["yes", "running", "5.0", "5.0", "5.0"]
    now[0] += 3.0  # alive but silent for 3 of its periods: stuck, as the health check calls it
    # The rates are blank (the target is the table's); the counts are the last heard.
    assert row("inference")[2:8] == ["yes", "stale", "5.0", "10", "9", "1"]
    assert "no status for 3 s (was running)" in " ".join(row("inference"))
    assert row("trainer")[3] == "running", "under 1 of its 4 s periods late"
    report("inference")  # it speaks again
    assert row("inference")[3] == "running"
    now[0] += 5.5  # the trainer silent for 8.5 s: stale, as the health check (8 s at most) calls it
    assert row("trainer")[3] == "stale"
    report("trainer")
    token.close()  # and dies
    now[0] += 11.0
    assert row("inference")[2:4] == ["no", "stale"] and row("trainer")[3] == "stale"
    monitor.close()


# The probe stands in for self-supervision, whose downstream is the trainer and inference.
WAITING_SPEC = dataclasses.replace(PROBE_SPEC, waits_for_downstream=True)


def test_the_first_tick_waits_for_the_services_downstream():
    bus, core, runner = _runner(spec=WAITING_SPEC, wait_for_s=30.0)
    bus.declare_liveliness(keys.liveliness("r1", "inference"))
    bus.declare_liveliness(keys.liveliness("other_robot", "trainer"))  # per robot: another's does not count
    bus.put(keys.key(t.FOOTHOLD, "r1"), encode(_foothold(0)), QoS.RELIABLE)
    stop = threading.Event()
    th = threading.Thread(target=runner.run, args=(stop,))
    th.start()
    try:
        time.sleep(0.5)
        assert core.ticks == 0, "ticked before the trainer was alive"
        status_key = keys.key(WAITING_SPEC.status_topic, "r1")
        states = [decode(p, m.ServiceStatus).state for k, p in bus.published if k == status_key]
        assert states and set(states) == {"waiting"}
        assert len(core.footholds) == 1, "inputs are served while waiting"
        bus.declare_liveliness(keys.liveliness("r1", "trainer"))
        deadline = time.monotonic() + 5.0
        while core.ticks == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert core.ticks > 0
    finally:
        stop.set()
        th.join(5)
    assert runner.status().state == "running"


def test_a_service_waited_for_in_vain_is_started_without_after_wait_for_s():
    bus, core, runner = _runner(spec=WAITING_SPEC, wait_for_s=0.3)
    # The decoder serves every robot under its own robot name: any robot's decoder counts; the
    # trainer is per robot: another robot's does not.
    bus.declare_liveliness(keys.liveliness("robot0", "decoder"))
    bus.declare_liveliness(keys.liveliness("other_robot", "trainer"))
    bus.declare_liveliness(keys.liveliness("other_robot", "recorder"))  # not in the table: ignored, no error
    assert runner.missing_services(("decoder", "trainer")) == ["trainer"]
    stop = threading.Event()
    t0 = time.monotonic()
    th = threading.Thread(target=runner.run, args=(stop,))
    th.start()
    try:
        while core.ticks == 0 and time.monotonic() - t0 < 5.0:
            time.sleep(0.02)
        assert 0.3 <= time.monotonic() - t0 < 3.0, "ticks start once wait_for_s has passed"
    finally:
        stop.set()
        th.join(5)
    # 0 waits not at all: the service run alone for debugging starts at once.
    _, _, alone = _runner(spec=WAITING_SPEC, wait_for_s=0.0)
    assert alone.awaited_services() == ()
    # A service the table does not mark waits for nothing.
    _, _, plain = _runner(wait_for_s=30.0)
    assert plain.awaited_services() == ()


def test_rate_limited_log_says_one_line_per_reason_per_period_and_a_forgotten_sources_at_once(caplog):
    from shared.rate_limited_log import RateLimitedLog

    now = [0.0]
    limited = RateLimitedLog(logging.getLogger("probe"), period_s=5.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING):
        for robot in ("r1", "r1", "r2", "r1"):
            limited.warning(("gap", robot), f"gap:{robot}")
        limited.forget_source("r2")
        limited.warning(("gap", "r2"), "gap:r2 again")
        now[0] = 5.0
        limited.warning(("gap", "r1"), "gap:r1 later")
    assert caplog.messages == ["gap:r1", "gap:r2", "gap:r2 again", "gap:r1 later (2 more suppressed)"]


def test_rate_limited_log_keeps_at_most_its_bound_of_reasons_dropping_the_longest_unsaid(caplog):
    from shared.rate_limited_log import RateLimitedLog

    limited = RateLimitedLog(logging.getLogger("probe"), period_s=5.0, clock=lambda: 0.0, max_reasons=2)
    with caplog.at_level(logging.WARNING):
        for robot in ("r1", "r2", "r3", "r3", "r2", "r1"):  # r1 dropped for r3, then said again at once
            limited.warning(("gap", robot), f"gap:{robot}")
    assert caplog.messages == ["gap:r1", "gap:r2", "gap:r3", "gap:r1"]
    assert len(limited._last) == 2


def test_a_source_starting_over_on_every_message_is_logged_once_a_period_per_key(caplog):
    """A replay beside the live stream restarts a key on each replayed message: each is counted
    and told to the core, but a line per key every few seconds, at info (it is what a relaunch does)."""
    core = ProbeCore()
    deliver = InputDelivery(core)

    def stamped(stamp_ns, robot="r1"):
        msg = sample(m.FootholdLabel, 0)
        return Envelope(
            t.FOOTHOLD, robot, msg.model_copy(update={"header": msg.header.model_copy(update={"stamp_ns": stamp_ns})})
        )

    caplog.set_level(logging.INFO, logger="shared.service_core")
    for i in range(50):  # live at 100 s on, the replay at 0 s on, in turn
        deliver(stamped(100_000_000_000 + i))
        deliver(stamped(i))
    deliver(stamped(100_000_000_000, robot="r2"))
    deliver(stamped(0, robot="r2"))
    assert deliver.restarts == 50 + 1 and len(core.restarts) == deliver.restarts  # each replayed message
    lines = [r for r in caplog.records if "its source started over" in r.getMessage()]
    assert [r.levelno for r in lines] == [logging.INFO, logging.INFO]
    assert [r.getMessage().split(" at ")[0] for r in lines] == [
        "self_supervision: foothold of r1",
        "self_supervision: foothold of r2",
    ]
