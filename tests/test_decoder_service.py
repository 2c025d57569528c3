"""The decoder service core: streaming equals batch, foothold labels, broken input streams."""

import dataclasses
import logging

import numpy as np
import pytest
import torch

from proto import keys, topics
from proto.arrays import NDArray
from proto.messages import HeightSamples
from services.decoder import service
from services.decoder.dataset import WindowSet, load_episode
from services.decoder.episode_replay import episode_messages
from services.decoder.physical_decoder import Checkpoint, DecoderConfig, PhysicalDecoder
from services.decoder.synthetic_dataset import write_dataset
from services.decoder.twin_estimator import TwinEstimator
from shared.bus import InMemoryBus
from shared.codec import decode, encode
from shared.service_runner import ServiceRunner
from shared.service_table import spec
from tests.message_samples import restamped

torch.set_num_threads(1)
STEPS = 100  # the synthetic episode's first segment is longer: the live stream has no restart in it


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("decoder_service")
    write_dataset(root / "data", steps=3 * STEPS, seeds={"train": [7]})
    episode_path = next((root / "data" / "train").glob("*.h5"))
    ws = WindowSet([load_episode(episode_path)], 50, "friction")
    p, g, _, _ = ws.batch(ws.ends())
    paths = {}
    for name, seed in (("friction", 1), ("stiffness", 2)):
        torch.manual_seed(seed)
        net = PhysicalDecoder(DecoderConfig(proprio_dim=p.shape[-1], extero_dim=g.shape[-1]))
        labels = torch.from_numpy(ws.episodes[0].friction if name == "friction" else ws.episodes[0].stiffness)
        net.update_statistics(torch.from_numpy(p), torch.from_numpy(g), labels)
        paths[name] = root / f"{name}.pt"
        Checkpoint(name, "twin", net.cfg, net.state_dict()).save(paths[name])
    return {"episode": episode_path, "windows": ws, "paths": paths}


def make_runner(setup, **overrides):
    settings = service.Settings(
        friction_checkpoint=setup["paths"]["friction"], stiffness_checkpoint=setup["paths"]["stiffness"], **overrides
    )
    bus = InMemoryBus()
    runner = ServiceRunner(service.build_core(settings), spec("decoder"), bus, settings)
    runner.start()
    return bus, runner


def feed(bus, runner, pairs, robot="robot0"):
    for proprio, heights in pairs:
        bus.put(keys.key(topics.PROPRIOCEPTION, robot), encode(proprio), topics.PROPRIOCEPTION.qos)
        bus.put(keys.key(topics.HEIGHT_SAMPLES, robot), encode(heights), topics.HEIGHT_SAMPLES.qos)
    runner.process_pending()


def outputs(bus, topic, robot="robot0"):
    prefix = keys.key(topic, robot)
    return [decode(p, topic.message, k) for k, p in bus.published if k == prefix]


def test_streaming_output_equals_the_batch_model(setup):
    bus, runner = make_runner(setup)
    feed(bus, runner, episode_messages(setup["episode"], 0, STEPS))
    estimates = outputs(bus, topics.DECODER_ESTIMATE)
    assert [e.header.stamp_ns for e in estimates] == [t * 20_000_000 for t in range(STEPS)]
    assert [e.valid for e in estimates] == [t >= 49 for t in range(STEPS)]
    batch = TwinEstimator.load(setup["paths"]["friction"], setup["paths"]["stiffness"]).estimate(
        *setup["windows"].batch(np.arange(STEPS))[:3]
    )
    np.testing.assert_allclose([e.friction for e in estimates], batch.friction, atol=1e-5)
    np.testing.assert_allclose([e.stiffness for e in estimates], batch.stiffness, atol=1e-4)
    np.testing.assert_allclose([e.gate_friction for e in estimates], batch.gate_friction, atol=1e-5)
    assert runner.stats.errors == 0 and runner.stats.rejected == 0


