"""Every topic: its producer service, message type and quality of service, declared together."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from proto import messages as m


class QoS(enum.Enum):
    # Must not be lost: reliable transport, congestion control BLOCK, bounded queue.
    RELIABLE = "reliable"
    # Only the newest matters (frames, feature maps): best effort, dropped under congestion;
    # a reader keeps one slot per key, the newest sample replacing an unprocessed one.
    LATEST = "latest"


@dataclass(frozen=True)
class Topic:
    service: str
    name: str
    message: type[m.Message]
    qos: QoS
    ground_truth: bool = False
    # A queryable rather than a stream: the producer answers requests of `request`.
    request: type[m.Message] | None = None
    # Whether header stamps are data time. An operator's tool has none (`ptp command` stamps 0).
    data_time: bool = True


T = Topic
R, L = QoS.RELIABLE, QoS.LATEST

COMMAND = T("operator", "command", m.VelocityCommand, R, data_time=False)
COMMAND_RELEASE = T("operator", "release", m.CommandRelease, R, data_time=False)

PROPRIOCEPTION = T("simulator", "proprioception", m.Proprioception, R)
HEIGHT_SAMPLES = T("simulator", "height_samples", m.HeightSamples, R)
POSE = T("simulator", "pose", m.RobotPose, R)
CAMERA = T("simulator", "camera", m.CameraFrame, L)
GT_FEET = T("simulator", "gt_feet", m.GroundTruthFeet, R, ground_truth=True)
GT_IMAGE = T("simulator", "gt_image", m.GroundTruthImage, L, ground_truth=True)

DECODER_ESTIMATE = T("decoder", "estimate", m.DecoderEstimate, R)
FOOTHOLD = T("decoder", "foothold", m.FootholdLabel, R)

DENSE_FEATURES = T("inference", "features", m.DenseFeatures, L)
DENSE_PREDICTION = T("inference", "prediction", m.DensePrediction, L)

GRAPH_STATS = T("self_supervision", "graph", m.GraphStats, R)
TRAINING_BATCH = T("self_supervision", "batch", m.TrainingBatch, R, request=m.TrainingBatchRequest)

WEIGHTS = T("trainer", "weights", m.ModelWeights, R)
TRAINING_STATS = T("trainer", "stats", m.TrainingStats, R)


def status_topic(service: str) -> Topic:
    return T(service, "status", m.ServiceStatus, R)


ALL_TOPICS: tuple[Topic, ...] = (
    COMMAND,
    COMMAND_RELEASE,
    PROPRIOCEPTION,
    HEIGHT_SAMPLES,
    POSE,
    CAMERA,
    GT_FEET,
    GT_IMAGE,
    DECODER_ESTIMATE,
    FOOTHOLD,
    DENSE_FEATURES,
    DENSE_PREDICTION,
    GRAPH_STATS,
    TRAINING_BATCH,
    WEIGHTS,
    TRAINING_STATS,
)
