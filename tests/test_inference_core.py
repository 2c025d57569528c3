"""The inference core: what it publishes per frame, hot swap on new weights, rejection of bad
weights while the old model keeps serving, stale frames, and the service wiring."""

import hashlib
import io
import logging
import weakref

import numpy as np
import pytest
import torch

from proto import keys
from proto import topics as t
from proto.arrays import NDArray
from proto.messages import CameraFrame, CameraModel, DenseFeatures, DensePrediction, Header, ModelWeights, Pose
from services.inference.service import Settings, build_core
from services.inference.visual_network import VisualNetwork, weights_message
from services.simulator.textures import render
from shared import service_table
from shared.bus import InMemoryBus
from shared.codec import decode, encode
from shared.service_core import Envelope, InputDelivery
from shared.service_runner import ServiceRunner
from tests.message_samples import sample

ROBOT = "r1"
POSE = Pose(position=[1.0, 2.0, 0.5], orientation_xyzw=[0.0, 0.0, 0.0, 1.0])


def _frame(seq, stamp_ns, image=None):
    if image is None:
        image = np.vstack(
            [np.tile(render("grass", seq), (1, 3, 1))[:, :320], np.tile(render("brick", seq), (1, 3, 1))[:112, :320]]
        )
    h, w, _ = image.shape
    cam = CameraModel(
        width=w,
        height=h,
        fx=250.0,
        fy=250.0,
        cx=(w - 1) / 2,
        cy=(h - 1) / 2,
        T_world_camera=[float(v) for v in np.eye(4).ravel()],
    )
    return CameraFrame(
        header=Header(stamp_ns=stamp_ns, seq=seq, source="simulator", frame_id="camera"),
        image=NDArray.from_numpy(image),
        camera=cam,
        pose=POSE,
    )


def _weights(core, version, seed, mean=0.1, std=0.02):
    torch.manual_seed(seed)
    net = VisualNetwork(core.extractor.feature_dim)
    return weights_message(
        net,
        version=version,
        step=version * 10,
        supervised_error_mean=mean,
        supervised_error_std=std,
        header=Header(stamp_ns=0, seq=version, source="trainer"),
    ), net


_DELIVERIES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # one per core, as its runner holds


def _step(core, msg):
    """One input as a shell hands it over (a source that starts over is told first)."""
    topic = t.CAMERA if isinstance(msg, CameraFrame) else t.WEIGHTS
    return _DELIVERIES.setdefault(core, InputDelivery(core))(Envelope(topic, ROBOT, msg))


@pytest.fixture
def core():
    return build_core(Settings(robot=ROBOT))


def test_frame_gives_features_and_prediction_stamped_with_the_frame():
    core = build_core(Settings(robot=ROBOT))
    assert core.state() == "waiting"
    frame = _frame(seq=4, stamp_ns=123_000_000)
    out = _step(core, frame)
    assert [e.topic for e in out] == [t.DENSE_FEATURES, t.DENSE_PREDICTION] and all(e.robot == ROBOT for e in out)
    feats, pred = out[0].message, out[1].message
    assert isinstance(feats, DenseFeatures) and isinstance(pred, DensePrediction)
    for m in (feats, pred):
        assert m.header.stamp_ns == 123_000_000 and m.frame_seq == 4 and m.header.source == "inference"
        assert m.camera.width == m.camera.height == 56
    assert feats.pose == POSE and feats.features.shape == (core.extractor.feature_dim, 56, 56)
    assert feats.features.dtype == "float16"
    # 240 x 320 -> short side 224 (x 14/15), centre crop 224, then / 4
    assert feats.camera.fx == pytest.approx(250 * (299 / 320) / 4) and feats.camera.fy == pytest.approx(
        250 * 14 / 15 / 4
    )
    assert feats.camera.T_world_camera == frame.camera.T_world_camera
    f, s = pred.friction.to_numpy(), pred.stiffness.to_numpy()
    assert f.shape == (56, 56) and f.min() >= 0 and f.max() <= 1 and s.min() >= 1 and s.max() <= 10
    assert pred.model_version == 0
    # Version 0 has seen no supervision: nothing is in distribution.
    assert not pred.confidence.to_numpy().any() and not pred.confidence_baseline.to_numpy().any()
    # Wire round trip of what it publishes.
    for e in out:
        assert decode(encode(e.message), type(e.message), "k") == e.message
    assert core.state() == "running" and core.status_detail()["frames"] == 1


