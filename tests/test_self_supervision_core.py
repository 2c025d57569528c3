"""The self-supervision core: graph stats on change, batches served, stamps, status."""

import numpy as np
import pytest

from proto import topics as t
from proto.messages import DenseFeatures, GraphStats, Header, TrainingBatch, TrainingBatchRequest
from services.self_supervision.service import Settings, build_core
from services.self_supervision.synthetic_mission import SyntheticMission
from shared.service_core import Envelope, InputDelivery
from tests.message_samples import sample


def request(seed: int = 0, max_pixels: int = 500) -> Envelope:
    msg = TrainingBatchRequest(
        header=Header(stamp_ns=0, seq=0, source="trainer"), max_pixels=max_pixels, max_nodes=100, seed=seed
    )
    return Envelope(t.TRAINING_BATCH, "r1", msg)


def test_core_fills_the_graph_and_serves_batches(tmp_path):
    core = build_core(Settings(robot="r1", store_path=tmp_path / "g.sqlite", d_main=0.45))
    assert core.state() == "waiting"
    empty = core.answer(request())
    assert isinstance(empty, TrainingBatch) and empty.features.shape[0] == 0

    stats: list[GraphStats] = []
    last_stamp = 0
    for msg in SyntheticMission(feature_dim=8, size=24).messages(10.0):
        topic = t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD
        for out in core.step(Envelope(topic, "r1", msg)):
            assert out.topic == t.GRAPH_STATS and out.robot == "r1"
            assert out.message.header.stamp_ns == msg.header.stamp_ns
            stats.append(out.message)
        last_stamp = msg.header.stamp_ns
    assert core.state() == "running"
    final = stats[-1]
    # frames every 0.1 m (0.5 m/s at 5 Hz) for 10 s: a node every 5th of the 50 frames
    assert final.node_count == 10 and final.supervised_node_count > 0 and final.labelled_pixels > 0
    assert final.foothold_count == 80  # 10 s x 2 steps/s x 4 feet
    assert [s.header.seq for s in stats] == list(range(len(stats)))

    batch = core.answer(request(seed=3))
    assert batch.header.stamp_ns == last_stamp  # the graph's data time
    n = batch.features.shape[0]
    assert 0 < n <= 500 and batch.labels.shape == (n, 2) and batch.context_features.shape == (n, 8)
    assert np.isfinite(batch.labels.to_numpy()).all()
    again = core.answer(request(seed=3))
    assert again.features == batch.features  # a seed gives one batch
    # Fewer pixels than are labelled: each seed draws its own.
    three, four = (core.answer(request(seed, max_pixels=100)).features.to_numpy() for seed in (3, 4))
    assert final.labelled_pixels > 100 and three.shape == four.shape and not np.array_equal(three, four)
    assert core.status_detail()["batches_served"] == 5
    core.close()


def test_a_reopened_store_says_what_the_graph_resumes_with(tmp_path, caplog):
    settings = Settings(robot="r1", store_path=tmp_path / "g.sqlite", d_main=0.45)
    core = build_core(settings)
    for msg in SyntheticMission(feature_dim=8, size=24).messages(3.0):
        core.step(Envelope(t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD, "r1", msg))
    nodes, supervised = len(core.graph.nodes), len(core.graph.supervised_nodes())
    core.close()
    with caplog.at_level("INFO", logger="services.self_supervision.self_supervision_core"):
        build_core(settings).close()
    resumed = [r.getMessage() for r in caplog.records if r.getMessage().startswith("resumed the Mission Graph")]
    assert len(resumed) == 1 and f"with {nodes} nodes ({supervised} supervised)" in resumed[0] and nodes > 0


def test_feature_maps_above_the_pixel_bound_are_refused(tmp_path):
    core = build_core(Settings(robot="r1", store_path=tmp_path / "g.sqlite", max_node_pixels=24 * 24 - 1))
    frames = [m for m in SyntheticMission(feature_dim=8, size=24).messages(2.0) if isinstance(m, DenseFeatures)]
    for msg in frames:
        assert core.step(Envelope(t.DENSE_FEATURES, "r1", msg)) == []
    assert not core.graph.nodes and core.status_detail()["refused_frames"] == len(frames) > 0
    core.close()
    at_the_bound = build_core(Settings(robot="r1", store_path=tmp_path / "h.sqlite", max_node_pixels=24 * 24))
    assert at_the_bound.step(Envelope(t.DENSE_FEATURES, "r1", frames[0]))  # taken: a node, its graph stats
    assert len(at_the_bound.graph.nodes) == 1 and at_the_bound.status_detail()["refused_frames"] == 0
    at_the_bound.close()


