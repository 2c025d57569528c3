"""The trainer core: waits without data, learns on a synthetic graph, publishes versioned weights,
checkpoints and resumes."""

import logging
import shutil

import numpy as np
import pytest
import torch

from proto import topics as t
from proto.arrays import NDArray
from proto.messages import DenseFeatures, Header, ModelWeights, TrainingBatch, TrainingStats
from services.inference.visual_network import MAX_WIDTH, load_weights, visual_loss
from services.self_supervision.service import Settings as GraphSettings
from services.self_supervision.service import build_core as build_graph_core
from services.self_supervision.synthetic_mission import FRICTION, SyntheticMission
from services.trainer.checkpoint import CheckpointFile
from services.trainer.service import Settings, build_core
from services.trainer.trainer_core import OtherNetwork
from shared.service_core import Envelope, InputDelivery
from tests.message_samples import restamped

C = 16


@pytest.fixture(scope="module")
def graph_core(tmp_path_factory):
    core = build_graph_core(GraphSettings(robot="r1", store_path=tmp_path_factory.mktemp("g") / "g.sqlite"))
    for msg in SyntheticMission(feature_dim=C, size=32).messages(30.0):
        topic = t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD
        core.step(Envelope(topic, "r1", msg))
    yield core
    core.close()


def trainer(tmp_path, **kw):
    return build_core(Settings(robot="r1", checkpoint_path=tmp_path / "ckpt.pt", **kw))


def serve(graph_core, query: Envelope) -> Envelope:
    assert query.is_query and query.topic == t.TRAINING_BATCH
    return Envelope(t.TRAINING_BATCH, "r1", graph_core.answer(query))


def train(core, graph_core, steps: int) -> list:
    out = []
    for _ in range(steps):
        (query,) = core.tick()
        out += core.step(serve(graph_core, query))
    return out


def empty_batch(stamp_ns: int = 0) -> Envelope:
    z = NDArray.from_numpy(np.zeros((0, 0), np.float32))
    msg = TrainingBatch(
        header=Header(stamp_ns=stamp_ns, seq=0, source="self_supervision"),
        features=z,
        labels=NDArray.from_numpy(np.zeros((0, 2), np.float32)),
        context_features=z,
        node_count=1,
        supervised_node_count=0,
    )
    return Envelope(t.TRAINING_BATCH, "r1", msg)


def test_waits_and_says_so_without_supervised_data(tmp_path):
    core = trainer(tmp_path)
    assert core.state() == "waiting"
    (query,) = core.tick()
    assert query.message.max_nodes == 100
    assert core.step(empty_batch()) == []
    assert core.state() == "waiting" and "supervised" in core.status_detail()["waiting_for"]
    # What the graph holds, from the batch: a node, none supervised yet.
    assert core.status_detail()["graph_nodes"] == 1 and core.status_detail()["graph_supervised_nodes"] == 0
    core.tick()
    core.tick()  # the previous query got no reply
    assert core.state() == "waiting" and "reply" in core.status_detail()["waiting_for"]


def test_queries_vary_their_seed(tmp_path):
    core = trainer(tmp_path)
    seeds = [core.tick()[0].message.seed for _ in range(3)]
    assert len(set(seeds)) == 3


def test_a_step_lowers_the_loss_on_a_synthetic_graph(tmp_path, graph_core):
    core = trainer(tmp_path)
    (query,) = core.tick()
    batch = serve(graph_core, query)
    x = torch.from_numpy(batch.message.features.to_numpy().copy())
    y = torch.from_numpy(batch.message.labels.to_numpy().copy())
    out = core.step(batch)
    assert core.state() == "running"
    stats = out[0].message
    assert isinstance(stats, TrainingStats) and stats.step == 1 and stats.batch_pixels == x.shape[0]
    with torch.no_grad():
        after = float(visual_loss(core.net(x), x, y, prediction_weight=core.config.prediction_weight)[0])
    # The batch's loss after its updates, well below their mean loss during them (without the
    # updates the two are equal: the minibatches partition the batch).
    assert after < 0.9 * stats.loss_total


