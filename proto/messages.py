"""Every message ptp exchanges. One place, one common header, physical ranges in the types.

Time: ``Header.stamp_ns`` is simulation/robot time in nanoseconds. Services never read the
wall clock for data time, so a recorded mission replays deterministically.

Masks: supervision masks and ground-truth maps use NaN for "no label / not applicable".
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from proto.arrays import JSON_BYTES, JsonBytes, NDArray

SCHEMA_VERSION = 3

NUM_FEET = 4
FOOT_NAMES = ("FR", "FL", "RR", "RL")
NUM_JOINTS = 12
# The order of every per-foot and per-joint list, for readers outside Python (the schemas say it).
FOOT_ORDER = ", ".join(FOOT_NAMES)
JOINT_ORDER = f"hip abduction, hip flexion, knee for each foot in turn ({FOOT_ORDER})"
CONTROL_PERIOD_NS = 20_000_000  # proprioception's stamp step: the robot's 50 Hz control loop
CONTROL_DT = CONTROL_PERIOD_NS / 1e9  # the same in seconds: a command is tracked once per step

FRICTION_MIN, FRICTION_MAX = 0.0, 1.0
STIFFNESS_MIN, STIFFNESS_MAX = 1.0, 10.0
PHYSICAL_RANGE = {"friction": (FRICTION_MIN, FRICTION_MAX), "stiffness": (STIFFNESS_MIN, STIFFNESS_MAX)}


# Checked in pydantic-core, not a Python call per value: proprioception alone carries ~60 floats.
# Within float32's range too: every consumer computes in float32, where a larger value is inf.
FLOAT32_MAX = 3.4028234663852886e38
Finite = Annotated[float, Field(allow_inf_nan=False, ge=-FLOAT32_MAX, le=FLOAT32_MAX)]
Friction = Annotated[float, Field(ge=FRICTION_MIN, le=FRICTION_MAX)]
Stiffness = Annotated[float, Field(ge=STIFFNESS_MIN, le=STIFFNESS_MAX)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Quat = Annotated[list[Finite], Field(min_length=4, max_length=4)]
PerFoot = Annotated[list[Finite], Field(min_length=NUM_FEET, max_length=NUM_FEET)]
PerJoint = Annotated[list[Finite], Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS)]
FrictionPerFoot = Annotated[list[Friction], Field(min_length=NUM_FEET, max_length=NUM_FEET)]
StiffnessPerFoot = Annotated[list[Stiffness], Field(min_length=NUM_FEET, max_length=NUM_FEET)]
NAME_CHARS = r"[A-Za-z0-9_\-]+"  # robot, service and source names: each is a key chunk too
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=f"^{NAME_CHARS}$")]
# The chunk where liveliness keys hold what data keys hold their robot in (proto.keys): a robot of
# that name would publish data that reads as other robots' tokens.
LIVELINESS_CHUNK = "alive"


def not_the_liveliness_chunk(name: str) -> str:
    if name == LIVELINESS_CHUNK:
        raise ValueError(f"{LIVELINESS_CHUNK!r} is the liveliness keys' chunk, not a robot name")
    return name


RobotName = Annotated[Name, AfterValidator(not_the_liveliness_chunk)]


INT64_MAX = 2**63 - 1  # stamps and counters fit a signed 64-bit integer (SQLite, MCAP, numpy)
Count = Annotated[int, Field(ge=0, le=INT64_MAX)]  # stamps, sequence numbers, counters, versions, seeds


DEFAULT_FRAME = "world"  # a message's frame unless its producer names one (the simulator names its world's)


class Header(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: Literal[SCHEMA_VERSION] = SCHEMA_VERSION
    stamp_ns: Count = Field(description="simulation/robot time in ns")
    seq: Count
    source: Name
    frame_id: str = Field(
        default=DEFAULT_FRAME,
        max_length=64,
        description="the frame the message's positions are in; world frames name one world (simulator: <scenario>-seed<seed>)",
    )


class Message(BaseModel):
    """Base of every message: unknown fields are errors, not silently dropped data."""

    model_config = ConfigDict(extra="forbid", frozen=True, **JSON_BYTES)

    header: Header


# --- robot ---------------------------------------------------------------------------------


VELOCITY_LIMIT = (
    3.0  # of any command component on the wire; a robot may take less (the simulator: command_schedules.COMMAND_LIMITS)
)
_Velocity = Annotated[float, Field(ge=-VELOCITY_LIMIT, le=VELOCITY_LIMIT)]


class VelocityCommand(Message):
    """Base-frame velocity command (m/s, m/s, rad/s)."""

    vx: _Velocity
    vy: _Velocity
    yaw_rate: _Velocity


class CommandRelease(Message):
    """Ends an operator override: the robot goes back to its scenario's command schedule."""