def test_a_mission_that_starts_over_moves_the_graphs_data_time_back_and_keeps_its_nodes(tmp_path):
    core = build_core(Settings(robot="r1", store_path=tmp_path / "g.sqlite", d_main=0.45))
    deliver = InputDelivery(core)  # as the runner hands inputs over
    mission = list(SyntheticMission(feature_dim=8, size=24).messages(10.0))
    replay = [m for m in mission if m.header.stamp_ns <= 3_000_000_000]  # the mission again, from the start
    for msg in mission + replay:
        deliver(Envelope(t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD, "r1", msg))
    assert deliver.restarts == 2  # features and footholds, each once
    # Batches carry the new stream's data time, not the first mission's newest stamp.
    assert core.answer(request()).header.stamp_ns == replay[-1].header.stamp_ns
    assert core.status_detail()["nodes"] >= 10  # the first mission's nodes are kept
    assert core.status_detail()["world_frames"] == 1  # the same world again
    other = next(m for m in replay if isinstance(m, DenseFeatures))
    core.step(
        Envelope(
            t.DENSE_FEATURES,
            "r1",
            other.model_copy(update={"header": other.header.model_copy(update={"frame_id": "elsewhere"})}),
        )
    )
    assert core.status_detail()["world_frames"] == 2
    core.close()


def test_a_first_input_stamped_0_after_a_reopen_is_the_data_time(tmp_path):
    settings = Settings(robot="r1", store_path=tmp_path / "g.sqlite", d_main=0.45)
    core = build_core(settings)
    mission = list(SyntheticMission(feature_dim=8, size=24).messages(5.0))
    for msg in mission:
        core.step(Envelope(t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD, "r1", msg))
    core.close()
    reopened = build_core(settings)
    assert reopened.answer(request()).header.stamp_ns > 0  # before any input: the stored graph's newest node
    first = next(m for m in mission if isinstance(m, DenseFeatures) and m.header.stamp_ns == 0)
    reopened.step(Envelope(t.DENSE_FEATURES, "r1", first))  # a new mission's first frame
    assert reopened.answer(request()).header.stamp_ns == 0
    reopened.close()


def test_a_message_it_does_not_read_is_an_error_and_does_not_move_the_graphs_data_time(tmp_path):
    core = build_core(Settings(robot="r1", store_path=tmp_path / "g.sqlite", d_main=0.45))
    first = next(m for m in SyntheticMission(feature_dim=8, size=24).messages(1.0) if isinstance(m, DenseFeatures))
    core.step(Envelope(t.DENSE_FEATURES, "r1", first))
    stray = sample(GraphStats).model_copy(update={"header": Header(stamp_ns=10**15, seq=0, source="x")})
    with pytest.raises(TypeError, match="self_supervision does not read GraphStats"):
        core.step(Envelope(t.DENSE_FEATURES, "r1", stray))
    assert core.answer(request()).header.stamp_ns == first.header.stamp_ns
    core.close()


def test_a_reopened_graph_goes_on_from_the_node_stored_last_not_the_largest_stamp(tmp_path):
    settings = Settings(robot="r1", store_path=tmp_path / "g.sqlite", d_main=0.45)
    core = build_core(settings)
    deliver = InputDelivery(core)
    long_run = list(SyntheticMission(feature_dim=8, size=24).messages(10.0))
    short_run = [m for m in long_run if m.header.stamp_ns <= 4_000_000_000]  # the mission again, shorter
    for msg in long_run + short_run:
        deliver(Envelope(t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD, "r1", msg))
    last = max(core.graph.nodes.values(), key=lambda n: n.id)
    assert last.stamp_ns <= 4_000_000_000 < max(n.stamp_ns for n in core.graph.nodes.values())
    core.close()
    reopened = build_core(settings)
    assert reopened.answer(request()).header.stamp_ns == last.stamp_ns
    reopened.close()