def test_training_learns_the_materials_and_publishes_versioned_weights(tmp_path, graph_core):
    core = trainer(tmp_path, publish_every=10)
    out = train(core, graph_core, 150)
    stats = [e.message for e in out if e.topic == t.TRAINING_STATS]
    weights = [e.message for e in out if e.topic == t.WEIGHTS]
    assert [s.step for s in stats] == list(range(1, 151))
    assert stats[-1].loss_total < 0.2 * stats[0].loss_total
    assert [w.version for w in weights] == list(range(1, 16)) and weights[-1].step == 150
    # Stats name the version the step leaves inference with, the one published in it too.
    assert [s.model_version for s in stats[9:11]] == [1, 1] and stats[8].model_version == 0
    assert all(e.message.header.stamp_ns == stats[-1].header.stamp_ns for e in out[-2:])
    last: ModelWeights = weights[-1]
    assert last.supervised_error_mean > 0 and last.supervised_error_std > 0
    net = load_weights(last, feature_dim=C)
    mission = SyntheticMission(feature_dim=C)
    _, friction, _ = net.predict_physical(torch.from_numpy(mission.embeddings[:2]))
    assert friction.numpy() == pytest.approx(FRICTION, abs=0.1)
    # unlabelled (sky) features reconstruct worse than supervised ones
    assert core.status_detail()["context_error"] > core.status_detail()["supervised_error_mean"]


def test_resumes_from_the_last_checkpoint(tmp_path, graph_core, monkeypatch):
    core = trainer(tmp_path, checkpoint_every=4, publish_every=2)
    train(core, graph_core, 8)
    state = {k: v.clone() for k, v in core.net.state_dict().items()}
    seed_next = core.requests
    lost = train(core, graph_core, 2)  # after the checkpoint: lost by a crash, its version 5 already out
    assert [e.message.version for e in lost if e.topic == t.WEIGHTS] == [5]
    # Resumed with other settings: the skip is the crashed run's (2 versions per checkpoint), not 4 // 4.
    resumed = trainer(tmp_path, checkpoint_every=4, publish_every=4, learning_rate=3e-4, weight_decay=0.0)
    assert resumed.step_count == 8 and resumed.requests == seed_next
    # The same run id, a higher nonce: inference takes its weights even where their versions repeat
    # published ones (a periodic checkpoint that failed), and two copies resumed are two runs.
    assert resumed.run_id == core.run_id and resumed.run_nonce > core.run_nonce
    # Kept in the checkpoint at once, before the resumed run's first periodic checkpoint.
    assert CheckpointFile(tmp_path / "ckpt.pt").load()["run_nonce"] == resumed.run_nonce
    crashed_again = trainer(tmp_path, checkpoint_every=4, publish_every=4)
    assert crashed_again.run_nonce > resumed.run_nonce
    # Two copies of one checkpoint resumed: two runs, each above the copied one.
    copies = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        for f in tmp_path.glob("ckpt.pt*"):
            shutil.copy(f, tmp_path / name / f.name)
        copies.append(trainer(tmp_path / name, checkpoint_every=4, publish_every=4))
    assert copies[0].run_nonce != copies[1].run_nonce
    assert min(c.run_nonce for c in copies) > crashed_again.run_nonce
    assert all(torch.equal(resumed.net.state_dict()[k], v) for k, v in state.items())
    # This run's settings, not the checkpoint's optimizer state, set the step size.
    assert [(g["lr"], g["weight_decay"]) for g in resumed.optimizer.param_groups] == [(3e-4, 0.0)]
    out = train(resumed, graph_core, 4)
    # Versions 5 and 6 may have reached inference from the lost steps: the resumed run goes on past them.
    assert [e.message.version for e in out if e.topic == t.WEIGHTS] == [7]
    resumed.close()  # close checkpoints what it has
    # A write that fails halfway (a full disk) leaves the last whole checkpoint, not a partial one.
    from services.trainer import checkpoint as checkpoint_module

    def half_written(state, f):
        f.write(b"\x80partial")
        raise OSError(28, "No space left on device")

    again = trainer(tmp_path)
    train(again, graph_core, 1)
    monkeypatch.setattr(checkpoint_module.torch, "save", half_written)
    with pytest.raises(OSError):
        again.checkpoint()
    monkeypatch.undo()
    assert trainer(tmp_path).step_count == 12


