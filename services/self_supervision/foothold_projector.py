"""Projection of a foothold's contact footprint into a camera image (the label projection of
Wellhausen et al. 2019, used by the paper's self-supervision task).

The footprint is a disk of the toe's radius around the foothold on the horizontal ground plane
through it. Points on its rim are projected with the pinhole model (OpenCV convention: x right,
y down, z forward; pixel (row i, column j) has its centre at u = j, v = i) and the polygon they
form is filled: every pixel whose centre lies inside it is labelled.

Rules that make the result well defined:
- a footprint with any rim point behind the camera (closer than ``NEAR_PLANE_M`` along z) is
  skipped whole: its image would wrap around the horizon and label the wrong side;
- a footprint wholly outside the image is skipped; one partly outside labels its visible part;
- a footprint smaller than a pixel, whose polygon covers no pixel centre, labels the one pixel
  containing its projected centre, so a distant foothold still gives a label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from proto.messages import CameraModel

RIM_POINTS = 16
NEAR_PLANE_M = 0.05


@dataclass(frozen=True, slots=True, eq=False)
class Pinhole:
    """A camera's pinhole projection, parsed once from its CameraModel: a Mission Graph node
    projects every foothold walked near it, so it keeps one of these rather than re-reading
    the flat T_world_camera list each time."""

    rotation: np.ndarray  # R_world_camera (3, 3)
    position: np.ndarray  # camera centre in the world (3,)
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def of(cls, camera: CameraModel) -> Pinhole:
        T = camera_to_world(camera)
        rotation, position = T[:3, :3].copy(), T[:3, 3].copy()
        rotation.flags.writeable = position.flags.writeable = False  # shared by whoever holds the pinhole
        return cls(rotation, position, camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coordinates (N, 2) as (u, v) and depth along the optical axis (N,)."""
        p_cam = (np.asarray(points_world, dtype=np.float64) - self.position) @ self.rotation  # R^T (p - t), row-wise
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p_cam[:, 0] / z + self.cx
            v = self.fy * p_cam[:, 1] / z + self.cy
        return np.stack([u, v], axis=1), z


def camera_to_world(camera: CameraModel) -> np.ndarray:
    return np.asarray(camera.T_world_camera, dtype=np.float64).reshape(4, 4)


def camera_position(camera: CameraModel) -> np.ndarray:
    return camera_to_world(camera)[:3, 3].copy()


def footprint_rim(center_world: np.ndarray, radius: float, points: int = RIM_POINTS) -> np.ndarray:
    theta = np.linspace(0.0, 2.0 * np.pi, points, endpoint=False)
    rim = np.empty((points, 3))
    rim[:, 0] = center_world[0] + radius * np.cos(theta)
    rim[:, 1] = center_world[1] + radius * np.sin(theta)
    rim[:, 2] = center_world[2]
    return rim


def _fill_convex_polygon(poly_uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Flat indices (row * width + col) of the pixels whose centres lie inside a convex polygon
    (or on its boundary), row by row: each pixel row's centre line crosses the polygon in one
    span, bounded by where it meets the edges."""
    v_lo, v_hi = poly_uv[:, 1].min(), poly_uv[:, 1].max()
    rows = np.arange(max(int(np.ceil(v_lo)), 0), min(int(np.floor(v_hi)), height - 1) + 1)
    if rows.size == 0:
        return np.empty(0, dtype=np.int64)
    a, b = poly_uv, np.roll(poly_uv, -1, axis=0)
    dv = b[:, 1] - a[:, 1]
    v = rows[:, None].astype(np.float64)
    crosses = (np.minimum(a[:, 1], b[:, 1]) <= v) & (v <= np.maximum(a[:, 1], b[:, 1]))
    with np.errstate(divide="ignore", invalid="ignore"):
        u = a[:, 0] + (v - a[:, 1]) * (b[:, 0] - a[:, 0]) / dv
    # An edge along a row's centre line (dv = 0) spans both its end points.
    flat = dv == 0
    u_lo = np.where(flat, np.minimum(a[:, 0], b[:, 0]), u)
    u_hi = np.where(flat, np.maximum(a[:, 0], b[:, 0]), u)
    left = np.where(crosses, u_lo, np.inf).min(axis=1)
    right = np.where(crosses, u_hi, -np.inf).max(axis=1)
    # Clipped to one column beyond the image before the cast, so far-off spans stay in range.
    j0 = np.ceil(np.clip(left, -1, width)).astype(np.int64).clip(0, None)
    j1 = np.floor(np.clip(right, -1, width)).astype(np.int64).clip(None, width - 1)
    counts = np.maximum(j1 - j0 + 1, 0)
    if not counts.any():
        return np.empty(0, dtype=np.int64)
    # Row i's pixels are i * width + j0[i] ... i * width + j1[i].
    starts = rows * width + j0
    offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(starts, counts) + offsets


def footprint_pixels(
    camera: CameraModel | Pinhole, center_world, radius: float, rim_world: np.ndarray | None = None
) -> np.ndarray:
    """Flat pixel indices (row * width + col) the footprint covers in ``camera``'s image; empty
    when the footprint is behind the camera or outside the image. ``rim_world``: the
    footprint's rim, when the caller projects one foothold into many images."""
    pinhole = camera if isinstance(camera, Pinhole) else Pinhole.of(camera)
    center = np.asarray(center_world, dtype=np.float64)
    rim = footprint_rim(center, radius) if rim_world is None else rim_world
    rim_uv, rim_z = pinhole.project(rim)
    # Behind the camera, or so far off that the projection overflows: nothing of it is in view.
    if not np.all(rim_z > NEAR_PLANE_M) or not np.isfinite(rim_uv).all():
        return np.empty(0, dtype=np.int64)
    pixels = _fill_convex_polygon(rim_uv, pinhole.width, pinhole.height)
    if pixels.size:
        return pixels
    centre_uv, _ = pinhole.project(center[None, :])
    uc, vc = centre_uv[0]
    j, i = int(np.floor(uc + 0.5)), int(np.floor(vc + 0.5))
    if 0 <= j < pinhole.width and 0 <= i < pinhole.height:
        return np.array([i * pinhole.width + j], dtype=np.int64)
    return np.empty(0, dtype=np.int64)
