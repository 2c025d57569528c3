"""The robot's forward camera: pinhole model, pose at capture time, ER_TINY_RENDERER images.

Convention of the published model (OpenCV): camera x right, y down, z forward; pixel (u, v)
has its centre at integer coordinates. ER_TINY_RENDERER samples pixel column i at window
coordinate i and flips rows, which puts the optical axis at (W / 2, H / 2 - 1) rather than
((W - 1) / 2, (H - 1) / 2): measured with small boxes, their pixel centroids then match the
projection to 0.1 px on the axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb

# Mount in the base (CoM) frame: in front of the trunk, pitched down to see the ground ahead.
MOUNT_XYZ = np.array([0.28, 0.0, 0.05])
PITCH_DOWN = np.radians(22.0)
VERTICAL_FOV_DEG = 70.0
NEAR, FAR = 0.05, 40.0
# Columns: camera x (right), y (down), z (forward) in the base frame.
R_BASE_CAMERA = np.array(
    [
        [0.0, -np.sin(PITCH_DOWN), np.cos(PITCH_DOWN)],
        [-1.0, 0.0, 0.0],
        [0.0, -np.cos(PITCH_DOWN), -np.sin(PITCH_DOWN)],
    ]
)


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, vertical_fov_deg: float = VERTICAL_FOV_DEG) -> Intrinsics:
        f = (height / 2) / np.tan(np.radians(vertical_fov_deg) / 2)
        # Where PyBullet's renderer puts the optical axis, not the textbook ((w-1)/2, (h-1)/2):
        # patch corners then project onto their segmentation edges (tests/test_simulator_camera.py).
        return cls(width, height, float(f), float(f), width / 2, height / 2 - 1)


@dataclass(frozen=True)
class Capture:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the optical axis; the far plane (40 m) on sky
    body_ids: np.ndarray  # (H, W) int, -1 = background (sky)
    intrinsics: Intrinsics
    T_world_camera: np.ndarray  # (4, 4)


def camera_pose(base_position: np.ndarray, base_rotation: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = base_rotation @ R_BASE_CAMERA
    T[:3, 3] = base_position + base_rotation @ MOUNT_XYZ
    return T


def capture(client: int, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> Capture:
    eye = T_world_camera[:3, 3]
    forward, down = T_world_camera[:3, 2], T_world_camera[:3, 1]
    view = pb.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), (-down).tolist(), physicsClientId=client)
    fov = np.degrees(2 * np.arctan((intrinsics.height / 2) / intrinsics.fy))
    proj = pb.computeProjectionMatrixFOV(
        float(fov), intrinsics.width / intrinsics.height, NEAR, FAR, physicsClientId=client
    )
    w, h, rgba, depth_buffer, seg = pb.getCameraImage(
        intrinsics.width,
        intrinsics.height,
        view,
        proj,
        renderer=pb.ER_TINY_RENDERER,
        lightDirection=[0.4, 0.3, 1.0],
        shadow=0,
        physicsClientId=client,
    )
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
    d = np.asarray(depth_buffer, dtype=np.float32).reshape(h, w)
    depth = (FAR * NEAR / (FAR - (FAR - NEAR) * d)).astype(np.float32)
    return Capture(rgba[..., :3].copy(), depth, np.asarray(seg).reshape(h, w), intrinsics, T_world_camera)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world_camera (OpenCV axes) of a camera at `eye` looking at `target`, world z up in the image."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:  # looking straight up or down: world +y is up in the image
        right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
    T[:3, 3] = eye
    return T