def test_rate_is_steps_per_second_of_data_time(tmp_path, graph_core):
    core = trainer(tmp_path)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    rates = []
    for k in range(5):
        msg = batch.model_copy(update={"header": Header(stamp_ns=k * 250_000_000, seq=k, source="self_supervision")})
        rates.append(core.step(Envelope(t.TRAINING_BATCH, "r1", msg))[0].message.rate_hz)
    assert rates[0] == 0.0 and rates[-1] == pytest.approx(4.0)


def test_after_the_graphs_data_time_starts_over_the_rate_and_stamps_follow_it(tmp_path, graph_core):
    core = trainer(tmp_path)
    deliver = InputDelivery(core)  # as the runner hands replies over
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    stamps = [60_000_000_000 + k * 250_000_000 for k in range(4)] + [k * 250_000_000 for k in range(4)]
    out = [deliver(Envelope(t.TRAINING_BATCH, "r1", restamped(batch, s, k)))[0].message for k, s in enumerate(stamps)]
    assert [o.header.stamp_ns for o in out] == stamps
    assert out[3].rate_hz == pytest.approx(4.0) and out[4].rate_hz == 0.0  # measured anew on the new stream
    assert out[-1].rate_hz == pytest.approx(4.0)
    (query,) = core.tick()
    assert query.message.header.stamp_ns == stamps[-1]
    assert core.step_count == len(stamps)  # the network went on learning


@pytest.mark.parametrize("content", ["garbage", "nan_weights", "missing_keys"])
def test_an_unusable_checkpoint_is_kept_aside_and_training_starts_anew(tmp_path, graph_core, content):
    path = tmp_path / "ckpt.pt"
    core = trainer(tmp_path, checkpoint_every=2)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    core.step(Envelope(t.TRAINING_BATCH, "r1", batch))
    train(core, graph_core, 1)
    core.close()
    old_run = core.run_id
    if content == "garbage":
        path.write_bytes(b"this is not a checkpoint")
    else:
        state = torch.load(path, weights_only=True)
        if content == "nan_weights":
            next(iter(state["model"].values())).fill_(float("nan"))
        elif content == "missing_keys":
            del state["optimizer"]
        torch.save(state, path)
    before = path.read_bytes()
    fresh = trainer(tmp_path, publish_every=1)
    assert fresh.step_count == 0 and fresh.net is None
    assert (tmp_path / "ckpt.pt.unusable").read_bytes() == before
    fresh.tick()
    # The graph has not moved since the old run's first batch, so the stamps are the same; the
    # new run's id still differs (inference keys on it to take version 1 again).
    (weights,) = [e.message for e in fresh.step(Envelope(t.TRAINING_BATCH, "r1", batch)) if e.topic == t.WEIGHTS]
    assert weights.version == 1, "trains from scratch"
    assert old_run == batch.header.stamp_ns and weights.run_id == old_run + 1
    fresh.close()
    # A run started later takes its data stamp as its id.
    path.unlink()
    later = trainer(tmp_path, publish_every=1)
    later.tick()
    (weights,) = [
        e.message
        for e in later.step(Envelope(t.TRAINING_BATCH, "r1", restamped(batch, batch.header.stamp_ns + 10)))
        if e.topic == t.WEIGHTS
    ]
    assert weights.run_id == batch.header.stamp_ns + 10
    later.close()


def test_a_checkpoint_of_another_network_than_the_settings_ask_for_is_refused_and_kept(tmp_path, graph_core):
    core = trainer(tmp_path)
    train(core, graph_core, 2)
    core.close()
    before = (tmp_path / "ckpt.pt").read_bytes()
    widths = ",".join(map(str, core.config.hidden))
    with pytest.raises(
        OtherNetwork,
        match=f"holds a network of hidden layers {widths}, this run asks for 16,8,16: set hidden to {widths}",
    ):
        trainer(tmp_path, hidden=(16, 8, 16))  # a ValueError: the service exits 2, not restarted
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt", "ckpt.pt.run_id"]
    assert (tmp_path / "ckpt.pt").read_bytes() == before
    assert trainer(tmp_path).step_count == 2  # with the settings it was trained with, it resumes


