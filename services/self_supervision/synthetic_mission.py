"""A synthetic mission for tests and benchmarks of the learning loop, and a feeder that sends one
to a running self-supervision service. The mission: a robot walking along +x
over flat ground of two materials, with a forward, downward-pitched camera whose dense features
are the material's embedding (plus noise) on the ground and a 'sky' embedding above the horizon.

Materials: x < ``boundary_x`` is material 0, beyond it material 1. Footholds are labelled with
the material's friction and stiffness. Everything is deterministic given the seed.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from proto import keys
from proto import topics as t
from proto.arrays import NDArray
from proto.messages import (
    CameraModel,
    DenseFeatures,
    FootholdLabel,
    GraphStats,
    Header,
    Message,
    Pose,
    TrainingBatchRequest,
)
from shared.codec import Frame, decode, encode
from shared.loopback_peers import wait_for

FRICTION = (0.2, 0.8)
STIFFNESS = (2.0, 8.0)
CAMERA_HEIGHT_M = 0.6
CAMERA_FORWARD_M = 0.3
FOOT_OFFSETS = ((0.3, -0.15), (0.3, 0.15), (-0.3, -0.15), (-0.3, 0.15))  # FR, FL, RR, RL


def forward_camera(
    x: float,
    y: float = 0.0,
    *,
    height: float = CAMERA_HEIGHT_M,
    pitch_deg: float = 30.0,
    size: int = 32,
    fov_deg: float = 70.0,
) -> CameraModel:
    """A camera at (x, y, height) looking along +x, pitched down by ``pitch_deg``."""
    p = np.deg2rad(pitch_deg)
    z_axis = np.array([np.cos(p), 0.0, -np.sin(p)])  # optical axis
    x_axis = np.array([0.0, -1.0, 0.0])  # image right = world -y when looking along +x
    y_axis = np.cross(z_axis, x_axis)  # image down
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x_axis, y_axis, z_axis, (x, y, height)
    f = (size / 2) / np.tan(np.deg2rad(fov_deg) / 2)
    return CameraModel(
        width=size, height=size, fx=f, fy=f, cx=(size - 1) / 2, cy=(size - 1) / 2, T_world_camera=T.ravel().tolist()
    )


def ground_hits(camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel centre's ray meets the ground z = 0: (H*W, 3) points and a (H*W,) mask of rays
    that hit it in front of the camera."""
    T = np.asarray(camera.T_world_camera).reshape(4, 4)
    jj, ii = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    rays_cam = np.stack(
        [(jj.ravel() - camera.cx) / camera.fx, (ii.ravel() - camera.cy) / camera.fy, np.ones(jj.size)], axis=1
    )
    rays = rays_cam @ T[:3, :3].T
    origin = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -origin[2] / rays[:, 2]
    hit = np.isfinite(s) & (s > 0)
    return origin + np.where(hit, s, 0.0)[:, None] * rays, hit


