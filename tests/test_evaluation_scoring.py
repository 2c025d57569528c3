"""The mission scorer and the paper's range-based error, on hand-made messages."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evaluation.confidence_ablation import AblationCurve, run_confidence_ablation
from evaluation.mission_report import _json_value
from evaluation.mission_scorer import MissionScorer, iou, scored_prediction
from evaluation.range_error import friction_range_error
from proto import messages as m
from proto import topics as t
from proto.arrays import NDArray
from services.self_supervision.graph_store import GraphStore
from shared.service_core import Envelope
from tests.message_samples import sample


def _h(stamp, seq=0):
    return m.Header(stamp_ns=stamp, seq=seq, source="test")


def test_range_error_follows_the_paper():
    truth = np.array([0.05, 0.05, 0.9, 0.9, 0.9])
    pred = np.array([0.1, 0.5, 0.6, 0.2, 1.0])
    np.testing.assert_allclose(friction_range_error(pred, truth), [0.0, 0.3, 0.0, 0.1, 0.0])
    # A truth in neither range (mud, snow at 0.25) is its own: a perfect prediction scores 0.
    gap = np.array([0.25, 0.25, 0.25, 0.2, 0.3])
    np.testing.assert_allclose(friction_range_error(np.array([0.25, 0.2, 0.9, 0.0, 1.0]), gap), [0, 0.05, 0.65, 0, 0])


def test_stood_on_counts_contacts_within_one_segment_as_the_decoder_does():
    s = MissionScorer()
    base = sample(m.Proprioception)
    gt = m.GroundTruthFeet(header=_h(0), friction=[0.8] * 4, stiffness=[5] * 4, material_id=[3, 2, 2, 2])
    # FL touches material 3 at every step, but the robot is placed anew at the second, whose truth
    # never comes.
    for stamp, start in ((10, False), (20, True), (30, False), (40, False), (50, False)):
        if stamp != 20:
            s.observe(_env(t.GT_FEET, gt.model_copy(update={"header": _h(stamp)})))
        proprio = {"header": _h(stamp), "foot_contact": [True, False, False, False], "segment_start": start}
        s.observe(_env(t.PROPRIOCEPTION, base.model_copy(update=proprio)))
        if stamp == 40:
            assert 3 not in s.visited  # two matched steps of this segment: not yet stable
    assert s.visited == {3: 50}


def test_a_prediction_that_is_not_a_number_scores_the_worst_error():
    truth = np.array([0.05, 0.9, 0.9])
    pred = np.array([np.nan, np.inf, 0.95])
    np.testing.assert_allclose(friction_range_error(pred, truth), [0.8, 0.3, 0.0])  # never inside a range
    np.testing.assert_allclose(scored_prediction(pred, truth, "friction"), [1.0, 0.0, 0.95])
    np.testing.assert_allclose(
        scored_prediction(np.array([np.nan, np.nan]), np.array([2.0, 8.0]), "stiffness"), [10, 1]
    )


def test_iou():
    a = np.array([[1, 1, 0, 0]], bool)
    b = np.array([[0, 1, 1, 0]], bool)
    assert iou(a, b) == 1 / 3 and iou(a, a) == 1.0
    assert np.isnan(iou(a & False, b & False)), "nothing known, nothing confident: no IoU, not a perfect one"


def _env(topic, msg):
    return Envelope(topic, "robot0", msg)


def test_scorer_matches_by_stamp_and_seq_and_scores_against_visited_materials():
    s = MissionScorer(sample_every_s=0.0)
    base = sample(m.Proprioception)
    proprio = base.model_copy(update={"header": _h(20), "foot_contact": [True, False, False, False]})
    gt = m.GroundTruthFeet(
        header=_h(20), friction=[0.8, 0.8, 0.8, 0.8], stiffness=[5, 5, 5, 5], material_id=[1, 2, 2, 2]
    )
    est = m.DecoderEstimate(
        header=_h(20),
        friction=[0.7, 0.8, 0.8, 0.8],
        stiffness=[5, 5, 5, 7],
        valid=True,
        gate_friction=[0.5] * 4,
        gate_stiffness=[0.5] * 4,
    )
    # Another robot's truth at the same stamp, first: not this robot's, so not scored.
    elsewhere = gt.model_copy(update={"friction": [0.1] * 4})
    s.observe(Envelope(t.GT_FEET, "robot1", elsewhere))
    for topic, msg in ((t.DECODER_ESTIMATE, est), (t.PROPRIOCEPTION, proprio), (t.GT_FEET, gt)):
        s.observe(_env(topic, msg))
    assert s.other_robots == {"robot1"}
    # An estimate the decoder marks invalid (its window still filling) is not scored.
    invalid = est.model_copy(update={"header": _h(15), "friction": [0.0] * 4, "valid": False})
    for topic, msg in ((t.DECODER_ESTIMATE, invalid), (t.GT_FEET, gt.model_copy(update={"header": _h(15)}))):
        s.observe(_env(topic, msg))
    mae = s.decoder_mae()
    assert abs(mae["friction"]["FR"] - 0.1) < 1e-6 and mae["friction"]["FL"] < 1e-6
    assert abs(mae["stiffness"]["overall"] - 0.5) < 1e-6
    assert s.visited == {}  # one step of contact is not yet a stable foothold
    # FL brushes material 2 for one step; FR stays on material 1 for two more steps.
    for stamp, contact in ((25, [True, True, False, False]), (30, [True, False, False, False])):
        s.observe(_env(t.GT_FEET, gt.model_copy(update={"header": _h(stamp)})))
        s.observe(_env(t.PROPRIOCEPTION, proprio.model_copy(update={"header": _h(stamp), "foot_contact": contact})))
    assert s.visited == {1: 30}  # stable contact (3 of the last 5 steps, in contact now) visits
    # One foothold label, 0.1 on material 1: the constant the range error is compared with.
    label = sample(m.FootholdLabel).model_copy(update={"header": _h(30), "foot": 0, "friction": 0.1})
    s.observe(_env(t.FOOTHOLD, label))

    # A 4x4 camera frame: left half material 1 (visited), right half material 2, top row scenery.
    material = np.array([[-1, -1, -1, -1], [1, 1, 2, 2], [1, 1, 2, 2], [1, 1, 2, 2]], np.int32)
    friction = np.where(material >= 0, 0.8, np.nan).astype(np.float32)
    cam = m.CameraModel(width=4, height=4, fx=4, fy=4, cx=1.5, cy=1.5, T_world_camera=list(np.eye(4).ravel()))
    frame = sample(m.CameraFrame, size=4).model_copy(update={"header": _h(40, seq=7), "camera": cam})
    gt_img = m.GroundTruthImage(
        header=_h(40),
        frame_seq=7,
        friction=NDArray.from_numpy(friction),
        stiffness=NDArray.from_numpy(np.full((4, 4), 5, np.float32)),
        material_id=NDArray.from_numpy(material),
    )
    confident = np.zeros((4, 4), np.uint8)
    confident[1:, :2] = 1
    confident[1, 2] = 1  # one false positive
    pred = m.DensePrediction(
        header=_h(40),
        frame_seq=7,
        friction=NDArray.from_numpy(np.full((4, 4), 0.7, np.float32)),
        stiffness=NDArray.from_numpy(np.full((4, 4), 5, np.float32)),
        confidence=NDArray.from_numpy(confident),
        confidence_baseline=NDArray.from_numpy(np.zeros((4, 4), np.uint8)),
        reconstruction_error=NDArray.from_numpy(np.zeros((4, 4), np.float32)),
        camera=cam,
        model_version=1,
        threshold=0.1,
    )
    for topic, msg in ((t.DENSE_PREDICTION, pred), (t.GT_IMAGE, gt_img), (t.CAMERA, frame)):
        s.observe(_env(topic, msg))
    assert len(s.frames) == 1
    f = s.frames[0]
    assert abs(f.iou_gmm - 6 / 7) < 1e-6 and f.iou_baseline == 0.0
    # The weights' message came after the prediction made with them: the frame's step follows it.
    s.observe(_env(t.WEIGHTS, sample(m.ModelWeights).model_copy(update={"version": 1, "step": 2})))
    assert f.training_step == 2 and s.samples[0].training_step == 2
    # The overlay's image is sampled at the prediction's pixels as the truth is (here the same grid).
    np.testing.assert_array_equal(s.samples[0].image_at_prediction, frame.image.to_numpy())
    assert abs(f.friction_error - 0.1) < 1e-6 and f.friction_range_error == 0.0
    # The constant 0.1 lies 0.2 below GROUND, where every scored truth is.
    assert f.friction_range_error_constant == pytest.approx(0.2)
    assert s.range_scene_pixels == {"WB": 0, "between": 0, "GROUND": 7}
    assert s.floor_frames == 1
    assert s.floor_weights == pytest.approx({(1, np.float32(0.8).item()): 6 / 7, (2, np.float32(0.8).item()): 1 / 7})
    assert s.vision_summary()["friction_appearance_floor"] == 0.0  # one friction per material
    assert len(s.samples) == 1
    # A network gone wrong (NaN) on GROUND-like 0.4, where the farthest physical value, 1.0, lies
    # inside GROUND's range: it must still err by the most a prediction can, not by nothing.
    nan_pred = pred.model_copy(
        update={"header": _h(60), "frame_seq": 8, "friction": NDArray.from_numpy(np.full((4, 4), np.nan, np.float32))}
    )
    gt_04 = gt_img.model_copy(
        update={"header": _h(60), "frame_seq": 8, "friction": NDArray.from_numpy(np.where(material >= 0, 0.4, np.nan))}
    )
    frame_8 = frame.model_copy(update={"header": _h(60, seq=8)})
    for topic, msg in ((t.DENSE_PREDICTION, nan_pred), (t.GT_IMAGE, gt_04), (t.CAMERA, frame_8)):
        s.observe(_env(topic, msg))
    assert s.frames[1].friction_range_error == pytest.approx(0.3) and s.frames[1].friction_error == pytest.approx(0.6)
    summary = s.vision_summary()
    assert summary["friction_range_pixels"] == {"WB": 0, "between": 0, "GROUND": 14}
    assert summary["iou_gmm_per_15s"] == [round(6 / 7, 3)]  # both frames in the first 15 s


@pytest.mark.parametrize("size", [(240, 320), (224, 224), (100, 150)])
def test_each_prediction_pixel_is_scored_against_the_full_resolution_pixel_its_ray_hits(size):
    from evaluation.mission_scorer import truth_at_prediction_pixels
    from services.inference.features import Geometry

    # Frames resized (short side to 224), centre-cropped and downscaled to 56 as inference does: a
    # plain rescale of the grid would ignore the crop and the pixel centres.
    h, w = size
    full = m.CameraModel(
        width=w, height=h, fx=250, fy=240, cx=w / 2 + 1.3, cy=h / 2 - 1.4, T_world_camera=list(np.eye(4).ravel())
    )
    g = Geometry.of(h, w, resize=224, crop=224, out=56)
    pred = g.camera(full)
    rows, cols = truth_at_prediction_pixels(pred, full, (h, w))
    assert rows.shape == (56, 1) and cols.shape == (1, 56)
    # Where each output pixel's centre lies in the full image: undo the downscale, crop and resize.
    centres = (np.arange(56) + 0.5) * g.crop / g.out - 0.5
    u = (centres + g.x0 + 0.5) * g.in_w / g.resized_w - 0.5
    v = (centres + g.y0 + 0.5) * g.in_h / g.resized_h - 0.5
    assert np.abs(cols.ravel() - u).max() <= 0.5 + 1e-9 and np.abs(rows.ravel() - v).max() <= 0.5 + 1e-9


def _frame_of_material(stamp, seq):
    """A 4x4 frame all of material 1, predicted confident everywhere."""
    cam = m.CameraModel(width=4, height=4, fx=4, fy=4, cx=1.5, cy=1.5, T_world_camera=list(np.eye(4).ravel()))
    ones = NDArray.from_numpy(np.ones((4, 4), np.float32))
    frame = sample(m.CameraFrame, size=4).model_copy(update={"header": _h(stamp, seq=seq), "camera": cam})
    gt = m.GroundTruthImage(
        header=_h(stamp),
        frame_seq=seq,
        friction=ones,
        stiffness=ones,
        material_id=NDArray.from_numpy(np.full((4, 4), 1, np.int32)),
    )
    pred = m.DensePrediction(
        header=_h(stamp),
        frame_seq=seq,
        friction=ones,
        stiffness=ones,
        confidence=NDArray.from_numpy(np.ones((4, 4), np.uint8)),
        confidence_baseline=NDArray.from_numpy(np.ones((4, 4), np.uint8)),
        reconstruction_error=NDArray.from_numpy(np.zeros((4, 4), np.float32)),
        camera=cam,
        model_version=0,
        threshold=0.1,
    )
    return [_env(t.DENSE_PREDICTION, pred), _env(t.GT_IMAGE, gt), _env(t.CAMERA, frame)]


def test_a_material_is_in_distribution_only_in_frames_from_when_it_was_first_stood_on():
    s = MissionScorer()
    base = sample(m.Proprioception)
    gt = m.GroundTruthFeet(header=_h(0), friction=[0.8] * 4, stiffness=[5] * 4, material_id=[1, 2, 2, 2])
    for stamp in (30, 40, 50):  # FL on material 1: a stable foothold from stamp 50
        s.observe(_env(t.GT_FEET, gt.model_copy(update={"header": _h(stamp)})))
        contact = {"header": _h(stamp), "foot_contact": [True, False, False, False]}
        s.observe(_env(t.PROPRIOCEPTION, base.model_copy(update=contact)))
    assert s.visited == {1: 50}
    # The frame of stamp 40 is scored late (after the visit): the robot had not stood there yet.
    for seq, stamp in enumerate((40, 50, 60)):
        for envelope in _frame_of_material(stamp, seq):
            s.observe(envelope)
    assert [f.in_distribution_fraction for f in s.frames] == [0.0, 1.0, 1.0]  # at or after the visit: in
    assert [f.iou_gmm for f in s.frames] == [0.0, 1.0, 1.0]


def test_appearance_floor_is_the_spread_of_truth_within_each_material():
    from evaluation.mission_scorer import appearance_floor

    # Material 1: patches of 0.4 and 0.6 (mean 0.5), one pixel each; material 2: one patch.
    # One frame's pixel shares: material 1 at 0.4 and 0.6 a quarter each, material 2 half.
    assert abs(appearance_floor({(1, 0.4): 0.25, (1, 0.6): 0.25, (2, 0.9): 0.5}, 1) - 0.05) < 1e-12
    # The median, not the mean: 0.6 on three pixels of four, 1.0 on one; predicting 0.6 errs by 0.1.
    assert abs(appearance_floor({(0, 0.6): 0.75, (0, 1.0): 0.25}, 1) - 0.1) < 1e-12
    # Weighted as the confident error is: two frames count alike, whatever their pixel counts.
    assert abs(appearance_floor({(0, 0.2): 1.0, (0, 0.8): 1.0}, 2) - 0.3) < 1e-12
    assert appearance_floor({}, 0) is None


def test_ablation_curve_reads_the_iou_of_the_weights_served_at_a_step():
    curve = AblationCurve(
        steps=[2, 4, 6],
        iou_gmm=[0.5, 0.85, 0.9],
        iou_baseline=[0.4, 0.5, 0.81],
        gmm_fallback_share=[1.0, 1 / 3, 0.0],
        images=3,
        training_images=3,
        nodes_without_truth=0,
        frames=[10, 20, 30],
        node_frames=[5, 10, 15, 20, 25, 30],
        materials=[0, 7],
    )
    assert curve.at_step(1) is None  # no weights published yet
    assert (
        curve.at_step(5) == 0.85 and curve.at_step(5, "baseline") == 0.5 and curve.at_step(5, "gmm_fallback") == 1 / 3
    )
    assert curve.step_staying_at(0.8) == 4 and curve.step_staying_at(0.8, "baseline") == 6
    assert curve.step_staying_at(0.95) is None
    dips = AblationCurve(
        **{**curve.__dict__, "steps": [2, 4, 6, 8], "iou_gmm": [0.85, 0.7, 0.82, 0.9], "gmm_fallback_share": [0] * 4}
    )
    assert dips.step_staying_at(0.8) == 6, "from the step after which it stays, not its first crossing"
    assert curve.at_step(20) is None  # the run stopped at step 6
    assert curve.at_step(6) == 0.9 and curve.summary()["iou_gmm_final"] == 0.9
    assert curve.summary()["gmm_fallback_share_mean"] == pytest.approx(4 / 9)


def test_ablation_on_a_graph_without_supervision_trains_nothing(tmp_path):
    GraphStore(tmp_path / "graph.sqlite").close()
    curve = run_confidence_ablation(tmp_path / "graph.sqlite", {}, {0}, steps=4)
    assert curve.images == 0 and curve.steps == [] and curve.materials == []
    assert curve.summary()["iou_gmm_at_step_20"] is None


def test_ablation_holds_out_every_second_node_or_the_older_half_never_the_newest():
    from types import SimpleNamespace

    from evaluation.confidence_ablation import held_out_nodes

    nodes = [SimpleNamespace(id=i) for i in range(7)]
    assert [n.id for n in held_out_nodes(nodes, 6, "alternate")] == [1, 3, 5]
    assert [n.id for n in held_out_nodes(nodes, 6, "contiguous")] == [0, 1, 2]
    assert [n.id for n in held_out_nodes(nodes[:2], 1, "alternate")] == [], "the newest stays in the graph"
    with pytest.raises(ValueError):
        run_confidence_ablation(Path("unused.sqlite"), {}, set(), hold_out="random")


def test_the_mission_report_writes_plain_json():
    value = {
        "iou": np.float32(0.5),
        "frames": [{"error": float("nan")}, {"error": np.float64(np.inf)}],
        "n": np.int64(3),
    }
    assert json.loads(json.dumps(_json_value(value), allow_nan=False)) == {
        "iou": 0.5,
        "frames": [{"error": None}, {"error": None}],
        "n": 3,
    }


def test_a_stage_after_the_mission_that_fails_is_recorded_and_the_demo_goes_on(capsys):
    from evaluation.mission_demo import after_the_mission

    failed: dict[str, str] = {}
    assert after_the_mission("abl1", lambda: 1 / 0, failed) is None
    assert failed == {"abl1": "ZeroDivisionError: division by zero"}
    assert "abl1 failed, the report is written without it" in capsys.readouterr().err
    assert after_the_mission("decoder scenarios", lambda: {"whiteboard": 1}, failed) == {"whiteboard": 1}
    assert list(failed) == ["abl1"]


@pytest.mark.parametrize("duration", ["-5", "0", "nan", "inf"])
def test_the_demo_refuses_a_duration_no_mission_can_run(duration, capsys):
    from evaluation.mission_demo import argument_parser

    with pytest.raises(SystemExit) as exit_:
        argument_parser().parse_args(["--duration", duration])
    assert exit_.value.code == 2
    assert f"argument --duration: {duration}: must be a number above 0" in capsys.readouterr().err


def test_scoring_ends_where_the_simulator_starts_over():
    from evaluation.mission_demo import MissionObserver
    from proto import keys
    from shared.bus import InMemoryBus
    from shared.codec import encode

    bus, scorer = InMemoryBus(), MissionScorer()
    observer = MissionObserver(bus, scorer)
    proprio = sample(m.Proprioception)
    for stamp_s in (*np.arange(0.0, 5.0, 0.5), 0.0, 0.5):  # a relaunched simulator counts from 0 again
        msg = proprio.model_copy(update={"header": _h(int(stamp_s * 1e9))})
        bus.put(keys.key(t.PROPRIOCEPTION, "robot0"), encode(msg), t.PROPRIOCEPTION.qos)
    assert observer.simulator_restarted_at_s == 4.5 and observer.sim_time_s == 4.5
    assert len(observer.arrivals[t.PROPRIOCEPTION.name]) == 10  # the new run's messages are not scored
    # Rates end at the old run's last step, not when the mission loop noticed.
    assert observer.last_proprioception_at == observer.arrivals[t.PROPRIOCEPTION.name][-1]
    observer.close()


def test_another_robots_clock_is_not_the_scored_robots():
    from evaluation.mission_demo import MissionObserver
    from proto import keys
    from shared.bus import InMemoryBus
    from shared.codec import encode

    bus, scorer = InMemoryBus(), MissionScorer()
    observer = MissionObserver(bus, scorer)
    proprio = sample(m.Proprioception)
    for robot, stamp_s in (*(("robot0", s) for s in np.arange(0.0, 10.0, 0.5)), ("robot1", 1.0), ("robot1", 60.0)):
        msg = proprio.model_copy(update={"header": _h(int(stamp_s * 1e9))})
        bus.put(keys.key(t.PROPRIOCEPTION, robot), encode(msg), t.PROPRIOCEPTION.qos)
    # robot1, behind and then ahead of robot0, neither restarts the mission nor moves its clock.
    assert observer.simulator_restarted_at_s is None and observer.sim_time_s == 9.5
    assert len(observer.arrivals[t.PROPRIOCEPTION.name]) == 20 and scorer.other_robots == {"robot1"}
    observer.close()


def test_a_run_folder_that_holds_a_mission_is_refused(tmp_path):
    from evaluation import run_folder
    from evaluation.mission_demo import run_mission

    run_folder.graph_store(tmp_path).parent.mkdir(parents=True, exist_ok=True)
    run_folder.graph_store(tmp_path).write_bytes(b"")  # its store would be resumed, its truth maps replaced
    with pytest.raises(FileExistsError, match="holds a mission already"):
        run_mission(tmp_path, duration_s=1.0)


def test_iou_per_period_counts_from_the_first_frame_and_leaves_out_a_sliver_at_the_end():
    from evaluation.mission_scorer import FrameScore

    def frame(t_s, iou_gmm):
        return FrameScore(
            stamp_ns=int(t_s * 1e9),
            frame_seq=0,
            model_version=1,
            training_step=1,
            iou_gmm=iou_gmm,
            iou_baseline=0.0,
            friction_error=0.0,
            friction_range_error=0.0,
            friction_range_error_constant=0.0,
            friction_error_vs_labels=0.0,
            stiffness_error=0.0,
            confident_fraction=0.0,
            in_distribution_fraction=0.0,
        )

    s = MissionScorer()
    s.frames = [frame(t, v) for t, v in ((2, 0.5), (10, np.nan), (17, 0.7), (20, 0.9), (32.01, 0.1))]
    assert s._iou_per_period(s.frames, 15.0) == [0.5, 0.8]  # NaN left out; 32 s is 0.01 s into a third
    s.frames.append(frame(42, 0.3))
    assert s._iou_per_period(s.frames, 15.0) == [0.5, 0.8, 0.2]  # 10 of its 15 s: a period of its own


@pytest.mark.parametrize(
    ("stopped", "restarted_at_s", "ruled_out"),
    [
        ("duration", None, set()),
        ("wall_clock_limit", None, set()),
        ("cannot_start", None, {"abl1", "decoder scenarios"}),
        ("interrupted", None, {"abl1", "decoder scenarios"}),
        ("simulator_restarted", 12.0, {"abl1"}),
        ("wall_clock_limit", 12.0, {"abl1"}),  # both at once: the graph still mixes two runs
    ],
)
def test_the_way_a_mission_ended_decides_the_stages_after_it(stopped, restarted_at_s, ruled_out):
    from evaluation.mission_demo import stages_ruled_out

    assert set(stages_ruled_out({"stopped": stopped, "simulator_restarted_at_s": restarted_at_s})) == ruled_out


def test_the_demo_beside_a_running_stack_exits_2_and_writes_nothing(tmp_path, monkeypatch, capsys):
    from evaluation import mission_demo
    from shared.launcher import PortTaken
    from shared.service_table import EXIT_CANNOT_START

    def taken(**_kwargs):
        raise PortTaken("port 7451 (simulator) already taken")

    monkeypatch.setattr(mission_demo, "Launcher", taken)
    out = tmp_path / "run"
    assert mission_demo.main(["--out", str(out), "--duration", "5"]) == EXIT_CANNOT_START
    assert "make demo: cannot start: port 7451 (simulator) already taken" in capsys.readouterr().err
    assert not out.exists()