@pytest.mark.parametrize(
    "content", [b"# a README\n\nsome text\n", b"", bytes(range(256)) * 8], ids=["text", "empty", "garbage"]
)
def test_a_file_that_is_not_a_checkpoint_is_set_aside_with_one_line_naming_it(tmp_path, caplog, content):
    path = tmp_path / "ckpt.pt"
    path.write_bytes(content)
    with caplog.at_level(logging.ERROR, logger="services.trainer.trainer_core"):
        core = trainer(tmp_path)
    # Not torch's unpickling text, whose advice to load with weights_only=False would run the file's code.
    assert [r.getMessage() for r in caplog.records] == [
        f"cannot resume from {path}: ValueError: not a ptp trainer checkpoint (torch cannot load it: "
        f"{'EOFError' if not content else 'UnpicklingError'}); kept as {path}.unusable, training starts anew"
    ]
    assert (tmp_path / "ckpt.pt.unusable").read_bytes() == content and core.net is None
    core.close()


def test_a_checkpoint_path_below_a_regular_file_is_refused_at_start(tmp_path):
    # Else the trainer would start and fail at its first checkpoint, minutes into training.
    blocker = tmp_path / "README.md"
    blocker.write_text("")
    for path in (blocker / "x.pt", blocker / "deeper" / "x.pt"):
        with pytest.raises(NotADirectoryError, match=f"^checkpoint_path {path}: {blocker} is a file, not a folder$"):
            build_core(Settings(robot="r1", checkpoint_path=path))
    # A folder: before, torch's "[Errno 21] Is a directory" when it was read.
    with pytest.raises(IsADirectoryError, match=f"^checkpoint_path {tmp_path}: a folder, not a checkpoint file$"):
        build_core(Settings(robot="r1", checkpoint_path=tmp_path))


@pytest.mark.parametrize("hidden", [(0, 32, 128), (128, -1, 128), (128, 32, MAX_WIDTH + 1)])
def test_hidden_layers_the_network_cannot_have_are_refused_at_start(tmp_path, hidden):
    # A ValueError from the settings: the service exits 2 at start instead of failing every batch.
    with pytest.raises(ValueError, match="hidden"):
        trainer(tmp_path, hidden=hidden)
    with pytest.raises(ValueError, match="hidden"):
        Settings(_cli_parse_args=["--hidden", ",".join(map(str, hidden))])
    assert trainer(tmp_path, hidden=(MAX_WIDTH, 1, MAX_WIDTH)).config.hidden == (MAX_WIDTH, 1, MAX_WIDTH)


@pytest.mark.parametrize("text", ["64,16,64", "[64,16,64]", " [64, 16, 64] "])
def test_hidden_layers_are_read_from_the_environment_as_the_cli_takes_them_or_as_json(monkeypatch, text):
    monkeypatch.setenv("PTP_TRAINER_HIDDEN", text)
    assert Settings().hidden == (64, 16, 64)
    monkeypatch.delenv("PTP_TRAINER_HIDDEN")
    assert Settings(_cli_parse_args=["--hidden", text]).hidden == (64, 16, 64)


def test_hidden_layers_of_another_form_are_refused_with_the_form_expected(monkeypatch, capsys):
    monkeypatch.setenv("PTP_TRAINER_HIDDEN", "64 16 64")
    with pytest.raises(ValueError, match=r"three widths, as 128,32,128 or \[128,32,128\], not '64 16 64'"):
        Settings()
    monkeypatch.delenv("PTP_TRAINER_HIDDEN")
    with pytest.raises(SystemExit):
        Settings(_cli_parse_args=["--help"])
    assert "hidden layers, as 128,32,128 or [128,32,128]" in " ".join(capsys.readouterr().out.split())


def test_features_too_wide_for_a_network_start_no_run(tmp_path, graph_core):
    core = trainer(tmp_path)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    wide = {
        name: NDArray.from_numpy(np.zeros((getattr(batch, name).shape[0], MAX_WIDTH + 1), np.float32))
        for name in ("features", "context_features")
    }
    for _ in range(3):
        with pytest.raises(ValueError, match="bad architecture"):
            core.step(Envelope(t.TRAINING_BATCH, "r1", batch.model_copy(update=wide)))
    assert core.run_id == 0 and not (tmp_path / "ckpt.pt.run_id").exists(), "no run recorded"
    core.step(Envelope(t.TRAINING_BATCH, "r1", batch))
    assert core.run_id == batch.header.stamp_ns, "the first network built starts the run, at its stamp"
    core.close()


