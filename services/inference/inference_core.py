"""The inference service's core (Sec. III-D, Task 1): camera frame -> dense features and a dense,
confidence-masked prediction of friction and stiffness; hot-swaps the visual network on new weights.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import torch

from proto import topics
from proto.arrays import NDArray
from proto.messages import CameraFrame, DenseFeatures, DensePrediction, ModelWeights
from services.inference.confidence import ConfidenceRule
from services.inference.features import FeatureExtractor
from services.inference.served_model import ServedModel
from services.inference.visual_network import WeightsRejected
from shared.rate_limited_log import RateLimitedLog
from shared.service_core import Envelope, HeaderFactory, ServiceCore

log = logging.getLogger(__name__)


def _run_name(run: tuple[int, int]) -> str:
    return f"{run[0]} nonce {run[1]:x}"


class InferenceCore(ServiceCore):
    name = "inference"

    def __init__(
        self,
        extractor: FeatureExtractor,
        *,
        robot: str,
        confidence: ConfidenceRule,
        seed: int = 0,
        features_dtype: str = "float16",
    ):
        self.extractor = extractor
        self.robot = robot
        self.confidence = confidence
        self.features_dtype = np.dtype(features_dtype)
        self.model = ServedModel.untrained(extractor.feature_dim, seed)
        self.headers = HeaderFactory(self.name)
        self.frames = 0
        self.trained_frames = 0  # served by the trainer's weights: those a GMM fallback is counted on
        self.stale_frames = 0
        self.gmm_fallbacks = 0
        self.weights_accepted = 0
        self.weights_rejected = 0
        self.last_rejection = ""
        # An old trainer still publishing is rejected twice a second: a line every 5 s per kind.
        self._log = RateLimitedLog(log)
        self.last_stamp_ns = -1
        self.timing_ms = {"features": 0.0, "network": 0.0, "confidence": 0.0}

    def step(self, envelope: Envelope) -> list[Envelope]:
        msg = envelope.message
        if isinstance(msg, ModelWeights):
            self._swap(msg)
            return []
        if isinstance(msg, CameraFrame):
            return self._infer(msg)
        raise TypeError(f"inference does not read {type(msg).__name__}")

    def source_restarted(self, envelope: Envelope) -> None:
        if envelope.topic != topics.CAMERA:  # weights are told apart by run and version, not by stamp
            return
        self.last_stamp_ns = -1
        # A replayed or relaunched mission trains a new run that may repeat the old one's id.
        self.model.run = None

    def _swap(self, msg: ModelWeights) -> None:
        run, served = (msg.run_id, msg.run_nonce), self.model.run
        # Versions count within a training run; a trainer that started anew counts from 1 again.
        if run == served and msg.version <= self.model.version:
            self._reject(msg, "stale version", f"stale version {msg.version} (serving {self.model.version})")
            return
        # The trainer's run ids only grow (one past its recorded last, or a later data stamp), so
        # a lower one is an older run's: an old trainer still publishing, or a replay of one,
        # would otherwise swap weights back and forth. Whichever order they arrive in. Two runs
        # of one id (two trainers started at one stamp) are ordered by their random nonces.
        if served is not None and run < served:
            what = "an older training run" if run[0] < served[0] else "another training run of the same id"
            self._reject(msg, "older run", f"{what} ({_run_name(run)}; serving run {_run_name(served)})")
            return
        try:
            model = ServedModel.from_weights(msg, self.extractor.feature_dim)
        except WeightsRejected as e:
            self._reject(msg, "unusable weights", e.reason)
            return
        if served is not None and run != served:
            log.info("weights of a new training run (%s, was %s)", _run_name(run), _run_name(served))
        self.model = model
        self.weights_accepted += 1
        # Weights come twice a second: the version served is in the status (model_version), not the log.
        log.debug("serving weights version %d (training step %d)", msg.version, msg.step)

    def _reject(self, msg: ModelWeights, kind: str, reason: str) -> None:
        self.weights_rejected += 1
        self.last_rejection = f"v{msg.version}: {reason}"[:200]
        self._log.warning(
            kind, f"rejected weights version {msg.version}, keeping version {self.model.version}: {reason}"
        )

    def _infer(self, frame: CameraFrame) -> list[Envelope]:
        stamp = frame.header.stamp_ns
        if stamp <= self.last_stamp_ns:  # an out-of-order frame: a newer one was already served
            self.stale_frames += 1
            return []
        self.last_stamp_ns = stamp
        t0 = time.perf_counter()
        image = frame.image.to_numpy()
        feats = self.extractor(image)  # (C, h, w) float32
        camera = self.extractor.geometry(image.shape[0], image.shape[1]).camera(frame.camera)
        t1 = time.perf_counter()

        c, h, w = feats.shape
        model = self.model
        pixels = model.predict(torch.from_numpy(feats.reshape(c, h * w).T.copy()), (h, w))
        t2 = time.perf_counter()

        gmm, baseline = model.masks(pixels.errors, self.confidence)
        # Frames of a trained network whose errors were unimodal: the mask came from the fallback.
        self.gmm_fallbacks += model.trained and not gmm.bimodal
        self.trained_frames += model.trained
        t3 = time.perf_counter()

        self.frames += 1
        for key, dt in zip(self.timing_ms, (t1 - t0, t2 - t1, t3 - t2), strict=True):
            self.timing_ms[key] = 1e3 * dt
        frame_id = frame.header.frame_id
        features_msg = DenseFeatures(
            header=self.headers.make(topics.DENSE_FEATURES, stamp, frame_id),
            frame_seq=frame.header.seq,
            features=NDArray.from_numpy(feats.astype(self.features_dtype)),
            camera=camera,
            pose=frame.pose,
        )
        prediction = DensePrediction(
            header=self.headers.make(topics.DENSE_PREDICTION, stamp, frame_id),
            frame_seq=frame.header.seq,
            friction=NDArray.from_numpy(pixels.friction),
            stiffness=NDArray.from_numpy(pixels.stiffness),
            confidence=NDArray.from_numpy(gmm.mask.astype(np.uint8)),
            confidence_baseline=NDArray.from_numpy(baseline.mask.astype(np.uint8)),
            reconstruction_error=NDArray.from_numpy(pixels.errors),
            camera=camera,
            model_version=model.version,
            threshold=gmm.value,
        )
        return [
            Envelope(topics.DENSE_FEATURES, self.robot, features_msg),
            Envelope(topics.DENSE_PREDICTION, self.robot, prediction),
        ]

    def state(self) -> str:
        return "running" if self.frames else "waiting"

    def status_detail(self) -> dict[str, float | int | str]:
        return {
            "model_version": self.model.version,
            "frames": self.frames,
            "stale_frames": self.stale_frames,
            "gmm_fallbacks": self.gmm_fallbacks,
            "trained_frames": self.trained_frames,
            "weights_accepted": self.weights_accepted,
            "weights_rejected": self.weights_rejected,
            "last_rejection": self.last_rejection,
            **{f"{k}_ms": round(v, 2) for k, v in self.timing_ms.items()},
        }