def test_untrained_model_is_seeded():
    a = _step(build_core(Settings(robot=ROBOT, seed=3)), _frame(0, 1))[1].message
    b = _step(build_core(Settings(robot=ROBOT, seed=3)), _frame(0, 1))[1].message
    c = _step(build_core(Settings(robot=ROBOT, seed=4)), _frame(0, 1))[1].message
    assert a.friction == b.friction and a.friction != c.friction


def test_hot_swap_takes_effect_on_the_next_frame(core):
    assert _step(core, _frame(1, 10))[1].message.model_version == 0
    msg, net = _weights(core, version=1, seed=11)
    assert _step(core, msg) == []
    # The very next frame is served by the network sent: its prediction on the frame's features.
    frame = _frame(2, 20)
    after = _step(core, frame)[1].message
    x = torch.from_numpy(core.extractor(frame.image.to_numpy()).reshape(core.extractor.feature_dim, -1).T.copy())
    _, friction, _ = net.predict_physical(x)
    assert after.model_version == 1
    assert np.allclose(after.friction.to_numpy().ravel(), friction.numpy(), atol=1e-6)
    assert core.status_detail()["model_version"] == 1 and core.status_detail()["weights_accepted"] == 1
    # Of the two frames, the one the trainer's weights served: what GMM fallbacks are counted among.
    assert (core.status_detail()["frames"], core.status_detail()["trained_frames"]) == (2, 1)


def test_frames_the_gmm_cannot_split_are_counted_as_fallbacks():
    core = build_core(Settings(robot=ROBOT))
    msg, _ = _weights(core, version=1, seed=11)
    _step(core, msg)
    # One colour: every pixel's error is the same up to float32 rounding, one population.
    pred = _step(core, _frame(1, 10, image=np.full((240, 320, 3), 128, np.uint8)))[1].message
    assert core.status_detail()["gmm_fallbacks"] == 1
    assert pred.threshold == pytest.approx(0.1 + 2.0 * 0.02)  # the WVN threshold decided