def test_a_foot_in_stable_contact_is_labelled_when_it_becomes_stable_and_every_period_after():
    from services.decoder.stable_contact import StableContactFilter

    filt = StableContactFilter(window=5, min_in=3, period_steps=3)
    # Foot 0 touches down at step 0 and stays 12 steps, lifts for 3, lands again; foot 1 flickers.
    contact = np.zeros((20, 4), dtype=bool)
    contact[:12, 0] = contact[15:, 0] = True
    contact[::2, 1] = True
    due = np.array([filt.update(contact[max(0, t - 4) : t + 1]) for t in range(20)])
    # Stable from the 3rd touching step (3 of the last 5): steps 2, 5, 8, 11; again 17 after landing.
    assert np.flatnonzero(due[:, 0]).tolist() == [2, 5, 8, 11, 17]
    # One step in two: 3 of 5 at every touching step from the 5th, so stable there, each a new stance.
    assert np.flatnonzero(due[:, 1]).tolist() == [4, 6, 8, 10, 12, 14, 16, 18]
    assert not due[:, 2:].any()
    filt.reset()  # stability counts from 1 again: due at once, then a period later
    assert [filt.update(contact[7:12])[0] for _ in range(4)] == [True, False, False, True]


def test_foothold_labels_only_for_stable_contacts(setup):
    bus, runner = make_runner(setup, label_period_steps=3)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    # Foot 3 only flickers (one touching step in five): never stable, never labelled. Positions
    # are in the world frame the robot names.
    pairs = [
        (
            p.model_copy(
                update={
                    "foot_contact": [*p.foot_contact[:3], t % 5 == 0],
                    "header": p.header.model_copy(update={"frame_id": "outdoor-seed3"}),
                }
            ),
            h,
        )
        for t, (p, h) in enumerate(pairs)
    ]
    feed(bus, runner, pairs)
    labels = outputs(bus, topics.FOOTHOLD)
    estimates = {e.header.stamp_ns: e for e in outputs(bus, topics.DECODER_ESTIMATE)}
    contact = np.array([p.foot_contact for p, _ in pairs])
    assert labels and {lab.foot for lab in labels} == {0, 1, 2}
    assert {e.header.frame_id for e in estimates.values()} == {"outdoor-seed3"}  # as its footholds
    last_label: dict[int, int] = {}
    for lab in labels:
        t = lab.header.stamp_ns // 20_000_000
        assert t >= 49 and estimates[lab.header.stamp_ns].valid
        assert contact[t, lab.foot] and contact[max(0, t - 4) : t + 1, lab.foot].sum() >= 3
        assert lab.position_world == pytest.approx(pairs[t][0].foot_position_world[lab.foot])
        assert lab.friction == pytest.approx(estimates[lab.header.stamp_ns].friction[lab.foot])
        assert lab.stiffness == pytest.approx(estimates[lab.header.stamp_ns].stiffness[lab.foot])
        assert lab.radius == pytest.approx(0.02)
        assert lab.header.frame_id == "outdoor-seed3"
        assert t - last_label.get(lab.foot, -99) >= 3  # bounded rate
        last_label[lab.foot] = t


