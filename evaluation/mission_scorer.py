"""Scores a running mission against the simulator's ground truth (evaluation only).

Pure logic: `observe(envelope)` takes what the stack publishes (predictions, estimates,
weights) and what only evaluation reads (gt_feet, gt_image), matched by stamp and frame seq.

- decoder: online friction and stiffness MAE per foot, estimates against gt_feet of the same stamp;
- vision: the confidence mask's IoU against the ground-truth in-distribution mask — pixels of
  materials the robot has stood on (stable contact, the decoder's foothold rule) before the
  frame; scenery and unvisited materials are out of distribution — for the GMM threshold and
  for the WVN Gaussian baseline; and the dense friction error on confident terrain pixels: the
  paper's range-based error (its `tab:dense_pred_err` metric), the absolute error against the
  truth (bounded below by the decoder's own error, since vision learns the decoder's labels),
  the absolute error against the mean decoder label of the pixel's material (what vision itself
  adds), and the appearance floor: the error, on the same pixels and weighted alike, of the best
  single friction per material over the mission (its weighted median), the best a prediction
  from looks alone can do, since patches of one material look alike but each has its own friction.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from evaluation.range_error import friction_range_error, friction_range_of
from proto import messages as m
from proto.messages import FOOT_NAMES, PHYSICAL_RANGE
from services.decoder.stable_contact import MIN_IN, WINDOW, stable_contact
from shared.service_core import Envelope
from shared.settings import DEFAULT_ROBOT

KEEP = 64  # frames / stamps kept while waiting for their partner message
# Ground-truth material maps kept for the offline `abl1` run on the mission's graph: 10 minutes
# of frames at 5 Hz, more than 40 nodes 1 m apart span at walking speed (older nodes are
# reported as nodes without truth).
MATERIAL_MAPS_KEPT = 3000


@dataclass
class FrameScore:
    stamp_ns: int
    frame_seq: int
    model_version: int
    training_step: int
    iou_gmm: float
    iou_baseline: float
    friction_error: float  # mean |pred - truth| on confident terrain pixels (NaN if none)
    friction_range_error: float  # the paper's range-based error on the same pixels
    # The same error of one constant, the mean of the decoder's labels so far: what reading no image scores.
    friction_range_error_constant: float
    friction_error_vs_labels: float  # |pred - mean decoder label of the pixel's material|
    stiffness_error: float
    confident_fraction: float
    in_distribution_fraction: float


@dataclass
class SampleFrame:
    frame_seq: int
    training_step: int
    image: np.ndarray
    image_at_prediction: np.ndarray  # the image at the prediction's pixels, sampled as the truth is
    friction: np.ndarray
    confidence: np.ndarray
    truth_in_distribution: np.ndarray
    iou: float


def scored_prediction(pred: np.ndarray, truth: np.ndarray, parameter: str) -> np.ndarray:
    """The prediction as scored: where it is not a number, the physical value farthest from the
    truth, so a broken network cannot drop out of an error's mean (or sit inside a range)."""
    lo, hi = PHYSICAL_RANGE[parameter]
    return np.where(np.isfinite(pred), pred, np.where(truth - lo < hi - truth, hi, lo))


def iou(mask: np.ndarray, truth: np.ndarray) -> float:
    """NaN when both are empty (nothing known in view, nothing confident): no overlap to score,
    and counting it as 1 would flatter a mean."""
    union = np.logical_or(mask, truth).sum()
    if union == 0:
        return float("nan")
    return float(np.logical_and(mask, truth).sum() / union)


def finite_mean(values) -> float:
    """The mean of the finite values (an IoU of NaN is no IoU); NaN if there are none."""
    scored = [v for v in values if np.isfinite(v)]
    return float(np.mean(scored)) if scored else float("nan")


def _bounded_put(d: OrderedDict, key, value, limit: int = KEEP) -> None:
    d[key] = value
    while len(d) > limit:
        d.popitem(last=False)