def test_a_resumed_run_records_its_id_for_the_runs_after_it(tmp_path, graph_core):
    core = trainer(tmp_path, checkpoint_every=1)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    core.step(Envelope(t.TRAINING_BATCH, "r1", batch))
    core.close()
    (tmp_path / "ckpt.pt.run_id").unlink()  # as a checkpoint written before the record existed
    trainer(tmp_path).close()
    assert (tmp_path / "ckpt.pt.run_id").read_text().strip() == str(core.run_id)


def test_two_trainers_starting_at_one_stamp_are_two_runs_of_one_id(tmp_path, graph_core):
    first, second = trainer(tmp_path / "a"), trainer(tmp_path / "b")  # each its own checkpoint
    (query,) = first.tick()
    batch = serve(graph_core, query)
    weights = [
        next(e.message for e in core.step(batch) + train(core, graph_core, 1) if e.topic == t.WEIGHTS)
        for core in (first, second)
    ]
    assert weights[0].run_id == weights[1].run_id == batch.message.header.stamp_ns
    assert weights[0].run_nonce != weights[1].run_nonce, "inference tells them apart by their nonces"
    for core in (first, second):
        core.close()


def test_a_checkpoint_from_before_run_nonces_resumes_its_run_above_nonce_0(tmp_path, graph_core):
    core = trainer(tmp_path, checkpoint_every=1)
    train(core, graph_core, 2)
    core.close()
    state = CheckpointFile(tmp_path / "ckpt.pt").load()
    del state["run_nonce"]
    CheckpointFile(tmp_path / "ckpt.pt").save(state)
    resumed = trainer(tmp_path)
    assert (resumed.run_id, resumed.step_count) == (core.run_id, 2) and resumed.run_nonce > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt", "ckpt.pt.run_id"], "nothing set aside"
    resumed.close()


def test_a_checkpoint_that_cannot_be_written_costs_no_weights_or_stats(tmp_path, graph_core, monkeypatch, caplog):
    core = trainer(tmp_path, checkpoint_every=2, publish_every=2)
    train(core, graph_core, 1)

    def disk_full(state):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(core.checkpoints, "save", disk_full)
    out = train(core, graph_core, 1)  # step 2: publishes and checkpoints
    assert [e.topic for e in out] == [t.TRAINING_STATS, t.WEIGHTS] and out[1].message.version == 1
    assert core.status_detail()["checkpoint_failures"] == 1
    train(core, graph_core, 1)
    with caplog.at_level("ERROR"):
        core.close()  # the service goes on stopping, and says what a resume loses
    assert (
        "checkpoint on close not written ([Errno 28] No space left on device): a resume starts from the last one"
        in caplog.text
    )
    assert "not step 3" in caplog.text
    monkeypatch.undo()


def test_error_statistics_not_yet_measured_resume_as_not_measured(tmp_path, graph_core):
    core = trainer(tmp_path)
    core.close()  # nothing trained: no checkpoint
    core = trainer(tmp_path, checkpoint_every=1)
    train(core, graph_core, 1)
    core.supervised_error_stats.seen = False  # as after a first step whose every update was skipped
    core.close()
    assert not trainer(tmp_path).supervised_error_stats.seen
    # A checkpoint from before `error_seen` was kept: measured if its mean is not 0.
    state = CheckpointFile(tmp_path / "ckpt.pt").load()
    del state["error_seen"]
    CheckpointFile(tmp_path / "ckpt.pt").save({**state, "error_mean": 0.25})
    assert trainer(tmp_path).supervised_error_stats.seen
    CheckpointFile(tmp_path / "ckpt.pt").save({**state, "error_mean": 0.0})
    assert not trainer(tmp_path).supervised_error_stats.seen