class Pose(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    position: Vec3
    orientation_xyzw: Quat

    @model_validator(mode="after")
    def _unit_quaternion(self) -> Pose:
        n = math.sqrt(sum(q * q for q in self.orientation_xyzw))
        if abs(n - 1.0) > 1e-3:
            raise ValueError(f"orientation must be a unit quaternion, norm is {n:.4f}")
        return self


class RobotPose(Message):
    pose: Pose
    linear_velocity_world: Vec3


class Proprioception(Message):
    """What the robot feels, at the control rate: the decoder's proprioceptive input."""

    command: Vec3 = Field(description="vx, vy, yaw rate being tracked")
    base_linear_velocity: Vec3 = Field(description="base frame, m/s")
    base_angular_velocity: Vec3 = Field(description="base frame, rad/s")
    projected_gravity: Vec3 = Field(description="unit gravity in the base frame")
    joint_position: PerJoint = Field(description=f"rad; {JOINT_ORDER}")
    joint_velocity: PerJoint = Field(description=f"rad/s; {JOINT_ORDER}")
    joint_target: PerJoint = Field(description=f"the controller's joint position targets, rad; {JOINT_ORDER}")
    leg_phase: PerFoot = Field(description=f"gait phase of each leg in [0, 1); {FOOT_ORDER}")
    foot_contact: Annotated[list[bool], Field(min_length=NUM_FEET, max_length=NUM_FEET)] = Field(
        description=f"each foot touching the ground; {FOOT_ORDER}"
    )
    foot_position_world: Annotated[list[Vec3], Field(min_length=NUM_FEET, max_length=NUM_FEET)] = Field(
        description=f"each foot's sole in the world frame (header frame_id), m; {FOOT_ORDER}"
    )
    segment_start: bool = Field(
        default=False,
        description="the robot (re)started here (a start; in simulation also a fall reset or a relocation): "
        "the steps before this one are not this place's history",
    )


class HeightSamples(Message):
    """Terrain height around each foot, relative to the foot (so sinkage is visible)."""

    heights: NDArray = Field(description=f"float32 (4, N): terrain z minus foot z, m; NaN = no hit; feet {FOOT_ORDER}")
    pattern_xy: NDArray = Field(description="float32 (N, 2): sample offsets around the foot, m")

    @model_validator(mode="after")
    def _shapes(self) -> HeightSamples:
        self.heights.expect(ndim=2, dtypes=("float32",))
        self.pattern_xy.expect(ndim=2, dtypes=("float32",))
        if self.heights.shape[0] != NUM_FEET or self.pattern_xy.shape != (self.heights.shape[1], 2):
            raise ValueError("heights must be (4, N) and pattern_xy (N, 2)")
        return self


MAX_ASPECT = 8  # of a camera image's long side to its short side


def check_aspect(width: int, height: int) -> None:
    if max(width, height) > MAX_ASPECT * min(width, height):
        raise ValueError(f"image sides {width} x {height}: aspect ratio above {MAX_ASPECT}")


class CameraModel(BaseModel):
    """Pinhole intrinsics and the camera-to-world transform (OpenCV convention: x right,
    y down, z forward) at capture time."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: Annotated[int, Field(gt=0, le=8192)]
    height: Annotated[int, Field(gt=0, le=8192)]
    # Bounded so that scaling to another resolution stays finite: a 0.5 degree view of 8192 px is 1e6 px.
    fx: Annotated[float, Field(gt=0, le=1e7)]
    fy: Annotated[float, Field(gt=0, le=1e7)]
    cx: Finite
    cy: Finite
    T_world_camera: Annotated[list[Finite], Field(min_length=16, max_length=16, description="row-major 4x4")]

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width): the shape of a per-pixel map of this camera's image."""
        return self.height, self.width

    @model_validator(mode="after")
    def _proper(self) -> CameraModel:
        check_aspect(self.width, self.height)
        t = self.T_world_camera
        if t[12:16] != [0.0, 0.0, 0.0, 1.0]:
            raise ValueError("T_world_camera's last row must be 0 0 0 1")
        # Written out: this runs on every camera frame and feature map decoded.
        a, b, c, d, e, f, g, h, i = t[0], t[1], t[2], t[4], t[5], t[6], t[8], t[9], t[10]
        gram = (
            a * a + b * b + c * c - 1.0,
            d * d + e * e + f * f - 1.0,
            g * g + h * h + i * i - 1.0,
            a * d + b * e + c * f,
            a * g + b * h + c * i,
            d * g + e * h + f * i,
        )
        if max(abs(x) for x in gram) > 1e-3:
            raise ValueError("T_world_camera's rotation must be orthonormal")
        if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:
            raise ValueError("T_world_camera's rotation must not be a reflection")
        return self


def _expect_pixel_map(name: str, array: NDArray, dtype: str, camera: CameraModel) -> None:
    """A 2-d map of `dtype` with one value per pixel of `camera`'s image."""
    array.expect(ndim=2, dtypes=(dtype,))
    if array.shape != camera.image_shape:
        raise ValueError(f"{name} must be (camera.height, camera.width) = {camera.image_shape}, got {array.shape}")


ROBOT_POSE_AT_CAPTURE = "the robot base pose at capture, kept for tools; projection uses camera.T_world_camera"


class CameraFrame(Message):
    image: NDArray = Field(description="uint8 (H, W, 3) RGB")
    depth: NDArray | None = Field(default=None, description="float32 (H, W) metres along z")
    camera: CameraModel
    pose: Pose = Field(description=ROBOT_POSE_AT_CAPTURE)

    @model_validator(mode="after")
    def _shapes(self) -> CameraFrame:
        self.image.expect(ndim=3, dtypes=("uint8",))
        h, w, c = self.image.shape
        if c != 3 or (h, w) != self.camera.image_shape:
            raise ValueError("image must be (camera.height, camera.width, 3)")
        if self.depth is not None:
            _expect_pixel_map("depth", self.depth, "float32", self.camera)
        return self


# --- ground truth: evaluation only -----------------------------------------------------------


class GroundTruthFeet(Message):
    """Terrain parameters under each foot (in swing: under the foot's projection)."""

    friction: FrictionPerFoot = Field(description=f"{FOOT_ORDER}")
    stiffness: StiffnessPerFoot = Field(description=f"{FOOT_ORDER}")
    material_id: Annotated[list[int], Field(min_length=NUM_FEET, max_length=NUM_FEET)] = Field(
        description=f"{FOOT_ORDER}"
    )


class GroundTruthImage(Message):
    """Per-pixel truth for the camera frame with the same header.seq. NaN / -1 = scenery."""

    frame_seq: Count
    friction: NDArray = Field(description="float32 (H, W), NaN where not terrain")
    stiffness: NDArray = Field(description="float32 (H, W), NaN where not terrain")
    material_id: NDArray = Field(description="int32 (H, W), -1 where not terrain")

    @model_validator(mode="after")
    def _shapes(self) -> GroundTruthImage:
        self.friction.expect(ndim=2, dtypes=("float32",))
        self.stiffness.expect(ndim=2, dtypes=("float32",))
        self.material_id.expect(ndim=2, dtypes=("int32",))
        if not (self.friction.shape == self.stiffness.shape == self.material_id.shape):
            raise ValueError("friction, stiffness and material_id must have one shape")
        return self


# --- physical decoder ------------------------------------------------------------------------


class DecoderEstimate(Message):
    friction: FrictionPerFoot = Field(description=f"{FOOT_ORDER}")
    stiffness: StiffnessPerFoot = Field(description=f"{FOOT_ORDER}")
    valid: bool = Field(description="false until the history window holds data")
    gate_friction: PerFoot = Field(description=f"weight of the proprioception-only path; {FOOT_ORDER}")
    gate_stiffness: PerFoot = Field(description=f"weight of the proprioception-only path; {FOOT_ORDER}")


class FootholdLabel(Message):
    foot: Annotated[int, Field(ge=0, lt=NUM_FEET)] = Field(description=f"index into {FOOT_ORDER}")
    position_world: Vec3 = Field(description="the foot's sole in the world frame (header frame_id), m")
    friction: Friction
    stiffness: Stiffness
    radius: Annotated[float, Field(gt=0.0, le=0.5)] = Field(description="contact footprint radius, m")


# --- vision ----------------------------------------------------------------------------------


class DenseFeatures(Message):
    """Header stamp is the camera frame's stamp; frame_seq its sequence number."""

    frame_seq: Count
    features: NDArray = Field(description="float16/float32 (C, H, W) at the prediction resolution")
    camera: CameraModel = Field(description="camera model at the feature resolution")
    pose: Pose = Field(description=ROBOT_POSE_AT_CAPTURE)

    @model_validator(mode="after")
    def _shapes(self) -> DenseFeatures:
        self.features.expect(ndim=3, dtypes=("float16", "float32"), finite=True)
        if self.features.shape[1:] != self.camera.image_shape or self.features.shape[0] < 1:
            raise ValueError("features must be (C >= 1, camera.height, camera.width)")
        return self


class DensePrediction(Message):
    """Header stamp is the camera frame's stamp; frame_seq its sequence number."""

    frame_seq: Count
    friction: NDArray = Field(description="float32 (H, W)")
    stiffness: NDArray = Field(description="float32 (H, W)")
    confidence: NDArray = Field(description="uint8 (H, W): 1 = in distribution (GMM), 0 = not")
    confidence_baseline: NDArray = Field(description="uint8 (H, W): WVN running-Gaussian threshold")
    reconstruction_error: NDArray = Field(description="float32 (H, W)")
    camera: CameraModel
    model_version: Count
    threshold: Finite = Field(description="GMM reconstruction-error threshold used")

    @model_validator(mode="after")
    def _shapes(self) -> DensePrediction:
        for name in ("friction", "stiffness", "reconstruction_error"):
            _expect_pixel_map(name, getattr(self, name), "float32", self.camera)
        for name in ("confidence", "confidence_baseline"):
            _expect_pixel_map(name, getattr(self, name), "uint8", self.camera)
        return self


class ModelWeights(Message):
    run_id: Count = Field(
        default=0,
        description="the training run (the data stamp it started at, or one past the previous run's id at the same "
        "checkpoint if that is later): versions count up within a run",
    )
    run_nonce: Count = Field(
        default=0,
        description="drawn at random when the run starts and kept when it resumes: two trainers that start "
        "at one data stamp, so under one run_id, are two runs all the same; inference serves the higher nonce",
    )
    version: Count
    step: Count = Field(description="training step that produced these weights")
    supervised_error_mean: Finite = Field(
        description="running mean of reconstruction error on supervised pixels (WVN baseline)"
    )
    supervised_error_std: Annotated[Finite, Field(ge=0)] = Field(description="running std of the same")
    architecture: dict[str, int] = Field(description="feature_dim and hidden sizes")
    state: JsonBytes = Field(description="torch state_dict serialised with torch.save", max_length=64 * 1024 * 1024)
    sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class TrainingStats(Message):
    step: Count
    loss_total: Finite
    loss_reconstruction: Finite
    loss_prediction: Finite
    rate_hz: Finite
    model_version: Count
    batch_pixels: Count


class TrainingBatchRequest(Message):
    max_pixels: Annotated[int, Field(gt=0, le=1_000_000)]
    max_nodes: Annotated[int, Field(gt=0, le=1000)]
    seed: Count


class TrainingBatch(Message):
    """Supervised pixels (features + labels), what the trainer learns from, and as many random
    pixels of the same nodes as context: not trained on, they measure how much worse unlabelled
    pixels reconstruct (the trainer's status)."""

    features: NDArray = Field(description="float32 (N, C) features of supervised pixels")
    labels: NDArray = Field(description="float32 (N, 2) friction, stiffness; NaN = unlabelled channel")
    context_features: NDArray = Field(description="float32 (M, C) features of random pixels of the same nodes")
    node_count: Count
    supervised_node_count: Count = Field(
        description="supervised nodes the batch could draw from: those of the newest node's feature width"
    )

    @model_validator(mode="after")
    def _shapes(self) -> TrainingBatch:
        self.features.expect(ndim=2, dtypes=("float32",), finite=True)
        self.labels.expect(ndim=2, dtypes=("float32",), no_inf=True)  # NaN marks an unlabelled channel
        self.context_features.expect(ndim=2, dtypes=("float32",), finite=True)
        n, c = self.features.shape
        if self.labels.shape != (n, 2) or self.context_features.shape[1] != c:
            raise ValueError("labels must be (N, 2) and context features (M, C)")
        return self


class GraphStats(Message):
    node_count: Count
    supervised_node_count: Count
    foothold_count: Count
    labelled_pixels: Count


# --- operations ------------------------------------------------------------------------------


class ServiceStatus(Message):
    service: Name
    state: Literal["starting", "running", "waiting", "error", "stopping"]
    received: Count
    published: Count
    rejected: Count
    rate_hz: Finite = Field(description="core steps per wall-clock second over the last window")
    output_hz: Finite = Field(
        default=0.0,
        description="publications of the output the service table rates it by, per wall-clock second over the "
        "last window (all robots together); its core steps per second where it has none",
    )
    latency_ms: Finite = Field(description="mean wall time of one core step")
    last_error: str = Field(default="", max_length=500)
    detail: dict[str, float | int | str] = Field(default_factory=dict)  # non-finite floats: text, below

    @field_validator("detail", mode="before")
    @classmethod
    def _not_yet_known_as_text(cls, detail):
        # A value not yet known (a loss before the first step) is NaN in a core: as text, every
        # message stays plain JSON (recordings, Foxglove, jq).
        if isinstance(detail, dict):
            return {k: str(v) if isinstance(v, float) and not math.isfinite(v) else v for k, v in detail.items()}
        return detail


ALL_MESSAGES: tuple[type[Message], ...] = (
    VelocityCommand,
    CommandRelease,
    RobotPose,
    Proprioception,
    HeightSamples,
    CameraFrame,
    GroundTruthFeet,
    GroundTruthImage,
    DecoderEstimate,
    FootholdLabel,
    DenseFeatures,
    DensePrediction,
    ModelWeights,
    TrainingStats,
    TrainingBatchRequest,
    TrainingBatch,
    GraphStats,
    ServiceStatus,
)
