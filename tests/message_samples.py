"""Random valid instances of every message type, drawn from a seeded generator."""

from __future__ import annotations

import numpy as np

from proto import messages as m
from proto.arrays import NDArray


def _vec(rng, n, lo=-1.0, hi=1.0):
    return [float(x) for x in rng.uniform(lo, hi, n)]


def _header(rng) -> m.Header:
    return m.Header(
        stamp_ns=int(rng.integers(0, 2**62)), seq=int(rng.integers(0, 2**40)), source="test", frame_id="world"
    )


def _pose(rng) -> m.Pose:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return m.Pose(position=_vec(rng, 3, -50, 50), orientation_xyzw=[float(x) for x in q])


def _camera(rng, h, w) -> m.CameraModel:
    return m.CameraModel(
        width=w,
        height=h,
        fx=float(rng.uniform(50, 500)),
        fy=float(rng.uniform(50, 500)),
        cx=w / 2,
        cy=h / 2,
        T_world_camera=[float(x) for x in np.eye(4).ravel()],
    )


def _arr(rng, shape, dtype="float32"):
    if dtype == "uint8":
        return NDArray.from_numpy(rng.integers(0, 256, shape, dtype=np.uint8))
    if dtype == "int32":
        return NDArray.from_numpy(rng.integers(-1, 20, shape, dtype=np.int32))
    return NDArray.from_numpy(rng.normal(size=shape).astype(dtype))


def _fric(rng, n=4):
    return [float(x) for x in rng.uniform(0, 1, n)]


def _stiff(rng, n=4):
    return [float(x) for x in rng.uniform(1, 10, n)]


def sample(message_type: type[m.Message], seed: int = 0, size: int = 8) -> m.Message:
    """A valid `message_type`; `size` scales its arrays (image side, pixel count)."""
    rng = np.random.default_rng(seed)
    h = _header(rng)
    s = size
    builders = {
        m.VelocityCommand: lambda: m.VelocityCommand(header=h, vx=0.5, vy=-0.1, yaw_rate=0.2),
        m.CommandRelease: lambda: m.CommandRelease(header=h),
        m.RobotPose: lambda: m.RobotPose(header=h, pose=_pose(rng), linear_velocity_world=_vec(rng, 3)),
        m.Proprioception: lambda: m.Proprioception(
            header=h,
            command=_vec(rng, 3),
            base_linear_velocity=_vec(rng, 3),
            base_angular_velocity=_vec(rng, 3),
            projected_gravity=_vec(rng, 3),
            joint_position=_vec(rng, 12),
            joint_velocity=_vec(rng, 12),
            joint_target=_vec(rng, 12),
            leg_phase=_vec(rng, 4, 0, 1),
            foot_contact=[bool(x) for x in rng.integers(0, 2, 4)],
            foot_position_world=[_vec(rng, 3) for _ in range(4)],
        ),
        m.HeightSamples: lambda: m.HeightSamples(header=h, heights=_arr(rng, (4, s)), pattern_xy=_arr(rng, (s, 2))),
        m.CameraFrame: lambda: m.CameraFrame(
            header=h,
            image=_arr(rng, (s, s, 3), "uint8"),
            depth=_arr(rng, (s, s)),
            camera=_camera(rng, s, s),
            pose=_pose(rng),
        ),
        m.GroundTruthFeet: lambda: m.GroundTruthFeet(
            header=h, friction=_fric(rng), stiffness=_stiff(rng), material_id=[1, 2, 3, 4]
        ),
        m.GroundTruthImage: lambda: m.GroundTruthImage(
            header=h,
            frame_seq=3,
            friction=_arr(rng, (s, s)),
            stiffness=_arr(rng, (s, s)),
            material_id=_arr(rng, (s, s), "int32"),
        ),
        m.DecoderEstimate: lambda: m.DecoderEstimate(
            header=h,
            friction=_fric(rng),
            stiffness=_stiff(rng),
            valid=True,
            gate_friction=_fric(rng),
            gate_stiffness=_fric(rng),
        ),
        m.FootholdLabel: lambda: m.FootholdLabel(
            header=h,
            foot=int(rng.integers(0, 4)),
            position_world=_vec(rng, 3),
            friction=0.3,
            stiffness=4.0,
            radius=0.02,
        ),
        m.DenseFeatures: lambda: m.DenseFeatures(
            header=h, frame_seq=1, features=_arr(rng, (5, s, s), "float16"), camera=_camera(rng, s, s), pose=_pose(rng)
        ),
        m.DensePrediction: lambda: m.DensePrediction(
            header=h,
            frame_seq=1,
            friction=_arr(rng, (s, s)),
            stiffness=_arr(rng, (s, s)),
            confidence=_arr(rng, (s, s), "uint8"),
            confidence_baseline=_arr(rng, (s, s), "uint8"),
            reconstruction_error=_arr(rng, (s, s)),
            camera=_camera(rng, s, s),
            model_version=2,
            threshold=0.1,
        ),
        m.ModelWeights: lambda: m.ModelWeights(
            header=h,
            version=3,
            step=30,
            supervised_error_mean=0.1,
            supervised_error_std=0.02,
            architecture={"feature_dim": 5},
            state=rng.bytes(s * 10),
            sha256="0" * 64,
        ),
        m.TrainingStats: lambda: m.TrainingStats(
            header=h,
            step=5,
            loss_total=0.5,
            loss_reconstruction=0.4,
            loss_prediction=0.1,
            rate_hz=4.0,
            model_version=1,
            batch_pixels=100,
        ),
        m.TrainingBatchRequest: lambda: m.TrainingBatchRequest(header=h, max_pixels=1000, max_nodes=10, seed=4),
        m.TrainingBatch: lambda: m.TrainingBatch(
            header=h,
            features=_arr(rng, (s, 5)),
            labels=_arr(rng, (s, 2)),
            context_features=_arr(rng, (2 * s, 5)),
            node_count=3,
            supervised_node_count=2,
        ),
        m.GraphStats: lambda: m.GraphStats(
            header=h, node_count=3, supervised_node_count=2, foothold_count=9, labelled_pixels=50
        ),
        m.ServiceStatus: lambda: m.ServiceStatus(
            header=h,
            service="decoder",
            state="running",
            received=1,
            published=2,
            rejected=0,
            rate_hz=50.0,
            latency_ms=0.5,
            last_error="",
            detail={"x": 1.5, "mode": "a"},
        ),
    }
    return builders[message_type]()


def restamped(msg: m.Message, stamp_ns: int, seq: int | None = None) -> m.Message:
    """``msg`` with its header's stamp (and ``seq``, if given) replaced."""
    header = {"stamp_ns": stamp_ns} if seq is None else {"stamp_ns": stamp_ns, "seq": seq}
    return msg.model_copy(update={"header": msg.header.model_copy(update=header)})