def truth_at_prediction_pixels(camera_pred: m.CameraModel, camera_full: m.CameraModel, shape: tuple[int, int]):
    """Row and column indices into the full-resolution image for every prediction pixel centre."""
    h, w = camera_pred.height, camera_pred.width
    u = (np.arange(w) - camera_pred.cx) / camera_pred.fx * camera_full.fx + camera_full.cx
    v = (np.arange(h) - camera_pred.cy) / camera_pred.fy * camera_full.fy + camera_full.cy
    cols = np.clip(np.rint(u).astype(int), 0, shape[1] - 1)
    rows = np.clip(np.rint(v).astype(int), 0, shape[0] - 1)
    return np.ix_(rows, cols)


def in_distribution(material: np.ndarray, known) -> np.ndarray:
    """The truth of the confidence mask: pixels of the `known` materials (scenery never is)."""
    return np.isin(material, sorted(known)) & (material >= 0)


def appearance_floor(weights: dict[tuple[int, float], float], frames: int) -> float | None:
    """The least per-frame mean |truth - c(material)| over `frames` frames that one friction per
    material can reach, weighted as the confident error is (a mean of per-frame means): `weights`
    holds, per (material, true friction), the sum over frames of its share of the frame's pixels.
    The best constant is each material's weighted median (a mean would minimise squares). A patch
    has one friction, so the table is small however many frames were scored."""
    if not frames or not weights:
        return None
    keys = np.array(list(weights), dtype=float)
    w = np.array(list(weights.values()), dtype=float)
    material, truth = keys[:, 0], keys[:, 1]
    error = 0.0
    for mid in np.unique(material):
        t, tw = truth[material == mid], w[material == mid]
        order = np.argsort(t)
        cumulative = np.cumsum(tw[order])
        median = t[order][np.searchsorted(cumulative, cumulative[-1] / 2)]
        error += float(np.sum(tw * np.abs(t - median)))
    return error / frames