def test_an_unreadable_run_record_is_ignored(tmp_path, graph_core):
    (tmp_path / "ckpt.pt.run_id").write_text("not a number")
    core = trainer(tmp_path)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    core.step(Envelope(t.TRAINING_BATCH, "r1", batch))
    assert core.run_id == batch.header.stamp_ns
    assert (tmp_path / "ckpt.pt.run_id").read_text().strip() == str(core.run_id), "and rewritten"
    core.close()


def test_an_update_whose_loss_is_not_finite_is_skipped_and_no_step_is_counted(tmp_path, graph_core, caplog):
    core = trainer(tmp_path)
    train(core, graph_core, 1)
    with torch.no_grad():
        for p in core.net.parameters():
            p.fill_(1e30)  # the forward pass overflows
    before = {k: v.clone() for k, v in core.net.state_dict().items()}
    with caplog.at_level(logging.WARNING, logger="services.trainer.trainer_core"):
        assert train(core, graph_core, 2) == [] and core.step_count == 1
    assert core.skipped_updates == 2 * core.config.updates_per_step
    assert all(torch.equal(core.net.state_dict()[k], v) for k, v in before.items()), "no update applied"
    # Every minibatch skipped, one line for them all (RateLimitedLog's period is 5 s).
    assert [r.getMessage() for r in caplog.records] == ["non-finite loss on a minibatch of step 2: update skipped"]
    core.close()


@pytest.mark.parametrize("pixels", [17, 20, 50])
def test_a_step_makes_updates_per_step_updates_whatever_the_batch_size(tmp_path, graph_core, pixels):
    core = trainer(tmp_path, updates_per_step=16)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    small = batch.model_copy(
        update={name: NDArray.from_numpy(getattr(batch, name).to_numpy()[:pixels]) for name in ("features", "labels")}
    )
    core.step(Envelope(t.TRAINING_BATCH, "r1", small))
    (state, *_) = core.optimizer.state.values()
    assert int(state["step"]) == 16
    core.close()


def test_a_checkpoint_that_cannot_be_read_is_not_set_aside(tmp_path, graph_core, monkeypatch):
    core = trainer(tmp_path)
    train(core, graph_core, 1)
    core.close()  # writes the checkpoint

    def unreadable(checkpoints):
        raise OSError(5, "Input/output error", str(checkpoints.path))

    monkeypatch.setattr(CheckpointFile, "load", unreadable)
    with pytest.raises(OSError, match="Input/output"):
        trainer(tmp_path)  # fails (the launcher restarts it) instead of giving up on a good checkpoint
    assert (tmp_path / "ckpt.pt").exists() and not list(tmp_path.glob("*.unusable*"))


def test_a_pixel_that_overflows_skips_its_minibatch_and_spares_the_statistics(tmp_path, graph_core):
    core = trainer(tmp_path, publish_every=1, updates_per_step=4)
    (query,) = core.tick()
    batch = serve(graph_core, query).message
    features = batch.features.to_numpy().copy()
    features[0] = 1e20  # finite, so it passes the wire, but its loss overflows
    poisoned = batch.model_copy(update={"features": NDArray.from_numpy(features)})
    out = core.step(Envelope(t.TRAINING_BATCH, "r1", poisoned))
    assert core.skipped_updates == 1 and core.step_count == 1
    (weights,) = [e.message for e in out if e.topic == t.WEIGHTS]
    assert np.isfinite([weights.supervised_error_mean, weights.supervised_error_std]).all()
    assert [e.topic for e in train(core, graph_core, 1)] == [t.TRAINING_STATS, t.WEIGHTS], "and trains on"
    core.close()


def test_non_finite_training_input_is_refused_at_the_wire():
    x = np.zeros((4, 3), np.float32)
    y = np.zeros((4, 2), np.float32)
    header = Header(stamp_ns=0, seq=0, source="test")
    bad_x, bad_y = x.copy(), y.copy()
    bad_x[1, 2], bad_y[0, 0] = np.nan, np.inf
    for features, labels in ((bad_x, y), (x, bad_y)):
        with pytest.raises(ValueError, match="NaN or inf|inf"):
            TrainingBatch(
                header=header,
                features=NDArray.from_numpy(features),
                labels=NDArray.from_numpy(labels),
                context_features=NDArray.from_numpy(x),
                node_count=1,
                supervised_node_count=1,
            )