def test_gaps_late_and_malformed_input_repair_the_window_without_crashing(setup, caplog):
    bus, runner = make_runner(setup, min_valid_steps=10)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    with caplog.at_level(logging.WARNING):
        feed(bus, runner, pairs[:30])
        feed(bus, runner, pairs[40:45])  # a 10-step gap: reset
        feed(bus, runner, [pairs[35], pairs[44]])  # late and repeated: dropped
        p, h = pairs[45]
        bad = HeightSamples(
            header=h.header,
            heights=NDArray.from_numpy(np.zeros((4, 3), np.float32)),
            pattern_xy=NDArray.from_numpy(np.zeros((3, 2), np.float32)),
        )
        feed(bus, runner, [(p, bad)])  # wrong sample count: dropped
        feed(bus, runner, [(pairs[46][0], pairs[46][1])])
        for q, _ in pairs[47:60]:  # heights never arrive: pending stays bounded
            bus.put(keys.key(topics.PROPRIOCEPTION, "robot0"), encode(q), topics.PROPRIOCEPTION.qos)
        runner.process_pending()
    estimates = outputs(bus, topics.DECODER_ESTIMATE)
    stamps = [e.header.stamp_ns // 20_000_000 for e in estimates]
    assert stamps == [*range(30), *range(40, 45), 46]
    valid = {s: e.valid for s, e in zip(stamps, estimates, strict=True)}
    assert valid[29] and not valid[40] and not valid[46]  # window restarted at step 40
    text = caplog.text
    assert "history window reset" in text and "not newer than the window" in text and "height samples" in text
    core = runner.core
    # the dropped step 45 leaves a gap before 46: a second reset
    assert core.counts["resets"] == 2 and core.counts["stale"] == 4 and core.counts["bad_input"] == 1
    assert len(core.robots["robot0"].proprio) <= core.params.max_pending
    assert runner.stats.errors == 0


def test_each_robots_gap_is_logged_though_another_robots_came_just_before(setup, caplog):
    bus, runner = make_runner(setup)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    with caplog.at_level(logging.WARNING):
        for robot in ("robot0", "robot1"):
            feed(bus, runner, pairs[:10] + pairs[20:22], robot=robot)  # a 10-step gap each
    gaps = [r.getMessage() for r in caplog.records if "history window reset" in r.getMessage()]
    assert runner.core.counts["resets"] == 2 and [g.split(":")[0] for g in gaps] == ["robot0", "robot1"]


def test_robots_have_separate_windows(setup):
    bus, runner = make_runner(setup)
    pairs = list(episode_messages(setup["episode"], 0, 5))
    feed(bus, runner, pairs, robot="robot0")
    feed(bus, runner, pairs[:2], robot="robot1")
    assert len(runner.core.robots["robot0"].window) == 5 and len(runner.core.robots["robot1"].window) == 2
    # one estimate per paired step, on each robot's own key, whose sequence numbers count without gaps
    for robot, steps in (("robot0", 5), ("robot1", 2)):
        estimates = outputs(bus, topics.DECODER_ESTIMATE, robot)
        assert [e.header.stamp_ns for e in estimates] == [p.header.stamp_ns for p, _ in pairs[:steps]]
        assert [e.header.seq for e in estimates] == list(range(steps))
    # Windows are bounded by the number of robots one decoder keeps. While both kept robots are
    # heard, a third is refused: its messages are dropped and the two windows go on.
    runner.core.params = dataclasses.replace(runner.core.params, max_robots=2, evict_after_steps=1.5)  # 6 messages
    later = list(episode_messages(setup["episode"], 5, 12))
    feed(bus, runner, later[:1], robot="robot0")  # first, yet heard last
    feed(bus, runner, pairs[:2], robot="robot2")
    assert set(runner.core.robots) == {"robot0", "robot1"} and runner.core.counts["robots_refused"] == 4
    assert outputs(bus, topics.DECODER_ESTIMATE, "robot2") == []
    # Once the least recent has gone unheard for evict_after_messages, a newcomer takes its place.
    feed(bus, runner, later[1:4], robot="robot0")  # robot1 now unheard for 8 of the kept robots' messages
    feed(bus, runner, pairs[:2], robot="robot2")
    assert set(runner.core.robots) == {"robot0", "robot2"} and runner.core.counts["robots_evicted"] == 1
    assert len(runner.core.robots["robot0"].window) == 9 and len(runner.core.robots["robot2"].window) == 2
    # An evicted robot's counts go with it: back (robot0 silent long enough), it counts from 0, as after a restart.
    feed(bus, runner, pairs[2:6], robot="robot2")
    feed(bus, runner, pairs[:1], robot="robot1")
    assert outputs(bus, topics.DECODER_ESTIMATE, "robot1")[-1].header.seq == 0


def test_one_robot_too_many_does_not_thrash_the_kept_windows(setup):
    bus, runner = make_runner(setup, min_valid_steps=10)
    runner.core.params = dataclasses.replace(runner.core.params, max_robots=2, evict_after_steps=4)  # 16 messages
    for pair in episode_messages(setup["episode"], 0, 30):  # three robots in turn, every step
        for robot in ("robot0", "robot1", "robot2"):
            feed(bus, runner, [pair], robot=robot)
    for robot in ("robot0", "robot1"):
        estimates = outputs(bus, topics.DECODER_ESTIMATE, robot)
        assert len(estimates) == 30 and estimates[-1].valid
    assert outputs(bus, topics.DECODER_ESTIMATE, "robot2") == []
    assert runner.core.counts["robots_evicted"] == 0 and runner.core.counts["robots_refused"] == 60


def test_a_flood_of_new_robot_names_does_not_push_out_robots_still_heard(setup):
    bus, runner = make_runner(setup, min_valid_steps=10)
    runner.core.params = dataclasses.replace(runner.core.params, max_robots=2, evict_after_steps=1.5)  # 6 messages
    pairs = list(episode_messages(setup["episode"], 0, 30))
    for robot in ("robot0", "robot1"):
        feed(bus, runner, pairs[:1], robot=robot)
    for i, pair in enumerate(pairs[1:20]):
        # After each kept robot's step, two newcomers, each once: in each step more messages from
        # newcomers than evict_after_messages, though fewer than that between two kept robots' messages.
        for robot in ("robot0", "robot1"):
            feed(bus, runner, [pair], robot=robot)
            for n in range(2):
                feed(bus, runner, [pair], robot=f"stray_{i}_{robot}_{n}")
    for robot in ("robot0", "robot1"):
        estimates = outputs(bus, topics.DECODER_ESTIMATE, robot)
        assert len(estimates) == 20 and estimates[-1].valid
    assert runner.core.counts["robots_evicted"] == 0 and runner.core.counts["robots_refused"] == 19 * 4 * 2
    # Once every kept robot has fallen silent, newcomers take their places: the first when the
    # kept robots have gone unheard for as many messages, the next when, again, no kept robot was.
    feed(bus, runner, pairs[:3], robot="robot2")
    feed(bus, runner, pairs[:4], robot="robot3")
    assert set(runner.core.robots) == {"robot2", "robot3"} and runner.core.counts["robots_evicted"] == 2


def _restamped(pair, stamp_ns):
    return tuple(restamped(m, stamp_ns) for m in pair)


def test_a_source_that_starts_over_restarts_the_robot_instead_of_going_stale(setup, caplog):
    bus, runner = make_runner(setup, min_valid_steps=10)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    with caplog.at_level(logging.INFO):  # a source starting over is logged at info
        stream = [_restamped(p, 10_000_000_000 + i * 20_000_000) for i, p in enumerate(pairs[:30])]
        feed(bus, runner, stream[:20])
        # A stray stamp far in the future, unpaired, many times: pending fills with strays...
        for i in range(runner.core.params.max_pending + 2):
            stray = _restamped(pairs[20], 2**63 - 1 - i)[0]
            bus.put(keys.key(topics.PROPRIOCEPTION, "robot0"), encode(stray), topics.PROPRIOCEPTION.qos)
        runner.process_pending()
        # ...and the stream goes on: each of its messages must evict a stray, not itself.
        feed(bus, runner, stream[20:])
        # The simulator is relaunched: its stamps start from 0 again.
        feed(bus, runner, pairs[:20])
    estimates = outputs(bus, topics.DECODER_ESTIMATE)
    stamps = [e.header.stamp_ns for e in estimates]
    assert stamps[:30] == [p.header.stamp_ns for p, _ in stream]
    assert len(stamps) == 50 and stamps[30:] == [p.header.stamp_ns for p, _ in pairs[:20]]
    assert estimates[30].header.seq == 0  # the restarted robot counts afresh, as an evicted one does
    assert runner.core.counts["robot_restarts"] == 1 and "started over" in caplog.text
    # The overflowing strays are logged once in the period, not one line each.
    drops = [r for r in caplog.records if "message without its pair dropped" in r.getMessage()]
    assert runner.core.counts["unpaired_dropped"] >= 3 and len(drops) == 1
    assert outputs(bus, topics.DECODER_ESTIMATE)[-1].valid  # a full window again after 20 steps


@pytest.mark.parametrize("heights_first", [False, True])
def test_a_source_that_starts_over_within_a_second_restarts_the_robot_at_its_first_step(setup, heights_first):
    # Too soon for a stamp far behind to tell (STREAM_RESTART_NS); the relaunched simulator's first
    # step is a segment start, which does. Its window must not join the old run's, and its first
    # height samples, on another key, may come before that step's proprioception.
    bus, runner = make_runner(setup, min_valid_steps=10)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    assert pairs[0][0].segment_start
    feed(bus, runner, pairs[:50])  # 1 s of a first run
    if heights_first:  # relaunched
        bus.put(keys.key(topics.HEIGHT_SAMPLES, "robot0"), encode(pairs[0][1]), topics.HEIGHT_SAMPLES.qos)
        bus.put(keys.key(topics.PROPRIOCEPTION, "robot0"), encode(pairs[0][0]), topics.PROPRIOCEPTION.qos)
        feed(bus, runner, pairs[1:60])
    else:
        feed(bus, runner, pairs[:60])
    estimates = outputs(bus, topics.DECODER_ESTIMATE)
    assert [e.header.stamp_ns for e in estimates] == [p.header.stamp_ns for p, _ in pairs[:50] + pairs[:60]]
    assert [e.valid for e in estimates[50:]] == [False] * 9 + [True] * 51, "valid again after 10 steps"
    assert runner.core.counts["robot_restarts"] == 1 and runner.core.counts["stale"] == int(heights_first)
    assert estimates[50].header.seq == 0


def test_a_far_future_pair_does_not_silence_the_robot(setup):
    bus, runner = make_runner(setup, min_valid_steps=10)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    feed(bus, runner, pairs[:10])
    feed(bus, runner, [_restamped(pairs[10], 2**63 - 1)])
    feed(bus, runner, pairs[11:20])
    stamps = [e.header.stamp_ns for e in outputs(bus, topics.DECODER_ESTIMATE)]
    assert stamps[-9:] == [p.header.stamp_ns for p, _ in pairs[11:20]]


@pytest.mark.parametrize("runtime", ["compiled", "torch"])
def test_a_value_beyond_float32_is_refused_not_kept_in_the_window(setup, runtime):
    bus, runner = make_runner(setup, min_valid_steps=10, runtime=runtime)
    pairs = list(episode_messages(setup["episode"], 0, STEPS))
    p, h = pairs[60]
    pairs[60] = (p.model_copy(update={"joint_velocity": [1e39] * len(p.joint_velocity)}), h)  # finite as float64
    feed(bus, runner, pairs)
    estimates = outputs(bus, topics.DECODER_ESTIMATE)
    assert [e.header.stamp_ns // 20_000_000 for e in estimates] == [t for t in range(STEPS) if t != 60]
    assert all(np.isfinite(e.friction).all() and np.isfinite(e.stiffness).all() for e in estimates)
    assert sum(e.valid for e in estimates if e.header.stamp_ns > 60 * 20_000_000) >= STEPS - 61 - 10
    # Refused by its schema (float32's range) before the core sees it, as any bad payload is.
    assert runner.stats.rejected == 1 and runner.stats.errors == 0


def test_a_checkpoint_of_another_kind_or_role_is_refused_at_start(setup, tmp_path):
    from services.decoder.physical_decoder import BeliefDecoderBaseline

    friction, stiffness = setup["paths"]["friction"], setup["paths"]["stiffness"]
    with pytest.raises(ValueError, match="twin network for stiffness, not the twin network for friction"):
        service.build_core(service.Settings(friction_checkpoint=stiffness, stiffness_checkpoint=friction))
    cfg = Checkpoint.load(friction).config
    Checkpoint("baseline", "baseline", cfg, BeliefDecoderBaseline(cfg).state_dict()).save(tmp_path / "b.pt")
    with pytest.raises(ValueError, match="a baseline network for baseline"):
        service.build_core(service.Settings(friction_checkpoint=tmp_path / "b.pt", stiffness_checkpoint=stiffness))
    bigger = dataclasses.replace(cfg, hidden=cfg.hidden + 1)
    Checkpoint("friction", "twin", bigger, Checkpoint.load(friction).state).save(tmp_path / "f.pt")
    with pytest.raises(ValueError, match="weights do not fit its twin config"):
        service.build_core(service.Settings(friction_checkpoint=tmp_path / "f.pt", stiffness_checkpoint=stiffness))


def test_height_samples_of_another_pattern_than_trained_on_are_refused(setup, tmp_path, caplog):
    pairs = list(episode_messages(setup["episode"], 0, 30))
    trained = pairs[0][1].pattern_xy.to_numpy()
    paths = {}
    for role in ("friction", "stiffness"):
        ckpt = Checkpoint.load(setup["paths"][role])
        paths[role] = tmp_path / f"{role}.pt"
        dataclasses.replace(ckpt, height_pattern=trained.tolist()).save(paths[role])
    settings = service.Settings(friction_checkpoint=paths["friction"], stiffness_checkpoint=paths["stiffness"])
    core = service.build_core(settings)
    assert np.array_equal(core.height_pattern, trained)
    bus = InMemoryBus()
    runner = ServiceRunner(core, spec("decoder"), bus, settings)
    runner.start()
    wider = NDArray.from_numpy((trained * 1.5).astype(np.float32))  # as many samples, farther out
    with caplog.at_level(logging.WARNING):
        feed(bus, runner, pairs[:10])
        feed(bus, runner, [(p, h.model_copy(update={"pattern_xy": wider})) for p, h in pairs[10:20]])
        feed(bus, runner, pairs[20:])
    stamps = [e.header.stamp_ns // 20_000_000 for e in outputs(bus, topics.DECODER_ESTIMATE)]
    assert stamps == [*range(10), *range(20, 30)] and core.counts["bad_input"] == 10
    assert "from where the decoder was trained to read them" in caplog.text
    # The twin's two networks must have read the same pattern.
    ckpt = Checkpoint.load(paths["stiffness"])
    dataclasses.replace(ckpt, height_pattern=(trained * 1.5).tolist()).save(paths["stiffness"])
    with pytest.raises(ValueError, match="trained on height samples of other patterns"):
        service.build_core(settings)


def test_a_contact_rule_no_foot_can_meet_is_refused_at_start(setup):
    paths = {"friction_checkpoint": setup["paths"]["friction"], "stiffness_checkpoint": setup["paths"]["stiffness"]}
    with pytest.raises(ValueError, match="contact_min 5 exceeds the contact window"):
        service.build_core(service.Settings(contact_window=3, contact_min=5, **paths))
    service.build_core(service.Settings(contact_window=5, contact_min=5, **paths))


@pytest.mark.parametrize("runtime", ["compiled", "torch"])
def test_a_segment_start_restarts_the_window_as_training_windows_do(setup, runtime):
    # The synthetic episode's second segment starts at step STEPS (a fall or relocation in the
    # simulator): the live window restarts there, and so equals the training window at every step.
    bus, runner = make_runner(setup, runtime=runtime)
    n = STEPS + 60
    pairs = list(episode_messages(setup["episode"], 0, n))
    assert [p.segment_start for p, _ in pairs].count(True) == 2 and pairs[STEPS][0].segment_start
    for at in range(0, n, 50):  # within the runner's input bound between two processing rounds
        feed(bus, runner, pairs[at : at + 50])
    estimates = outputs(bus, topics.DECODER_ESTIMATE)
    batch = TwinEstimator.load(setup["paths"]["friction"], setup["paths"]["stiffness"]).estimate(
        *setup["windows"].batch(np.arange(n))[:3]
    )
    np.testing.assert_allclose([e.friction for e in estimates], batch.friction, atol=1e-5)
    np.testing.assert_allclose([e.stiffness for e in estimates], batch.stiffness, atol=1e-4)
    assert estimates[STEPS - 1].valid and not estimates[STEPS].valid
    assert runner.core.counts["segment_starts"] == 1 and runner.core.counts["resets"] == 0


def test_scenario_estimates_are_scored_where_the_live_decoder_publishes_valid_ones(setup):
    from services.decoder.evaluate import episode_estimates

    episode = dataclasses.replace(load_episode(setup["episode"]), scenario="whiteboard")
    checkpoints = {"friction": Checkpoint.load(setup["paths"]["friction"])}
    parameter, truth, pred, valid = episode_estimates(checkpoints, episode)
    assert parameter == "friction" and truth.shape == pred["friction"].shape == (3 * STEPS, 4)
    # The second segment begins at step STEPS: 49 steps of each segment's start are not scored.
    expected = np.ones(3 * STEPS, bool)
    expected[:49] = expected[STEPS : STEPS + 49] = False
    np.testing.assert_array_equal(valid, expected)
    # The live decoder agrees: its estimate is valid from the same steps on.
    bus, runner = make_runner(setup)
    for at in range(0, STEPS + 60, 50):
        feed(bus, runner, list(episode_messages(setup["episode"], at, min(at + 50, STEPS + 60))))
    assert [e.valid for e in outputs(bus, topics.DECODER_ESTIMATE)] == expected[: STEPS + 60].tolist()