@dataclass
class MissionScorer:
    sample_every_s: float = 20.0
    # One robot's mission: messages are matched by stamp and frame seq, which robots share.
    robot: str = DEFAULT_ROBOT
    other_robots: set[str] = field(default_factory=set)  # heard, not scored
    frames: list[FrameScore] = field(default_factory=list)
    samples: list[SampleFrame] = field(default_factory=list)
    decoder_abs_error: dict[str, list[np.ndarray]] = field(default_factory=lambda: {"friction": [], "stiffness": []})
    decoder_series: list[tuple[int, list[float], list[float], list[float], list[float]]] = field(default_factory=list)
    visited: dict[int, int] = field(default_factory=dict)  # material id -> first stamp stood on
    weights_step: dict[int, int] = field(default_factory=lambda: {0: 0})
    training: list[m.TrainingStats] = field(default_factory=list)
    graph: m.GraphStats | None = None
    status: dict[str, m.ServiceStatus] = field(default_factory=dict)
    footholds: int = 0
    label_sums: dict[int, list[float]] = field(default_factory=dict)  # material -> [friction sum, count]
    # The range error's pixels (confident terrain, trained weights) by the range their truth is in:
    # with no WB pixel the error says nothing of low friction, and with GROUND alone any
    # prediction in (0.3, 1.0) scores 0.
    range_scene_pixels: dict[str, int] = field(default_factory=lambda: {"WB": 0, "between": 0, "GROUND": 0})
    # Confident terrain pixels of frames with trained weights, by (material, true friction).
    floor_weights: dict[tuple[int, float], float] = field(default_factory=dict)  # see appearance_floor
    # Frame seq -> material id at the prediction pixels, the most recent MATERIAL_MAPS_KEPT frames.
    material_maps: OrderedDict[int, np.ndarray] = field(default_factory=OrderedDict)

    def __post_init__(self) -> None:
        self._step_unknown: dict[int, list] = {}  # version -> frames scored before its weights message
        self._weights_seen = {0}  # versions whose weights message came (0: the untrained network)
        self._gt_feet: OrderedDict[int, m.GroundTruthFeet] = OrderedDict()
        self._contacts: OrderedDict[int, list[bool]] = OrderedDict()
        self._segment_ns = 0  # the newest segment start heard
        self._estimates: OrderedDict[int, m.DecoderEstimate] = OrderedDict()
        self._gt_images: OrderedDict[int, m.GroundTruthImage] = OrderedDict()
        self._cameras: OrderedDict[int, m.CameraFrame] = OrderedDict()
        self._predictions: OrderedDict[int, m.DensePrediction] = OrderedDict()
        self._labels: OrderedDict[int, list[m.FootholdLabel]] = OrderedDict()
        self._last_sample_ns = -(10**18)
        self._recent_contacts: deque[tuple[int, np.ndarray]] = deque(maxlen=WINDOW)

    # --- input -----------------------------------------------------------------------------

    def observe(self, envelope: Envelope) -> None:
        if envelope.robot != self.robot:
            self.other_robots.add(envelope.robot)
            return
        msg = envelope.message
        stamp = msg.header.stamp_ns
        if isinstance(msg, m.Proprioception):
            _bounded_put(self._contacts, stamp, list(msg.foot_contact))
            if msg.segment_start:  # noted on arrival: its truth may never come
                self._segment_ns = max(self._segment_ns, stamp)
            self._match_feet(stamp)
        elif isinstance(msg, m.GroundTruthFeet):
            _bounded_put(self._gt_feet, stamp, msg)
            self._match_feet(stamp)
        elif isinstance(msg, m.DecoderEstimate):
            _bounded_put(self._estimates, stamp, msg)
            self._match_feet(stamp)
        elif isinstance(msg, m.FootholdLabel):
            self.footholds += 1
            self._labels.setdefault(stamp, []).append(msg)
            while len(self._labels) > KEEP:
                self._labels.popitem(last=False)
            self._match_feet(stamp)
        elif isinstance(msg, m.CameraFrame):
            _bounded_put(self._cameras, msg.header.seq, msg)
            self._match_frame(msg.header.seq)
        elif isinstance(msg, m.GroundTruthImage):
            _bounded_put(self._gt_images, msg.frame_seq, msg)
            self._match_frame(msg.frame_seq)
        elif isinstance(msg, m.DensePrediction):
            _bounded_put(self._predictions, msg.frame_seq, msg)
            self._match_frame(msg.frame_seq)
        elif isinstance(msg, m.ModelWeights):
            self._version_step(msg.version, msg.step)
        elif isinstance(msg, m.TrainingStats):
            self.training.append(msg)
            # The first stats naming a version are its publishing step's: a stand-in until its
            # weights message comes.
            self.weights_step.setdefault(msg.model_version, msg.step)
        elif isinstance(msg, m.GraphStats):
            self.graph = msg
        elif isinstance(msg, m.ServiceStatus):
            self.status[msg.service] = msg

    # --- decoder ---------------------------------------------------------------------------

    def _match_feet(self, stamp: int) -> None:
        gt = self._gt_feet.get(stamp)
        if gt is None:
            return
        for label in self._labels.pop(stamp, []):
            sums = self.label_sums.setdefault(gt.material_id[label.foot], [0.0, 0])
            sums[0] += label.friction
            sums[1] += 1
        contact = self._contacts.get(stamp)
        # Stood on = stable contact, the decoder's foothold rule at its defaults (a foot brushing
        # a patch edge does not visit that material), counted within the segment as the
        # decoder's window is. Each stamp is matched once.
        if contact is not None and (not self._recent_contacts or stamp > self._recent_contacts[-1][0]):
            self._recent_contacts.append((stamp, np.asarray(contact, dtype=bool)))
            in_segment = [c for s, c in self._recent_contacts if s >= self._segment_ns]
            for foot in np.flatnonzero(stable_contact(np.stack(in_segment), MIN_IN) if in_segment else []):
                self.visited.setdefault(gt.material_id[foot], stamp)
        est = self._estimates.pop(stamp, None)
        if est is None or not est.valid:
            return
        self.decoder_abs_error["friction"].append(np.abs(np.subtract(est.friction, gt.friction)))
        self.decoder_abs_error["stiffness"].append(np.abs(np.subtract(est.stiffness, gt.stiffness)))
        self.decoder_series.append(
            (stamp, list(est.friction), list(gt.friction), list(est.stiffness), list(gt.stiffness))
        )

    def decoder_mae(self) -> dict[str, dict[str, float]]:
        out = {}
        for name, errors in self.decoder_abs_error.items():
            if not errors:
                continue
            e = np.stack(errors)
            out[name] = {"overall": float(e.mean()), **{f: float(e[:, i].mean()) for i, f in enumerate(FOOT_NAMES)}}
        return out

    # --- vision ----------------------------------------------------------------------------

    def _match_frame(self, seq: int) -> None:
        pred, gt, cam = self._predictions.get(seq), self._gt_images.get(seq), self._cameras.get(seq)
        if pred is None or gt is None or cam is None:
            return
        del self._predictions[seq], self._gt_images[seq], self._cameras[seq]
        stamp = pred.header.stamp_ns
        material = gt.material_id.to_numpy()
        idx = truth_at_prediction_pixels(pred.camera, cam.camera, material.shape)
        material = material[idx]
        _bounded_put(self.material_maps, seq, material.astype(np.int16), MATERIAL_MAPS_KEPT)
        truth_id = in_distribution(material, [mid for mid, first in self.visited.items() if first <= stamp])
        confident = pred.confidence.to_numpy().astype(bool)
        baseline = pred.confidence_baseline.to_numpy().astype(bool)
        terrain = confident & (material >= 0)
        truth, stiffness_truth = gt.friction.to_numpy()[idx], gt.stiffness.to_numpy()[idx]
        friction = scored_prediction(pred.friction.to_numpy(), truth, "friction")
        stiffness = scored_prediction(pred.stiffness.to_numpy(), stiffness_truth, "stiffness")

        def confident_error(p: np.ndarray, t: np.ndarray) -> tuple[float, np.ndarray]:
            sel = terrain & np.isfinite(t)
            return (float(np.abs(p[sel] - t[sel]).mean()) if sel.any() else float("nan")), sel

        friction_error, sel = confident_error(friction, truth)
        stiffness_error, _ = confident_error(stiffness, stiffness_truth)
        # From the raw prediction: range_error places a non-number in no range (the farthest
        # physical value could lie inside one).
        raw = pred.friction.to_numpy()
        range_err = float(friction_range_error(raw[sel], truth[sel]).mean()) if sel.any() else float("nan")
        labelled = sum(n for _total, n in self.label_sums.values())
        range_constant = float("nan")
        if sel.any() and labelled:
            constant = np.full(int(sel.sum()), sum(total for total, _n in self.label_sums.values()) / labelled)
            range_constant = float(friction_range_error(constant, truth[sel]).mean())
        if pred.model_version > 0:
            for name, in_range in friction_range_of(truth[sel]).items():
                self.range_scene_pixels[name] += int(in_range.sum())
            pairs, counts = np.unique(np.stack((material[sel], truth[sel]), axis=1), axis=0, return_counts=True)
            for (mid, value), share in zip(pairs.tolist(), (counts / max(counts.sum(), 1)).tolist(), strict=True):
                key = (int(mid), value)
                self.floor_weights[key] = self.floor_weights.get(key, 0.0) + share
        label_mean = {mid: total / n for mid, (total, n) in self.label_sums.items()}
        # One lookup per material in view, not per pixel.
        ids, where = np.unique(material, return_inverse=True)
        target = np.array([label_mean.get(int(i), np.nan) for i in ids])[where.ravel()].reshape(material.shape)
        sel = confident & np.isfinite(target)
        label_err = float(np.abs(friction[sel] - target[sel]).mean()) if sel.any() else float("nan")
        step = self.weights_step.get(pred.model_version, 0)  # mended by _version_step if not yet known
        score = FrameScore(
            stamp_ns=stamp,
            frame_seq=seq,
            model_version=pred.model_version,
            training_step=step,
            iou_gmm=iou(confident, truth_id),
            iou_baseline=iou(baseline, truth_id),
            friction_error=friction_error,
            friction_range_error=range_err,
            friction_range_error_constant=range_constant,
            friction_error_vs_labels=label_err,
            stiffness_error=stiffness_error,
            confident_fraction=float(confident.mean()),
            in_distribution_fraction=float(truth_id.mean()),
        )
        self.frames.append(score)
        scored = [score]
        if stamp - self._last_sample_ns >= self.sample_every_s * 1e9 and pred.model_version > 0:
            self._last_sample_ns = stamp
            image = cam.image.to_numpy()
            scored.append(
                SampleFrame(
                    seq,
                    step,
                    image.copy(),
                    image[idx],
                    pred.friction.to_numpy().copy(),
                    confident,
                    truth_id,
                    score.iou_gmm,
                )
            )
            self.samples.append(scored[-1])
        if pred.model_version not in self._weights_seen:
            # The prediction came before its weights message reached us (real time): the step
            # is filled in when it does.
            self._step_unknown.setdefault(pred.model_version, []).extend(scored)

    def _version_step(self, version: int, step: int) -> None:
        self.weights_step[version] = step
        self._weights_seen.add(version)
        for frame in self._step_unknown.pop(version, []):
            frame.training_step = step

    @property
    def floor_frames(self) -> int:
        """Frames in the appearance floor: those of trained weights with confident terrain (whose
        error is therefore finite), each weighing one."""
        return sum(bool(np.isfinite(f.friction_error)) for f in self.trained_frames())

    def trained_frames(self) -> list[FrameScore]:
        return [f for f in self.frames if f.model_version > 0]

    def _iou_per_period(self, frames: list[FrameScore], period_s: float) -> list[float | None]:
        """Mean GMM IoU of `frames` in each `period_s` of data time from the first frame scored (None
        for a period without a scored frame); a last period the frames span less than half of is
        left out (a 180 s mission's frames at 180 s are not a period of their own)."""
        if not frames:
            return []
        start = self.frames[0].stamp_ns
        bins: dict[int, list[float]] = {}
        for f in frames:
            bins.setdefault(int((f.stamp_ns - start) / 1e9 // period_s), []).append(f.iou_gmm)
        span_s = (frames[-1].stamp_ns - start) / 1e9
        periods = int(span_s // period_s) + (span_s % period_s >= period_s / 2)
        means = [finite_mean(bins.get(i, [])) for i in range(max(periods, 1))]
        return [round(v, 3) if np.isfinite(v) else None for v in means]

    def vision_summary(self) -> dict[str, float | int | None]:
        trained = self.trained_frames()
        late = trained[len(trained) // 2 :]

        def mean(values):  # None, not NaN, in the summary's plain JSON
            value = finite_mean(values)
            return value if np.isfinite(value) else None

        # The IoU the model reaches by learning step 20: frames served by weights of steps 16-25.
        around_20 = [f.iou_gmm for f in trained if 15 < f.training_step <= 25]
        around_20_baseline = [f.iou_baseline for f in trained if 15 < f.training_step <= 25]
        return {
            "frames_scored": len(self.frames),
            "frames_with_trained_model": len(trained),
            "iou_gmm_mean": mean(f.iou_gmm for f in trained),
            "iou_baseline_mean": mean(f.iou_baseline for f in trained),
            "iou_gmm_second_half": mean(f.iou_gmm for f in late),
            "iou_baseline_second_half": mean(f.iou_baseline for f in late),
            "friction_range_error_confident": mean(f.friction_range_error for f in trained),
            "friction_range_error_constant_label": mean(f.friction_range_error_constant for f in trained),
            "friction_range_pixels": dict(self.range_scene_pixels),
            "friction_error_confident": mean(f.friction_error for f in trained),
            "friction_error_vs_labels": mean(f.friction_error_vs_labels for f in trained),
            "friction_appearance_floor": appearance_floor(self.floor_weights, self.floor_frames),
            "stiffness_error_confident": mean(f.stiffness_error for f in trained),
            "iou_gmm_per_15s": self._iou_per_period(trained, 15.0),
            "iou_gmm_at_step_20_online": mean(around_20),
            "iou_baseline_at_step_20_online": mean(around_20_baseline),
            "materials_visited": len(self.visited),
        }