@dataclass
class SyntheticMission:
    feature_dim: int = 16
    size: int = 32
    boundary_x: float = 6.0
    speed_mps: float = 0.5
    frame_hz: float = 5.0
    step_hz: float = 2.0
    noise: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        # Rows: material 0, material 1, sky.
        self.embeddings = rng.normal(size=(3, self.feature_dim)).astype(np.float32)

    def material(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) >= self.boundary_x).astype(np.int64)

    def features(self, camera: CameraModel, rng: np.random.Generator) -> np.ndarray:
        """(C, H, W) float32 dense features seen by ``camera``."""
        points, hit = ground_hits(camera)
        kind = np.where(hit, self.material(points[:, 0]), 2)
        f = self.embeddings[kind] + self.noise * rng.normal(size=(kind.size, self.feature_dim)).astype(np.float32)
        return np.ascontiguousarray(f.T.reshape(self.feature_dim, camera.height, camera.width))

    def messages(self, duration_s: float) -> Iterator[Message]:
        """DenseFeatures at frame_hz and one FootholdLabel per foot per gait step, in time order,
        with unique increasing stamps."""
        rng = np.random.default_rng(self.seed + 1)
        events = [(k / self.frame_hz, 0, k) for k in range(int(duration_s * self.frame_hz))]
        # Half a millisecond apart so no foothold shares a stamp with a frame.
        events += [
            (k / self.step_hz + 5e-4 * (foot + 1), 1, foot)
            for k in range(int(duration_s * self.step_hz))
            for foot in range(4)
        ]
        for time_s, kind, index in sorted(events):
            stamp = int(round(time_s * 1e9))
            base_x = self.speed_mps * time_s
            if kind == 0:
                camera = forward_camera(base_x + CAMERA_FORWARD_M, size=self.size)
                yield DenseFeatures(
                    header=Header(stamp_ns=stamp, seq=index, source="inference"),
                    frame_seq=index,
                    features=NDArray.from_numpy(self.features(camera, rng)),
                    camera=camera,
                    pose=Pose(position=[base_x, 0.0, 0.5], orientation_xyzw=[0.0, 0.0, 0.0, 1.0]),
                )
            else:
                dx, dy = FOOT_OFFSETS[index]
                m = int(self.material(base_x + dx))
                yield FootholdLabel(
                    header=Header(stamp_ns=stamp, seq=0, source="decoder"),
                    foot=index,
                    position_world=[base_x + dx, dy, 0.0],
                    friction=FRICTION[m],
                    stiffness=STIFFNESS[m],
                    radius=0.03,
                )


class GraphFeeder:
    """Feeds messages to a running self-supervision service over a bus, one at a time: each is
    sent once the previous one's GraphStats (stamped with its stamp) came back, so latest-only
    frames are never superseded and nothing is sent before the routes exist. Every message must
    change the graph: frames need a d_main below their spacing."""

    def __init__(self, bus, robot: str):
        self.bus, self.robot = bus, robot
        self.stats: list = []
        self._cv = threading.Condition()
        bus.subscribe(keys.pattern(t.GRAPH_STATS, robot), self._on_stats)

    def _on_stats(self, key: str, frame: Frame) -> None:
        with self._cv:
            self.stats.append(decode(frame, GraphStats, key))
            self._cv.notify_all()

    def send_without_waiting(self, msg: Message) -> None:
        topic = t.DENSE_FEATURES if isinstance(msg, DenseFeatures) else t.FOOTHOLD
        self.bus.put(keys.key(topic, self.robot), encode(msg), topic.qos)

    def _send(self, msg: Message, timeout_s: float) -> bool:
        """Put ``msg`` and wait for the GraphStats it causes."""
        with self._cv:
            seen = len(self.stats)
        self.send_without_waiting(msg)
        stamp = msg.header.stamp_ns
        with self._cv:
            return self._cv.wait_for(lambda: any(s.header.stamp_ns == stamp for s in self.stats[seen:]), timeout_s)

    def handshake(self, timeout_s: float = 20.0) -> None:
        """Ask for a training batch until the service answers: it declares its subscribers before
        its queryable, so once its answer is here, so are the routes to them, and our GraphStats
        subscription reached it before our query did. Nothing is stored, unlike a probe message."""
        request = TrainingBatchRequest(
            header=Header(stamp_ns=0, seq=0, source="feeder"), max_pixels=1, max_nodes=1, seed=0
        )
        if not wait_for(
            lambda: self.bus.query(keys.key(t.TRAINING_BATCH, self.robot), encode(request), 0.5), timeout_s
        ):
            raise TimeoutError("self_supervision did not answer over the bus")

    def feed(self, messages, timeout_s: float = 20.0) -> GraphStats:
        for msg in messages:
            if not self._send(msg, timeout_s):
                raise TimeoutError(f"no GraphStats for the message stamped {msg.header.stamp_ns}")
        return self.stats[-1]