def _saved(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _rehash(msg, state):
    return msg.model_copy(update={"state": state, "sha256": hashlib.sha256(state).hexdigest()})


def test_bad_weights_are_rejected_and_the_old_model_keeps_serving():
    core = build_core(Settings(robot=ROBOT))
    good, _ = _weights(core, version=2, seed=5)
    _step(core, good)
    reference = _step(core, _frame(1, 10))[1].message
    dim = core.extractor.feature_dim
    wrong_dim = weights_message(
        VisualNetwork(dim + 1),
        version=3,
        step=1,
        supervised_error_mean=0.1,
        supervised_error_std=0.1,
        header=good.header,
    )
    bad: list[ModelWeights] = [
        good.model_copy(update={"version": 3, "state": good.state[:-1]}),  # checksum mismatch
        _rehash(good.model_copy(update={"version": 4}), good.state[:100]),  # truncated
        _rehash(good.model_copy(update={"version": 5}), bytes(len(good.state))),  # corrupt
        wrong_dim.model_copy(update={"version": 6}),  # features of another dimension
        good.model_copy(update={"version": 7, "architecture": {**good.architecture, "hidden_2": 64}}),  # shapes
        _rehash(good.model_copy(update={"version": 8}), _saved({0: torch.zeros(1)})),  # unnamed tensors
        _weights(core, version=2, seed=9)[0],  # not newer than the served version
    ]
    for i, msg in enumerate(bad, start=1):
        assert _step(core, msg) == []
        assert core.status_detail()["weights_rejected"] == i and core.status_detail()["last_rejection"]
        served = _step(core, _frame(1 + i, 10 + i))[1].message
        assert served.model_version == 2
    again = _step(core, _frame(1, 10 + len(bad) + 1, image=_frame(1, 0).image.to_numpy()))[1].message
    assert again.friction == reference.friction  # same image, same old model
    assert "stale version 2" in core.status_detail()["last_rejection"]


def test_a_burst_of_rejected_weights_logs_a_line_per_kind_of_rejection(core, caplog):
    good, _ = _weights(core, version=2, seed=5)
    _step(core, good.model_copy(update={"run_id": 100}))
    kinds = {
        "stale version": good.model_copy(update={"run_id": 100}),
        "an older training run": good.model_copy(update={"run_id": 50, "version": 3}),
        "sha256 mismatch": good.model_copy(update={"run_id": 100, "version": 4, "state": good.state[:-1]}),
    }
    with caplog.at_level(logging.WARNING, logger="services.inference.inference_core"):
        for msg in kinds.values():
            for _ in range(10):  # as an old trainer publishing twice a second, well within one period
                _step(core, msg)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == len(kinds) and all(kind in line for kind, line in zip(kinds, lines, strict=True)), lines
    assert core.weights_rejected == 10 * len(kinds) and "sha256 mismatch" in core.last_rejection, "each counted"


def test_out_of_order_frames_are_dropped(core):
    n = core.status_detail()["stale_frames"]
    assert _step(core, _frame(50, 1000))
    assert _step(core, _frame(49, 999)) == [] and _step(core, _frame(50, 1000)) == []
    assert core.status_detail()["stale_frames"] == n + 2


def test_trained_model_gives_gmm_and_baseline_masks():
    core = build_core(Settings(robot=ROBOT))
    grass = np.tile(render("grass", 1), (2, 2, 1))[:224, :224]
    frame = _frame(0, 1, image=np.vstack([grass[:112], np.tile(render("brick", 1), (1, 2, 1))[:112, :224]]))
    x = torch.from_numpy(core.extractor(frame.image.to_numpy()).reshape(core.extractor.feature_dim, -1).T.copy())
    ground = x.reshape(56, 56, -1)[:28].reshape(-1, x.shape[1])
    torch.manual_seed(0)
    net = VisualNetwork(x.shape[1])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(300):
        loss = ((net(ground)[0] - ground) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    err = ((net(ground)[0] - ground) ** 2).mean(1).detach()
    msg = weights_message(
        net,
        version=1,
        step=300,
        supervised_error_mean=float(err.mean()),
        supervised_error_std=float(err.std()),
        header=Header(stamp_ns=0, seq=0, source="trainer"),
    )
    _step(core, msg)
    pred = _step(core, frame)[1].message
    truth = np.zeros((56, 56), bool)
    truth[:28] = True
    for mask in (pred.confidence.to_numpy().astype(bool), pred.confidence_baseline.to_numpy().astype(bool)):
        assert (mask & truth).sum() / (mask | truth).sum() > 0.8
    e = pred.reconstruction_error.to_numpy()
    assert np.array_equal(pred.confidence.to_numpy().astype(bool), e <= pred.threshold)


def test_runs_in_the_service_runner_over_a_bus():
    bus = InMemoryBus()
    settings = Settings(robot=ROBOT)
    core = build_core(settings)
    runner = ServiceRunner(core, service_table.spec("inference"), bus, settings)
    got: list[str] = []
    bus.subscribe(keys.pattern(t.DENSE_PREDICTION), lambda k, p: got.append(k))
    runner.start()
    try:
        bus.put(keys.key(t.WEIGHTS, ROBOT), encode(_weights(core, version=1, seed=2)[0]), t.WEIGHTS.qos)
        for seq in range(3):  # latest-only: the runner keeps one frame, the newest
            bus.put(keys.key(t.CAMERA, ROBOT), encode(_frame(seq, 10 + seq)), t.CAMERA.qos)
        runner.process_pending()
    finally:
        runner.close()
    assert len(got) == 1 and core.status_detail()["model_version"] == 1
    assert core.last_stamp_ns == 12


def test_a_camera_that_starts_over_is_served_again(core):
    assert _step(core, _frame(60, 50_000_000_000))
    restarts = _DELIVERIES[core].restarts
    assert _step(core, _frame(0, 0)), "stamps from 0 again: a relaunched source, not stale frames"
    assert _step(core, _frame(1, 200_000_000))
    assert _DELIVERIES[core].restarts == restarts + 1


def test_versions_count_within_a_training_run_and_a_new_run_is_taken():
    core = build_core(Settings(robot=ROBOT))
    first, _ = _weights(core, version=5, seed=1)
    _step(core, first.model_copy(update={"run_id": 100}))
    _step(core, first.model_copy(update={"run_id": 100, "version": 4}))  # stale within its run
    assert core.status_detail()["model_version"] == 5 and core.weights_rejected == 1
    # The trainer started anew (its checkpoint was set aside): version 1 of a new run is served.
    _step(core, first.model_copy(update={"run_id": 900, "version": 1}))
    assert core.status_detail()["model_version"] == 1 and core.weights_accepted == 2
    # The old run still publishing (or a replay of it) does not swap its weights back in.
    _step(core, first.model_copy(update={"run_id": 100, "version": 6}))
    assert core.status_detail()["model_version"] == 1 and core.weights_rejected == 2
    assert "an older training run" in core.last_rejection
    # Whichever arrives first after a camera restart, the newer run is the one served.
    assert _step(core, _frame(0, 0))
    _step(core, first.model_copy(update={"run_id": 100, "version": 7}))
    _step(core, first.model_copy(update={"run_id": 900, "version": 2}))
    _step(core, first.model_copy(update={"run_id": 100, "version": 8}))
    assert core.model.run == (900, 0) and core.status_detail()["model_version"] == 2


def test_of_two_runs_of_one_id_the_higher_nonce_is_served_whichever_comes_first():
    for order in ((5, 9), (9, 5)):
        core = build_core(Settings(robot=ROBOT))
        weights, _ = _weights(core, version=1, seed=1)
        # Two trainers started at one data stamp publish in turn, their versions interleaved.
        for version in range(1, 6):
            for nonce in order:
                _step(core, weights.model_copy(update={"run_id": 100, "run_nonce": nonce, "version": version}))
        assert core.model.run == (100, 9) and core.status_detail()["model_version"] == 5
        assert core.weights_accepted == 5 + (order[0] == 5), "the other run's versions never swap in"
        assert "another training run of the same id" in core.last_rejection
    # A run resumed (a higher nonce) is served from its first weights, though their version repeats one.
    _step(core, weights.model_copy(update={"run_id": 100, "run_nonce": 10, "version": 3}))
    assert core.model.run == (100, 10) and core.status_detail()["model_version"] == 3


def test_after_a_restart_the_next_weights_are_taken_whatever_their_version():
    core = build_core(Settings(robot=ROBOT))
    weights, _ = _weights(core, version=7, seed=1)
    _step(core, weights)
    assert _step(core, _frame(5, 60_000_000_000))
    assert _step(core, _frame(0, 0))  # the mission is replayed from the start: so is its training run
    _step(core, weights.model_copy(update={"version": 1}))
    assert core.status_detail()["model_version"] == 1


def test_a_message_it_does_not_read_is_an_error(core):
    stray = sample(DensePrediction)
    with pytest.raises(TypeError, match="inference does not read DensePrediction"):
        core.step(Envelope(t.CAMERA, ROBOT, stray))
